"""``--algo ppo``: PPO on its own on-policy unrolls, evaluated by deterministic returns."""

from __future__ import annotations

import math
from typing import Any, Callable

import jax

from mjxrl import core, rollout, wrappers
from mjxrl import learner as learner_lib
from mjxrl import program as program_lib
from mjxrl.algos.ppo.config import PPOConfig
from mjxrl.algos.ppo.learner import make


def program(config: PPOConfig, env: core.Env, train: Any,
            constrain: Callable[[int, int], Callable[[Any], Any] | None]) -> program_lib.Program:
    """PPO on ``train.num_envs`` envs; ``constrain(axis, size)`` is the engine's sharding hook."""
    return composed(config, env, train, constrain)


def composed(config: PPOConfig, env: core.Env, train: Any,
             constrain: Callable[[int, int], Callable[[Any], Any] | None],
             compose: Callable[[learner_lib.Learner], learner_lib.Learner] = lambda learner: learner,
             train_env: core.Env | None = None, program_config: Any = None,
             eval_metrics: bool = False) -> program_lib.Program:
    """The PPO program with hooks for learners built on PPO: ``compose(ppo learner)`` is the
    learner that runs (e.g. PPO with a discriminator relabelling its rewards), ``train_env``
    the env the unrolls step (e.g. a reset curriculum around ``env``; evaluation always runs
    on ``env``), ``program_config`` the config written to ``config.json`` (default ``config``);
    ``eval_metrics`` adds the env's final-step metrics (``eval_success``, ...) to the return."""
    if config.num_sequences % train.num_envs:
        raise ValueError(
            f"ppo.batch_size * ppo.num_minibatches = {config.num_sequences} must be a multiple of train.num_envs "
            f"= {train.num_envs}; change one of them"
        )
    num_unrolls = config.num_sequences // train.num_envs
    per_iteration = num_unrolls * config.unroll_length * train.num_envs
    total_updates = max(1, math.ceil(train.total_steps / per_iteration))
    obs_spec = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    learner = compose(make(config, obs_spec, env.action_size, constrain(1, config.batch_size), total_updates))
    vec = wrappers.VecEnv(train_env or env, train.num_envs, train.reset_pool)

    def evaluate(learner_state, key):
        return rollout.evaluate_episodes(env, learner, learner_state, key, train.eval_envs, metrics=eval_metrics)

    chunk = max(1, math.ceil(env.episode_length / (num_unrolls * config.unroll_length)))
    source = program_lib.on_policy(vec, learner, num_unrolls, config.unroll_length)
    return program_lib.Program(learner, source, evaluate, chunk, config if program_config is None else program_config)
