"""Data-parallel scaling of PPO training on CheetahRun over 1, 2, 4, 8 devices.

Weak scaling: every device holds the same number of envs (``--per-device-envs``) and
each update uses ``--unrolls`` unrolls of every env, so the work per device is fixed
and perfect scaling is ``speedup == num_devices``. The env batch is sharded over a
mesh of the first N devices (``train.devices = N``), parameters are replicated and XLA
averages the gradients (see ``mjxrl/loops.py``). The rate is env steps/s of the jitted
training chunk in steady state (compile and a warm-up chunk excluded), as in
:mod:`benchmarks.train_throughput`.

PPO settings: Playground's CheetahRun config on an accelerator (2048 envs per device,
16 unrolls of 30 steps: batch 1024 x 32 minibatches per device), mjxrl's CPU-sized
defaults on a CPU; the batch grows with the device count either way.

Usage::

    python -m benchmarks.scaling          # every device count that fits
    XLA_FLAGS=--xla_force_host_platform_device_count=2 JAX_PLATFORMS=cpu \\
        python -m benchmarks.scaling --per-device-envs 8 --chunks 1 --out /tmp/scaling.json   # fake devices: a check
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any

import jax

from benchmarks.common import (add_output_arguments, add_set_arguments, block, device_name, output_path, parse_sets,
                               versions, write_rows)
from benchmarks.presets import as_dict, preset
from mjxrl import loops
from mjxrl.algos.ppo import PPOConfig


def ppo_for(ppo_cfg: PPOConfig, num_envs: int, unrolls: int) -> PPOConfig:
    """``ppo_cfg`` with a batch of ``unrolls`` unrolls of ``num_envs`` envs (same minibatch count)."""
    seqs = num_envs * unrolls
    if seqs % ppo_cfg.num_minibatches:
        raise ValueError(
            f"{num_envs} envs x {unrolls} unrolls = {seqs} sequences do not split into "
            f"{ppo_cfg.num_minibatches} minibatches; change --per-device-envs, --unrolls or ppo num_minibatches"
        )
    return dataclasses.replace(ppo_cfg, batch_size=seqs // ppo_cfg.num_minibatches)


def scaling_rate(num_devices: int, per_device_envs: int, ppo_cfg: PPOConfig, unrolls: int, chunks: int,
                 iterations_per_chunk: int, impl: str) -> dict[str, Any]:
    """Steady-state training env steps/s on the first ``num_devices`` devices."""
    num_envs = per_device_envs * num_devices
    ppo_cfg = ppo_for(ppo_cfg, num_envs, unrolls)
    cfg = loops.make_config(
        {"env_id": "CheetahRun", "num_envs": num_envs, "devices": num_devices, "impl": impl,
         "iterations_per_chunk": iterations_per_chunk, "total_steps": 10**12},
        as_dict(ppo_cfg),
    )
    setup = loops.build(cfg)
    state = block(loops.init_states(setup))
    t = time.perf_counter()
    chunk = loops.compile_chunk(setup, 1, state).lower(state).compile()
    compile_s = time.perf_counter() - t
    state, m = block(chunk(state))  # warm-up
    t = time.perf_counter()
    for _ in range(chunks):
        state, m = block(chunk(state))
    run_s = time.perf_counter() - t
    steps = chunks * setup.iterations_per_chunk * setup.steps_per_iteration
    return {
        "num_devices": setup.mesh.size,
        "num_envs": num_envs,
        "per_device_envs": per_device_envs,
        "steps_per_s": steps / run_s,
        "compile_s": compile_s,
        "steps_per_iteration": setup.steps_per_iteration,
        "measured_steps": steps,
        "episode_return": float(m["episode_return"]),
        "ppo_config": as_dict(ppo_cfg),
    }


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure each device count, print a table, write JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_output_arguments(p)
    on_cpu = jax.devices()[0].platform == "cpu"
    p.add_argument("--devices", default="1,2,4,8",
                   help="device counts to measure (those above jax.device_count() are skipped)")
    p.add_argument("--per-device-envs", type=int, default=64 if on_cpu else 2048, help="envs on each device")
    p.add_argument("--unrolls", type=int, default=1 if on_cpu else 16, help="unrolls of every env per update")
    p.add_argument("--chunks", type=int, default=3, help="timed chunks (after a warm-up one)")
    p.add_argument("--iterations-per-chunk", type=int, default=1)
    p.add_argument("--impl", default="jax", help="physics backend (jax: the one that shards)")
    p.add_argument("--cpu-config", action="store_true", default=None, help="mjxrl's CPU-sized PPO config")
    p.add_argument("--playground-config", dest="cpu_config", action="store_false", help="Playground's PPO config")
    add_set_arguments(p)
    args = p.parse_args(argv)
    args.out = output_path(args, "scaling")
    sets = parse_sets(args)
    if sets["train"] or sets["env"]:
        raise SystemExit("scaling takes ppo.* overrides only (its train and env configs are its measurement)")
    ppo_cfg = preset(on_cpu if args.cpu_config is None else args.cpu_config, sets["learner"])
    counts = [n for n in (int(x) for x in args.devices.split(",") if x) if n <= jax.device_count()]
    base = {"device": device_name(), "device_count": jax.device_count(), "versions": versions(),
            "impl": args.impl, "unrolls": args.unrolls}
    print(f"device: {base['device']} x {jax.device_count()} | {args.per_device_envs} envs per device | counts {counts}")
    print(f"{'devices':>7} {'envs':>7} {'steps/s':>12} {'speedup':>8} {'efficiency':>10} {'compile s':>9}")
    rows: list[dict[str, Any]] = []
    for n in counts:
        r = scaling_rate(n, args.per_device_envs, ppo_cfg, args.unrolls, args.chunks, args.iterations_per_chunk,
                         args.impl)
        ref = next((x["steps_per_s"] for x in rows if x["num_devices"] == 1), None)
        r["speedup"] = r["steps_per_s"] / ref if ref else (1.0 if n == 1 else None)
        rows.append(dict(base, **r))
        eff = f"{r['speedup'] / n:10.2f}" if r["speedup"] is not None else f"{'-':>10}"
        speed = f"{r['speedup']:7.2f}x" if r["speedup"] is not None else f"{'-':>8}"
        print(f"{n:>7} {r['num_envs']:>7} {r['steps_per_s']:>12,.0f} {speed} {eff} {r['compile_s']:9.1f}", flush=True)
        write_rows(args.out, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
