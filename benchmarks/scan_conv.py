"""Convolution gradients inside ``lax.scan`` against the same gradient as its own jitted program.

Rows: the latent autoencoder's encoder gradient and decoder gradient (64 images of 64x64,
``mjxrl.algos.latent.models``) and the encoder's forward pass, each timed alone (the
reference, one jitted call) and per step of a 3-step ``lax.scan`` of the same computation
in the same process: ``ratio`` = per scan step / alone. On XLA:CPU the gradients ran many
times slower inside the scan, which is why ``train_autoencoder`` loops on the host.

    python -m benchmarks.scan_conv
    python -m benchmarks.scan_conv --set batch=16 --set scan_length=5 --variant small
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks.common import Results, device_name, median_time, output_path, parser, source_commit, versions
from mjxrl import config as config_lib
from mjxrl.algos.latent import models


@dataclasses.dataclass(frozen=True)
class Shapes:
    """What the timed convolutions see (``--set KEY=VALUE``): the latent autoencoder's sizes."""

    batch: int = 64  # images per gradient
    image_size: int = 64
    latent_size: int = models.LATENT_SIZE
    scan_length: int = 3

    def validate(self) -> None:
        """Raise ``ValueError`` on sizes that cannot work."""
        for name in ("batch", "image_size", "latent_size", "scan_length"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


def cases(shapes: Shapes) -> tuple[jax.Array, dict[str, tuple[Any, Any]]]:
    """The scanned inputs ``[scan_length, batch, H, W, 3]`` and each case's (function, params)."""
    key = jax.random.PRNGKey(0)
    x = jax.random.uniform(key, (shapes.scan_length, shapes.batch, shapes.image_size, shapes.image_size, 3))
    enc = models.Encoder(latent_size=shapes.latent_size)
    dec = models.Decoder(image_size=shapes.image_size)
    pe, pd = enc.init(key, x[0, :1]), dec.init(key, jnp.zeros((1, shapes.latent_size)))
    z = jax.random.normal(jax.random.PRNGKey(1), (shapes.batch, shapes.latent_size))
    return x, {"encoder gradient": (jax.grad(lambda q, xx: jnp.sum(enc.apply(q, xx))), pe),
               "decoder gradient": (jax.grad(lambda q, xx: jnp.sum(dec.apply(q, z) * xx)), pd),
               "encoder forward": (lambda q, xx: jnp.sum(enc.apply(q, xx)), pe)}


def _print(r: dict[str, Any]) -> None:
    print(f"{r['case']:>18}: alone {r['alone_ms']:8.1f} ms  per scan step {r['per_scan_step_ms']:8.1f} ms  "
          f"({r['ratio']:.1f}x)", flush=True)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure, print a table, write JSON."""
    p = parser(__doc__)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help=f"a size of the timed case ({', '.join(config_lib.field_names(Shapes))}; repeatable)")
    args = p.parse_args(argv)
    args.out = output_path(args, "scan_conv")
    shapes = config_lib.replace(Shapes(), dict(kv.split("=", 1) for kv in args.set), what="scan_conv")
    x, timed = cases(shapes)
    base = {"device": device_name(), "jax_backend": jax.default_backend(), "versions": versions(),
            "commit": source_commit(), "batch": f"{shapes.batch} images of {shapes.image_size}x{shapes.image_size}x3",
            "latent_size": shapes.latent_size, "scan_length": shapes.scan_length, "rounds": args.rounds}
    results = Results(args.out, _print, base)
    print(f"device: {base['device']}")
    with jax.default_matmul_precision("float32"):
        for name, (g, params) in timed.items():
            alone = jax.jit(lambda q, g=g: g(q, x[0]))
            scanned = jax.jit(lambda q, g=g: jax.lax.scan(
                lambda c, xx: (jax.tree.map(jnp.add, c, g(q, xx)), None), jax.tree.map(jnp.zeros_like, g(q, x[0])),
                x)[0])
            a = median_time(alone, params, repeats=args.rounds)
            b = median_time(scanned, params, repeats=args.rounds) / x.shape[0]
            results.add({"case": name, "alone_ms": 1e3 * a, "per_scan_step_ms": 1e3 * b, "ratio": b / a})
    results.close()


if __name__ == "__main__":
    main()
