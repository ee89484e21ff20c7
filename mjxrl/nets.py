"""Networks: MLPs and an LSTM policy core, plus the squashed-Gaussian action head."""

from __future__ import annotations

from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "tanh": jnp.tanh,
    "relu": nn.relu,
    "swish": nn.swish,
    "elu": nn.elu,
}


def activation(name: str) -> Callable[[jax.Array], jax.Array]:
    """Look up an activation by name (``ValueError`` lists the valid ones)."""
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; valid: {', '.join(ACTIVATIONS)}")
    return ACTIVATIONS[name]


class MLP(nn.Module):
    """Dense layers with an activation between them; the last layer is linear."""

    hidden: Sequence[int]
    out: int
    act: str = "swish"
    last_scale: float = 1.0
    # dtype of the matmuls and activations (parameters stay float32; the output is float32):
    # bfloat16 halves the bytes each activation moves and doubles the tensor-core rate
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        f = activation(self.act)
        for width in self.hidden:
            x = f(nn.Dense(width, kernel_init=nn.initializers.lecun_uniform(), dtype=self.dtype)(x))
        init = nn.initializers.variance_scaling(self.last_scale, "fan_avg", "uniform")
        return nn.Dense(self.out, kernel_init=init, dtype=self.dtype)(x).astype(jnp.float32)


class LSTMPolicyCore(nn.Module):
    """MLP torso -> LSTM -> linear head; one time step, carry passed explicitly.

    ``reset`` (bool) zeroes the carry before the step: episode starts in a rollout.
    """

    hidden: Sequence[int]
    lstm_size: int
    out: int
    act: str = "swish"

    @nn.compact
    def __call__(self, carry, x: jax.Array, reset: jax.Array):
        f = activation(self.act)
        for width in self.hidden:
            x = f(nn.Dense(width, kernel_init=nn.initializers.lecun_uniform())(x))
        keep = (~reset)[..., None].astype(x.dtype)
        carry = jax.tree.map(lambda c: c * keep, carry)
        carry, y = nn.OptimizedLSTMCell(self.lstm_size)(carry, x)
        init = nn.initializers.variance_scaling(0.01, "fan_avg", "uniform")
        return carry, nn.Dense(self.out, kernel_init=init)(y)

    @staticmethod
    def initial_carry(batch_shape: tuple[int, ...], size: int):
        """Zero (c, h) carry for a batch."""
        z = jnp.zeros(batch_shape + (size,))
        return (z, z)


class PixelEncoder(nn.Module):
    """Zhu et al. (2018)'s visual encoder: uint8 pixels ``[..., H, W, C]`` scaled to [0, 1],
    conv 16 8x8 stride 4, conv 32 4x4 stride 2, a fully connected layer of ``features``."""

    features: int = 128
    act: str = "tanh"

    @nn.compact
    def __call__(self, pixels: jax.Array) -> jax.Array:
        f = activation(self.act)
        lead = pixels.shape[:-3]
        x = pixels.reshape((-1,) + pixels.shape[-3:]).astype(jnp.float32) / 255.0
        x = f(nn.Conv(16, (8, 8), strides=(4, 4), padding="VALID")(x))
        x = f(nn.Conv(32, (4, 4), strides=(2, 2), padding="VALID")(x))
        x = f(nn.Dense(self.features)(x.reshape(x.shape[0], -1)))
        return x.reshape(lead + (self.features,))


class VisuomotorCore(nn.Module):
    """Pixels through :class:`PixelEncoder` and proprioception through an MLP, concatenated
    into an LSTM, then a linear head (Zhu et al. 2018); one time step, carry explicit.

    ``x`` is ``(pixels, proprio)``; ``reset`` (bool) zeroes the carry before the step. With
    ``aux_size`` > 0 it also has the paper's auxiliary head (:meth:`aux`: an MLP of
    ``aux_hidden`` on the encoder's features, predicting e.g. the objects' positions), so
    that a regression loss on it trains the encoder too.
    """

    hidden: Sequence[int]
    lstm_size: int
    out: int
    act: str = "tanh"
    pixel_features: int = 128
    aux_size: int = 0
    aux_hidden: Sequence[int] = (200, 100)

    def setup(self):
        self.encoder = PixelEncoder(self.pixel_features, self.act)
        self.proprio_layers = [nn.Dense(w, kernel_init=nn.initializers.lecun_uniform()) for w in self.hidden]
        self.lstm = nn.OptimizedLSTMCell(self.lstm_size)
        self.head = nn.Dense(self.out, kernel_init=nn.initializers.variance_scaling(0.01, "fan_avg", "uniform"))
        if self.aux_size:
            self.aux_head = MLP(self.aux_hidden, self.aux_size, act=self.act)

    def __call__(self, carry, x, reset: jax.Array):
        return self.core(carry, self.encode(x), reset)

    def encode(self, x) -> jax.Array:
        """The LSTM's input from ``(pixels, proprio)``, for any leading axes: a sequence's frames
        go through the CNN as one batch, outside the time loop (see :meth:`core`)."""
        pixels, proprio = x
        f = activation(self.act)
        for layer in self.proprio_layers:
            proprio = f(layer(proprio))
        return jnp.concatenate([self.encoder(pixels), proprio], axis=-1)

    def core(self, carry, h: jax.Array, reset: jax.Array):
        """One LSTM step on encoded inputs ``h``: ``(carry, head output)``."""
        keep = (~reset)[..., None].astype(h.dtype)
        carry = jax.tree.map(lambda c: c * keep, carry)
        carry, y = self.lstm(carry, h)
        return carry, self.head(y)

    def aux(self, pixels: jax.Array) -> jax.Array:
        """The auxiliary head's prediction from ``pixels`` (``[..., H, W, C]`` -> ``[..., aux_size]``)."""
        return self.aux_head(self.encoder(pixels))

    def init_all(self, carry, x, reset: jax.Array):
        """Touch every submodule (``init(..., method=VisuomotorCore.init_all)`` creates the aux head too)."""
        out = self(carry, x, reset)
        return (out, self.aux(x[0])) if self.aux_size else out


# --- squashed Gaussian ------------------------------------------------------------

MIN_STD = 1e-3


def gaussian_params(out: jax.Array, init_std: float = 0.0) -> tuple[jax.Array, jax.Array]:
    """Split a head output into (mean, std) with a softplus std floor; with ``init_std`` > 0
    the scale is shifted so that a zero output (a freshly initialised head) gives that std."""
    mean, scale = jnp.split(out, 2, axis=-1)
    if init_std > 0:
        scale = scale + std_shift(init_std)
    return mean, jax.nn.softplus(scale) + MIN_STD


def std_shift(init_std: float) -> float:
    """The pre-softplus offset that maps a zero scale output to ``init_std``."""
    if init_std <= MIN_STD:
        raise ValueError(f"init_std must be > {MIN_STD} (the std floor), got {init_std}")
    return float(np.log(np.expm1(init_std - MIN_STD)))


def gaussian_log_prob(x: jax.Array, mean: jax.Array, std: jax.Array) -> jax.Array:
    """Log density of a diagonal Gaussian, summed over the last axis."""
    z = (x - mean) / std
    return jnp.sum(-0.5 * z**2 - jnp.log(std) - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def gaussian_entropy(std: jax.Array) -> jax.Array:
    """Entropy of a diagonal Gaussian (pre-squash), summed over the last axis."""
    return jnp.sum(0.5 + 0.5 * jnp.log(2 * jnp.pi) + jnp.log(std), axis=-1)


def gaussian_kl(mean0, std0, mean1, std1) -> jax.Array:
    """KL(N0 || N1) of diagonal Gaussians; invariant under the tanh squash."""
    return jnp.sum(jnp.log(std1 / std0) + (std0**2 + (mean0 - mean1) ** 2) / (2 * std1**2) - 0.5, axis=-1)


def squash(raw: jax.Array, mode: str) -> jax.Array:
    """Map an unbounded Gaussian sample to an action in [-1, 1]."""
    if mode == "tanh":
        return jnp.tanh(raw)
    if mode == "clip":
        return jnp.clip(raw, -1.0, 1.0)
    raise ValueError(f"unknown action squash {mode!r}; valid: tanh, clip")
