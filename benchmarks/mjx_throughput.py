"""MJX-JAX raw env-step rate on an accelerator against native MuJoCo on the same
machine's CPU cores (the reference), per env and batch size.

Each row: ``jit(scan(vmap(env.step)))`` with random actions on ``impl="jax"`` (the
default device, e.g. the GPU), then the same env on ``impl="native"`` in a subprocess
with ``JAX_PLATFORMS=cpu`` (every core), from the same start states. Compile times are
reported for both. The JSON is rewritten after every row, so a run cut short keeps
what it measured.

Usage (GPU machine; as a suite: bash benchmarks/device.sh gpu-fetch-hand)::

    python -m benchmarks.mjx_throughput --env-ids FetchPush,FetchReach --envs 4096,16384 --out gpu_fetch.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from typing import Any

import jax

from benchmarks.common import (add_env_set_argument, add_output_arguments, device_name, output_path, parse_env_sets,
                               versions, write_rows)
from benchmarks.train_throughput import raw_step_runner


def mjx_row(env_id: str, num_envs: int, steps: int, env_over: dict[str, Any] | None = None) -> dict[str, Any]:
    """MJX-JAX rate on the default device (best of two timed runs after the warm-up)."""
    run, compile_s = raw_step_runner(num_envs, steps, "jax", env_id=env_id, env_over=env_over)
    best = min(run(), run())
    return {"ours_steps_per_s": num_envs * steps / best, "ours_compile_s": compile_s}


def native_reference(env_id: str, num_envs: int, steps: int, env_over: dict[str, Any] | None = None) -> dict[str, Any]:
    """Native MuJoCo on the CPU cores, measured in a subprocess (JAX on the CPU there)."""
    code = (
        "import json,sys; from benchmarks.train_throughput import raw_step_runner; from mjxrl import native;"
        f"run, c = raw_step_runner({num_envs}, {steps}, 'native', env_id={env_id!r},"
        f" env_over={dict(env_over or {})!r});"
        "b = min(run(), run());"
        f"print(json.dumps({{'rate': {num_envs} * {steps} / b, 'compile_s': c, 'threads': native.default_threads()}}))"
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    return {"reference_steps_per_s": res["rate"], "reference_compile_s": res["compile_s"], "threads": res["threads"]}


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure, print a table, write JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_output_arguments(p)
    p.add_argument("--env-ids", default="HandReach,FetchReach,FetchPush,FetchPickAndPlace,FetchSlide")
    p.add_argument("--envs", default="4096,16384,256")
    p.add_argument("--steps", type=int, default=20, help="timed control steps per run")
    p.add_argument("--no-reference", action="store_true", help="skip the native CPU reference")
    add_env_set_argument(p)
    args = p.parse_args(argv)
    args.out = output_path(args, "mjx_throughput")
    base = {"device": device_name(), "jax_backend": jax.default_backend(), "versions": versions(),
            "command": " ".join(["python -m benchmarks.mjx_throughput"] + sys.argv[1:])}
    env_over = parse_env_sets(args.set)
    print(f"device: {base['device']}")
    print(f"{'env':>18} {'envs':>6} {'mjx-jax':>10} {'compile':>8} {'native cpu':>11} {'mjx/native':>10}", flush=True)
    rows = []
    for n in [int(x) for x in args.envs.split(",") if x]:
        for env_id in [e for e in args.env_ids.split(",") if e]:
            row = dict(base, kind="raw_step", env_id=env_id, impl="jax", num_envs=n, steps=args.steps,
                       **mjx_row(env_id, n, args.steps, env_over))
            if not args.no_reference:
                row.update(native_reference(env_id, n, args.steps, env_over),
                           reference="native MuJoCo (mujoco.batch) on this machine's CPU cores")
                row["ratio"] = row["ours_steps_per_s"] / row["reference_steps_per_s"]
            rows.append(row)
            ref = (f"{row['reference_steps_per_s']:>11,.0f} {row['ratio']:>9.2f}x" if "ratio" in row
                   else f"{'-':>11} {'-':>10}")
            print(f"{env_id:>18} {n:>6} {row['ours_steps_per_s']:>10,.0f} {row['ours_compile_s']:>7.0f}s {ref}",
                  flush=True)
            write_rows(args.out, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
