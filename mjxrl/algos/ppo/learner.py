"""PPO as a :class:`~mjxrl.learner.Learner`: ``make(config, obs_spec, action_size)``.

Clipped surrogate (``objective="clip"``) or adaptive KL penalty (``objective="kl"``,
Schulman et al. 2017, sec. 4: beta doubles when KL > 1.5 target and halves when
KL < target / 1.5, after every update). GAE bootstraps truncated steps from the
pre-reset observation ``final_obs`` and cuts traces at every episode end. The policy is
a squashed Gaussian (``tanh`` or ``clip``) over an MLP or an LSTM core; the value is an
MLP (it may read a different observation key, e.g. privileged physical state).
Observation statistics (Brax's ``running_statistics``) live in the learner state.

The batch is ``[S, T]`` sequences (S = ``batch_size * num_minibatches``) so that the
recurrent policy can be replayed through its sequences; minibatches are sets of
``batch_size`` sequences.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from brax.training.acme import running_statistics
from flax import struct
from jax.flatten_util import ravel_pytree

from mjxrl import learner as learner_lib
from mjxrl import nets, optim, rollout
from mjxrl.algos.ppo import losses, networks
from mjxrl.algos.ppo.config import PPOConfig


@struct.dataclass
class PPOState:
    """Everything PPO needs to continue: params, optimiser, normaliser, counters (keys come with each call)."""

    params: dict[str, Any]
    opt_state: optax.OptState
    normalizer: running_statistics.RunningStatisticsState
    kl_coef: jax.Array
    updates: jax.Array
    aux_opt_state: Any = None  # the auxiliary head's Adam state (``ppo.aux_obs_key``), over the policy's parameters


@struct.dataclass
class ActOutput:
    """What a rollout stores about each action (``Transition.extras``)."""

    raw_action: jax.Array
    log_prob: jax.Array


def learning_rate(config: PPOConfig, total_updates: int = 0) -> Any:
    """The learning rate, per optimiser step: a constant, or a linear decay to 0 over
    ``schedule_updates`` PPO updates (or ``total_updates`` when that is 0), each update being
    ``num_updates_per_batch * num_minibatches`` optimiser steps."""
    if config.lr_schedule != "linear":
        return config.learning_rate
    updates = config.schedule_updates or total_updates
    if updates < 1:
        raise ValueError("ppo.lr_schedule='linear' needs ppo.schedule_updates > 0 or the run's number of updates")
    steps = updates * config.num_updates_per_batch * config.num_minibatches
    return optax.linear_schedule(config.learning_rate, 0.0, steps)


def optimizer(config: PPOConfig, total_updates: int = 0, rate_scale: Any = None) -> optax.GradientTransformation:
    """Adam with optional global-norm clipping and the learning rate of :func:`learning_rate`.

    ``rate_scale`` (optional, shaped like the optimised parameters) multiplies each
    parameter's step: per-network learning rates (:func:`rate_scale`)."""
    chain = [optax.adam(learning_rate(config, total_updates))]
    if config.max_grad_norm > 0:
        chain.insert(0, optax.clip_by_global_norm(config.max_grad_norm))
    if rate_scale is not None:
        chain.append(optax.stateless(lambda updates, params=None: jax.tree.map(jnp.multiply, updates, rate_scale)))
    return optax.chain(*chain)


def rate_scale(config: PPOConfig, shapes: Any, action_size: int) -> Any:
    """Each parameter's learning rate over ``learning_rate`` (1 for the policy, ``value_learning_rate /
    learning_rate`` for the value), shaped as the optimiser sees the parameters (one flat vector
    with ``flat_optimizer``); ``None`` when both networks share one rate."""
    if not config.value_learning_rate or config.value_learning_rate == config.learning_rate:
        return None
    tree = jax.eval_shape(lambda: networks.init_params(jax.random.PRNGKey(0), jax.random.PRNGKey(1), config, shapes,
                                                       action_size))
    ratio = config.value_learning_rate / config.learning_rate
    scale = {"policy": jax.tree.map(lambda s: jnp.ones(s.shape, s.dtype), tree["policy"]),
             "value": jax.tree.map(lambda s: jnp.full(s.shape, ratio, s.dtype), tree["value"])}
    return ravel_pytree(scale)[0] if config.flat_optimizer else scale


def _shapes(obs_spec: Any) -> Any:
    """Shapes of an observation spec: a dict of arrays / ShapeDtypeStructs / shapes, or one of them."""
    to_shape = lambda v: tuple(v) if isinstance(v, (tuple, list)) else tuple(v.shape)  # noqa: E731
    if isinstance(obs_spec, dict):
        return {k: to_shape(v) for k, v in obs_spec.items()}
    return to_shape(obs_spec)


def make(
    config: PPOConfig,
    obs_spec: Any,
    action_size: int,
    constrain_minibatches: Callable[[Any], Any] | None = None,
    total_updates: int = 0,
) -> learner_lib.Learner:
    """A PPO learner for observations like ``obs_spec`` and ``action_size`` actions in [-1, 1].

    Args:
      config: hyperparameters (validated here).
      obs_spec: the observation's shapes: a dict ``{key: shape or array or ShapeDtypeStruct}``
        (the policy reads ``config.policy_obs_key``, the value ``config.value_obs_key``)
        or a single one for flat observations (both read it).
      action_size: action dimensions.
      constrain_minibatches: optional, value-preserving: applied to each epoch's
        shuffled minibatches (leading axes ``[num_minibatches, batch_size]``); a caller
        running on several devices passes a sharding constraint on axis 1 so that each
        device computes the gradient of its part of every minibatch.
      total_updates: the run's PPO updates, the linear schedule's length when
        ``config.schedule_updates`` is 0 (the engine passes it; never written to the config,
        so a resume to a larger total stretches the schedule).
    """
    config.validate()
    shapes = _shapes(obs_spec)
    if isinstance(shapes, dict):
        for k in ({config.policy_obs_key, config.value_obs_key}
                  | ({config.policy_pixels_key, config.aux_obs_key} - {""})):
            if k not in shapes:
                raise ValueError(f"observation key {k!r} not produced by the env; available: {', '.join(shapes)} "
                                 f"(set ppo.policy_obs_key / ppo.value_obs_key / ppo.policy_pixels_key / "
                                 "ppo.aux_obs_key)")
        norm_spec: Any = {k: jax.ShapeDtypeStruct(s, jnp.float32) for k, s in shapes.items() if len(s) == 1}
    else:
        norm_spec = jax.ShapeDtypeStruct(shapes, jnp.float32)
    opt = optimizer(config, total_updates, rate_scale(config, shapes, action_size))
    aux = _aux(config, action_size, networks.aux_size(config, shapes)) if config.aux_obs_key else None

    def init(key: jax.Array) -> PPOState:
        k_pi, k_v = jax.random.split(key)
        params = networks.init_params(k_pi, k_v, config, shapes, action_size)
        return PPOState(
            params=params,
            opt_state=opt.init(ravel_pytree(params)[0] if config.flat_optimizer else params),
            normalizer=running_statistics.init_state(norm_spec),
            kl_coef=jnp.asarray(config.kl_coef_init, jnp.float32),
            updates=jnp.zeros((), jnp.int32),
            aux_opt_state=aux.init(params["policy"]) if aux else None,
        )

    def act(state: PPOState, obs: Any, carry: Any, key: jax.Array, deterministic: bool = False):
        reset = jnp.zeros(networks.select(obs, config.policy_obs_key).shape[:-1], bool)  # the caller resets carry
        with jax.default_matmul_precision(config.matmul_precision):
            carry, (mean, std) = networks.policy_step(state.params["policy"], state.normalizer, config, action_size,
                                                      carry, obs, reset)
        raw = mean if deterministic else mean + std * jax.random.normal(key, mean.shape)
        return nets.squash(raw, config.action_squash), ActOutput(raw, nets.gaussian_log_prob(raw, mean, std)), carry

    def update(state: PPOState, batch: rollout.Transition, key: jax.Array):
        with jax.default_matmul_precision(config.matmul_precision):
            if aux is None:
                return _update(config, opt, action_size, constrain_minibatches, state, batch, key)
            key, k_aux = jax.random.split(key)
            state, metrics = _update(config, opt, action_size, constrain_minibatches, state, batch, key)
            policy, aux_opt_state, aux_metrics = aux.update(state.params["policy"], state.aux_opt_state, batch, k_aux)
            state = state.replace(params={**state.params, "policy": policy}, aux_opt_state=aux_opt_state)
            return state, {**metrics, **aux_metrics}

    return learner_lib.Learner(init=init, update=update, act=act,
                               initial_carry=lambda shape: networks.initial_carry(config, shape))


class _AuxUpdate(NamedTuple):
    init: Callable
    update: Callable


def _aux(config: PPOConfig, action_size: int, size: int) -> _AuxUpdate:
    """The auxiliary head's own optimiser: ``update(policy_params, opt_state, batch, key)`` takes
    ``aux_updates`` Adam steps of the squared error to ``obs[aux_obs_key]`` on random frames."""
    opt = optax.adam(config.aux_learning_rate)

    def loss(params, mb):
        pixels, target = mb
        err = jnp.mean(jnp.sum((networks.aux_predict(params, config, action_size, size, pixels) - target) ** 2, -1))
        return err, {"aux_loss": err}

    def update(params, opt_state, batch: rollout.Transition, key):
        pixels = batch.obs[config.policy_pixels_key]
        frames = pixels.reshape((-1,) + pixels.shape[-3:])
        targets = batch.obs[config.aux_obs_key].reshape(-1, size).astype(jnp.float32)

        size_mb = min(config.aux_batch_size, frames.shape[0])  # no more frames per step than the batch has

        def sample(k):
            idx = jax.random.randint(k, (size_mb,), 0, frames.shape[0])
            return frames[idx], targets[idx]

        params, opt_state, metrics = optim.sampled(opt, loss, params, opt_state, sample, key, config.aux_updates)
        return params, opt_state, {"aux_loss": metrics["aux_loss"].mean()}

    return _AuxUpdate(init=opt.init, update=update)


def _prepare(config: PPOConfig, action_size: int, state: PPOState, batch: rollout.Transition) -> losses.UpdateData:
    """What every minibatch step needs, computed once with the rollout's networks."""
    reward = batch.reward * config.reward_scaling
    value = networks.value(state.params["value"], state.normalizer, config, batch.obs)
    next_value = networks.value(state.params["value"], state.normalizer, config, batch.final_obs)
    old_mean, old_std = networks.replay_policy(state.params["policy"], state.normalizer, config, action_size,
                                               batch.obs, batch.reset, batch.carry0)
    data = losses.UpdateData(batch=batch, reward=reward, old_value=value, next_value=next_value, old_mean=old_mean,
                             old_std=old_std)
    if config.advantages == "batch":
        adv, targets = losses.batch_advantages(config, batch, reward, value, next_value)
        data = data.replace(advantages=adv, value_targets=targets)
    return data


def _stats_obs(normalizer, obs):
    """The observations the running statistics track (1-D dict entries, or the flat array)."""
    if isinstance(normalizer.mean, dict):
        return {k: obs[k] for k in normalizer.mean}
    return obs


def _update(config, opt, action_size, constrain_minibatches, state: PPOState, batch: rollout.Transition, key):
    n_seq = batch.reward.shape[0]
    if n_seq != config.num_sequences:
        raise ValueError(f"PPO got {n_seq} sequences; ppo.batch_size x ppo.num_minibatches = {config.num_sequences}")
    if config.normalize_observations:
        state = state.replace(normalizer=running_statistics.update(state.normalizer,
                                                                   _stats_obs(state.normalizer, batch.obs)))
    data = _prepare(config, action_size, state, batch)
    # optimise `params` as given or as one flat vector (see PPOConfig.flat_optimizer)
    params, unravel = ravel_pytree(state.params) if config.flat_optimizer else (state.params, lambda p: p)
    loss = lambda p, mb: losses.loss(unravel(p), state.normalizer, state.kl_coef, config, action_size, mb)  # noqa: E731
    params, opt_state, metrics = optim.epochs(opt, loss, params, state.opt_state, data, key,
                                              config.num_updates_per_batch, config.num_minibatches,
                                              constrain_minibatches)
    metrics = jax.tree.map(jnp.mean, metrics)
    kl_coef = state.kl_coef
    if config.objective == "kl":
        kl = metrics["kl"]
        kl_coef = jnp.where(kl > 1.5 * config.kl_target, kl_coef * 2.0, kl_coef)
        kl_coef = jnp.where(kl < config.kl_target / 1.5, kl_coef / 2.0, kl_coef)
    metrics["kl_coef"] = kl_coef
    metrics["value_mean"] = data.old_value.mean()
    new = state.replace(params=unravel(params), opt_state=opt_state, kl_coef=kl_coef,
                        updates=state.updates + 1)
    return new, metrics
