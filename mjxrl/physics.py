"""Physics backends: the only module that calls MJX.

Env code builds a :class:`Physics` once (static, closed over by jitted code) and then
uses :func:`reset_data`, :func:`step` and :func:`forward`. After :func:`step` the
position- and velocity-derived fields (body/site/geom poses, COM velocities, sensors)
describe the *new* ``qpos``/``qvel``, as after dm_control's legacy step; MJX's own
``mjx.step`` leaves them one step behind, which would lag every reward and observation
that reads them.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

Impl = Literal["jax", "auto"]
VALID_IMPLS = ("jax", "auto")


@dataclasses.dataclass(frozen=True, eq=False)
class Physics:
    """A compiled model on one backend: static, hashable by identity.

    Attributes:
      mj_model: the host MuJoCo model (source of truth for sizes and names).
      model: the device model (an ``mjx.Model`` for ``impl="jax"``).
      n_substeps: physics steps per control step.
      impl: the backend actually in use.
    """

    mj_model: mujoco.MjModel
    model: mjx.Model
    n_substeps: int
    impl: str

    @property
    def control_dt(self) -> float:
        """Seconds of simulated time per control step."""
        return float(self.mj_model.opt.timestep) * self.n_substeps


def resolve_impl(impl: str) -> str:
    """Map ``auto`` to a concrete backend and reject unknown names."""
    if impl not in VALID_IMPLS:
        raise ValueError(f"unknown physics impl {impl!r}; valid: {', '.join(VALID_IMPLS)}")
    return "jax"


def load(mj_model: mujoco.MjModel, *, n_substeps: int = 1, impl: str = "auto") -> Physics:
    """Put a MuJoCo model on the chosen backend."""
    if n_substeps < 1:
        raise ValueError(f"n_substeps must be >= 1, got {n_substeps}")
    impl = resolve_impl(impl)
    supported = (mujoco.mjtIntegrator.mjINT_EULER, mujoco.mjtIntegrator.mjINT_IMPLICITFAST)
    if mj_model.opt.integrator not in supported:
        raise ValueError(f"integrator {mujoco.mjtIntegrator(mj_model.opt.integrator).name} is not supported; use Euler or implicitfast")
    model = mjx.put_model(mj_model, impl="jax")
    return Physics(mj_model=mj_model, model=model, n_substeps=n_substeps, impl=impl)


def _strip_weak_types(tree):
    # make_data returns weakly typed scalars; step outputs are strongly typed. Without this
    # a scan carry built from reset data retraces or fails on dtype mismatch.
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=x.dtype) if hasattr(x, "dtype") else x, tree)


def _position_velocity(phys: Physics, data: mjx.Data) -> mjx.Data:
    """Position- and velocity-dependent stages (MuJoCo's ``mj_step1``)."""
    m = phys.model
    data = mjx.fwd_position(m, data)
    data = mjx.sensor_pos(m, data)
    data = mjx.fwd_velocity(m, data)
    return mjx.sensor_vel(m, data)


def _acceleration_integrate(phys: Physics, data: mjx.Data) -> mjx.Data:
    """Actuation, acceleration, constraint solve and Euler/implicit integration
    (MuJoCo's ``mj_step2``), reusing the position/velocity stages already in ``data``."""
    m = phys.model
    data = mjx.fwd_actuation(m, data)
    data = mjx.fwd_acceleration(m, data)
    if data._impl.efc_J.size == 0:  # no constraint rows: the smooth acceleration is final
        data = data.replace(qacc=data.qacc_smooth)
    else:
        data = mjx.solve(m, data)
        data = mjx.sensor_acc(m, data)
    if phys.mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER:
        return mjx.euler(m, data)
    return mjx.implicit(m, data)


def reset_data(phys: Physics, qpos: jax.Array, qvel: jax.Array | None = None) -> mjx.Data:
    """Fresh data at (qpos, qvel) with every derived field computed (a full forward)."""
    data = mjx.make_data(phys.model)
    qvel = jnp.zeros(phys.mj_model.nv) if qvel is None else qvel
    data = data.replace(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32))
    data = mjx.forward(phys.model, data)
    return _strip_weak_types(data)


def forward(phys: Physics, data: mjx.Data) -> mjx.Data:
    """Full forward dynamics at the current state (no integration)."""
    return mjx.forward(phys.model, data)


def step(phys: Physics, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
    """Advance one control step (``n_substeps`` physics steps) holding ``ctrl``.

    Each physics step is ``mj_step2`` then ``mj_step1`` (dm_control's legacy order):
    the same work as one ``mjx.step``, but the derived fields end up describing the new
    state. ``data`` must come from :func:`reset_data` or :func:`step`.
    """
    data = data.replace(ctrl=jnp.asarray(ctrl, data.ctrl.dtype))

    def substep(d, _):
        return _position_velocity(phys, _acceleration_integrate(phys, d)), None

    data, _ = jax.lax.scan(substep, data, None, length=phys.n_substeps)
    return data


def is_finite(data: mjx.Data) -> jax.Array:
    """True where the integration state holds no NaN/inf."""
    return jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
