"""Gymnasium and Brax adapters: spaces, Gymnasium's same-step autoreset, env_checker, and
training through Brax's PPO (mjxrl env) and through mjxrl's PPO (a Brax env)."""

from __future__ import annotations

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mjxrl
import mjxrl.brax as mjxrl_brax
import mjxrl.gym as mjxrl_gym
from mjxrl import core, loops, wrappers

EPISODE = 5


def _vec(num_envs=3, **kw):
    return mjxrl_gym.make_vec("PointMassEasy", num_envs, impl="native", episode_length=EPISODE, **kw)


def test_single_env_passes_gymnasium_env_checker():
    env = mjxrl_gym.make("PointMassEasy", impl="native")
    check_env(env, skip_render_check=True)
    box = mjxrl_gym.make("PointMassEasy", obs_key="state", impl="native")
    check_env(box, skip_render_check=True)
    assert box.observation_space.shape == (4,) and box.action_space.shape == (2,)


def test_spaces_follow_the_env():
    envs = _vec(4)
    assert isinstance(envs.single_observation_space, gymnasium.spaces.Dict)
    assert envs.single_observation_space["state"].shape == (4,)
    assert envs.observation_space["state"].shape == (4, 4)
    assert envs.action_space.shape == (4, 2) and envs.action_space.low.min() == -1.0
    assert envs.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP
    obs, info = envs.reset(seed=0)
    assert envs.observation_space.contains(obs) and info == {}


def test_vector_env_steps_as_the_jitted_vecenv_with_same_step_autoreset():
    """The adapter returns what ``VecEnv`` computes for the same seed and actions; at an episode's
    end the returned observation starts the next episode, ``final_obs`` is the one it ended on,
    and ``episode`` holds its return and length."""
    envs = _vec(3)
    vec = wrappers.VecEnv(mjxrl.make("PointMassEasy", impl="native", episode_length=EPISODE), 3)
    actions = np.random.default_rng(0).uniform(-1, 1, (EPISODE + 1, 3, 2)).astype(np.float32)
    obs, _ = envs.reset(seed=7)
    state = jax.jit(vec.reset)(jax.random.PRNGKey(7))
    np.testing.assert_array_equal(obs["state"], state.obs["state"])
    step = jax.jit(vec.step)
    total = np.zeros(3)
    for t in range(EPISODE + 1):
        obs, reward, terminated, truncated, info = envs.step(actions[t])
        state = step(state, jnp.asarray(actions[t]))
        np.testing.assert_array_equal(obs["state"], state.obs["state"])
        np.testing.assert_array_equal(reward, state.reward)
        assert not terminated.any()
        if t < EPISODE - 1 or t == EPISODE:
            assert not truncated.any() and "final_obs" not in info
            total += reward
        else:
            total += reward
            assert truncated.all() and info["_final_obs"].all()
            for i in range(3):
                np.testing.assert_array_equal(info["final_obs"][i]["state"], state.final_obs["state"][i])
                assert not np.array_equal(info["final_obs"][i]["state"], obs["state"][i])  # a new episode
            np.testing.assert_allclose(info["episode"]["r"], total, rtol=1e-5)
            np.testing.assert_array_equal(info["episode"]["l"], EPISODE)
            assert set(info["final_info"]) == {"distance", "_distance"}
        assert info["distance"].shape == (3,) and info["_distance"].all()


def test_obs_key_gives_a_box_and_bad_input_is_named():
    envs = _vec(2, obs_key="state")
    obs, _ = envs.reset(seed=0)
    assert isinstance(envs.single_observation_space, gymnasium.spaces.Box) and obs.shape == (2, 4)
    obs, *_ = envs.step(np.zeros((2, 2)))
    assert obs.shape == (2, 4)
    with pytest.raises(ValueError, match="unknown obs_key 'pixels'; this env observes: state"):
        _vec(2, obs_key="pixels")
    with pytest.raises(ValueError, match=r"actions have shape \(2,\); this vector env takes \(2, 2\)"):
        envs.step(np.zeros(2))
    with pytest.raises(ValueError, match="unsupported reset options"):
        envs.reset(options={"reset_mask": np.ones(2, bool)})
    with pytest.raises(RuntimeError, match="call reset"):
        _vec(2).step(np.zeros((2, 2)))


def test_brax_ppo_trains_an_mjxrl_env():
    """Brax's own PPO on CheetahRun (200-step episodes) through the adapter: the evaluation
    return rises well above the random policy's (~1)."""
    from brax.training.agents.ppo import train as ppo

    mjxrl_brax.patch_jax_for_brax_training()
    env = mjxrl_brax.to_brax(mjxrl.make("CheetahRun", impl="native", episode_length=200))
    assert env.observation_size == 17 and env.action_size == 6 and env.backend == "native"
    evals = []
    ppo.train(env, num_timesteps=150_000, episode_length=env.episode_length, num_envs=64, batch_size=64,
              num_minibatches=4, unroll_length=20, num_updates_per_batch=4, learning_rate=1e-3, entropy_cost=1e-2,
              discounting=0.97, num_evals=3, num_eval_envs=16, normalize_observations=True, seed=0,
              progress_fn=lambda step, m: evals.append(float(m["eval/episode_reward"])))
    assert evals[0] < 5 and evals[-1] > 15, evals


def test_mjxrl_ppo_trains_a_brax_env():
    """A Brax env mjxrl does not define (inverted pendulum, Brax's generalized backend),
    registered through the adapter and trained by mjxrl's engine: the pendulum stays up longer."""
    import brax.envs

    mjxrl_brax.register("BraxInvertedPendulumTest",
                        lambda: brax.envs.get_environment("inverted_pendulum", backend="generalized"),
                        episode_length=200)
    try:
        env = mjxrl.make("BraxInvertedPendulumTest")
        assert env.action_size == 1 and env.observation_shapes() == {"state": (4,)}
        cfg = loops.make_config({"env_id": "BraxInvertedPendulumTest", "num_envs": 32, "total_steps": 50_000,
                                 "seed": 0, "eval_at_end": False},
                                {"unroll_length": 20, "batch_size": 32, "num_minibatches": 4, "learning_rate": 1e-3},
                                {})
        returns = [r["episode_return"] for r in loops.train(cfg, verbose=False).metrics]
    finally:  # other tests in this process list the registered envs
        core._REGISTRY.pop("BraxInvertedPendulumTest", None)  # noqa: SLF001
    assert returns[0] < 20 and np.mean(returns[-2:]) > 60, np.round(returns, 1)
    with pytest.raises(TypeError, match="not a Brax/Playground-style env"):
        mjxrl_brax.from_brax(object())
