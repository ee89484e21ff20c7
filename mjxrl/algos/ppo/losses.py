"""PPO's losses: GAE, the clipped or KL-penalised surrogate, the value loss.

Everything the loss needs about a sequence batch travels in one :class:`UpdateData`
with named fields, whichever GAE timing is used (``PPOConfig.advantages``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from mjxrl import nets, rollout
from mjxrl.algos.ppo import networks
from mjxrl.algos.ppo.config import PPOConfig


@struct.dataclass
class UpdateData:
    """One update's sequences ``[S, T]`` and what was computed on them before the first step.

    ``advantages`` and ``value_targets`` are set with ``advantages="batch"``; with
    ``"minibatch"`` they are ``None`` and each minibatch step computes them from
    ``reward`` and ``next_value`` with the current critic.
    """

    batch: rollout.Transition
    reward: jax.Array  # scaled
    old_value: jax.Array
    next_value: jax.Array  # the rollout critic's value of each step's final_obs
    old_mean: jax.Array
    old_std: jax.Array
    advantages: jax.Array | None = None
    value_targets: jax.Array | None = None


def gae(
    reward: jax.Array,
    value: jax.Array,
    next_value: jax.Array,
    terminated: jax.Array,
    done: jax.Array,
    discount: float,
    lam: float,
    unroll: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation over the last (time) axis.

    ``next_value[t]`` is the value of the state reached by step t (from ``final_obs``);
    terminated steps do not bootstrap; traces stop at every episode end ``done``.
    Returns (advantages, value targets). ``unroll``: unroll the time loop (short
    sequences inside a minibatch step: one fused kernel instead of a loop per step).
    """
    not_term = 1.0 - terminated.astype(value.dtype)
    not_done = 1.0 - done.astype(value.dtype)
    delta = reward + discount * not_term * next_value - value

    def body(acc, xs):
        d, nd = xs
        acc = d + discount * lam * nd * acc
        return acc, acc

    xs = (jnp.moveaxis(delta, -1, 0), jnp.moveaxis(not_done, -1, 0))
    _, adv = jax.lax.scan(body, jnp.zeros(delta.shape[:-1]), xs, reverse=True, unroll=unroll)
    adv = jnp.moveaxis(adv, 0, -1)
    return adv, adv + value


def normalised(adv: jax.Array) -> jax.Array:
    """Advantages standardised to zero mean, unit variance."""
    return (adv - adv.mean()) / (adv.std() + 1e-8)


def batch_advantages(config: PPOConfig, batch: rollout.Transition, reward, value, next_value):
    """GAE once for the whole batch with the rollout's critic: (advantages, value targets)."""
    done = batch.terminated | batch.truncated
    adv, targets = gae(reward, value, next_value, batch.terminated, done, config.discounting, config.gae_lambda)
    return (normalised(adv) if config.normalize_advantage else adv), targets


def minibatch_advantages(value_params, normalizer, config: PPOConfig, data: UpdateData, value: jax.Array):
    """GAE with the current critic on one minibatch (``advantages="minibatch"``).

    The next state's value is the current critic's: the next step's value, or at the last
    step that of ``final_obs``. Where an episode ended mid-sequence, the next step is a
    reset, so the end state's value is the rollout critic's (``data.next_value``): the
    current one would cost a second critic pass over every ``final_obs`` for ~1/1000 of
    the steps.
    """
    batch = data.batch
    v = jax.lax.stop_gradient(value)
    last_obs = jax.tree.map(lambda x: x[:, -1], batch.final_obs)
    last = jax.lax.stop_gradient(networks.value(value_params, normalizer, config, last_obs))
    done = batch.terminated | batch.truncated
    next_v = jnp.where(done, data.next_value, jnp.concatenate([v[:, 1:], last[:, None]], axis=1))
    adv, targets = gae(data.reward, v, next_v, batch.terminated, done, config.discounting, config.gae_lambda,
                       unroll=True)
    return (normalised(adv) if config.normalize_advantage else adv), targets


def surrogate(config: PPOConfig, log_prob: jax.Array, old_log_prob: jax.Array, advantages: jax.Array,
              kl: jax.Array, kl_coef: jax.Array) -> jax.Array:
    """The policy loss: clipped surrogate (``objective="clip"``) or KL-penalised (``"kl"``)."""
    ratio = jnp.exp(log_prob - old_log_prob)
    if config.objective == "clip":
        clipped = jnp.clip(ratio, 1 - config.clipping_epsilon, 1 + config.clipping_epsilon)
        return -jnp.mean(jnp.minimum(ratio * advantages, clipped * advantages))
    return -jnp.mean(ratio * advantages) + kl_coef * kl


def value_loss(config: PPOConfig, value: jax.Array, targets: jax.Array, old_value: jax.Array) -> jax.Array:
    """Half the mean squared error to the targets (optionally clipped around the old values)."""
    v_err = (value - targets) ** 2
    if config.value_clipping > 0:
        v_clip = old_value + jnp.clip(value - old_value, -config.value_clipping, config.value_clipping)
        v_err = jnp.maximum(v_err, (v_clip - targets) ** 2)
    return 0.5 * jnp.mean(v_err)


def loss(params: dict[str, Any], normalizer, kl_coef: jax.Array, config: PPOConfig, action_size: int,
         data: UpdateData) -> tuple[jax.Array, dict[str, jax.Array]]:
    """PPO's total loss on a minibatch and its parts."""
    batch = data.batch
    value = networks.value(params["value"], normalizer, config, batch.obs)
    if config.advantages == "minibatch":
        adv, targets = minibatch_advantages(params["value"], normalizer, config, data, value)
    else:
        adv, targets = data.advantages, data.value_targets
    mean, std = networks.replay_policy(params["policy"], normalizer, config, action_size, batch.obs, batch.reset,
                                       batch.carry0)
    log_prob = nets.gaussian_log_prob(batch.extras.raw_action, mean, std)
    kl = jnp.mean(nets.gaussian_kl(data.old_mean, data.old_std, mean, std))
    policy_loss = surrogate(config, log_prob, batch.extras.log_prob, adv, kl, kl_coef)
    v_loss = value_loss(config, value, targets, data.old_value)
    entropy = jnp.mean(nets.gaussian_entropy(std))
    total = policy_loss + config.value_cost * v_loss - config.entropy_cost * entropy
    return total, {"policy_loss": policy_loss, "value_loss": v_loss, "entropy": entropy, "kl": kl}
