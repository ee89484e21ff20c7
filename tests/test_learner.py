"""The learner protocol: PPO built once by its factory, a composed learner, an env mjxrl
does not register trained in the user's own ``lax.scan``, and the algo registry on the CLI."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from mjxrl import cli, learner as learner_lib, loops, rollout
from mjxrl.algos import ppo

SMALL = ppo.PPOConfig(unroll_length=16, batch_size=16, num_minibatches=4, num_updates_per_batch=4,
                      learning_rate=3e-3, entropy_cost=1e-3, policy_hidden=(32, 32), value_hidden=(32, 32),
                      discounting=0.9)


# -- a user's own env: pure JAX, flat observation, never registered with mjxrl ---------------

@struct.dataclass
class Reach1D:
    x: jax.Array
    target: jax.Array

    def obs(self):
        return jnp.stack([self.x, self.target], -1)


def reset(key):
    kx, kt = jax.random.split(key)
    return Reach1D(jax.random.uniform(kx, (), minval=-1, maxval=1), jax.random.uniform(kt, (), minval=-1, maxval=1))


def step(s, action):
    x = jnp.clip(s.x + 0.2 * action[0], -1.5, 1.5)
    return s.replace(x=x), -jnp.abs(x - s.target)


def _user_training(num_envs: int, iterations: int):
    """What a user writes: ``ppo.make`` once, then init / act / update inside their own scan."""
    learner = ppo.make(SMALL, jax.ShapeDtypeStruct((2,), jnp.float32), action_size=1)
    T = SMALL.unroll_length

    def iteration(carry, key):
        state = carry
        k_reset, k_steps, k_update = jax.random.split(key, 3)
        env = jax.vmap(reset)(jax.random.split(k_reset, num_envs))

        def env_step(env, k):
            obs = env.obs()
            action, extras, _ = learner.act(state, obs, None, k)
            env, reward = jax.vmap(step)(env, action)
            return env, (obs, action, extras, reward, env.obs())

        _, (obs, action, extras, reward, next_obs) = jax.lax.scan(env_step, env, jax.random.split(k_steps, T))
        seq = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731 - [T, N] -> [N, T]
        last = jnp.zeros((num_envs, T), bool).at[:, -1].set(True)
        batch = rollout.Transition(obs=seq(obs), action=seq(action), extras=jax.tree.map(seq, extras),
                                   reward=seq(reward), terminated=jnp.zeros_like(last), truncated=last,
                                   final_obs=seq(next_obs), reset=jnp.zeros_like(last).at[:, 0].set(True))
        state, metrics = learner.update(state, batch, k_update)
        return state, reward.sum(0).mean()

    @jax.jit
    def train(key):
        k_init, k_run = jax.random.split(key)
        return jax.lax.scan(iteration, learner.init(k_init), jax.random.split(k_run, iterations))

    return train(jax.random.PRNGKey(0))


def test_ppo_learns_a_users_own_env_in_their_own_scan():
    _, returns = _user_training(num_envs=64, iterations=40)
    returns = np.asarray(returns)
    first, last = returns[:5].mean(), returns[-5:].mean()
    assert last > first + 1.5, (first, last)  # a random policy drifts; a learned one walks to the target


def test_ppo_factory_is_built_once_and_rejects_a_wrong_batch():
    learner = ppo.make(SMALL, {"state": (3,)}, 2)
    state = learner.init(jax.random.PRNGKey(0))
    obs = {"state": jnp.zeros((5, 3))}
    action, extras, carry = learner.act(state, obs, learner.initial_carry((5,)), jax.random.PRNGKey(1))
    assert action.shape == (5, 2) and extras.log_prob.shape == (5,) and carry is None
    greedy, _, _ = learner.act(state, obs, None, jax.random.PRNGKey(2), deterministic=True)
    again, _, _ = learner.act(state, obs, None, jax.random.PRNGKey(3), deterministic=True)
    np.testing.assert_array_equal(greedy, again)
    with pytest.raises(ValueError, match="observation key 'pixels'"):
        ppo.make(ppo.PPOConfig(policy_obs_key="pixels"), {"state": (3,)}, 2)
    n, t = SMALL.num_sequences + 1, SMALL.unroll_length  # one sequence too many
    z = jnp.zeros((n, t))
    batch = rollout.Transition(obs={"state": jnp.zeros((n, t, 3))}, action=jnp.zeros((n, t, 2)),
                               extras=ppo.ActOutput(jnp.zeros((n, t, 2)), z), reward=z, terminated=z > 0,
                               truncated=z > 0, final_obs={"state": jnp.zeros((n, t, 3))}, reset=z > 0)
    with pytest.raises(ValueError, match="batch_size x ppo.num_minibatches"):
        learner.update(state, batch, jax.random.PRNGKey(4))


def _counter_model() -> learner_lib.Learner:
    """A model that counts its updates; its 'reward' is the count."""
    return learner_lib.Learner(init=lambda key: jnp.zeros(()),
                               update=lambda c, batch, key: (c + 1, {"model_updates": c + 1}))


def test_composed_learner_relabels_with_the_model_before_its_update():
    policy = ppo.make(SMALL, {"state": (3,)}, 2)
    composed = learner_lib.with_model(policy, _counter_model(), reward=lambda c, batch: jnp.full_like(batch.reward, c))
    state = composed.init(jax.random.PRNGKey(0))
    n, t = SMALL.num_sequences, SMALL.unroll_length
    z = jnp.zeros((n, t))
    obs = {"state": jax.random.normal(jax.random.PRNGKey(1), (n, t, 3))}
    batch = rollout.Transition(obs=obs, action=jnp.zeros((n, t, 2)), extras=ppo.ActOutput(jnp.zeros((n, t, 2)), z),
                               reward=z + 5.0, terminated=z > 0, truncated=z > 0, final_obs=obs, reset=z > 0)
    update = jax.jit(composed.update)
    for i in range(2):
        new, metrics = update(state, batch, jax.random.PRNGKey(2 + i))
        assert float(metrics["relabelled_reward_mean"]) == i  # the count before this update, not the task's 5
        assert int(metrics["model_updates"]) == i + 1 and "policy_loss" in metrics
        assert not np.allclose(jax.flatten_util.ravel_pytree(new.policy.params)[0],
                               jax.flatten_util.ravel_pytree(state.policy.params)[0])
        state = new
    a1, _, _ = composed.act(state, {"state": jnp.ones((4, 3))}, None, jax.random.PRNGKey(9))
    a2, _, _ = policy.act(state.policy, {"state": jnp.ones((4, 3))}, None, jax.random.PRNGKey(9))
    np.testing.assert_array_equal(a1, a2)  # the composition acts with the policy alone
    clash = learner_lib.with_model(policy, learner_lib.Learner(init=lambda k: (),
                                                               update=lambda s, b, k: (s, {"kl": 0.0})))
    with pytest.raises(ValueError, match="both report metrics"):
        clash.update(clash.init(jax.random.PRNGKey(0)), batch, jax.random.PRNGKey(1))


def test_unknown_algo_lists_the_registered_ones(capsys):
    assert cli.main(["train", "PointMassEasy", "--algo", "sac"]) == 2
    assert "unknown algo 'sac'; valid: ppo, exploration" in capsys.readouterr().err


def test_set_reaches_a_non_ppo_learner_and_its_nested_configs():
    sets = loops.parse_set(["exploration.delta=2.5", "exploration.agent.learning_rate=3e-4",
                            "exploration.model.lstm_size=32", "stabilise=false"], "exploration")
    cfg = loops.make_config({"env_id": "FetchReach", "algo": "exploration", **sets["train"]}, sets["learner"])
    assert cfg.learner.delta == 2.5 and cfg.learner.stabilise is False
    assert cfg.learner.agent.learning_rate == 3e-4 and cfg.learner.model.lstm_size == 32
    assert cfg.to_json()["exploration"]["model"]["lstm_size"] == 32
    assert loops.ExperimentConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="configures --algo ppo, but this run's algo is exploration"):
        loops.parse_set(["ppo.learning_rate=1"], "exploration")
    with pytest.raises(ValueError, match=r"unknown exploration.model key\(s\) lstm; valid: hidden, lstm_size"):
        loops.make_config({"env_id": "FetchReach", "algo": "exploration"}, {"model.lstm": 3})


def _batch(n: int, t: int, key=jax.random.PRNGKey(1)) -> rollout.Transition:
    z = jnp.zeros((n, t))
    obs = {"state": jax.random.normal(key, (n, t, 3))}
    raw = jax.random.normal(jax.random.fold_in(key, 1), (n, t, 2))
    return rollout.Transition(obs=obs, action=jnp.tanh(raw), extras=ppo.ActOutput(raw, z - 1.0),
                              reward=jax.random.normal(jax.random.fold_in(key, 2), (n, t)), terminated=z > 0,
                              truncated=z > 0, final_obs=obs, reset=z > 0)


def test_linear_schedule_decays_over_the_runs_optimizer_steps():
    """``lr_schedule="linear"`` reaches 0 after the run's last update, not after its first
    (the schedule counts optimiser steps: epochs x minibatches per update)."""
    import dataclasses

    import optax

    cfg = dataclasses.replace(SMALL, lr_schedule="linear")
    total, per_update = 6, SMALL.num_updates_per_batch * SMALL.num_minibatches
    lr = ppo.learning_rate(cfg, total)
    learner = ppo.make(cfg, {"state": (3,)}, 2, total_updates=total)
    state = learner.init(jax.random.PRNGKey(0))
    update = jax.jit(learner.update)
    batch = _batch(SMALL.num_sequences, SMALL.unroll_length)
    def count(opt_state):  # the schedule's own step counter
        is_schedule = lambda x: isinstance(x, optax.ScaleByScheduleState)  # noqa: E731
        (schedule,) = [x for x in jax.tree.leaves(opt_state, is_leaf=is_schedule) if is_schedule(x)]
        return int(schedule.count)

    seen = []
    for i in range(total):
        seen.append(float(lr(count(state.opt_state))))
        before = jax.flatten_util.ravel_pytree(state.params)[0]
        state, _ = update(state, batch, jax.random.PRNGKey(10 + i))
        assert not np.allclose(jax.flatten_util.ravel_pytree(state.params)[0], before), f"update {i} did not move"
    np.testing.assert_allclose([seen[0], seen[total // 2], seen[-1]],
                               [cfg.learning_rate, cfg.learning_rate / 2, cfg.learning_rate / total], rtol=1e-5)
    assert count(state.opt_state) == total * per_update
    assert float(lr(total * per_update)) == 0.0
    # the engine passes the run's length; the saved config keeps 0, so a resume to a larger total re-derives it
    setup = loops.build(loops.make_config({"env_id": "PointMassEasy", "num_envs": 8, "total_steps": 1600},
                                          {"lr_schedule": "linear", "unroll_length": 10, "batch_size": 8,
                                           "num_minibatches": 2}, {"episode_length": 100}))
    assert setup.config.learner.schedule_updates == 0 and setup.total_iterations == 10
