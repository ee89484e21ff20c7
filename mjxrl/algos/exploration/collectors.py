"""Data collectors of adversarial active exploration and its baselines, as learners.

Each is a :class:`~mjxrl.learner.Learner` that acts (the agent rewarded by the inverse
model is PPO itself, composed in :mod:`mjxrl.algos.exploration.training`):

* :func:`uniform`: uniform random actions in [-1, 1]; learns nothing.
* :func:`parameter_noise`: adaptive parameter-space noise (Plappert et al. 2018) on a
  policy network that is never trained: each episode perturbs its weights with
  N(0, sigma^2), and sigma adapts after every update so that the perturbed policy's
  actions stay ``noise_target`` (RMS) from the unperturbed one's.
* :func:`icm`: Pathak et al. 2017's intrinsic curiosity module as a model learner (phi
  trained by an inverse head, the forward model on stopped features); its forward error
  is the curiosity reward (:func:`icm_reward`).
* :func:`warmup`: a wrapper acting uniformly (and not updating) for the first samples.
* :func:`idle`: learns and acts nothing (the demo method's policy).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mjxrl import learner as learner_lib
from mjxrl import nets, optim
from mjxrl.algos.exploration.config import STATE_KEY, ExplorationConfig


def _uniform(key: jax.Array, obs: Any, action_size: int) -> jax.Array:
    batch = obs[STATE_KEY].shape[:-1]
    return jax.random.uniform(key, batch + (action_size,), minval=-1.0, maxval=1.0)


def uniform(action_size: int) -> learner_lib.Learner:
    """Uniform random actions; no state, no learning."""

    def act(state, obs, carry, key, deterministic=False):
        return _uniform(key, obs, action_size), None, carry

    return learner_lib.Learner(init=lambda key: (), update=lambda state, batch, key: (state, {}), act=act)


def idle() -> learner_lib.Learner:
    """No acting, no learning (a collector whose data comes from elsewhere)."""
    return learner_lib.Learner(init=lambda key: (), update=lambda state, batch, key: (state, {}))


@struct.dataclass
class NoiseState:
    """Parameter-space noise: the (never trained) policy and the adaptive scale."""

    params: Any
    sigma: jax.Array


@struct.dataclass
class NoiseCarry:
    """Per env: the key of this episode's weight perturbation, and whether it is yet to be drawn."""

    key: jax.Array
    fresh: jax.Array


def _perturb(params, sigma, key):
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(tree, [p + sigma * jax.random.normal(k, p.shape) for p, k in zip(leaves, keys)])


def parameter_noise(config: ExplorationConfig, state_size: int, action_size: int) -> learner_lib.Learner:
    """Adaptive parameter-space noise on an untrained tanh MLP (module docstring)."""
    net = nets.MLP(config.noise_hidden, action_size, "tanh")

    def init(key):
        return NoiseState(net.init(key, jnp.zeros(state_size)), jnp.asarray(config.noise_init, jnp.float32))

    def initial_carry(batch_shape):
        return NoiseCarry(jnp.zeros(batch_shape + (2,), jnp.uint32), jnp.ones(batch_shape, bool))

    def act(state, obs, carry, key, deterministic=False):
        x = obs[STATE_KEY]
        drawn = jax.random.split(key, x.shape[0])  # a new episode's perturbation, used where fresh
        keys = jnp.where(carry.fresh[:, None], drawn, carry.key)
        perturbed = jax.vmap(lambda k: _perturb(state.params, state.sigma, k))(keys)
        action = jnp.tanh(jax.vmap(net.apply)(perturbed, x))
        return action, None, NoiseCarry(keys, jnp.zeros_like(carry.fresh))

    def update(state, batch, key):
        x = batch.obs[STATE_KEY].reshape(-1, state_size)
        probe = _perturb(state.params, state.sigma, key)
        dist = jnp.sqrt(jnp.mean((jnp.tanh(net.apply(probe, x)) - jnp.tanh(net.apply(state.params, x))) ** 2))
        sigma = jnp.where(dist > config.noise_target, state.sigma / config.noise_adapt,
                          state.sigma * config.noise_adapt)
        return state.replace(sigma=sigma), {"noise_sigma": sigma, "noise_distance": dist}

    return learner_lib.Learner(init=init, update=update, act=act, initial_carry=initial_carry)


@struct.dataclass
class ICMState:
    """Curiosity's feature, inverse and forward networks and their optimiser."""

    params: Any
    opt_state: optax.OptState


def _icm_nets(config: ExplorationConfig, action_size: int):
    phi = nets.MLP(config.icm_hidden, config.icm_features, "tanh")
    inverse = nets.MLP(config.icm_hidden, action_size, "tanh")
    forward = nets.MLP(config.icm_hidden, config.icm_features, "tanh")
    return phi, inverse, forward


def icm_losses(params, config: ExplorationConfig, action_size: int, x, a, x_next):
    """Per transition: (forward error = the curiosity reward, inverse loss)."""
    phi, inverse, forward = _icm_nets(config, action_size)
    f, f_next = phi.apply(params["phi"], x), phi.apply(params["phi"], x_next)
    a_hat = inverse.apply(params["inverse"], jnp.concatenate([f, f_next], -1))
    f_pred = forward.apply(params["forward"], jnp.concatenate([jax.lax.stop_gradient(f), a], -1))
    fwd = 0.5 * jnp.sum((f_pred - jax.lax.stop_gradient(f_next)) ** 2, -1)
    inv = jnp.sum((a_hat - a) ** 2, -1)
    return fwd, inv


def _transitions(batch, state_size: int, action_size: int):
    x = batch.obs[STATE_KEY].reshape(-1, state_size)
    xn = batch.final_obs[STATE_KEY].reshape(-1, state_size)
    return x, batch.action.reshape(-1, action_size), xn


def icm(config: ExplorationConfig, state_size: int, action_size: int) -> learner_lib.Learner:
    """ICM as a model learner: ``icm_batches`` Adam steps on random transitions of each batch."""
    phi, inverse, forward = _icm_nets(config, action_size)
    opt = optax.adam(config.icm_learning_rate)

    def init(key):
        k1, k2, k3 = jax.random.split(key, 3)
        f = jnp.zeros(config.icm_features)
        params = {"phi": phi.init(k1, jnp.zeros(state_size)), "inverse": inverse.init(k2, jnp.concatenate([f, f])),
                  "forward": forward.init(k3, jnp.concatenate([f, jnp.zeros(action_size)]))}
        return ICMState(params=params, opt_state=opt.init(params))

    def update(state, batch, key):
        x, a, xn = _transitions(batch, state_size, action_size)

        def loss(params, idx):
            fwd, inv = icm_losses(params, config, action_size, x[idx], a[idx], xn[idx])
            total = jnp.mean(config.icm_inverse_weight * inv + (1 - config.icm_inverse_weight) * fwd)
            return total, {"icm_loss": total}

        sample = lambda k: jax.random.randint(k, (config.icm_batch_size,), 0, x.shape[0])  # noqa: E731
        params, opt_state, metrics = optim.sampled(opt, loss, state.params, state.opt_state, sample, key,
                                                   config.icm_batches)
        return ICMState(params, opt_state), {"icm_loss": metrics["icm_loss"].mean()}

    return learner_lib.Learner(init=init, update=update)


def icm_reward(config: ExplorationConfig, state_size: int, action_size: int):
    """``reward(icm_state, batch)``: the forward model's error on each transition."""

    def reward(state, batch):
        x, a, xn = _transitions(batch, state_size, action_size)
        fwd, _ = icm_losses(state.params, config, action_size, x, a, xn)
        return fwd.reshape(batch.reward.shape)

    return reward


@struct.dataclass
class WarmupState:
    """The wrapped learner's state and the samples seen so far."""

    inner: Any
    samples: jax.Array


def warmup(inner: learner_lib.Learner, samples: int, action_size: int) -> learner_lib.Learner:
    """``inner`` after ``samples`` transitions of uniform random actions (its updates skipped until then)."""
    if samples <= 0:
        return inner

    def init(key):
        return WarmupState(inner.init(key), jnp.zeros((), jnp.int32))

    def act(state, obs, carry, key, deterministic=False):
        k_inner, k_uniform = jax.random.split(key)
        action, extras, carry = inner.act(state.inner, obs, carry, k_inner, deterministic)
        return jnp.where(state.samples < samples, _uniform(k_uniform, obs, action_size), action), extras, carry

    def update(state, batch, key):
        warm = state.samples < samples
        new, metrics = inner.update(state.inner, batch, key)
        kept = jax.tree.map(lambda n, o: jnp.where(warm, o, n), new, state.inner)
        return WarmupState(kept, state.samples + batch.reward.size), {**metrics, "warmup": warm.astype(jnp.float32)}

    return learner_lib.Learner(init=init, update=update, act=act, initial_carry=inner.initial_carry)
