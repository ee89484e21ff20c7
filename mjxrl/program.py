"""A training program: a learner, an experience source and an evaluation, run by the engine.

:class:`Source` says where an iteration's batch comes from: :func:`on_policy` unrolls
the learner in a :class:`~mjxrl.wrappers.VecEnv`; :func:`episodes_from` draws episodes
from a fixed dataset (demonstrations); :func:`replay` unrolls the learner into a device
replay buffer and draws minibatches from it (off-policy learners). The engine
(:mod:`mjxrl.loops`) knows nothing else about what it runs.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from mjxrl import buffers, core, learner as learner_lib, rollout, wrappers

# collect(source_state, learner_state, key, axis_names) -> (batch, source_state, key, summary or None)
CollectFn = Callable[[Any, Any, jax.Array, tuple[str, ...]], tuple[Any, Any, jax.Array, Any]]


@dataclasses.dataclass(frozen=True)
class Source:
    """Where batches come from.

    Attributes:
      init: ``init(key) -> source state`` (env states, policy carry, ...).
      collect: one iteration's batch (see :data:`CollectFn`); returns the key it
        advanced and a :class:`~mjxrl.rollout.EpisodeSummary` of the episodes it ran
        (``None`` when it runs none).
      steps_per_collect: env steps (or dataset transitions) one collect yields.
      batch_sequences: leading size of the batch (sequences) that several devices split;
        0 for a batch without a sequence axis (not split).
      num_envs: every leaf of the source state has this env axis first (sharded over
        devices); 0 when the state has no per-env leaves.
    """

    init: Callable[[jax.Array], Any]
    collect: CollectFn
    steps_per_collect: int
    batch_sequences: int
    num_envs: int = 0


@dataclasses.dataclass(frozen=True)
class Program:
    """What the engine runs: ``learner`` updated on ``source``'s batches; ``evaluate(learner
    state, key) -> {name: per-episode values}`` (logged as ``eval_<name>`` mean and std);
    ``iterations_per_chunk`` when the run's config leaves it 0; ``config``: the learner's
    config as run (e.g. a schedule length filled in), written to ``config.json``."""

    learner: learner_lib.Learner
    source: Source
    evaluate: Callable[[Any, jax.Array], dict[str, jax.Array]] | None
    iterations_per_chunk: int
    config: Any


def on_policy(vec: wrappers.VecEnv, learner: learner_lib.Learner, num_unrolls: int, unroll_length: int) -> Source:
    """Unrolls of the learner's own policy: ``num_unrolls`` x ``unroll_length`` steps of
    every env per iteration, as ``num_unrolls * num_envs`` sequences (envs keep running
    across iterations; episodes auto-reset)."""
    if learner.act is None:
        raise ValueError("an on-policy source needs a learner that acts")

    def init(key):
        return (vec.reset(key), learner.initial_carry((vec.num_envs,)))

    def collect(source_state, learner_state, key, axis_names=()):
        env_state, carry = source_state
        batch, env_state, carry, key, summary = rollout.collect(vec, learner, learner_state, env_state, carry, key,
                                                                num_unrolls, unroll_length, axis_names)
        return batch, (env_state, carry), key, summary

    return Source(init, collect, num_unrolls * unroll_length * vec.num_envs, num_unrolls * vec.num_envs, vec.num_envs)


def episodes_from(obs: core.Obs, actions: jax.Array, num_episodes: int) -> Source:
    """Uniformly drawn whole episodes of a dataset as ``[num_episodes, T]`` transitions.

    ``obs`` (N, T + 1, ...) per key, ``actions`` (N, T, da); rewards are zero and every
    episode is truncated at its last step. For learners trained from demonstrations.
    """
    n, horizon = actions.shape[:2]

    def collect(source_state, learner_state, key, axis_names=()):
        key, k_pick = jax.random.split(key)
        idx = jax.random.randint(k_pick, (num_episodes,), 0, n)
        o = jax.tree.map(lambda x: x[idx], obs)
        last = jnp.zeros((num_episodes, horizon), bool).at[:, -1].set(True)
        batch = rollout.Transition(
            obs=jax.tree.map(lambda x: x[:, :-1], o), action=actions[idx], extras=None,
            reward=jnp.zeros((num_episodes, horizon)), terminated=jnp.zeros_like(last), truncated=last,
            final_obs=jax.tree.map(lambda x: x[:, 1:], o), reset=jnp.zeros_like(last).at[:, 0].set(True))
        return batch, source_state, key, None

    return Source(lambda key: (), collect, num_episodes * horizon, num_episodes, 0)


@struct.dataclass
class ReplayBatch:
    """What :func:`replay` yields per iteration: ``samples`` (``num_batches`` minibatches of
    stored transitions, leaves ``[num_batches, batch_size, ...]``: ``obs``, ``action``,
    ``reward``, ``discount`` (0 where the episode terminated, 1 where it goes on or was
    truncated), ``next_obs``), ``fresh_obs`` (the observations just collected, for running
    statistics), ``ready`` (the buffer holds at least the warm-up), ``buffer_size``."""

    samples: Any
    fresh_obs: core.Obs
    ready: jax.Array
    buffer_size: jax.Array


def transitions(batch: rollout.Transition) -> dict[str, Any]:
    """A rollout batch ``[S, T]`` as flat replay items ``[S * T]`` (the step's own final
    observation is its next one: truncated steps bootstrap from it)."""
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
    return {"obs": jax.tree.map(flat, batch.obs), "action": flat(batch.action), "reward": flat(batch.reward),
            "discount": flat(1.0 - batch.terminated.astype(jnp.float32)),
            "next_obs": jax.tree.map(flat, batch.final_obs)}


def _warmup_actor(learner: learner_lib.Learner) -> learner_lib.Learner:
    """``learner`` acting on ``(its state, random)``: uniform random actions where ``random``."""

    def act(state, obs, carry, key, deterministic=False):
        inner, random = state
        k_act, k_rand = jax.random.split(key)
        action, extras, carry = learner.act(inner, obs, carry, k_act, deterministic)
        uniform = jax.random.uniform(k_rand, action.shape, minval=-1.0, maxval=1.0)
        return jnp.where(random, uniform, action), extras, carry

    return learner_lib.Learner(init=learner.init, update=learner.update, act=act, initial_carry=learner.initial_carry)


def replay(vec: wrappers.VecEnv, learner: learner_lib.Learner, unroll_length: int, capacity: int, batch_size: int,
           num_batches: int, warmup_steps: int, prefill: dict[str, Any] | None = None) -> Source:
    """Experience replay: each collect unrolls every env ``unroll_length`` steps with the
    learner's policy (uniform random actions until ``warmup_steps`` transitions are stored),
    adds the transitions to a ring buffer of ``capacity`` (in the source state: checkpoints
    hold it, so a resumed run replays the same data), and draws ``num_batches`` minibatches
    of ``batch_size`` uniformly from it (a :class:`ReplayBatch`). ``prefill``: transitions
    (leaves ``[N, ...]``, the items of :func:`transitions`, e.g. demonstrations) stored
    before the first collect; they count towards the warm-up. The buffer has no env axis:
    the source state is replicated on several devices."""
    if learner.act is None:
        raise ValueError("a replay source needs a learner that acts")
    if capacity < vec.num_envs * unroll_length:
        raise ValueError(f"a replay buffer of {capacity} cannot hold one collect of {vec.num_envs * unroll_length} "
                         "transitions; raise the buffer size")
    if prefill is not None:
        n = jax.tree.leaves(prefill)[0].shape[0]
        if n > capacity:
            raise ValueError(f"{n} prefill transitions do not fit a replay buffer of {capacity}; raise the buffer size")
    explorer = _warmup_actor(learner)

    def init(key):
        env_state = vec.reset(key)
        obs = jax.tree.map(lambda x: jnp.zeros(x.shape[1:], x.dtype), env_state.obs)
        one = {"obs": obs, "action": jnp.zeros(vec.action_size), "reward": jnp.zeros(()), "discount": jnp.zeros(()),
               "next_obs": obs}
        buffer = buffers.replay_buffer(capacity, one)
        if prefill is not None:
            buffer = buffers.add(buffer, jax.tree.map(jnp.asarray, prefill))
        return env_state, learner.initial_carry((vec.num_envs,)), buffer

    def collect(source_state, learner_state, key, axis_names=()):
        env_state, carry, buffer = source_state
        random = buffer.size < warmup_steps
        batch, env_state, carry, key, summary = rollout.collect(vec, explorer, (learner_state, random), env_state,
                                                                carry, key, 1, unroll_length, axis_names)
        buffer = buffers.add(buffer, transitions(batch))
        key, k_sample = jax.random.split(key)
        samples = buffers.sample(buffer, k_sample, (num_batches, batch_size))
        ready = buffer.size >= max(warmup_steps, 1)
        out = ReplayBatch(samples=samples, fresh_obs=batch.obs, ready=ready, buffer_size=buffer.size)
        return out, (env_state, carry, buffer), key, summary

    return Source(init, collect, unroll_length * vec.num_envs, 0, 0)

