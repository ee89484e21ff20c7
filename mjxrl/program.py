"""A training program: a learner, an experience source and an evaluation, run by the engine.

:class:`Source` says where an iteration's batch comes from: :func:`on_policy` unrolls
the learner in a :class:`~mjxrl.wrappers.VecEnv`; :func:`episodes_from` draws episodes
from a fixed dataset (demonstrations). A replay buffer fed by an unroll is a third kind
(off-policy learners). The engine (:mod:`mjxrl.loops`) knows nothing else about what it
runs.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

from mjxrl import core, learner as learner_lib, rollout, wrappers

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
      batch_sequences: leading size of the batch (sequences).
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
