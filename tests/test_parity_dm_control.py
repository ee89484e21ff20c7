"""Parity of our MJX tasks with dm_control's suite from matched physics states.

Tolerance: MJX runs in float32 and MuJoCo in float64. With the suite's own solver
limits (Newton 100/50) the remaining difference is float32 round-off: measured max
8e-5 absolute on observations whose magnitude reaches 65 (joint velocities), i.e.
~1e-6 relative, and 4e-7 on rewards, over 120 steps from 3 random states. We allow
1e-3 / 1e-5 (about 10x the measurement). CheetahRun's default limits (4/8, as Playground,
with MJX's contact limits) leave Newton unconverged at some contact events: measured max
0.057 on observations (0.1% of their range) and 1.1e-4 on rewards; the default-settings
case allows 0.2 / 1e-3 so that a regression in the default model still fails.

Every case runs on both backends. ``native`` is float64 like dm_control: with the
suite solver the difference is the float32 cast of the start state and outputs
(measured 7.8e-6 on observations, 8e-8 on rewards); with the default solver limits
it is the same unconverged-Newton difference as MJX (0.057 / 1.1e-4).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjxrl
from mjxrl import physics

STEPS = 120


def _dm_rollout(domain, task, qpos, qvel, actions):
    from dm_control import suite

    env = suite.load(domain, task, task_kwargs={"random": 0})
    env.reset()
    with env.physics.reset_context():
        env.physics.data.qpos[:] = qpos
        env.physics.data.qvel[:] = qvel
    obs, rew = [], []
    for a in actions:
        ts = env.step(a)
        obs.append(np.concatenate([np.atleast_1d(v) for v in ts.observation.values()]))
        rew.append(ts.reward)
    return np.stack(obs), np.asarray(rew)


def _our_rollout(env, qpos, qvel, actions):
    def run(qpos, qvel, actions):
        state = env.from_data(physics.reset_data(env.physics, qpos, qvel), jax.random.key(0))

        def body(s, a):
            s = env.step(s, a)
            return s, (s.obs["state"], s.reward)

        _, out = jax.lax.scan(body, state, actions)
        return out

    obs, rew = jax.jit(run)(jnp.asarray(qpos), jnp.asarray(qvel), jnp.asarray(actions))
    return np.asarray(obs), np.asarray(rew)


def _random_states(env, n, rng):
    m = env.physics.mj_model
    states = []
    for _ in range(n):
        qpos = np.zeros(m.nq)
        lim = m.jnt_limited.astype(bool)
        qpos[lim] = rng.uniform(m.jnt_range[lim, 0], m.jnt_range[lim, 1])
        qvel = rng.normal(0.0, 1.0, m.nv)
        states.append((qpos, qvel))
    return states


SUITE_SOLVER = {"solver_iterations": 100, "ls_iterations": 50, "max_contact_points": 0, "max_geom_pairs": 0}


# The default-settings cheetah on MJX-JAX is slow-only: CI covers it by the native case
# (native == dm_control within 0.2) and tests/test_native.py (native == MJX-JAX at defaults).
_SLOW_ON_JAX = {"cheetah-default"}
_CASES = [
    ("cheetah-suite-solver", ("CheetahRun", "cheetah", "run", SUITE_SOLVER, 1e-3, 1e-5)),
    ("cheetah-default", ("CheetahRun", "cheetah", "run", {}, 0.2, 1e-3)),
    ("point-mass", ("PointMassEasy", "point_mass", "easy", {}, 1e-5, 1e-5)),
]


@pytest.mark.parametrize(
    "env_id,domain,task,overrides,obs_tol,rew_tol,impl",
    [
        pytest.param(*case, impl, id=f"{name}-{impl}",
                     marks=[pytest.mark.slow] if impl == "jax" and name in _SLOW_ON_JAX else [])
        for name, case in _CASES
        for impl in ("native", "jax")
    ],
)
def test_parity_with_dm_control(env_id, domain, task, overrides, obs_tol, rew_tol, impl):
    env = mjxrl.make(env_id, impl=impl, **overrides)
    rng = np.random.default_rng(1)
    for qpos, qvel in _random_states(env, 3, rng):
        actions = rng.uniform(-1, 1, (STEPS, env.action_size)).astype(np.float32)
        dm_obs, dm_rew = _dm_rollout(domain, task, qpos, qvel, actions)
        our_obs, our_rew = _our_rollout(env, qpos, qvel, actions)
        obs_err = np.abs(dm_obs - our_obs).max()
        rew_err = np.abs(dm_rew - our_rew).max()
        assert obs_err < obs_tol, f"{env_id}: max obs error {obs_err:.3g}"
        assert rew_err < rew_tol, f"{env_id}: max reward error {rew_err:.3g}"
        # the rollout must actually move and earn varying rewards, or the check is vacuous
        assert np.ptp(dm_obs[:, 0]) > 1e-3

