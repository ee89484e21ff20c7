"""PPO's networks: a squashed-Gaussian policy (MLP or LSTM core) and an MLP value,
reading (normalised) observations that may be a dict (by key) or a flat array."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from brax.training.acme import running_statistics

from mjxrl import nets
from mjxrl.algos.ppo.config import PPOConfig


def select(obs: Any, key: str) -> Any:
    """``obs[key]`` for dict observations, ``obs`` itself for a flat array."""
    return obs[key] if isinstance(obs, dict) else obs


def policy_module(config: PPOConfig, action_size: int, aux_size: int = 0):
    """The policy network: mean and pre-softplus scale of each action dimension (a
    visuomotor one with ``aux_size`` > 0 also has the auxiliary head)."""
    if config.policy_pixels_key:
        return nets.VisuomotorCore(config.policy_hidden, config.lstm_size, 2 * action_size, config.activation,
                                   aux_size=aux_size)
    if config.recurrent:
        return nets.LSTMPolicyCore(config.policy_hidden, config.lstm_size, 2 * action_size, config.activation)
    return nets.MLP(config.policy_hidden, 2 * action_size, config.activation, last_scale=0.01,
                    dtype=jnp.dtype(config.compute_dtype))


def value_module(config: PPOConfig):
    """The value network."""
    return nets.MLP(config.value_hidden, 1, config.activation, dtype=jnp.dtype(config.compute_dtype))


def initial_carry(config: PPOConfig, batch_shape: tuple[int, ...]):
    """The policy's zero recurrent state for a batch (``None`` for an MLP)."""
    if not config.recurrent:
        return None
    return nets.LSTMPolicyCore.initial_carry(batch_shape, config.lstm_size)


def normalise(normalizer, config: PPOConfig, x: jax.Array, key: str) -> jax.Array:
    """``x`` (observation ``key``) standardised by the running statistics, if enabled."""
    if not config.normalize_observations:
        return x
    stats = running_statistics.NestedMeanStd(select(normalizer.mean, key), select(normalizer.std, key))
    return running_statistics.normalize(x, stats)


def _policy_input(normalizer, config: PPOConfig, obs):
    """What the policy network reads: the (normalised) policy observation, with the raw
    uint8 pixels beside it for a visuomotor policy (its encoder scales them)."""
    x = normalise(normalizer, config, select(obs, config.policy_obs_key), config.policy_obs_key)
    return (obs[config.policy_pixels_key], x) if config.policy_pixels_key else x


def policy_step(params, normalizer, config: PPOConfig, action_size: int, carry, obs, reset):
    """One policy step: ``(carry, (mean, std))`` of the pre-squash Gaussian."""
    x = _policy_input(normalizer, config, obs)
    module = policy_module(config, action_size)
    if config.recurrent:
        carry, out = module.apply(params, carry, x, reset)
    else:
        out = module.apply(params, x)
    return carry, nets.gaussian_params(out, config.init_std)


def _replay_visuomotor(params, normalizer, config: PPOConfig, action_size: int, obs, reset, carry0):
    """:func:`replay_policy` of a visuomotor policy: every frame of the ``[S, T]`` batch through
    the CNN at once (one large convolution, not T small ones in the loop), then the LSTM over time."""
    module = policy_module(config, action_size)
    h = module.apply(params, _policy_input(normalizer, config, obs), method=nets.VisuomotorCore.encode)

    def body(carry, xs):
        h_t, r_t = xs
        return module.apply(params, carry, h_t, r_t, method=nets.VisuomotorCore.core)

    _, out = jax.lax.scan(body, carry0, (jnp.swapaxes(h, 0, 1), jnp.swapaxes(reset, 0, 1)))
    mean, std = nets.gaussian_params(jnp.swapaxes(out, 0, 1), config.init_std)
    return mean, std


def aux_size(config: PPOConfig, obs_shapes: Any) -> int:
    """Size of the auxiliary head's target (0 without one)."""
    return int(obs_shapes[config.aux_obs_key][-1]) if config.aux_obs_key else 0


def aux_predict(params, config: PPOConfig, action_size: int, size: int, pixels: jax.Array) -> jax.Array:
    """The auxiliary head's prediction of the ``size``-long target from raw ``pixels``."""
    return policy_module(config, action_size, size).apply(params, pixels, method=nets.VisuomotorCore.aux)


def value(params, normalizer, config: PPOConfig, obs) -> jax.Array:
    """State values of a batch of observations."""
    x = normalise(normalizer, config, select(obs, config.value_obs_key), config.value_obs_key)
    return value_module(config).apply(params, x)[..., 0]


def replay_policy(params, normalizer, config: PPOConfig, action_size: int, obs, reset, carry0):
    """(mean, std) for every step of ``[S, T]`` sequences (a recurrent policy replays each
    sequence from ``carry0``, resetting where ``reset``)."""
    if not config.recurrent:
        _, out = policy_step(params, normalizer, config, action_size, None, obs, reset)
        return out
    if config.policy_pixels_key:
        return _replay_visuomotor(params, normalizer, config, action_size, obs, reset, carry0)

    def body(carry, xs):
        o, r = xs
        return policy_step(params, normalizer, config, action_size, carry, o, r)

    time_major = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), (obs, reset))
    _, (mean, std) = jax.lax.scan(body, carry0, time_major)
    return jnp.swapaxes(mean, 0, 1), jnp.swapaxes(std, 0, 1)


def init_params(k_pi: jax.Array, k_v: jax.Array, config: PPOConfig, obs_shapes: Any,
                action_size: int) -> dict[str, Any]:
    """Fresh policy (``k_pi``) and value (``k_v``) parameters for observations of ``obs_shapes``
    (a dict of shapes, or one shape for flat observations)."""
    pi_obs = jnp.zeros(select(obs_shapes, config.policy_obs_key))
    if config.policy_pixels_key:
        pi_obs = (jnp.zeros(obs_shapes[config.policy_pixels_key], jnp.uint8), pi_obs)
    module = policy_module(config, action_size, aux_size(config, obs_shapes))
    if config.policy_pixels_key:
        pi_params = module.init(k_pi, initial_carry(config, ()), pi_obs, jnp.zeros((), bool),
                                method=nets.VisuomotorCore.init_all)
    elif config.recurrent:
        pi_params = module.init(k_pi, initial_carry(config, ()), pi_obs, jnp.zeros((), bool))
    else:
        pi_params = module.init(k_pi, pi_obs)
    v_params = value_module(config).init(k_v, jnp.zeros(select(obs_shapes, config.value_obs_key)))
    return {"policy": pi_params, "value": v_params}
