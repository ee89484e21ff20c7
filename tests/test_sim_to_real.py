"""Sim-to-real wrapper: sensor rates (sample-and-hold), observation noise, action dropping.

Every test runs the wrapped env beside the unwrapped one from the same key: the wrapper
never advances the env's key and (without dropping) never changes its actions, so the
two trajectories share their physics and the difference is exactly the corruption.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjxrl
from mjxrl import loops, wrappers

DT = 0.02  # PointMassEasy's control step


class Sensors(wrappers.Wrapper):
    """Adds ``pixels``, a synthetic uint8 image (a function of ``state``, plus constant 0 and
    255 pixels to test clipping), and ``action``, the action the physics executed."""

    def _obs(self, state, action):
        varying = jnp.clip(128.0 + 400.0 * state.obs["state"], 0, 255).astype(jnp.uint8)  # [4]
        row = jnp.concatenate([varying, jnp.array([0, 0, 255, 255], jnp.uint8)])  # [8]
        return {"state": state.obs["state"], "pixels": jnp.broadcast_to(row[None, :, None], (4, 8, 3)),
                "action": action}

    def reset(self, key):
        s = self.env.reset(key)
        return s.replace(obs=self._obs(s, jnp.zeros(self.action_size)))

    def step(self, state, action):
        s = self.env.step(state.replace(obs={"state": state.obs["state"]}), action)
        return s.replace(obs=self._obs(s, jnp.clip(action, -1.0, 1.0)))


@functools.lru_cache(maxsize=None)
def _env(episode_length):
    return Sensors(mjxrl.make("PointMassEasy", impl="native", episode_length=episode_length))


@functools.lru_cache(maxsize=None)
def _runner(vec):
    """One compiled program per VecEnv: reset, then a scan of ``vec.step`` over the actions."""

    def run(key, actions):
        first = vec.reset(key)
        _, later = jax.lax.scan(lambda s, a: (vec.step(s, a),) * 2, first, actions)
        return jax.tree.map(lambda x, y: jnp.concatenate([x[None], y]), first, later)

    return jax.jit(run)


def _actions(vec, steps, seed=0):
    key = jax.random.PRNGKey(100 + seed)
    return jax.random.uniform(key, (steps, vec.num_envs, vec.action_size), minval=-1.0, maxval=1.0)


def _rollout(vec, steps, seed=0, actions=None):
    """States after reset and after each of ``steps`` random-action steps (host arrays)."""
    actions = _actions(vec, steps, seed) if actions is None else actions
    stacked = jax.device_get(_runner(vec)(jax.random.PRNGKey(seed), actions))
    return [jax.tree.map(lambda x: x[i], stacked) for i in range(steps + 1)], np.asarray(actions)


@functools.lru_cache(maxsize=None)
def _plain(episode_length, num_envs):
    return wrappers.VecEnv(_env(episode_length), num_envs)


# one shape for every run, so the unwrapped reference compiles once: 40 steps of 8 envs in
# episodes of 7 steps (auto-resets at steps 7, 14, ...)
ENVS, STEPS, EPISODE = 8, 40, 7


def _wrapped(config):
    return wrappers.VecEnv(wrappers.SimToReal(_env(EPISODE), config), ENVS)


def _pair(config, seed=0):
    """Rollouts of the wrapped and the unwrapped env from one key with the same actions."""
    ref, actions = _rollout(_plain(EPISODE, ENVS), STEPS, seed)
    got, _ = _rollout(_wrapped(config), STEPS, seed, actions)
    return got, ref


@functools.lru_cache(maxsize=None)
def _noisy():
    """One run with Gaussian noise on ``state`` and pixel noise on ``pixels`` (two tests read it)."""
    return _pair(wrappers.SimToRealConfig(noise_std={"state": 0.01}, pixel_noise=5))


def test_all_off_is_the_identity():
    """An all-off wrapper traces to the very program of the unwrapped env (reset, then steps
    with auto-resets), so it is bit-exact without compiling and running both."""
    assert not wrappers.SimToRealConfig().enabled
    plain, off = _plain(EPISODE, ENVS), _wrapped(wrappers.SimToRealConfig())
    args = (jax.random.PRNGKey(0), _actions(plain, STEPS))
    assert jax.tree.structure(jax.eval_shape(_runner(off), *args)) == jax.tree.structure(
        jax.eval_shape(_runner(plain), *args))
    assert str(jax.make_jaxpr(_runner(off))(*args)) == str(jax.make_jaxpr(_runner(plain))(*args))


def test_rates_hold_and_refresh_on_schedule_and_restart_after_reset():
    # state every 3 steps, pixels every 2: rate = 1 / (period * dt)
    periods = {"state": 3, "pixels": 2}
    cfg = wrappers.SimToRealConfig(rates={k: 1 / (p * DT) for k, p in periods.items()})
    assert wrappers.SimToReal(_env(EPISODE), cfg).periods == periods
    got, ref = _pair(cfg)
    for i, (g, r) in enumerate(zip(got, ref)):
        phase = i % EPISODE  # the 7th step truncates; VecEnv's reset restarts the phase
        np.testing.assert_array_equal(g.task.steps, phase)
        np.testing.assert_array_equal(g.reward, r.reward)
        np.testing.assert_array_equal(g.obs["action"], r.obs["action"])  # unconfigured: untouched
        for key, period in periods.items():
            if phase % period == 0:
                np.testing.assert_array_equal(g.obs[key], r.obs[key], err_msg=f"{key} fresh at step {i}")
            else:
                np.testing.assert_array_equal(g.obs[key], got[i - 1].obs[key], err_msg=f"{key} held at step {i}")
                assert not np.array_equal(g.obs[key], r.obs[key]), "a held value is stale"
        if i and phase == 0:  # the episode's last observation (phase 7) was held since phase 6
            for key in periods:
                np.testing.assert_array_equal(g.final_obs[key], got[i - 1].obs[key])
                np.testing.assert_array_equal(g.final_obs[key], ref[i - 1].obs[key])
            np.testing.assert_array_equal(g.final_obs["action"], r.final_obs["action"])
        elif i:
            jax.tree.map(np.testing.assert_array_equal, g.final_obs, g.obs)
        np.testing.assert_array_equal(g.task.clean_obs["state"], r.obs["state"])


def test_gaussian_noise_has_the_configured_std_and_touches_nothing_else():
    """Readings ``obs - clean`` over n = 8 envs x 41 states x 4 dims = 1312 values: the sample
    std of n normals has standard error std / sqrt(2n) (2 % here) and the mean std / sqrt(n);
    both are allowed 5 standard errors (a false failure is a < 1e-6 event)."""
    std = 0.01
    got, ref = _noisy()
    noise = np.stack([g.obs["state"] - r.obs["state"] for g, r in zip(got, ref)]).ravel()
    n = noise.size
    assert abs(noise.std() - std) < 5 * std / np.sqrt(2 * n), noise.std()
    assert abs(noise.mean()) < 5 * std / np.sqrt(n), noise.mean()
    assert len(np.unique(noise)) > 0.99 * n, "every step, env and dimension draws its own noise"
    for g, r in zip(got, ref):
        np.testing.assert_array_equal(g.obs["action"], r.obs["action"])
        np.testing.assert_array_equal(g.reward, r.reward)
        np.testing.assert_array_equal(g.task.clean_obs["state"], r.obs["state"])
        np.testing.assert_array_equal(g.final_obs["action"], r.final_obs["action"])


def test_pixel_noise_stays_in_range_and_keeps_uint8():
    got, ref = _noisy()
    obs = np.stack([g.obs["pixels"] for g in got])
    clean = np.stack([r.obs["pixels"] for r in ref])
    assert obs.dtype == np.uint8
    diff = obs.astype(int) - clean.astype(int)
    assert diff.min() >= -5 and diff.max() <= 5
    interior = diff[..., :4, :]  # pixels far from 0 and 255 see the noise unclipped
    assert set(np.unique(interior)) == set(range(-5, 6))
    assert abs(interior.mean()) < 0.1  # uniform on 11 integers: std 3.16, n = 15,744: 5.5 standard errors
    # at 0 and 255 the draws beyond the range clip onto the bound: 6 of 11 values land there
    low, high = obs[..., 4:6, :], obs[..., 6:, :]
    assert low.max() <= 5 and high.min() >= 250
    for edge, bound in ((low, 0), (high, 255)):
        assert abs(np.mean(edge == bound) - 6 / 11) < 0.05  # n = 7,872: 8 standard errors


def test_action_dropping_repeats_the_last_executed_action():
    """Drop draws: 8 envs x 40 steps less each episode's first step (never dropped) = 272; the
    drop frequency has standard error sqrt(p (1 - p) / n) (2.8 % at p = 0.3); allowed 5 of them."""
    p = 0.3
    got, actions = _rollout(_wrapped(wrappers.SimToRealConfig(action_drop=p)), STEPS)
    actions = np.clip(actions, -1, 1)
    executed = np.stack([g.final_obs["action"] for g in got[1:]])  # [steps, envs, act], kept over resets
    first = np.stack([g.task.steps == 0 for g in got[:-1]])  # the step starts an episode
    assert first.sum() == ENVS * 6
    np.testing.assert_array_equal(executed[first], actions[first], "an episode's first action runs")
    new = np.all(executed[1:] == actions[1:], axis=-1)[~first[1:]]
    repeated = np.all(executed[1:] == executed[:-1], axis=-1)[~first[1:]]
    assert np.all(new | repeated), "only the new action or the last executed one runs"
    assert abs(repeated.mean() - p) < 5 * np.sqrt(p * (1 - p) / repeated.size), repeated.mean()
    # through the physics: the unwrapped env stepped with the executed actions is the same trajectory
    ref, _ = _rollout(_plain(EPISODE, ENVS), STEPS, actions=jnp.asarray(executed))
    for g, r in zip(got, ref):
        np.testing.assert_array_equal(g.obs["state"], r.obs["state"])
        np.testing.assert_array_equal(g.reward, r.reward)


def test_deterministic_under_jit_and_vmap():
    cfg = wrappers.SimToRealConfig(rates={"pixels": 1 / (4 * DT), "state": 1 / (2 * DT)}, noise_std={"state": 0.01},
                                   pixel_noise=5, action_drop=0.5)
    vec = _wrapped(cfg)
    a, actions = _rollout(vec, STEPS, seed=1)
    b, _ = _rollout(vec, STEPS, seed=1, actions=actions)
    for x, y in zip(a, b):
        jax.tree.map(np.testing.assert_array_equal, x, y)
    c, _ = _rollout(vec, STEPS, seed=2, actions=actions)
    assert not np.array_equal(a[1].obs["pixels"], c[1].obs["pixels"]), "another seed, other noise"
    # a held value is the noisy reading, repeated; the next reading draws new noise
    np.testing.assert_array_equal(a[3].obs["state"], a[2].obs["state"])
    assert not np.array_equal(a[4].obs["state"], a[2].obs["state"])
    # a plain jit(vmap(step)) (no VecEnv) gives the same states within the first episode
    env = vec.env
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), ENVS))
    step = jax.jit(jax.vmap(env.step))
    for i in range(EPISODE):
        jax.tree.map(np.testing.assert_array_equal, state.obs, a[i].obs)
        state = step(state, actions[i])
    jax.tree.map(np.testing.assert_array_equal, state.obs, a[EPISODE].final_obs)


def test_config_errors_and_the_train_hook():
    env = _env(100)
    with pytest.raises(ValueError, match="no observation 'proprio'; valid: action, pixels, state"):
        wrappers.SimToReal(env, wrappers.SimToRealConfig(rates={"proprio": 10.0}))
    with pytest.raises(ValueError, match="faster than the control rate 50 Hz"):
        wrappers.SimToReal(env, wrappers.SimToRealConfig(rates={"state": 100.0}))
    # rates count agent steps: under ActionRepeat(2) one step is 0.04 s
    slow = wrappers.SimToReal(wrappers.ActionRepeat(env, 2), wrappers.SimToRealConfig(rates={"state": 12.5}))
    assert slow.periods == {"state": 2}
    with pytest.raises(ValueError, match="not float"):
        wrappers.SimToReal(env, wrappers.SimToRealConfig(noise_std={"pixels": 1.0}))
    with pytest.raises(ValueError, match="action_drop must be in"):
        wrappers.SimToRealConfig(action_drop=1.0).validate()
    assert wrappers.SimToRealConfig(rates="pixels:5, state:10").rates == {"pixels": 5.0, "state": 10.0}
    assert wrappers.SimToRealConfig(noise_std='{"state": 0.01}').noise_std == {"state": 0.01}
    sets = loops.parse_set(["train.sim_to_real.rates=state:10", "train.sim_to_real.action_drop=0.5"])
    config = loops.make_config({"env_id": "PointMassEasy", **sets["train"]}, env={"impl": "native"})
    assert config.train.sim_to_real == wrappers.SimToRealConfig(rates={"state": 10.0}, action_drop=0.5)
    assert loops.ExperimentConfig.from_json(config.to_json()).train.sim_to_real == config.train.sim_to_real
    env = loops.build(config).env
    assert isinstance(env, wrappers.SimToReal) and env.periods == {"state": 5}
    assert not isinstance(loops.build(loops.make_config({"env_id": "PointMassEasy"})).env, wrappers.SimToReal)
