"""Recurrent inverse dynamics model I(x_t, x_{t+1} | h_t) as pure functions.

Architecture (Hong et al. 2019, sec. 5.1.2): the pair (x_t, x_{t+1}), normalised by
running statistics of the states seen in training, goes through 3 fully connected
layers of 256 units with tanh, then an LSTM (forget-gate bias 1), then a linear action
head. The LSTM carry runs along the episode: at step t it has seen the pairs of steps
0..t-1, so h_t summarises the states before x_t (the paper's h_t = f(h_{t-1}, x_t)).

Loss L_I = beta * ||a_t - a_hat_t||^2 per transition. Training (``update``): Adam on
``batches`` uniform minibatches of transitions from an :class:`~mjxrl.buffers.EpisodeBuffer`;
each sampled transition is predicted after running the LSTM over its episode's earlier
steps (its recurrent context), so every stored transition is equally likely and sees
exactly the history it would see when the model is used.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from brax.training.acme import running_statistics
from flax import struct

from mjxrl import buffers, optim
from mjxrl import learner as learner_lib


@dataclasses.dataclass(frozen=True)
class InverseDynamicsConfig:
    """Model and training settings (paper defaults)."""

    hidden: tuple[int, ...] = (256, 256, 256)
    lstm_size: int = 256
    beta: float = 1.0  # loss scale; the paper's beta (value not given: 1)
    learning_rate: float = 1e-3
    batch_size: int = 64
    max_grad_norm: float = 0.0  # 0: no clipping (the paper mentions none)
    normalize_states: bool = True
    # time steps of the LSTM scan per loop iteration: the same math, fewer (fused) loop
    # iterations, which is what a latency-bound 50-step recurrence costs on an accelerator
    scan_unroll: int = 1
    # what a minibatch is: "transitions" (default): batch_size uniform transitions, each
    # replayed through its episode's LSTM prefix; "episodes": batch_size // T whole episodes
    # (at least one) with every step's loss: the same expected gradient (episodes have equal
    # length), about T times less LSTM work per Adam step, but correlated transitions
    sample: Literal["transitions", "episodes"] = "transitions"

    def validate(self) -> None:
        """Raise ``ValueError`` on values that cannot work."""
        if self.batch_size < 1 or self.lstm_size < 1 or not self.hidden:
            raise ValueError("inverse dynamics: batch_size, lstm_size >= 1 and at least one hidden layer")
        if self.beta <= 0 or self.learning_rate <= 0:
            raise ValueError("inverse dynamics: beta and learning_rate must be > 0")
        if self.sample not in ("transitions", "episodes"):
            raise ValueError(f"inverse dynamics: sample must be 'transitions' or 'episodes', got {self.sample!r}")
        if self.scan_unroll < 1:
            raise ValueError(f"inverse dynamics: scan_unroll must be >= 1, got {self.scan_unroll}")


class LSTMCell(nn.Module):
    """A plain LSTM cell with forget-gate bias 1 (flax's cells have no forget bias)."""

    size: int

    @nn.compact
    def __call__(self, carry, x):
        c, h = carry
        gates = nn.Dense(4 * self.size)(jnp.concatenate([x, h], axis=-1))
        i, f, g, o = jnp.split(gates, 4, axis=-1)
        c = jax.nn.sigmoid(f + 1.0) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        return (c, h), h


class InverseDynamicsNet(nn.Module):
    """FC(tanh) x 3 -> LSTM -> linear action head; one step, carry explicit.

    It defines the parameters (``init``); :func:`predict` and :func:`episode_losses` apply
    them as plain functions so that whole episodes can hoist everything but the recurrence
    out of the time loop."""

    hidden: tuple[int, ...]
    lstm_size: int
    action_size: int

    @nn.compact
    def __call__(self, carry, x_t, x_next):
        z = jnp.concatenate([x_t, x_next], axis=-1)
        for width in self.hidden:
            z = jnp.tanh(nn.Dense(width)(z))
        carry, h = LSTMCell(self.lstm_size)(carry, z)
        return carry, nn.Dense(self.action_size)(h)


@struct.dataclass
class InverseDynamicsState:
    """Parameters, optimiser state, state-normalisation statistics, update counter."""

    params: Any
    opt_state: optax.OptState
    normalizer: running_statistics.RunningStatisticsState
    updates: jax.Array


def _net(config: InverseDynamicsConfig, action_size: int) -> InverseDynamicsNet:
    return InverseDynamicsNet(tuple(config.hidden), config.lstm_size, action_size)


def initial_carry(config: InverseDynamicsConfig, batch_shape: tuple[int, ...] = ()):
    """Zero LSTM state (start of an episode)."""
    zeros = jnp.zeros(batch_shape + (config.lstm_size,))
    return zeros, zeros


def _optimizer(config: InverseDynamicsConfig) -> optax.GradientTransformation:
    chain = [optax.adam(config.learning_rate)]
    if config.max_grad_norm > 0:
        chain.insert(0, optax.clip_by_global_norm(config.max_grad_norm))
    return optax.chain(*chain)


def init(key: jax.Array, state_size: int, action_size: int, config: InverseDynamicsConfig) -> InverseDynamicsState:
    """A fresh model for states of ``state_size`` and actions of ``action_size``."""
    config.validate()
    x = jnp.zeros(state_size)
    params = _net(config, action_size).init(key, initial_carry(config), x, x)
    return InverseDynamicsState(
        params=params,
        opt_state=_optimizer(config).init(params),
        normalizer=running_statistics.init_state(jax.ShapeDtypeStruct((state_size,), jnp.float32)),
        updates=jnp.zeros((), jnp.int32),
    )


def _normalise(state: InverseDynamicsState, config: InverseDynamicsConfig, x: jax.Array) -> jax.Array:
    if not config.normalize_states:
        return x
    return running_statistics.normalize(x, state.normalizer)


_HIGHEST = jax.lax.Precision.HIGHEST  # the model's matmuls in float32 on every device


def _dense(p, x):
    return jnp.dot(x, p["kernel"], precision=_HIGHEST) + p["bias"]


def _encode(params, config: InverseDynamicsConfig, x_t, x_next):
    """The FC(tanh) stack on (x_t, x_next): no recurrence, so it runs for every step at once."""
    z = jnp.concatenate([x_t, x_next], axis=-1)
    for i in range(len(config.hidden)):
        z = jnp.tanh(_dense(params[f"Dense_{i}"], z))
    return z


def _input_gates(params, z):
    """The LSTM gates' input part (W_x z + b), also for every step at once."""
    cell = params["LSTMCell_0"]["Dense_0"]
    return jnp.dot(z, cell["kernel"][: z.shape[-1]], precision=_HIGHEST) + cell["bias"]


def _cell(params, carry, input_gates):
    """The recurrent part of :class:`LSTMCell` (W_h h): all that must run step after step."""
    c, h = carry
    w_h = params["LSTMCell_0"]["Dense_0"]["kernel"][-h.shape[-1] :]
    gates = input_gates + jnp.dot(h, w_h, precision=_HIGHEST)
    i, f, g, o = jnp.split(gates, 4, axis=-1)
    c = jax.nn.sigmoid(f + 1.0) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
    h = jax.nn.sigmoid(o) * jnp.tanh(c)
    return (c, h), h


def _head(params, config: InverseDynamicsConfig, h):
    return _dense(params[f"Dense_{len(config.hidden)}"], h)


def predict(state: InverseDynamicsState, config: InverseDynamicsConfig, action_size: int, carry, x_t, x_next,
            params: Any = None):
    """One step: (next carry, predicted action) for states ``x_t`` -> ``x_next`` (any batch shape)."""
    p = (state.params if params is None else params)["params"]
    z = _encode(p, config, _normalise(state, config, x_t), _normalise(state, config, x_next))
    carry, h = _cell(p, carry, _input_gates(p, z))
    return carry, _head(p, config, h)


def loss_fn(config: InverseDynamicsConfig, action: jax.Array, predicted: jax.Array) -> jax.Array:
    """L_I = beta * ||a - a_hat||^2 over the last axis."""
    return config.beta * jnp.sum((action - predicted) ** 2, axis=-1)


def episode_losses(state: InverseDynamicsState, config: InverseDynamicsConfig, states: jax.Array, actions: jax.Array,
                   params: Any = None) -> jax.Array:
    """Per-step L_I along episodes: states (..., T + 1, dx), actions (..., T, da) -> (..., T),
    the LSTM carried from each episode's start.

    The same function as :func:`predict` stepped along each episode, arranged so that only
    the LSTM's recurrent matmul runs inside the time loop: the FC stack, the gates' input
    part and the action head run for all steps as one batched matmul each.
    """
    p = (state.params if params is None else params)["params"]
    x = _normalise(state, config, states)
    gates_in = _input_gates(p, _encode(p, config, x[..., :-1, :], x[..., 1:, :]))  # (..., T, 4L)
    carry0 = initial_carry(config, actions.shape[:-2])
    _, hs = jax.lax.scan(lambda c, g: _cell(p, c, g), carry0, jnp.moveaxis(gates_in, -2, 0), unroll=config.scan_unroll)
    return loss_fn(config, actions, _head(p, config, jnp.moveaxis(hs, 0, -2)))


def _batch_loss(params, state, config, states, actions, t):
    losses = episode_losses(state, config, states, actions, params)  # (B, T)
    picked = jnp.take_along_axis(losses, t[:, None], axis=1)[:, 0]
    return jnp.mean(picked), picked


def update(state: InverseDynamicsState, config: InverseDynamicsConfig, buffer: buffers.EpisodeBuffer, key: jax.Array,
           batches: int) -> tuple[InverseDynamicsState, dict[str, jax.Array]]:
    """``batches`` Adam steps on minibatches from ``buffer`` (``config.sample``: uniform
    transitions, or whole episodes). Metrics: mean loss and every sampled transition's
    loss (before each step; for the loss-density plots)."""

    if config.sample == "episodes":
        episodes = max(1, config.batch_size // buffer.horizon)

        def loss(params, minibatch):
            losses = episode_losses(state, config, *minibatch, params)
            return jnp.mean(losses), {"picked": losses.reshape(-1)}

        def sample(k):
            ep = jax.random.randint(k, (episodes,), 0, jnp.maximum(buffer.size, 1))
            return buffer.states[ep], buffer.actions[ep]
    else:

        def loss(params, minibatch):
            mean, picked = _batch_loss(params, state, config, *minibatch)
            return mean, {"picked": picked}

        def sample(k):
            ep, t = buffers.sample_transitions(buffer, k, config.batch_size)
            return buffer.states[ep], buffer.actions[ep], t

    params, opt_state, metrics = optim.sampled(_optimizer(config), loss, state.params, state.opt_state, sample, key,
                                               batches)
    new = state.replace(params=params, opt_state=opt_state, updates=state.updates + batches)
    return new, {"model_loss": jnp.mean(metrics["picked"]), "batch_losses": metrics["picked"]}


def observe(state: InverseDynamicsState, config: InverseDynamicsConfig, states: jax.Array) -> InverseDynamicsState:
    """Fold newly collected states (..., dx) into the normalisation statistics."""
    if not config.normalize_states:
        return state
    return state.replace(normalizer=running_statistics.update(state.normalizer, states.reshape(-1, states.shape[-1])))


@struct.dataclass
class ModelLearnerState:
    """The inverse model and its episode buffer Z_I."""

    model: InverseDynamicsState
    buffer: buffers.EpisodeBuffer


def episodes_of(batch: Any, state_key: str) -> jax.Array:
    """States (E, T + 1, dx) of a batch of whole episodes (one episode per sequence)."""
    return jnp.concatenate([batch.obs[state_key], batch.final_obs[state_key][:, -1:]], axis=1)


def make(config: InverseDynamicsConfig, state_size: int, action_size: int, *, capacity: int, horizon: int,
         batches_per_episode: int, state_key: str = "observation", record_losses: bool = False) -> learner_lib.Learner:
    """The inverse model as a learner on batches of whole episodes (``[E, T]`` transitions of
    one episode each): every update stores the episodes in its buffer (``capacity``
    episodes), folds their states into the normaliser and takes ``batches_per_episode``
    Adam steps per episode. It predicts the first ``action_size`` action dims. Metrics:
    ``model_loss``; with ``record_losses`` also ``batch_losses`` (every sampled loss)."""
    config.validate()

    def init_learner(key):
        return ModelLearnerState(init(key, state_size, action_size, config),
                                 buffers.episode_buffer(capacity, horizon, state_size, action_size))

    def update_learner(state: ModelLearnerState, batch: Any, key: jax.Array):
        states = episodes_of(batch, state_key)
        actions = batch.action[..., :action_size]
        buffer = buffers.insert(state.buffer, states, actions)
        model = observe(state.model, config, states)
        model, metrics = update(model, config, buffer, key, batches_per_episode * states.shape[0])
        if not record_losses:
            metrics.pop("batch_losses")
        return ModelLearnerState(model, buffer), metrics

    return learner_lib.Learner(init=init_learner, update=update_learner)
