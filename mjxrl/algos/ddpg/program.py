"""``--algo ddpg``: DDPG on a device replay buffer fed by its own noisy unrolls."""

from __future__ import annotations

import math
from typing import Any, Callable

import jax

from mjxrl import core, rollout, wrappers
from mjxrl import program as program_lib
from mjxrl.algos.ddpg.config import DDPGConfig
from mjxrl.algos.ddpg.learner import make


def program(config: DDPGConfig, env: core.Env, train: Any,
            constrain: Callable[[int, int], Callable[[Any], Any] | None]) -> program_lib.Program:
    """DDPG on ``train.num_envs`` envs, evaluated by the deterministic actor's returns."""
    del constrain  # the replay source is replicated (no env axis to split)
    obs_spec = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    learner = make(config, obs_spec, env.action_size)
    vec = wrappers.VecEnv(env, train.num_envs, train.reset_pool)
    per_collect = train.num_envs * config.unroll_length
    grad_steps = config.grad_steps or per_collect
    source = program_lib.replay(vec, learner, config.unroll_length, config.buffer_size, config.batch_size, grad_steps,
                                config.warmup_steps)

    def evaluate(learner_state, key):
        return rollout.evaluate_episodes(env, learner, learner_state, key, train.eval_envs, metrics=False)

    # a chunk of about one episode of every env
    chunk = max(1, math.ceil(env.episode_length / config.unroll_length))
    return program_lib.Program(learner, source, evaluate, chunk, config)
