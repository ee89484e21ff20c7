"""The latent models of Luck et al. (2019), Sec. III-A/B: a time-contrastive autoencoder and
latent dynamics with the frame-stack rotation.

* :class:`Encoder`: 3 convolutions 3x3 stride 2 (ReLU) -> linear ``latent_size`` (20) -> L2
  normalisation: every image lands on the unit sphere. :class:`Decoder` mirrors it
  (linear -> 3 transposed convolutions 3x3 stride 2 -> sigmoid RGB in [0, 1]).
* :func:`autoencoder_loss` (Eqs. 1-2): reconstruction ``||Im_t - D(E(Im_t))||`` plus the
  time-contrastive term ``||E(Im_t) - E(Im_{t+1})|| + max(margin - ||E(Im_t) - E(Im_r)||, 0)``
  (a temporal neighbour pulled close, a random image pushed at least ``margin`` away).
  The paper's norms are taken per example and averaged over the batch; the reconstruction
  norm is the root mean square over pixels (the Euclidean norm scaled by 1/sqrt(pixels),
  so its size does not depend on the image size).
* :func:`embed_stack`: a frame stack ``[H, W, 3k]`` (oldest first, as :class:`mjxrl.wrappers.Pixels`)
  embedded frame by frame and concatenated (Eq. 3): ``[k * latent_size]``.
* :class:`Dynamics`: MLP 400-400-``latent_size`` (ReLU) of (stacked latent, action) predicting
  the newest sub-state; :func:`rotate` shifts the stack and appends the prediction (Eq. 4);
  :func:`dynamics_loss` is Eq. 5's ``||Psi_bar(z_t, a_t) - E(Im_{t+1})||``.
"""

from __future__ import annotations

import pathlib
from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import serialization

from mjxrl import files

LATENT_SIZE = 20


class Encoder(nn.Module):
    """Image (uint8 or float in [0, 1], ``[..., H, W, 3]``) -> unit vector ``[..., latent_size]``."""

    latent_size: int = LATENT_SIZE
    channels: Sequence[int] = (32, 32, 32)

    @nn.compact
    def __call__(self, image: jax.Array) -> jax.Array:
        x = _as_float(image)
        lead = x.shape[:-3]
        x = x.reshape((-1,) + x.shape[-3:])
        for c in self.channels:
            x = nn.relu(nn.Conv(c, (3, 3), strides=(2, 2), padding="SAME")(x))
        z = nn.Dense(self.latent_size)(x.reshape(x.shape[0], -1))
        z = z / jnp.maximum(jnp.linalg.norm(z, axis=-1, keepdims=True), 1e-8)
        return z.reshape(lead + (self.latent_size,))


class Decoder(nn.Module):
    """Unit vector ``[..., latent_size]`` -> image ``[..., H, W, 3]`` in [0, 1]."""

    image_size: int = 64
    channels: Sequence[int] = (32, 32, 32)

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        lead = z.shape[:-1]
        s = self.image_size // 2 ** len(self.channels)
        x = nn.relu(nn.Dense(s * s * self.channels[0])(z.reshape(-1, z.shape[-1])))
        x = x.reshape(-1, s, s, self.channels[0])
        for c in self.channels[1:]:
            x = nn.relu(nn.ConvTranspose(c, (3, 3), strides=(2, 2), padding="SAME")(x))
        x = nn.sigmoid(nn.ConvTranspose(3, (3, 3), strides=(2, 2), padding="SAME")(x))
        return x.reshape(lead + x.shape[1:])


def _as_float(image: jax.Array) -> jax.Array:
    return image.astype(jnp.float32) / 255.0 if image.dtype == jnp.uint8 else image.astype(jnp.float32)


def contrastive_loss(z_t: jax.Array, z_next: jax.Array, z_random: jax.Array, margin: float) -> jax.Array:
    """Eq. 2's time-contrastive term per example: ``||z_t - z_next|| + max(margin - ||z_t - z_random||, 0)``."""
    near = jnp.linalg.norm(z_t - z_next, axis=-1)
    far = jnp.linalg.norm(z_t - z_random, axis=-1)
    return near + jnp.maximum(margin - far, 0.0)


def autoencoder_loss(encoder: Encoder, decoder: Decoder, params: dict, im_t: jax.Array, im_next: jax.Array,
                     im_random: jax.Array, margin: float) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Eq. 1 averaged over a batch of (image, its successor, a random image); params
    ``{"encoder": ..., "decoder": ...}``."""
    z_t, z_next, z_r = (encoder.apply(params["encoder"], x) for x in (im_t, im_next, im_random))
    recon = decoder.apply(params["decoder"], z_t)
    err = recon - _as_float(im_t)
    ae = jnp.sqrt(jnp.mean(err * err, axis=(-3, -2, -1)) + 1e-12)
    contr = contrastive_loss(z_t, z_next, z_r, margin)
    return jnp.mean(ae + contr), {"reconstruction": jnp.mean(ae), "contrastive": jnp.mean(contr)}


def frames(stack: jax.Array) -> jax.Array:
    """``[..., H, W, 3k]`` -> ``[..., k, H, W, 3]`` (oldest first)."""
    k = stack.shape[-1] // 3
    x = stack.reshape(stack.shape[:-1] + (k, 3))
    return jnp.moveaxis(x, -2, -4)


def embed_stack(encoder: Encoder, params, stack: jax.Array) -> jax.Array:
    """Eq. 3: every frame of a stack embedded, concatenated oldest first: ``[..., k * latent]``."""
    z = encoder.apply(params, frames(stack))
    return z.reshape(z.shape[:-2] + (-1,))


class Dynamics(nn.Module):
    """(stacked latent ``[..., k * latent]``, action) -> the next newest sub-state ``[..., latent]``."""

    latent_size: int = LATENT_SIZE
    hidden: Sequence[int] = (400, 400)

    @nn.compact
    def __call__(self, z: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([z, action], axis=-1)
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.latent_size)(x)


def rotate(z: jax.Array, newest: jax.Array) -> jax.Array:
    """Eq. 4: drop the oldest sub-state of ``z``, append ``newest``."""
    return jnp.concatenate([z[..., newest.shape[-1]:], newest], axis=-1)


def predict(dynamics: Dynamics, params, z: jax.Array, action: jax.Array) -> jax.Array:
    """Psi: the whole next stacked latent state."""
    return rotate(z, dynamics.apply(params, z, action))


def dynamics_loss(dynamics: Dynamics, params, z: jax.Array, action: jax.Array, z_next_newest: jax.Array):
    """Eq. 5 averaged over a batch: ``||Psi_bar(z_t, a_t) - E(Im_{t+1})||``."""
    err = jnp.linalg.norm(dynamics.apply(params, z, action) - z_next_newest, axis=-1)
    return jnp.mean(err), {"dynamics_error": jnp.mean(err)}


def train_autoencoder(episodes: jax.Array, key: jax.Array, steps: int = 2000, batch_size: int = 64,
                      learning_rate: float = 1e-3, margin: float = 0.5, channels: Sequence[int] = (32, 32, 32),
                      latent_size: int = LATENT_SIZE) -> tuple[Encoder, dict, dict[str, jax.Array]]:
    """Fit the time-contrastive autoencoder to ``episodes`` (frames ``[N, T, H, W, 3]``, uint8
    or [0, 1] floats; T >= 2) with Adam: each example is a frame, its successor and a frame
    drawn uniformly from all episodes. Returns (encoder, its params, per-step metrics); freeze
    the encoder (close over the params) to embed observations for a learner."""
    n, t, h, w, _ = episodes.shape
    if t < 2:
        raise ValueError(f"the time-contrastive loss needs episodes of >= 2 frames, got {t}")
    if h != w or h % 2 ** len(channels):
        raise ValueError(f"frames must be square with a size divisible by {2 ** len(channels)}, got {h}x{w}")
    from mjxrl import optim  # the engine's SGD helper (no import cycle: optim imports no algorithm)
    import optax

    encoder, decoder = Encoder(latent_size, channels), Decoder(h, channels)
    k_enc, k_dec, k_train = jax.random.split(key, 3)
    params = {"encoder": encoder.init(k_enc, episodes[0, :1]),
              "decoder": decoder.init(k_dec, jnp.zeros((1, latent_size)))}
    opt = optax.adam(learning_rate)

    def loss(p, mb):
        return autoencoder_loss(encoder, decoder, p, *mb, margin=margin)

    # One jitted step per Python iteration rather than one lax.scan: on XLA:CPU convolution
    # gradients run many times slower inside a scan body than as their own program (the
    # scan_conv benchmark); the frames are an argument, not a constant.
    @jax.jit
    def fit(p, o, data, k):
        k_ep, k_t, k_rep, k_rt = jax.random.split(k, 4)
        ep = jax.random.randint(k_ep, (batch_size,), 0, n)
        step = jax.random.randint(k_t, (batch_size,), 0, t - 1)
        rep, rstep = jax.random.randint(k_rep, (batch_size,), 0, n), jax.random.randint(k_rt, (batch_size,), 0, t)
        return optim.step(opt, loss, p, o, (data[ep, step], data[ep, step + 1], data[rep, rstep]))

    data, opt_state, history = jnp.asarray(episodes), opt.init(params), []
    for k in jax.random.split(k_train, steps):
        (params, opt_state), m = fit(params, opt_state, data, k)
        history.append(m)
    metrics = jax.tree.map(lambda *xs: jnp.stack(xs), *history)
    return encoder, params["encoder"], metrics


def save_encoder(path: str | pathlib.Path, encoder: Encoder, params) -> pathlib.Path:
    """Write a trained encoder (its sizes and parameters) to ``path`` (flax msgpack, atomically):
    the file ``train.encoder`` names to embed a run's pixels."""
    payload = {"latent_size": encoder.latent_size, "channels": list(encoder.channels),
               "params": jax.device_get(params)}
    return files.write_atomic(pathlib.Path(path), lambda f: f.write(serialization.msgpack_serialize(payload)),
                              binary=True)


def load_encoder(path: str | pathlib.Path) -> tuple[Encoder, dict]:
    """``(encoder, params)`` from a file of :func:`save_encoder` (a clear error if it is not one)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no encoder file at {path}; train one with "
                                "mjxrl.algos.latent.models.train_autoencoder "
                                "and save_encoder (experiments/latent_ddpg.py does both)")
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
        channels = payload["channels"]  # msgpack restores a list as {"0": ..., "1": ...}
        channels = channels.values() if isinstance(channels, dict) else channels
        encoder = Encoder(int(payload["latent_size"]), tuple(int(c) for c in channels))
        return encoder, jax.tree.map(jnp.asarray, payload["params"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path} is not an encoder file of save_encoder ({exc})") from exc


def stack_embedder(path: str | pathlib.Path) -> Callable[[jax.Array], jax.Array]:
    """A pure function embedding a frame stack ``[H, W, 3k]`` with the frozen encoder of ``path``
    (Eq. 3), for :class:`mjxrl.wrappers.Embed`."""
    encoder, params = load_encoder(path)
    return lambda stack: embed_stack(encoder, params, stack)
