"""The one minibatch-SGD helper: optimiser steps over shuffled epochs or sampled batches.

Every learner that takes gradient steps on minibatches goes through :func:`epochs`
(``num_epochs`` passes over a batch split into ``num_minibatches`` shuffled minibatches:
PPO) or :func:`sampled` (``num_steps`` steps, each on a minibatch its sampler draws from
a buffer: the inverse dynamics model, ICM). Both run :func:`step` inside a ``lax.scan``.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import optax

# loss(params, minibatch) -> (scalar loss, metrics)
LossFn = Callable[[Any, Any], tuple[jax.Array, dict[str, jax.Array]]]


def step(optimizer: optax.GradientTransformation, loss: LossFn, params: Any, opt_state: Any, minibatch: Any):
    """One optimiser step: ``((params, opt_state), metrics)`` (the loss's metrics plus ``grad_norm``)."""
    grads, metrics = jax.grad(loss, has_aux=True)(params, minibatch)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    metrics = {**metrics, "grad_norm": optax.global_norm(grads)}
    return (optax.apply_updates(params, updates), opt_state), metrics


def epochs(
    optimizer: optax.GradientTransformation,
    loss: LossFn,
    params: Any,
    opt_state: Any,
    data: Any,
    key: jax.Array,
    num_epochs: int,
    num_minibatches: int,
    constrain: Callable[[Any], Any] | None = None,
):
    """``num_epochs`` passes over ``data`` (leading axis: samples), each a fresh shuffle
    split into ``num_minibatches`` minibatches. ``constrain`` (optional, value-preserving)
    is applied to each epoch's ``[num_minibatches, minibatch, ...]`` data (a sharding
    constraint on several devices). Returns ``(params, opt_state, metrics)``, metrics
    stacked ``[num_epochs, num_minibatches]``."""
    n = jax.tree.leaves(data)[0].shape[0]
    if n % num_minibatches:
        raise ValueError(f"{n} samples do not split into {num_minibatches} minibatches")

    def one_epoch(carry, k):
        perm = jax.random.permutation(k, n)
        shuffled = jax.tree.map(lambda x: x[perm].reshape((num_minibatches, -1) + x.shape[1:]), data)
        if constrain is not None:
            shuffled = constrain(shuffled)
        return jax.lax.scan(lambda c, mb: step(optimizer, loss, *c, mb), carry, shuffled)

    (params, opt_state), metrics = jax.lax.scan(one_epoch, (params, opt_state), jax.random.split(key, num_epochs))
    return params, opt_state, metrics


def sampled(
    optimizer: optax.GradientTransformation,
    loss: LossFn,
    params: Any,
    opt_state: Any,
    sample: Callable[[jax.Array], Any],
    key: jax.Array,
    num_steps: int,
):
    """``num_steps`` optimiser steps, each on ``sample(key)`` (a minibatch drawn from a
    buffer). Returns ``(params, opt_state, metrics)``, metrics stacked ``[num_steps]``."""

    def one(carry, k):
        return step(optimizer, loss, *carry, sample(k))

    (params, opt_state), metrics = jax.lax.scan(one, (params, opt_state), jax.random.split(key, num_steps))
    return params, opt_state, metrics
