"""Convolution gradients inside ``lax.scan`` against the same gradient as its own jitted program.

Rows: the latent autoencoder's encoder gradient and decoder gradient (64 images of 64x64,
``mjxrl.algos.latent.models``) and the encoder's forward pass, each timed alone (the
reference, one jitted call) and per step of a 3-step ``lax.scan`` of the same computation
in the same process: ``ratio`` = per scan step / alone. On XLA:CPU the gradients ran many
times slower inside the scan, which is why ``train_autoencoder`` loops on the host.

    python -m benchmarks.scan_conv
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp

from benchmarks.common import add_output_arguments, device_name, output_path, source_commit, versions, write_rows
from mjxrl.algos.latent import models


def _median(f, p, rounds: int) -> float:
    jax.block_until_ready(f(p))  # compile
    times = []
    for _ in range(rounds):
        t = time.perf_counter()
        jax.block_until_ready(f(p))
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure, print a table, write JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_output_arguments(p)
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args(argv)
    args.out = output_path(args, "scan_conv")
    jax.config.update("jax_default_matmul_precision", "float32")
    x = jax.random.uniform(jax.random.PRNGKey(0), (3, 64, 64, 64, 3))
    enc, dec = models.Encoder(), models.Decoder()
    pe, pd = enc.init(jax.random.PRNGKey(0), x[0, :1]), dec.init(jax.random.PRNGKey(0), jnp.zeros((1, 20)))
    z = jax.random.normal(jax.random.PRNGKey(1), (64, 20))
    cases = {"encoder gradient": (jax.grad(lambda q, xx: jnp.sum(enc.apply(q, xx))), pe),
             "decoder gradient": (jax.grad(lambda q, xx: jnp.sum(dec.apply(q, z) * xx)), pd),
             "encoder forward": (lambda q, xx: jnp.sum(enc.apply(q, xx)), pe)}
    command = " ".join(["python -m benchmarks.scan_conv"] + (sys.argv[1:] if argv is None else argv))
    base = {"device": device_name(), "jax_backend": jax.default_backend(), "versions": versions(),
            "commit": source_commit(), "command": command,
            "batch": "64 images of 64x64x3", "scan_length": 3, "rounds": args.rounds}
    rows = []
    print(f"device: {base['device']}")
    for name, (g, params) in cases.items():
        alone = jax.jit(lambda q, g=g: g(q, x[0]))
        scanned = jax.jit(lambda q, g=g: jax.lax.scan(
            lambda c, xx: (jax.tree.map(jnp.add, c, g(q, xx)), None), jax.tree.map(jnp.zeros_like, g(q, x[0])), x)[0])
        a, b = _median(alone, params, args.rounds), _median(scanned, params, args.rounds) / x.shape[0]
        rows.append({**base, "case": name, "alone_ms": 1e3 * a, "per_scan_step_ms": 1e3 * b, "ratio": b / a})
        print(f"{name:>18}: alone {1e3 * a:8.1f} ms  per scan step {1e3 * b:8.1f} ms  ({b / a:.1f}x)", flush=True)
        write_rows(args.out, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
