"""Native MuJoCo on the CPU, behind JAX: ``mujoco.batch.Batch`` called through
``jax.pure_callback``.

Only :mod:`mjxrl.physics` uses this module. The physics state travels through JAX as
:class:`NativeData`: MuJoCo's float64 ``mjSTATE_INTEGRATION`` row (less the applied
forces, which are per-step inputs) stored bit for bit as ``uint32`` pairs (JAX runs in
float32, and a float32 round trip per step would break determinism and exact resets),
plus float32 copies of the fields env code reads (``qpos``, ``qvel``, ``ctrl``, and the
derived fields the env names: poses, sensors, ...). Every operation is one callback
over the whole batch: ``vmap`` (any nesting) is ``vmap_method="broadcast_all"``, and
the callback flattens the leading axes into the simulations of one ``Batch`` call.

Results are bit-identical to a loop of ``mujoco.mj_step`` over one ``MjData`` per
simulation (``Batch``'s own guarantee, kept because the rows never leave float64).
A simulation that diverges is reset by MuJoCo itself (its ``BADQPOS``/``BADQVEL``/
``BADQACC`` warnings); we report it as NaN instead, so that the auto-reset wrapper
resets and counts it exactly as on the MJX backends.
"""

from __future__ import annotations

import functools
import os
import threading
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import batch as mj_batch

# MjData fields of the integration row that physics.set_state / step inputs may write.
STATE_FIELDS = ("time", "qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "qfrc_applied", "xfrc_applied")
# The ones NativeData always mirrors in float32 (the others only on request).
MIRRORED = ("time", "qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat")
# Derived fields carried when an env does not name its own. Every carried field is
# copied out of MuJoCo and through JAX each step, so envs name just what they read
# (physics.load(fields=...)); the default set is a measurable share of a cheetah step
# (benchmarks/notes/native_throughput.md).
DEFAULT_DERIVED = (
    "xpos", "xquat", "xmat", "xipos", "site_xpos", "site_xmat", "geom_xpos", "geom_xmat",
    "sensordata", "subtree_com", "cvel", "qacc", "actuator_force", "ten_length",
)
_DIVERGED = slice(int(mujoco.mjtWarning.mjWARN_BADQPOS), int(mujoco.mjtWarning.mjWARN_BADQACC) + 1)
assert _DIVERGED.stop - _DIVERGED.start == 3, "BADQPOS, BADQVEL, BADQACC are adjacent in mjtWarning"
_STEP_STAGE = int(mujoco.mjtStage.mjSTAGE_VEL)  # derived fields at the new state, as mj_step1
_FORWARD_STAGE = int(mujoco.mjtStage.mjSTAGE_ACC)  # a full mj_forward


class GradientError(TypeError):
    """Raised when JAX differentiates through native physics."""


@struct.dataclass
class NativeData:
    """Physics data of the native backend (a leading batch axis once vmapped).

    Attributes:
      state: the float64 integration row without ``qfrc_applied``/``xfrc_applied``, as
        ``uint32`` pairs, ``(2 * Simulator.nstate,)``; ``physics.mj_state`` gives the
        full MuJoCo row.
      fields: float32 copies of the state and derived fields, by MjData name; read
        them as attributes (``data.qpos``). They are outputs: change the state with
        ``mjxrl.physics.set_state``.
    """

    state: jax.Array
    fields: dict[str, jax.Array]

    def __getattr__(self, name: str):
        try:
            fields = object.__getattribute__(self, "fields")
        except AttributeError:  # during construction and unpickling
            raise AttributeError(name) from None
        if name in fields:
            return fields[name]
        raise AttributeError(
            f"native physics data carries no field {name!r}; carried: {', '.join(sorted(fields))}. "
            f"Ask for it with mjxrl.physics.load(..., fields=({name!r},))"
        )


def default_threads() -> int:
    """The CPU cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


class Simulator:
    """Host side of one model: ``Batch`` objects by size, the row layout, the ops.

    Hashable by identity so that jitted code can close over it.
    """

    def __init__(self, mj_model: mujoco.MjModel, n_substeps: int, threads: int, derived: Sequence[str]):
        if threads < 0:
            raise ValueError(f"threads must be >= 0 (0: all available cores), got {threads}")
        self.mj_model = mj_model
        self.n_substeps = n_substeps
        self.threads = threads or default_threads()
        probe = mj_batch.Batch(mj_model, 1, 1)
        # Applied forces (qfrc_applied, xfrc_applied: 6 per body) are most of the row and
        # almost always zero; they are per-step inputs rather than carried state, so every
        # step moves half the bytes (the copies through JAX dominate on many cores).
        q_off, q_size = probe._component(mujoco.mjtState.mjSTATE_QFRC_APPLIED)
        x_off, x_size = probe._component(mujoco.mjtState.mjSTATE_XFRC_APPLIED)
        if x_off != q_off + q_size:
            raise AssertionError("mjSTATE_QFRC_APPLIED and mjSTATE_XFRC_APPLIED are expected to be adjacent")
        self.cut = (q_off, x_off + x_size)
        self.full_nstate = probe.nstate
        self.nstate = probe.nstate - (self.cut[1] - self.cut[0])
        mj_data = mujoco.MjData(mj_model)
        unknown = [f for f in derived if f not in mj_batch.DATA_FIELDS or f in MIRRORED]
        if unknown:
            raise ValueError(f"unknown derived fields {unknown}; valid: {', '.join(sorted(mj_batch.DATA_FIELDS))}")
        self.derived = tuple(dict.fromkeys(derived))
        self.shapes = {f: np.shape(getattr(mj_data, f)) for f in STATE_FIELDS}
        self.carried = MIRRORED + self.derived
        self.shapes.update({f: np.shape(getattr(mj_data, f)) for f in self.carried})
        # every float32 field travels packed in one array: one callback output, not dozens
        self.layout, offset = {}, 0
        for f in self.carried:
            size = int(np.prod(self.shapes[f], dtype=np.int64))
            self.layout[f] = (offset, size)
            offset += size
        self.packed_size = offset
        # The mirrored fields are columns of the full state rows (mjSTATE_<FIELD>): one gather
        # copies them all into the packed output (per-field binds and copies took 35-50 us a
        # step at 256 envs, the gather 15-22).
        cols = []
        for f in MIRRORED:
            o, size = probe._component(getattr(mujoco.mjtState, f"mjSTATE_{f.upper()}"))
            if size != self.layout[f][1]:
                raise AssertionError(f"state component of {f} has {size} values, MjData has {self.layout[f][1]}")
            cols.extend(range(o, o + size))
        self._mirror_cols = np.asarray(cols, np.intp)
        mujoco.mj_resetData(mj_model, mj_data)
        row = np.empty(self.full_nstate)
        mujoco.mj_getState(mj_model, mj_data, row, mujoco.mjtState.mjSTATE_INTEGRATION)
        self.default_row = self.carry_rows(row[None])[0]
        self._batches: dict[tuple, tuple[mj_batch.Batch, threading.Lock]] = {}
        self._cache_lock = threading.Lock()

    def carry_rows(self, full: np.ndarray) -> np.ndarray:
        """Full ``mjSTATE_INTEGRATION`` rows -> the carried rows (applied forces dropped)."""
        a, z = self.cut
        return np.concatenate([full[..., :a], full[..., z:]], axis=-1)

    def full_rows(self, carried: np.ndarray) -> np.ndarray:
        """Carried rows -> full ``mjSTATE_INTEGRATION`` rows (applied forces zero)."""
        a, z = self.cut
        zeros = np.zeros(carried.shape[:-1] + (z - a,), carried.dtype)
        return np.concatenate([carried[..., :a], zeros, carried[..., a:]], axis=-1)

    # -- JAX side -------------------------------------------------------------------

    def default_state(self) -> jax.Array:
        """The reset row (``mj_resetData``) as ``uint32`` bits."""
        return jnp.asarray(self.default_row.view(np.uint32))

    def result_shapes(self) -> tuple[jax.ShapeDtypeStruct, jax.ShapeDtypeStruct]:
        """Per-simulation shapes of a callback's outputs: state bits, packed float32 fields."""
        return (jax.ShapeDtypeStruct((2 * self.nstate,), jnp.uint32),
                jax.ShapeDtypeStruct((self.packed_size,), jnp.float32))

    def unpack(self, state: jax.Array, packed: jax.Array) -> NativeData:
        """Split the packed float32 output into named fields (in JAX, per simulation)."""
        fields = {f: packed[o : o + n].reshape(self.shapes[f]) for f, (o, n) in self.layout.items()}
        return NativeData(state=state, fields=fields)

    def run(self, kind: str, state: jax.Array, writes: Mapping[str, jax.Array],
            params: Mapping[str, jax.Array]) -> NativeData:
        """One batched op: load rows, write state fields, ``step`` or ``forward``."""
        for name in writes:
            if name not in STATE_FIELDS:
                raise ValueError(f"cannot set {name!r}; settable state fields: {', '.join(STATE_FIELDS)}")
        for name, value in writes.items():
            if jnp.shape(value) != self.shapes[name]:
                raise ValueError(
                    f"{name} must have shape {self.shapes[name]} (one simulation), got {jnp.shape(value)}; "
                    "batch with jax.vmap"
                )
        wnames, pnames = tuple(sorted(writes)), tuple(sorted(params))
        wvals = tuple(jnp.asarray(writes[n], jnp.float32) for n in wnames)
        pvals = tuple(jnp.asarray(params[n], jnp.float32) for n in pnames)
        return self.unpack(*_call(self, (kind, wnames, pnames), state, wvals, pvals))

    # -- host side ------------------------------------------------------------------

    def _batch(self, kind: str, nsim: int, pnames: tuple[str, ...]) -> tuple[mj_batch.Batch, threading.Lock]:
        # Batches that write model fields are kept apart from those that don't, so a
        # call without params never sees another call's randomised model. Steps get
        # their own persistent batch: when a row comes back unchanged, the next step
        # continues from the position/velocity stages of the last one instead of
        # recomputing them (the native_throughput benchmark measures the saving).
        key = (kind, nsim, pnames)
        with self._cache_lock:
            if key not in self._batches:
                b = mj_batch.Batch(self.mj_model, nsim, self.threads, persistent=kind == "step")
                for f in self.carried:
                    b.bind(f)
                for p in pnames:
                    b.expand(p)
                self._batches[key] = (b, threading.Lock())
            return self._batches[key]

    def host_op(self, op: tuple, state: np.ndarray, wvals: tuple, pvals: tuple):
        """The callback body: any leading batch axes of ``state`` are the simulations."""
        kind, wnames, pnames = op
        lead = state.shape[:-1]
        n = int(np.prod(lead, dtype=np.int64))
        rows = np.ascontiguousarray(state, dtype=np.uint32).reshape(n, 2 * self.nstate).view(np.float64)
        b, lock = self._batch(kind, n, pnames)
        a, z = self.cut
        with lock:
            full = b.state
            full[:, :a] = rows[:, :a]
            full[:, a:z] = 0.0  # applied forces: zero unless this call's inputs set them
            full[:, z:] = rows[:, a:]
            for name, value in zip(wnames, wvals):
                _write_changed(b.bind(name), np.asarray(value).reshape((n,) + self.shapes[name]))
            self._write_params(b, pnames, pvals, n)
            b.warning[:] = 0  # counters persist per simulation; a row is loaded fresh each call
            if kind == "step":
                b.step(nstep=self.n_substeps, stage=_STEP_STAGE)
            else:
                b.forward(stage=_FORWARD_STAGE)
            diverged = b.warning[:, _DIVERGED, 1].any(axis=1)
            out_rows = np.concatenate([full[:, :a], full[:, z:]], axis=1)
            packed = np.empty((n, self.packed_size), np.float32)
            packed[:, : len(self._mirror_cols)] = full[:, self._mirror_cols]
            for f in self.derived:
                o, size = self.layout[f]
                packed[:, o : o + size] = b.bind(f).reshape(n, size)
        if diverged.any():
            out_rows[diverged] = np.nan
            for f in ("qpos", "qvel"):
                o, size = self.layout[f]
                packed[diverged, o : o + size] = np.nan
        return out_rows.view(np.uint32).reshape(lead + (2 * self.nstate,)), packed.reshape(lead + (self.packed_size,))

    def _write_params(self, b: mj_batch.Batch, pnames: tuple, pvals: tuple, n: int) -> None:
        setconst = False
        for name, value in zip(pnames, pvals):
            target = b.expand(name)
            target[:] = np.asarray(value, np.float64).reshape(target.shape)
            setconst |= name.startswith("opt.") or name in mujoco.MjModel._setconst_inputs
        if setconst:
            b.set_const()


def _write_changed(target: np.ndarray, value: np.ndarray) -> None:
    """Write the float32 ``value`` into the float64 state ``target`` where it differs
    from the float32 mirror of ``target``: writing back a field with a few elements
    changed (e.g. pinned joints) keeps the other elements' float64 bits."""
    changed = target.astype(np.float32) != value
    target[changed] = value[changed]


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _call(sim: Simulator, op: tuple, state, wvals, pvals):
    def host(state, wvals, pvals):
        return sim.host_op(op, np.asarray(state), tuple(map(np.asarray, wvals)), tuple(map(np.asarray, pvals)))

    return jax.pure_callback(host, sim.result_shapes(), state, wvals, pvals, vmap_method="broadcast_all")


@_call.defjvp
def _no_gradient(sim, op, primals, tangents):
    raise GradientError(
        "native MuJoCo physics is not differentiable: build the env with impl='jax' "
        "(MJX-JAX) to take gradients through the simulation"
    )
