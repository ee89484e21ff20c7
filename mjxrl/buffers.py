"""Jittable ring buffers (fixed-shape pytrees, functional insert and sample).

:class:`EpisodeBuffer` stores whole fixed-length episodes of (state, action) so that a
sampled transition (x_t, a_t, x_{t+1}) comes with its recurrent context: the episode's
states before ``t``. :class:`ReplayBuffer` stores single items of any pytree (an
off-policy learner's transitions) and samples them uniformly. Inserting past capacity
overwrites the oldest entries.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class EpisodeBuffer:
    """Episodes ``states`` (C, T + 1, dx) and ``actions`` (C, T, da); ``size`` episodes
    are valid, ``cursor`` is where the next one goes."""

    states: jax.Array
    actions: jax.Array
    size: jax.Array
    cursor: jax.Array

    @property
    def capacity(self) -> int:
        """Episodes the buffer holds."""
        return self.states.shape[0]

    @property
    def horizon(self) -> int:
        """Transitions per episode."""
        return self.actions.shape[1]


def episode_buffer(capacity: int, horizon: int, state_size: int, action_size: int) -> EpisodeBuffer:
    """An empty buffer for ``capacity`` episodes of ``horizon`` transitions."""
    if capacity < 1 or horizon < 1:
        raise ValueError(f"capacity and horizon must be >= 1, got {capacity}, {horizon}")
    return EpisodeBuffer(
        states=jnp.zeros((capacity, horizon + 1, state_size)),
        actions=jnp.zeros((capacity, horizon, action_size)),
        size=jnp.zeros((), jnp.int32),
        cursor=jnp.zeros((), jnp.int32),
    )


def insert(buffer: EpisodeBuffer, states: jax.Array, actions: jax.Array) -> EpisodeBuffer:
    """Append a batch of episodes, states (B, T + 1, dx) and actions (B, T, da)."""
    n = states.shape[0]
    if n > buffer.capacity:
        raise ValueError(f"inserting {n} episodes into a buffer of {buffer.capacity}")
    idx = (buffer.cursor + jnp.arange(n)) % buffer.capacity
    return buffer.replace(
        states=buffer.states.at[idx].set(states.astype(buffer.states.dtype)),
        actions=buffer.actions.at[idx].set(actions.astype(buffer.actions.dtype)),
        size=jnp.minimum(buffer.size + n, buffer.capacity),
        cursor=(buffer.cursor + n) % buffer.capacity,
    )


def sample_transitions(buffer: EpisodeBuffer, key: jax.Array, batch: int) -> tuple[jax.Array, jax.Array]:
    """Uniform transitions over the valid episodes: (episode index, step index), each (batch,).

    Every stored transition is equally likely. An empty buffer returns index 0 (callers
    fill the buffer before training)."""
    flat = jax.random.randint(key, (batch,), 0, jnp.maximum(buffer.size, 1) * buffer.horizon)
    return flat // buffer.horizon, flat % buffer.horizon


@struct.dataclass
class ReplayBuffer:
    """``data``: a pytree whose leaves have ``capacity`` rows; ``size`` rows are valid,
    ``cursor`` is where the next one goes."""

    data: object
    size: jax.Array
    cursor: jax.Array

    @property
    def capacity(self) -> int:
        """Rows the buffer holds."""
        return jax.tree.leaves(self.data)[0].shape[0]


def replay_buffer(capacity: int, example: object) -> ReplayBuffer:
    """An empty buffer for ``capacity`` items shaped like ``example`` (one item, no batch axis)."""
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example)
    return ReplayBuffer(data=data, size=jnp.zeros((), jnp.int32), cursor=jnp.zeros((), jnp.int32))


def add(buffer: ReplayBuffer, items: object) -> ReplayBuffer:
    """Append a batch of items (every leaf with the same leading size, at most the capacity)."""
    n = jax.tree.leaves(items)[0].shape[0]
    if n > buffer.capacity:
        raise ValueError(f"adding {n} items to a buffer of {buffer.capacity}")
    idx = (buffer.cursor + jnp.arange(n)) % buffer.capacity
    data = jax.tree.map(lambda d, x: d.at[idx].set(x.astype(d.dtype)), buffer.data, items)
    return buffer.replace(data=data, size=jnp.minimum(buffer.size + n, buffer.capacity),
                          cursor=(buffer.cursor + n) % buffer.capacity)


def sample(buffer: ReplayBuffer, key: jax.Array, shape: tuple[int, ...]) -> object:
    """Items drawn uniformly with replacement from the valid rows, leaves shaped ``shape + item``.
    An empty buffer returns row 0 (callers fill the buffer before training)."""
    idx = jax.random.randint(key, shape, 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda d: d[idx], buffer.data)
