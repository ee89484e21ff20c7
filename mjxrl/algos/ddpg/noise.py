"""Exploration noise of deterministic policies: Ornstein-Uhlenbeck and Gaussian."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def ou_coefficients(theta: float, sigma: float, dt: float) -> tuple[float, float]:
    """(decay, scale) of the exact discretisation x' = decay x + scale N(0, 1) of
    dx = -theta x dt + sigma dW over a step ``dt`` (Euler's x + -theta x dt + sigma sqrt(dt) N
    for theta = 0). Its stationary std is sigma / sqrt(2 theta)."""
    if theta == 0:
        return 1.0, sigma * math.sqrt(dt)
    decay = math.exp(-theta * dt)
    return decay, sigma * math.sqrt((1.0 - decay * decay) / (2.0 * theta))


def ou_step(x: jax.Array, key: jax.Array, theta: float, sigma: float, dt: float) -> jax.Array:
    """One step of the Ornstein-Uhlenbeck process from ``x`` (any shape, mean 0)."""
    decay, scale = ou_coefficients(theta, sigma, dt)
    return decay * x + scale * jax.random.normal(key, x.shape, x.dtype)


def gaussian(x: jax.Array, key: jax.Array, sigma: float) -> jax.Array:
    """Fresh N(0, sigma^2) noise shaped like ``x`` (no memory)."""
    return sigma * jax.random.normal(key, x.shape, x.dtype)


def stationary_std(theta: float, sigma: float) -> float:
    """The Ornstein-Uhlenbeck process's stationary standard deviation sigma / sqrt(2 theta)."""
    return sigma / math.sqrt(2.0 * theta) if theta > 0 else math.inf


def initial(batch_shape: tuple[int, ...], action_size: int) -> jax.Array:
    """The noise at an episode start (0)."""
    return jnp.zeros(batch_shape + (action_size,))
