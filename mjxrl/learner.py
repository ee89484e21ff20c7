"""The learner protocol: a record of pure functions built once by a factory.

A learner is made like an optax ``GradientTransformation``: a factory closes over the
hyperparameters, sizes, networks and optimisers once, and returns a :class:`Learner`
whose functions take only state, data and keys, so a learner can be jitted, vmapped over
seeds and embedded in someone else's ``lax.scan``::

    learner = ppo.make(config, obs_spec, action_size)
    state = learner.init(key)
    action, extras, carry = learner.act(state, obs, carry, key)
    state, metrics = learner.update(state, batch, key)

``act`` is ``None`` for learners that only learn from data (a model, a discriminator);
:func:`with_model` composes a policy learner with such a model without either knowing
the other.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

State = Any
Metrics = dict[str, jax.Array]
# act(state, obs, carry, key, deterministic=False) -> (action, extras, carry)
ActFn = Callable[..., tuple[jax.Array, Any, Any]]


def no_carry(batch_shape: tuple[int, ...]) -> None:
    """``initial_carry`` of a feed-forward learner."""
    return None


@dataclasses.dataclass(frozen=True)
class Learner:
    """Pure functions over a learner's state (a pytree).

    Attributes:
      init: ``init(key) -> state``.
      update: ``update(state, batch, key) -> (state, metrics)``; ``batch`` is what the
        program's experience source yields (a :class:`mjxrl.rollout.Transition` of
        ``[S, T]`` sequences for on-policy unrolls).
      act: ``act(state, obs, carry, key, deterministic=False) -> (action in [-1, 1],
        extras stored with the transition, next carry)`` for a batch of observations;
        the caller resets ``carry`` to ``initial_carry`` where an episode starts.
        ``None`` for learners that do not act.
      initial_carry: ``initial_carry(batch_shape)``: the recurrent state at an episode
        start (``None`` for feed-forward policies).
    """

    init: Callable[[jax.Array], State]
    update: Callable[[State, Any, jax.Array], tuple[State, Metrics]]
    act: ActFn | None = None
    initial_carry: Callable[[tuple[int, ...]], Any] = no_carry


def reset_carry(learner: Learner, carry: Any, reset: jax.Array) -> Any:
    """``carry`` with the entries where ``reset`` (batch shape) is true set to the initial carry."""
    if carry is None:
        return None
    fresh = learner.initial_carry(reset.shape)
    return jax.tree.map(lambda c, z: jnp.where(reset.reshape(reset.shape + (1,) * (c.ndim - reset.ndim)), z, c),
                        carry, fresh)


@struct.dataclass
class WithModelState:
    """State of :func:`with_model`: the acting learner's and the model's."""

    policy: Any
    model: Any


def with_model(
    policy: Learner,
    model: Learner,
    reward: Callable[[Any, Any], jax.Array] | None = None,
) -> Learner:
    """A policy learner plus a model learned from the same data (e.g. an inverse model
    that rewards the policy, a GAIL discriminator, a passenger model trained on the
    policy's data).

    ``reward(model_state, batch) -> reward`` (optional) relabels the batch's rewards for
    the policy with the model *before* the model's update on that batch; without it the
    policy learns from the batch as it came. The policy acts; the model only learns.
    Metrics of both are merged (names must not collide).
    """

    def init(key):
        k_policy, k_model = jax.random.split(key)
        return WithModelState(policy=policy.init(k_policy), model=model.init(k_model))

    def update(state, batch, key):
        k_policy, k_model = jax.random.split(key)
        metrics: Metrics = {}
        policy_batch = batch
        if reward is not None:
            r = reward(state.model, batch)
            policy_batch = batch.replace(reward=r)
            metrics["relabelled_reward_mean"] = jnp.mean(r)
        policy_state, m_policy = policy.update(state.policy, policy_batch, k_policy)
        model_state, m_model = model.update(state.model, batch, k_model)
        clash = (set(m_policy) & set(m_model)) | (set(metrics) & (set(m_policy) | set(m_model)))
        if clash:
            raise ValueError(f"with_model: the policy and the model both report metrics {sorted(clash)}")
        return WithModelState(policy=policy_state, model=model_state), {**metrics, **m_policy, **m_model}

    def act(state, obs, carry, key, deterministic=False):
        return policy.act(state.policy, obs, carry, key, deterministic)

    return Learner(init=init, update=update, act=act if policy.act is not None else None,
                   initial_carry=policy.initial_carry)
