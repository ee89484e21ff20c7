"""``--algo exploration``: the collectors composed with the inverse model, on the engine.

A round (one engine iteration) runs ``train.num_envs`` episodes side by side from fresh
resets (an on-policy unroll of one episode length), updates the collector once from the
round (the paper's T_P = 2050 = 41 envs x 50 steps, its Z_P, then discarded), then the
inverse model with ``model_batches_per_episode`` batches per episode from its buffer Z_I
of all collected episodes. The adversarial agent's reward is the model's loss on the
round's transitions, computed with the model as it is before the round's update
(:func:`mjxrl.learner.with_model`), stabilised as ``-|r - delta|``. The demo method
draws ``num_envs`` training demonstrations per round instead of collecting.
Evaluation: the model follows held-out expert episodes from their exact starts
(:func:`mjxrl.rollout.follow_expert`); ``eval_success`` is the success rate.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp

from mjxrl import core, demos as demos_lib, learner as learner_lib, rollout, wrappers
from mjxrl import program as program_lib
from mjxrl.algos import inverse_dynamics as idm
from mjxrl.algos import ppo
from mjxrl.algos.exploration import collectors
from mjxrl.algos.exploration.config import STATE_KEY, ExplorationConfig


def stabilise(reward: jax.Array, delta: float) -> jax.Array:
    """The paper's reward reshaping, eq. (4): ``-|r - delta|``."""
    return -jnp.abs(reward - delta)


def adversarial_reward(config: ExplorationConfig, model_actions: int) -> Callable[[Any, Any], jax.Array]:
    """``reward(model learner state, batch)``: the inverse model's per-step loss on the
    batch's episodes (raw scale), stabilised unless ``config.stabilise`` is off."""

    def reward(state: idm.ModelLearnerState, batch) -> jax.Array:
        states = idm.episodes_of(batch, STATE_KEY)
        loss = idm.episode_losses(state.model, config.model, states, batch.action[..., :model_actions])
        return stabilise(loss, config.delta) if config.stabilise else loss

    return reward


def agent_config(config: ExplorationConfig, num_envs: int, horizon: int) -> ppo.PPOConfig:
    """The agent's PPO config with its batch set to one round of ``num_envs`` episodes."""
    a = config.agent
    if num_envs % a.batch_size:
        raise ValueError(f"train.num_envs = {num_envs} must be a multiple of exploration.agent.batch_size = "
                         f"{a.batch_size} (the agent's batch is one round)")
    return dataclasses.replace(a, unroll_length=horizon, num_minibatches=num_envs // a.batch_size)


def collector(config: ExplorationConfig, env: core.Env, state_size: int, action_size: int, num_envs: int,
              horizon: int, reward_fn, constrain=lambda axis, size: None) -> tuple[learner_lib.Learner, Any]:
    """The method's collecting learner and the reward it is relabelled with (or ``None``);
    ``constrain`` is the engine's sharding hook (the agent's minibatches)."""
    method = config.collector
    if method == "random":
        return collectors.uniform(action_size), None
    if method == "demo":
        return collectors.idle(), None
    if method == "noise":
        inner, reward = collectors.parameter_noise(config, state_size, action_size), None
    else:
        agent_cfg = agent_config(config, num_envs, horizon)
        agent = ppo.make(agent_cfg, {STATE_KEY: (state_size,)}, action_size, constrain(1, agent_cfg.batch_size))
        if method == "curiosity":
            inner = learner_lib.with_model(agent, collectors.icm(config, state_size, action_size),
                                           collectors.icm_reward(config, state_size, action_size))
            reward = None
        else:
            inner, reward = agent, reward_fn
    return collectors.warmup(inner, config.warmup(env), action_size), reward


def inverse_model(config: ExplorationConfig, env: core.Env, train: Any) -> learner_lib.Learner:
    """The inverse-model learner (model + buffer Z_I of every episode of the run, unless
    ``buffer_episodes`` caps it) for ``train.num_envs`` episodes per round."""
    state_size = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs[STATE_KEY].shape[-1]
    rounds = math.ceil(train.total_steps / (train.num_envs * env.episode_length))
    return idm.make(config.model, state_size, config.model_action_size(env),
                    capacity=config.buffer_episodes or rounds * train.num_envs, horizon=env.episode_length,
                    batches_per_episode=config.model_batches_per_episode, state_key=STATE_KEY,
                    record_losses=config.record_losses)


def program(config: ExplorationConfig, env: core.Env, train: Any,
            constrain: Callable[[int, int], Any]) -> program_lib.Program:
    """The exploration program for ``config.method`` on ``train.env_id`` with ``train.num_envs`` episodes per round."""
    env_id, num_envs, horizon = train.env_id, train.num_envs, env.episode_length
    spec = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    if STATE_KEY not in spec:
        raise ValueError(f"--algo exploration needs goal-task observations with {STATE_KEY!r} (Fetch*, HandReach); "
                         f"{env_id} has {', '.join(spec)}")
    state_size, action_size = spec[STATE_KEY].shape[-1], env.action_size
    model_actions = config.model_action_size(env)
    model = inverse_model(config, env, train)
    policy, reward = collector(config, env, state_size, action_size, num_envs, horizon,
                               adversarial_reward(config, model_actions), constrain)
    learner = learner_lib.with_model(policy, model, reward)
    train_demos, eval_demos = demos_lib.cached_split(env, config.train_demos, config.eval_demos,
                                                     seed=config.demo_seed)
    if config.collector == "demo":
        source = program_lib.episodes_from({STATE_KEY: jnp.asarray(train_demos.obs[STATE_KEY])},
                                           jnp.asarray(train_demos.actions), num_envs)
    else:
        source = program_lib.on_policy(wrappers.VecEnv(env, num_envs), learner, 1, horizon)
    starts = core.EpisodeStart(**{k: jnp.asarray(v) for k, v in eval_demos.start.items()})
    expert_states = jnp.asarray(eval_demos.obs[STATE_KEY])
    pad = action_size - model_actions

    def evaluate(state: learner_lib.WithModelState, key: jax.Array) -> dict[str, jax.Array]:
        m = state.model.model

        def controller(carry, x, target):
            carry, action = idm.predict(m, config.model, model_actions, carry, x, target)
            return carry, jnp.concatenate([action, jnp.zeros(pad)])

        out = rollout.follow_expert(env, controller, idm.initial_carry(config.model), starts, expert_states, STATE_KEY)
        return {"success": out["success"]}

    rounds_per_eval = max(1, round(10_000 / (num_envs * horizon)))
    return program_lib.Program(learner, source, evaluate, rounds_per_eval, config)
