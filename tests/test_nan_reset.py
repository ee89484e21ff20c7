"""An env whose physics goes NaN is reset and counted, and does not poison the batch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mjxrl import core, loops, physics, wrappers
from mjxrl.envs import point_mass

from conftest import SMALL_ENV, SMALL_PPO, SMALL_TRAIN


class NaNPointMass(point_mass.PointMassEasy):
    """Point mass whose velocity becomes NaN at step 3 when it started at x > 0."""

    def _step(self, state, action):
        new = super()._step(state, action)
        poison = (state.t == 2) & (state.task > 0)
        qvel = jnp.where(poison, jnp.nan, new.data.qvel)
        data = physics.set_state(self.physics, new.data, qvel=qvel)
        return new.replace(data=data, obs={"state": jnp.concatenate([data.qpos, data.qvel])})

    def from_data(self, data, key):
        return super().from_data(data, key).replace(task=data.qpos[0])


core.register("NaNPointMassTest", NaNPointMass, point_mass.PointMassConfig)


def test_nan_env_is_reset_and_counted():
    env = core.make("NaNPointMassTest", **SMALL_ENV)
    vec = wrappers.VecEnv(env, 8)
    state = jax.jit(vec.reset)(jax.random.PRNGKey(0))
    poisoned = np.asarray(state.task > 0)
    assert 0 < poisoned.sum() < 8, "the seed must poison some envs but not all"
    step = jax.jit(vec.step)
    for _ in range(3):
        state = step(state, jnp.zeros((8, 2)))
    np.testing.assert_array_equal(state.stats.nan_reset, poisoned)
    np.testing.assert_array_equal(state.terminated, poisoned)
    assert np.all(np.isfinite(state.obs["state"])), "NaN envs start a fresh episode"
    assert np.all(np.isfinite(state.final_obs["state"]))
    np.testing.assert_array_equal(np.asarray(state.t)[poisoned], 0)
    np.testing.assert_array_equal(np.asarray(state.t)[~poisoned], 3)
    np.testing.assert_array_equal(np.asarray(state.reward)[poisoned], 0.0)


def test_training_survives_nan_envs():
    cfg = loops.make_config({**SMALL_TRAIN, "env_id": "NaNPointMassTest"}, SMALL_PPO, SMALL_ENV)
    result = loops.train(cfg, verbose=False)
    assert sum(r["nan_resets"] for r in result.metrics) > 0
    leaves = jax.tree.leaves(result.state.learner.params)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
    assert all(np.isfinite(r["policy_loss"]) and np.isfinite(r["value_loss"]) for r in result.metrics)
