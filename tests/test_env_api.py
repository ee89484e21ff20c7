"""Env API: registry errors, auto-reset/truncation semantics, episode stats, action repeat."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjxrl
from mjxrl import loops, wrappers

from conftest import SMALL_ENV


def test_unknown_env_lists_valid_ones():
    with pytest.raises(ValueError, match="unknown env .NoSuchEnv.; valid: CheetahRun, .*PointMassEasy"):
        mjxrl.make("NoSuchEnv")


def test_unknown_override_lists_valid_ones():
    with pytest.raises(ValueError, match="unknown PointMassEasy config key.*valid: episode_length"):
        mjxrl.make("PointMassEasy", bogus=1)


def test_bad_values_are_errors():
    with pytest.raises(ValueError, match="episode_length"):
        mjxrl.make("PointMassEasy", episode_length=0)
    with pytest.raises(ValueError, match="unknown physics impl"):
        mjxrl.make("PointMassEasy", impl="gpu")
    with pytest.raises(ValueError, match="unknown ppo key"):
        loops.make_config({"env_id": "PointMassEasy"}, {"learnin_rate": 1})
    with pytest.raises(ValueError, match="valid: 'clip', 'kl'"):
        loops.make_config({"env_id": "PointMassEasy"}, {"objective": "trpo"})
    with pytest.raises(ValueError, match="unknown config key"):
        loops.parse_set(["not_a_key=1"])


def _run(vec, steps, action):
    state = jax.jit(vec.reset)(jax.random.PRNGKey(0))
    step = jax.jit(vec.step)
    out = []
    for _ in range(steps):
        prev = state
        state = step(state, action)
        out.append((prev, state))
    return out


def test_auto_reset_keeps_final_obs_and_truncates():
    env = mjxrl.make("PointMassEasy", **{**SMALL_ENV, "episode_length": 5})
    vec = wrappers.VecEnv(env, 3)
    action = jnp.full((3, env.action_size), 0.7)
    trace = _run(vec, 7, action)
    single_step = jax.jit(env.step)
    rewards = np.zeros(3)
    for i, (prev, state) in enumerate(trace):
        rewards += np.asarray(state.reward)
        # the pre-reset observation equals a plain single-env step from the previous state
        plain = jax.vmap(single_step)(prev.replace(final_obs=None, stats=None), action)
        np.testing.assert_allclose(state.final_obs["state"], plain.obs["state"], atol=1e-6)
        assert not np.any(state.terminated), "PointMass never terminates"
        if i == 4:  # 5th step: time limit
            assert np.all(state.truncated)
            assert np.all(state.t == 0), "auto-reset restarts the clock"
            assert not np.allclose(state.obs["state"], state.final_obs["state"]), "reset obs differs from final obs"
            np.testing.assert_allclose(state.stats.done_return, rewards, rtol=1e-5)
            np.testing.assert_array_equal(state.stats.done_length, 5)
            np.testing.assert_allclose(state.stats.episode_return, 0.0)
        else:
            assert not np.any(state.truncated)
            np.testing.assert_array_equal(state.obs["state"], state.final_obs["state"])


def test_resets_use_fresh_randomness():
    env = mjxrl.make("PointMassEasy", **{**SMALL_ENV, "episode_length": 2})
    vec = wrappers.VecEnv(env, 4)
    trace = _run(vec, 4, jnp.zeros((4, env.action_size)))
    first_reset = np.asarray(trace[1][1].obs["state"])
    second_reset = np.asarray(trace[3][1].obs["state"])
    assert not np.allclose(first_reset, second_reset)
    assert len({tuple(np.round(r, 6)) for r in first_reset}) == 4, "each env draws its own start"


def test_reset_pool_restarts_from_pooled_starts_with_fresh_keys():
    env = mjxrl.make("PointMassEasy", **{**SMALL_ENV, "episode_length": 2})
    vec = wrappers.VecEnv(env, 4, reset_pool=3)
    trace = _run(vec, 12, jnp.zeros((4, env.action_size)))
    starts = np.asarray(trace[0][0].starts.obs["state"])  # [envs, 3, obs]
    assert len({tuple(np.round(r, 6)) for r in starts.reshape(-1, starts.shape[-1])}) == 12, "12 real resets"
    np.testing.assert_array_equal(trace[0][0].obs["state"], starts[:, 0])
    picked = set()
    for _, after in trace[1::2]:  # every second step ends an episode: the state after it is a start
        obs = np.asarray(after.obs["state"])
        for i in range(4):
            match = [j for j in range(3) if np.array_equal(obs[i], starts[i, j])]
            assert match, f"env {i} restarted from a state outside its pool"
            picked.add((i, match[0]))
        assert not np.array_equal(np.asarray(after.key), np.asarray(trace[0][0].key))
    assert len(picked) > 4, "restarts must draw from the whole pool, not one entry per env"
    with pytest.raises(ValueError, match="reset_pool must be >= 0"):
        wrappers.VecEnv(env, 4, reset_pool=-1)


def test_reset_pool_step_has_no_branch():
    """Pooled restarts are a select: no data-dependent cond (a host sync per step on a GPU)."""
    env = mjxrl.make("PointMassEasy", **SMALL_ENV)
    action = jnp.zeros((4, env.action_size))
    for pool, branches in ((0, True), (3, False)):
        vec = wrappers.VecEnv(env, 4, reset_pool=pool)
        jaxpr = str(jax.make_jaxpr(vec.step)(vec.reset(jax.random.key(0)), action))
        assert ("cond[" in jaxpr) == branches, f"reset_pool={pool}"


def test_action_repeat_sums_rewards_and_shortens_episodes():
    env = mjxrl.make("PointMassEasy", **{**SMALL_ENV, "episode_length": 6})
    rep = wrappers.ActionRepeat(env, 3)
    assert rep.episode_length == 2
    s0 = jax.jit(env.reset)(jax.random.PRNGKey(3))
    a = jnp.array([0.3, -0.2])
    s_rep = jax.jit(rep.step)(s0, a)
    s = s0
    total = 0.0
    for _ in range(3):
        s = jax.jit(env.step)(s, a)
        total += float(s.reward)
    np.testing.assert_allclose(s_rep.obs["state"], s.obs["state"], atol=1e-6)
    np.testing.assert_allclose(float(s_rep.reward), total, rtol=1e-5, atol=1e-7)
    assert int(s_rep.t) == 3


def test_cheetah_eulerdamp_off_is_playgrounds_model():
    """``eulerdamp=False`` compiles Playground's cheetah (implicit damping off), which moves differently."""
    import mujoco

    finals = {}
    for flag in (True, False):
        env = mjxrl.make("CheetahRun", impl="native", eulerdamp=flag, settle_steps=0)
        disabled = bool(env.physics.mj_model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
        assert disabled == (not flag)
        state = env.reset(jax.random.key(0))
        for _ in range(30):
            state = env.step(state, jnp.ones(env.action_size))
        finals[flag] = np.asarray(state.obs["state"])
    assert not np.allclose(finals[True], finals[False], atol=1e-4)
