"""``--algo ddpg``: DDPG on a device replay buffer fed by its own noisy unrolls (and,
optionally, by demonstrations stored before the first collect)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from mjxrl import core, demos as demos_lib, rollout, wrappers
from mjxrl import program as program_lib
from mjxrl.algos.ddpg.config import DDPGConfig
from mjxrl.algos.ddpg.learner import make


def base_env(env: core.Env) -> core.Env:
    """The env under every wrapper (the one its demonstrations are collected on)."""
    while isinstance(env, wrappers.Wrapper):
        env = env.env
    return env


def frameless(env: core.Env) -> core.Env:
    """The env under every wrapper, without rendering where its config has a ``pixels`` switch
    (demonstrations are replayed from their starts and actions: their frames are not needed)."""
    inner = base_env(env)
    if not getattr(inner.config, "pixels", False):
        return inner
    fields = {f.name: getattr(inner.config, f.name) for f in dataclasses.fields(inner.config)}
    return core.make(env.env_id, **{**fields, "pixels": False})


def load_demos(config: DDPGConfig, env: core.Env) -> demos_lib.Demos:
    """``config.demo_episodes`` successful demonstrations: from ``config.demos_file``, else the
    env's scripted expert (collected once, without frames, and cached, as ``mjxrl demos collect``)."""
    inner = base_env(env) if config.demos_file else frameless(env)
    if config.demos_file:
        demos = demos_lib.load(config.demos_file, env=inner, env_id=env.env_id)
    else:
        demos = demos_lib.cached_split(inner, config.demo_episodes, 0)[0]
    good = np.flatnonzero(demos.success)
    if len(good) < config.demo_episodes:
        raise ValueError(f"ddpg.demo_episodes {config.demo_episodes} needs that many successful demonstrations; "
                         f"{config.demos_file or 'the expert'} has {len(good)} of {len(demos)}; collect more "
                         "(mjxrl demos collect) or lower ddpg.demo_episodes")
    return demos.select(good[:config.demo_episodes])


def demo_transitions(env: core.Env, demos: demos_lib.Demos) -> dict[str, Any]:
    """The demonstrations' actions replayed in ``env`` from their starts, as replay items
    (:func:`mjxrl.program.transitions`' fields) up to each episode's termination: the stored
    observations are ``env``'s own (an embedding wrapper's latent, not the recorded frames)."""
    starts = demos.starts(base_env(env))
    actions = jnp.asarray(demos.actions)

    def episode(start, acts, key):
        def step(state, a):
            nxt = env.step(state, a)
            item = {"obs": state.obs, "action": a, "reward": nxt.reward,
                    "discount": 1.0 - nxt.terminated.astype(jnp.float32), "next_obs": nxt.obs,
                    "terminated": nxt.terminated}
            return nxt, item

        return jax.lax.scan(step, env.reset_to(start, key), acts)[1]

    keys = jax.random.split(jax.random.PRNGKey(0), len(demos))
    items = jax.device_get(jax.jit(jax.vmap(episode))(starts, actions, keys))
    # keep each episode up to (and including) its first terminal step
    terminated = np.asarray(items.pop("terminated"), np.int32)
    keep = np.cumsum(terminated, axis=1) - terminated == 0  # no termination before this step
    return jax.tree.map(lambda x: np.asarray(x)[keep], items)


def program(config: DDPGConfig, env: core.Env, train: Any,
            constrain: Callable[[int, int], Callable[[Any], Any] | None]) -> program_lib.Program:
    """DDPG on ``train.num_envs`` envs, evaluated by the deterministic actor's returns."""
    del constrain  # the replay source is replicated (no env axis to split)
    obs_spec = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    learner = make(config, obs_spec, env.action_size)
    vec = wrappers.VecEnv(env, train.num_envs, train.reset_pool)
    per_collect = train.num_envs * config.unroll_length
    grad_steps = config.grad_steps or per_collect
    prefill = demo_transitions(env, load_demos(config, env)) if config.demo_episodes else None
    source = program_lib.replay(vec, learner, config.unroll_length, config.buffer_size, config.batch_size, grad_steps,
                                config.warmup_steps, prefill)

    def evaluate(learner_state, key):
        return rollout.evaluate_episodes(env, learner, learner_state, key, train.eval_envs, metrics=False)

    # a chunk of about one episode of every env
    chunk = max(1, math.ceil(env.episode_length / config.unroll_length))
    return program_lib.Program(learner, source, evaluate, chunk, config)
