"""Physics backends: the only module that calls MJX or MuJoCo's stepping.

Env code builds a :class:`Physics` once (static, closed over by jitted code) and then
uses :func:`reset_data`, :func:`step`, :func:`set_state` and :func:`forward`; it never
branches on the backend. After :func:`step` the position- and velocity-derived fields
(body/site/geom poses, COM velocities, sensors) describe the *new* ``qpos``/``qvel``,
as after dm_control's legacy step; MJX's own ``mjx.step`` leaves them one step behind,
which would lag every reward and observation that reads them.

Backends (``impl``):
  * ``jax``: MJX-JAX, any device, differentiable.
  * ``warp``: MJX-Warp (needs ``warp-lang``); step then a full forward, so a step
    costs about one extra forward pass to keep the derived fields current.
  * ``native``: MuJoCo's C engine on the CPU through ``jax.pure_callback``
    (:mod:`mjxrl.native`); bit-identical to ``mj_step``, not differentiable.
  * ``auto``: ``native`` when JAX's default device is a CPU, else ``jax``.

Domain randomisation: every function takes ``params``, a mapping from MjModel field
names (``geom_friction``, ``body_mass``, ``opt.timestep``, ...) to per-simulation
values of the field's shape; on ``jax``/``warp`` they replace the device model's
fields (constants derived from them are not recomputed), on ``native`` they are
per-simulation model fields of the batch (``mj_setConst`` is rerun when needed).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib.util
import io
from typing import Any, Literal, Mapping

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# mujoco.mjx prints "Failed to import warp" to stdout when MJX-Warp is not installed (the
# usual case; impl="warp" reports it clearly): keep it off the user's terminal
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from mjxrl import native

Impl = Literal["jax", "warp", "native", "auto"]
VALID_IMPLS = ("auto", "jax", "native", "warp")
SOLVER_LOOPS = ("while", "scan", "unrolled")
Params = Mapping[str, jax.Array] | None


@dataclasses.dataclass(frozen=True, eq=False)
class Physics:
    """A compiled model on one backend: static, hashable by identity.

    Attributes:
      mj_model: the host MuJoCo model (source of truth for sizes and names).
      model: the device model (an ``mjx.Model``) on ``jax``/``warp``; ``None`` on ``native``.
      n_substeps: physics steps per control step.
      impl: the backend actually in use.
      sim: the native simulator on ``native``, else ``None``.
      solver_loop: ``jax`` only: how the constraint solver iterates (see :func:`solve`).
    """

    mj_model: mujoco.MjModel
    model: Any
    n_substeps: int
    impl: str
    sim: native.Simulator | None = None
    solver_loop: str = "scan"

    @property
    def control_dt(self) -> float:
        """Seconds of simulated time per control step."""
        return float(self.mj_model.opt.timestep) * self.n_substeps


def resolve_impl(impl: str, device: str | None = None) -> str:
    """Map ``auto`` to a concrete backend; reject unknown or impossible choices.

    Args:
      impl: one of ``VALID_IMPLS``.
      device: the JAX platform to run on (default: JAX's default backend).
    """
    if impl not in VALID_IMPLS:
        raise ValueError(f"unknown physics impl {impl!r}; valid: {', '.join(VALID_IMPLS)}")
    device = device or jax.default_backend()
    if impl == "auto":
        return "native" if device == "cpu" else "jax"
    if impl == "native" and device != "cpu":
        raise ValueError(
            f"impl='native' runs MuJoCo's C engine on the CPU, but JAX's default device is {device!r}: "
            "use impl='jax' (or 'warp') on an accelerator, or JAX_PLATFORMS=cpu to stay on the CPU"
        )
    if impl == "warp" and importlib.util.find_spec("warp") is None:
        raise ValueError("impl='warp' needs MJX-Warp: pip install warp-lang (or use impl='jax')")
    return impl


# XLA:CPU's fusion emitters (its default) compile some MJX-JAX graphs (deep kinematic chains:
# the Jaco arm, PegInsertion's chain string) into code that runs orders of magnitude slower;
# but PPO on native physics trains slower without them (the networks' updates), so the flag is
# for processes that run MJX-JAX on a CPU only (`benchmarks/notes/pixel_env_throughput.md`,
# "XLA:CPU fusion emitters"). CPU only; no effect on GPUs.
CPU_XLA_FLAG = "--xla_cpu_use_fusion_emitters=false"


def use_cpu_xla_flags() -> bool:
    """Add :data:`CPU_XLA_FLAG` to ``XLA_FLAGS`` unless the option is already set there (either
    way). XLA reads the variable when JAX starts its backends, so call this first thing in a
    process that runs MJX-JAX on a CPU (the ``mjxrl`` command does with ``--impl jax``). Returns
    whether the flag is in effect."""
    import os

    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {CPU_XLA_FLAG}".strip()
    return CPU_XLA_FLAG in os.environ["XLA_FLAGS"]


_WARNED_CPU_FLAGS = False


def _warn_cpu_fusion_emitters() -> None:
    import os
    import warnings

    global _WARNED_CPU_FLAGS
    if _WARNED_CPU_FLAGS or jax.default_backend() != "cpu" or CPU_XLA_FLAG in os.environ.get("XLA_FLAGS", ""):
        return
    _WARNED_CPU_FLAGS = True
    warnings.warn(f"MJX-JAX on XLA:CPU with its fusion emitters on: some models run orders of magnitude slower "
                  f"(deep kinematic chains such as the Jaco arm's). Start the process with "
                  f"XLA_FLAGS={CPU_XLA_FLAG} (the mjxrl command does with --impl jax), or call "
                  "mjxrl.physics.use_cpu_xla_flags() before JAX runs anything", RuntimeWarning, stacklevel=3)


def check_solver_loop(loop: str) -> None:
    """Reject an unknown ``solver_loop`` (see :func:`solve`), listing the valid ones."""
    if loop not in SOLVER_LOOPS:
        raise ValueError(f"unknown solver_loop {loop!r}; valid: {', '.join(SOLVER_LOOPS)}")


def load(
    mj_model: mujoco.MjModel,
    *,
    n_substeps: int = 1,
    impl: str = "auto",
    threads: int = 0,
    fields: tuple[str, ...] | None = None,
    solver_loop: str = "scan",
) -> Physics:
    """Put a MuJoCo model on the chosen backend.

    Args:
      mj_model: the compiled model.
      n_substeps: physics steps per control step.
      impl: backend, see the module docstring.
      threads: native only: CPU threads for batched stepping (0: every available core).
      fields: native only: the derived MjData fields the env reads (``sensordata``,
        ``site_xpos``, ...; default ``native.DEFAULT_DERIVED``). ``time``, ``qpos``,
        ``qvel``, ``act``, ``ctrl`` and the mocap poses are always carried.
      solver_loop: ``jax`` only: ``scan`` (default: a fixed trip count, no host sync per
        iteration on a GPU), ``unrolled`` or ``while`` (MJX's early-exit loop); see :func:`solve`.
    """
    if n_substeps < 1:
        raise ValueError(f"n_substeps must be >= 1, got {n_substeps}")
    check_solver_loop(solver_loop)
    impl = resolve_impl(impl)
    supported = (mujoco.mjtIntegrator.mjINT_EULER, mujoco.mjtIntegrator.mjINT_IMPLICITFAST)
    if mj_model.opt.integrator not in supported:
        raise ValueError(f"integrator {mujoco.mjtIntegrator(mj_model.opt.integrator).name} is not supported; "
                         "use Euler or implicitfast")
    if impl == "native":
        sim = native.Simulator(mj_model, n_substeps, threads,
                               native.DEFAULT_DERIVED if fields is None else tuple(fields))
        return Physics(mj_model=mj_model, model=None, n_substeps=n_substeps, impl=impl, sim=sim)
    if impl == "jax":
        _warn_cpu_fusion_emitters()
    model = mjx.put_model(mj_model, impl=impl)
    return Physics(mj_model=mj_model, model=model, n_substeps=n_substeps, impl=impl, solver_loop=solver_loop)


def float32_matmuls(fn):
    """Run ``fn`` (physics, rendering) at full float32 matmul precision, whatever the
    caller's setting: on a GPU the default would use TF32 passes (10-bit mantissas).
    Learners set their own precision (e.g. ``ppo.matmul_precision``)."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return wrapped



def _strip_weak_types(tree):
    # make_data returns weakly typed scalars; step outputs are strongly typed. Without this
    # a scan carry built from reset data retraces or fails on dtype mismatch.
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=x.dtype) if hasattr(x, "dtype") else x, tree)


def _model(phys: Physics, params: Params):
    """The device model with per-simulation fields replaced."""
    m = phys.model
    for name, value in (params or {}).items():
        if name.startswith("opt."):
            m = m.replace(opt=m.opt.replace(**{name[4:]: value}))
        elif not hasattr(m, name):
            raise ValueError(f"unknown model field {name!r} in params")
        else:
            m = m.replace(**{name: jnp.asarray(value, getattr(m, name).dtype)})
    return m


def _position_velocity(m, data: mjx.Data) -> mjx.Data:
    """Position- and velocity-dependent stages (MuJoCo's ``mj_step1``)."""
    data = mjx.fwd_position(m, data)
    data = mjx.sensor_pos(m, data)
    data = mjx.fwd_velocity(m, data)
    return mjx.sensor_vel(m, data)


def _acceleration_integrate(phys: Physics, m, data: mjx.Data) -> mjx.Data:
    """Actuation, acceleration, constraint solve and Euler/implicit integration
    (MuJoCo's ``mj_step2``), reusing the position/velocity stages already in ``data``."""
    data = mjx.fwd_actuation(m, data)
    data = mjx.fwd_acceleration(m, data)
    if data._impl.efc_J.size == 0:  # no constraint rows: the smooth acceleration is final
        data = data.replace(qacc=data.qacc_smooth)
    else:
        data = solve(m, data, phys.solver_loop)
        data = mjx.sensor_acc(m, data)
    if phys.mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER:
        return mjx.euler(m, data)
    return mjx.implicit(m, data)


def solve(m, data: mjx.Data, loop: str = "scan") -> mjx.Data:
    """The constraint solve of MJX-JAX (``mjx.solve``), optionally with a fixed trip count.

    ``while`` is ``mjx.solve``: its loop stops once every simulation has converged, which
    on a GPU means copying the stop flag to the host after each iteration (a sync that
    drains the launch queue). ``scan`` runs exactly ``opt.iterations`` iterations, each
    simulation freezing its own solution once converged, so results equal ``mjx.solve``'s
    (same iterations, same per-simulation stop rule); ``unrolled`` also inlines them.
    Both rely on MJX's private solver stages (mujoco/mujoco-mjx are bounded to their major
    versions in pyproject.toml; if a release moves them, this raises and names ``while``;
    ``tests/test_physics_solver.py``, slow, compares them with ``mjx.solve``, and CI checks
    the default through the MJX-vs-native agreement in ``tests/test_native.py``). ``scan`` is the
    default because it steps fastest of the three on a GPU (the gpu_profile benchmark).
    """
    if loop == "while" or m.opt.iterations == 1:
        return mjx.solve(m, data)
    mjx_math, mjx_solver, DisableBit, SolverType = _mjx_solver_stages()
    qacc = data.qacc_smooth
    if not m.opt.disableflags & DisableBit.WARMSTART:
        warm = mjx_solver.Context.create(m, data.replace(qacc=data.qacc_warmstart), grad=False)
        smooth = mjx_solver.Context.create(m, data.replace(qacc=data.qacc_smooth), grad=False)
        qacc = jnp.where(warm.cost < smooth.cost, data.qacc_warmstart, data.qacc_smooth)
    data = data.replace(qacc=qacc)

    def converged(ctx):
        improvement = mjx_solver._rescale(m, data, ctx.prev_cost - ctx.cost)  # noqa: SLF001
        gradient = mjx_solver._rescale(m, data, mjx_math.norm(ctx.grad))  # noqa: SLF001
        return (improvement < m.opt.tolerance) | (gradient < m.opt.tolerance)

    def iteration(ctx, _):
        new = mjx_solver._linesearch(m, data, ctx)  # noqa: SLF001
        new = mjx_solver._update_constraint(m, data, new)  # noqa: SLF001
        new = mjx_solver._update_gradient(m, data, new)  # noqa: SLF001
        if m.opt.solver == SolverType.NEWTON:
            search = -new.Mgrad
        else:  # conjugate gradient, Polak-Ribiere
            beta = jnp.dot(new.grad, new.Mgrad - ctx.Mgrad) / jnp.maximum(mujoco.mjMINVAL, jnp.dot(ctx.grad, ctx.Mgrad))
            search = -new.Mgrad + jnp.maximum(0.0, beta) * ctx.search
        new = new.replace(search=search, solver_niter=ctx.solver_niter + 1)
        done = converged(ctx)
        return jax.tree.map(lambda a, b: jnp.where(done, b, a), new, ctx), None

    ctx = mjx_solver.Context.create(m, data)
    ctx, _ = jax.lax.scan(iteration, ctx, None, length=int(m.opt.iterations), unroll=loop == "unrolled")
    return data.tree_replace({"qfrc_constraint": ctx.qfrc_constraint, "qacc": ctx.qacc,
                              "_impl.efc_force": ctx.efc_force})


def _mjx_solver_stages():
    try:
        from mujoco.mjx._src import math as mjx_math
        from mujoco.mjx._src import solver as mjx_solver
        from mujoco.mjx._src.types import DisableBit, SolverType

        for name in ("Context", "_rescale", "_linesearch", "_update_constraint", "_update_gradient"):
            getattr(mjx_solver, name)
    except (ImportError, AttributeError) as e:
        raise RuntimeError(
            f"this MJX version lacks the solver stages solver_loop='scan'/'unrolled' use ({e}); "
            "set env.solver_loop='while' (mjx.solve) or install a mujoco-mjx 3.x release"
        ) from e
    return mjx_math, mjx_solver, DisableBit, SolverType


def _mjx_inputs(data, fields: Mapping[str, jax.Array]):
    return data.replace(**{k: jnp.asarray(v, getattr(data, k).dtype) for k, v in fields.items()})


@float32_matmuls
def reset_data(phys: Physics, qpos: jax.Array, qvel: jax.Array | None = None, params: Params = None,
               **state: jax.Array):
    """Fresh data (MuJoCo's defaults) at (qpos, qvel) with every derived field computed.

    ``state`` sets other state fields of the fresh data (``time``, ``act``, ``mocap_pos``, ...).
    """
    qvel = jnp.zeros(phys.mj_model.nv) if qvel is None else qvel
    fields = {"qpos": jnp.asarray(qpos, jnp.float32), "qvel": jnp.asarray(qvel, jnp.float32)}
    fields.update({k: jnp.asarray(v, jnp.float32) for k, v in state.items()})
    unknown = [k for k in fields if k not in native.STATE_FIELDS]
    if unknown:
        raise ValueError(f"cannot set {unknown}; settable state fields: {', '.join(native.STATE_FIELDS)}")
    if phys.impl == "native":
        return phys.sim.run("forward", phys.sim.default_state(), fields, params or {})
    m = _model(phys, params)
    data = mjx.make_data(phys.model if phys.impl == "jax" else phys.mj_model, impl=phys.impl)
    data = mjx.forward(m, _mjx_inputs(data, fields))
    return _strip_weak_types(data)


@float32_matmuls
def set_state(phys: Physics, data, params: Params = None, **fields: jax.Array):
    """Overwrite state fields (``time``, ``qpos``, ``qvel``, ``mocap_pos``, ...) and
    recompute every derived field (a full forward)."""
    if phys.impl == "native":
        return phys.sim.run("forward", data.state, fields, params or {})
    unknown = [k for k in fields if k not in native.STATE_FIELDS]
    if unknown:
        raise ValueError(f"cannot set {unknown}; settable state fields: {', '.join(native.STATE_FIELDS)}")
    return mjx.forward(_model(phys, params), _mjx_inputs(data, fields))


@float32_matmuls
def forward(phys: Physics, data, params: Params = None):
    """Full forward dynamics at the current state (no integration)."""
    if phys.impl == "native":
        return phys.sim.run("forward", data.state, {}, params or {})
    return mjx.forward(_model(phys, params), data)


@float32_matmuls
def step(
    phys: Physics,
    data,
    ctrl: jax.Array,
    params: Params = None,
    *,
    pin_qpos: tuple[Any, jax.Array] | None = None,
    **inputs: jax.Array,
):
    """Advance one control step (``n_substeps`` physics steps) holding ``ctrl``.

    ``inputs`` sets other user inputs for the step (``mocap_pos``, ``mocap_quat``,
    ``qfrc_applied``, ``xfrc_applied``); the applied forces hold for this step only
    (zero unless given), mocap poses persist. On ``jax`` each physics step is ``mj_step2``
    then ``mj_step1`` (dm_control's legacy order): the same work as one ``mjx.step``,
    but the derived fields end up describing the new state. ``data`` must come from
    :func:`reset_data`, :func:`set_state` or :func:`step`.

    ``pin_qpos=(indices, values)`` sets those ``qpos`` entries after the last physics
    step, and the derived fields describe the pinned state (a blocked gripper: the same
    result as :func:`set_state` after the step, without a second forward pass on MJX).
    """
    inputs = {"ctrl": ctrl, **inputs}
    unknown = [k for k in inputs if k not in ("ctrl", "mocap_pos", "mocap_quat", "qfrc_applied", "xfrc_applied")]
    if unknown:
        raise ValueError(f"unknown step inputs {unknown}; "
                         "valid: ctrl, mocap_pos, mocap_quat, qfrc_applied, xfrc_applied")
    pin = (lambda q: q) if pin_qpos is None else (lambda q: q.at[pin_qpos[0]].set(pin_qpos[1]))
    if phys.impl == "native":
        data = phys.sim.run("step", data.state, inputs, params or {})
        return data if pin_qpos is None else set_state(phys, data, params, qpos=pin(data.qpos))
    m = _model(phys, params)
    for name in ("qfrc_applied", "xfrc_applied"):  # per-step inputs on every backend
        inputs.setdefault(name, jnp.zeros_like(getattr(data, name)))
    data = _mjx_inputs(data, inputs)
    if phys.impl == "warp":  # mjx.step runs the whole forward pass itself
        for _ in range(phys.n_substeps):
            data = mjx.step(m, data)
        return mjx.forward(m, data.replace(qpos=pin(data.qpos)))
    if "mocap_pos" in inputs or "mocap_quat" in inputs:
        # mocap poses feed the position stage (weld residuals, poses): the stages carried
        # over from the last step describe the old poses, so recompute them (mj_step does)
        data = _position_velocity(m, data)

    def substep(d, i):
        d = _acceleration_integrate(phys, m, d)
        if pin_qpos is not None:  # MuJoCo's forward never writes qacc_warmstart: same state as set_state
            d = d.replace(qpos=jnp.where(i == phys.n_substeps - 1, pin(d.qpos), d.qpos))
        return _position_velocity(m, d), None

    data, _ = jax.lax.scan(substep, data, jnp.arange(phys.n_substeps))
    return data


def is_finite(data) -> jax.Array:
    """True where the integration state holds no NaN/inf (``qpos``/``qvel``; every float leaf of a
    state from physics mjxrl does not run, e.g. a Brax env's, :mod:`mjxrl.brax`)."""
    if not hasattr(data, "qpos"):
        leaves = [x for x in jax.tree.leaves(data) if jnp.issubdtype(jnp.result_type(x), jnp.floating)]
        return jnp.all(jnp.asarray([jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.asarray(True)
    return jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))


def mj_state(phys: Physics, data) -> np.ndarray:
    """Host copy of the float64 ``mjSTATE_INTEGRATION`` row(s) of ``data`` (leading
    batch axes kept): exact on ``native``, float32 values widened on ``jax``/``warp``."""
    if phys.impl == "native":
        bits = np.ascontiguousarray(np.asarray(data.state))
        return phys.sim.full_rows(bits.view(np.float64))
    lead = tuple(np.shape(data.qpos)[:-1])
    host = {f: np.asarray(getattr(data, f))
            for f in ("time", "qpos", "qvel", "act", "ctrl", "qacc_warmstart", "mocap_pos", "mocap_quat")}
    size = mujoco.mj_stateSize(phys.mj_model, mujoco.mjtState.mjSTATE_INTEGRATION)
    rows = np.empty(lead + (size,))
    d = mujoco.MjData(phys.mj_model)
    for idx in np.ndindex(*lead):
        for f, v in host.items():
            if f == "time":
                d.time = float(v[idx])
            else:
                getattr(d, f)[:] = v[idx]
        mujoco.mj_getState(phys.mj_model, d, rows[idx], mujoco.mjtState.mjSTATE_INTEGRATION)
    return rows


# --- kinematics and MuJoCo Warp's renderer, for mjxrl.render --------------------------------

_KINEMATIC_MODELS: dict[int, tuple[mujoco.MjModel, Any]] = {}


def _kinematic_model(mj_model: mujoco.MjModel):
    """The MJX-JAX model of ``mj_model``, put once per host model (kept beside it so its id stays unique)."""
    key = id(mj_model)
    if key not in _KINEMATIC_MODELS:
        with jax.ensure_compile_time_eval():  # may be first called while tracing: keep the model concrete
            _KINEMATIC_MODELS[key] = (mj_model, mjx.put_model(mj_model))
    return _KINEMATIC_MODELS[key][1]


def kinematics(mj_model: mujoco.MjModel, qpos: jax.Array, mocap_pos: jax.Array | None = None,
               mocap_quat: jax.Array | None = None) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """``(geom_xpos, geom_xmat, cam_xpos, cam_xmat)`` of one simulation at ``qpos`` (and mocap poses):
    forward kinematics, pure JAX (MJX's), for data that does not carry them (native data carries only
    what its env asked for). ``xmat``s flat ``[n, 9]`` as MuJoCo's; a model without dofs (a static
    scene, which MJX cannot scan) is posed on the host."""
    if mj_model.nq == 0:
        d = mujoco.MjData(mj_model)
        mujoco.mj_forward(mj_model, d)
        return tuple(jnp.asarray(x, jnp.float32) for x in (d.geom_xpos, d.geom_xmat, d.cam_xpos, d.cam_xmat))
    m = _kinematic_model(mj_model)
    d = mjx.make_data(m).replace(qpos=qpos)
    if mj_model.nmocap and mocap_pos is not None:
        d = d.replace(mocap_pos=mocap_pos, mocap_quat=mocap_quat)
    d = mjx.camlight(m, mjx.com_pos(m, mjx.kinematics(m, d)))
    return d.geom_xpos, d.geom_xmat, d.cam_xpos, d.cam_xmat


def warp_render_context(mj_model: mujoco.MjModel, num_worlds: int, width: int, height: int, camera_id: int):
    """``(model, context)`` of MuJoCo Warp's batch renderer for ``num_worlds`` simulations, RGB and
    depth of camera ``camera_id`` only (``impl='warp'`` physics; needs MJX-Warp)."""
    model = mjx.put_model(mj_model, impl="warp")
    active = [i == camera_id for i in range(mj_model.ncam)]
    context = mjx.create_render_context(mj_model, num_worlds, cam_res=(width, height), render_rgb=True,
                                        render_depth=True, cam_active=active)
    return model, context


def warp_render(model: Any, context: Any, data: Any, camera_id: int, far: float) -> tuple[jax.Array, jax.Array]:
    """RGB in [0, 1] ``[B, H, W, 3]`` and depth in metres ``[B, H, W, 1]`` of a batch of Warp ``mjx.Data``."""
    rgb, depth, _ = mjx.render(model, data, context)
    rgb = mjx.get_rgb(context, camera_id, rgb)
    # get_depth divides by a scale and clips to [0, 1]: scale by the far plane, then undo it
    return rgb, mjx.get_depth(context, camera_id, depth, far) * far
