"""``PointMassEasy``: DM Control's planar point mass, easy task.

A small, fast task for learning tests. Model: ``point_mass.xml`` from the installed
dm_control suite, unchanged except for the solver limits (contacts are disabled in
the model, so the solver does no work).

Task (as ``dm_control.suite.point_mass.easy``): control timestep 0.02 s = 1 physics
step, 1000 steps (20 s); observation ``state`` (4) = position (2), velocity (2); reward
``near_target * (control_reward + 4) / 5`` with ``near_target = tolerance(|target -
mass|, (0, r), margin=r)`` (gaussian) and ``control_reward`` the mean of quadratic
``tolerance(ctrl, margin=1, value_at_margin=0)``; reset uniform in the joint ranges.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from mjxrl import core, physics, rewards
from mjxrl.envs import dm_suite


@dataclasses.dataclass(frozen=True)
class PointMassConfig(core.EnvConfig):
    """PointMassEasy settings."""

    episode_length: int = 1000


class PointMassEasy(core.Env):
    """Move the mass onto the target at the centre with small controls."""

    def __init__(self, config: PointMassConfig):
        self.config = config
        spec = dm_suite.load_suite_spec("point_mass.xml")
        dm_suite.set_solver(spec, config.solver_iterations, config.ls_iterations)
        mj_model = spec.compile()
        self.physics = physics.load(mj_model, n_substeps=1, **config.physics_options(), fields=("geom_xpos",))
        self._target = mj_model.geom("target").id
        self._mass = mj_model.geom("pointmass").id
        self._target_size = float(mj_model.geom_size[self._target, 0])
        self._joints = dm_suite.JointRanges.of(mj_model)  # both slides limited: uniform over the arena

    def _obs(self, data) -> core.Obs:
        return {"state": jnp.concatenate([data.qpos, data.qvel])}

    def _reward(self, data) -> tuple[jax.Array, jax.Array]:
        dist = jnp.linalg.norm(data.geom_xpos[self._target] - data.geom_xpos[self._mass])
        size = self._target_size
        near = rewards.tolerance(dist, bounds=(0.0, size), margin=size)
        control = rewards.tolerance(data.ctrl, margin=1.0, value_at_margin=0.0, sigmoid="quadratic").mean()
        return near * (control + 4.0) / 5.0, dist

    def _reset(self, key: jax.Array) -> core.EnvState:
        key, sub = jax.random.split(key)
        return self.from_data(physics.reset_data(self.physics, self._joints.sample(sub)), key)

    def from_data(self, data, key: jax.Array) -> core.EnvState:
        """An episode start at a given physics state (exact resets, parity tests)."""
        _, dist = self._reward(data)
        return core.EnvState.initial(data, self._obs(data), key, metrics={"distance": dist})

    def _step(self, state: core.EnvState, action: jax.Array) -> core.EnvState:
        data = physics.step(self.physics, state.data, action)
        reward, dist = self._reward(data)
        return state.replace(data=data, obs=self._obs(data), reward=reward, metrics={"distance": dist})


core.register("PointMassEasy", PointMassEasy, PointMassConfig)
