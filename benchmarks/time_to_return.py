"""Wall-clock time to a CheetahRun evaluation return, ours against the anchor.

Both sides start from a fresh process state (the anchor includes its env build and
compiles, ours too) and evaluate the deterministic policy on 32 envs at regular
intervals; the time reported is the first evaluation at or above ``--target``
(default 300), on the same CPU, one after the other in one process.

* ours: ``mjxrl`` PPO with its CPU defaults (``impl`` auto: native on a CPU),
  evaluated every ``--eval-every`` chunks;
* anchor: Playground ``CheetahRun`` + Brax PPO with the same CPU-sized config (the
  best of the configs we measured for it on this CPU), ``--anchor-evals`` evaluations
  over ``--anchor-steps`` env steps.

Usage::

    python -m benchmarks.time_to_return --out benchmarks/results/cpu_time_to_300.json
    # the GPU learning check (issue 8): Playground's config, 20M steps, 3 seeds, no early stop
    python -m benchmarks.time_to_return --playground-config --num-envs 2048 --target 1e9 --max-steps 20000000 \
        --eval-every 5 --seeds 0,1,2 --no-anchor --set matmul_precision=high --out gpu_learning_20m.json
    # (on the device: STAGES=learning bash benchmarks/run_gpu_issue8.sh)
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import jax
import numpy as np

from benchmarks.train_throughput import CPU_PPO, PLAYGROUND_PPO, _write, device_name, fit_batch, parse_overrides, to_brax, versions
from mjxrl import loops


def ours_time_to_return(target: float, num_envs: int, max_steps: int, eval_every: int, ppo_cfg: dict, impl: str,
                        seed: int = 0, env_over: dict[str, Any] | None = None,
                        train_over: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train until the evaluation return reaches ``target`` (or ``max_steps``)."""
    t0 = time.perf_counter()
    cfg = loops.make_config(
        {"env_id": "CheetahRun", "num_envs": num_envs, "total_steps": max_steps, "eval_envs": 32, "impl": impl,
         "eval_at_end": False, "seed": seed, **(train_over or {})},
        ppo_cfg,
        env_over,
    )
    setup = loops.build(cfg)
    state = loops.init_states(setup)
    chunk = loops.compile_chunk(setup, 1)
    curve, iteration, chunks = [], 0, 0
    while iteration < setup.total_iterations:
        state, _ = chunk(state)
        iteration += setup.iterations_per_chunk
        chunks += 1
        if chunks % eval_every:
            continue
        row: dict[str, Any] = {"iteration": iteration}
        loops._attach_eval(setup, state, [row])  # noqa: SLF001 - the loop's own evaluation
        steps = iteration * setup.steps_per_iteration
        curve.append((time.perf_counter() - t0, steps, row["eval_return"]))
        print(f"  ours   {curve[-1][0]:7.1f}s {steps:>10,} steps  eval {row['eval_return']:7.1f}", flush=True)
        if row["eval_return"] >= target:
            break
    if chunks % eval_every:  # the last evaluation is at the end of training
        row = {"iteration": iteration}
        loops._attach_eval(setup, state, [row])  # noqa: SLF001
        curve.append((time.perf_counter() - t0, iteration * setup.steps_per_iteration, row["eval_return"]))
        print(f"  ours   {curve[-1][0]:7.1f}s {curve[-1][1]:>10,} steps  eval {row['eval_return']:7.1f}", flush=True)
    return _summary(curve, target, setup.config.learner.__dict__ | {"num_envs": num_envs, "impl": setup.env.physics.impl})


def anchor_time_to_return(target: float, num_envs: int, steps: int, evals: int, ppo_cfg: dict) -> dict[str, Any]:
    """Brax PPO on Playground CheetahRun; its evaluation curve."""
    from benchmarks import anchor

    anchor.patch_brax_for_new_jax()
    res = anchor.anchor_ppo_rate(num_envs, steps, dict(to_brax(ppo_cfg, num_envs), num_evals=evals, num_eval_envs=32,
                                                         num_resets_per_eval=0))
    for t, s, r in res["curve"]:
        print(f"  anchor {t:7.1f}s {s:>10,} steps  eval {r:7.1f}", flush=True)
    return _summary(res["curve"], target, res["config"])


def _summary(curve, target, config) -> dict[str, Any]:
    hit = next((c for c in curve if c[2] >= target), None)
    return {
        "time_to_target_s": hit[0] if hit else None,
        "steps_to_target": hit[1] if hit else None,
        "best_eval_return": max(c[2] for c in curve) if curve else float("nan"),
        "final_eval_return": curve[-1][2] if curve else float("nan"),
        "final_steps": curve[-1][1] if curve else 0,
        "curve": curve,
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in config.items() if k != "eval_env"},
    }


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: run both sides, print a table, write JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--target", type=float, default=300.0)
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--max-steps", type=int, default=8_000_000, help="ours: give up after this many env steps")
    p.add_argument("--eval-every", type=int, default=2, help="ours: chunks between evaluations")
    p.add_argument("--impl", default="auto")
    p.add_argument("--anchor-steps", type=int, default=6_000_000)
    p.add_argument("--anchor-evals", type=int, default=16)
    p.add_argument("--no-anchor", action="store_true")
    p.add_argument("--seeds", default="0", help="ours: comma-separated seeds, one training run each")
    p.add_argument("--playground-config", action="store_true",
                   help="Playground's CheetahRun PPO config on both sides (the GPU comparison) instead of the CPU-sized one")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="PPO config override (both sides)")
    p.add_argument("--env-set", action="append", default=[], metavar="KEY=VALUE", help="CheetahRun config override, ours only")
    p.add_argument("--train-set", action="append", default=[], metavar="KEY=VALUE",
                   help="mjxrl train config override, ours only (reset_pool=4, ...)")
    args = p.parse_args(argv)
    ppo_cfg = fit_batch(dict(PLAYGROUND_PPO if args.playground_config else CPU_PPO), args.num_envs) | parse_overrides(args.set)
    base = {"device": device_name(), "versions": versions(), "num_envs": args.num_envs, "target": args.target,
            "command": " ".join(["python -m benchmarks.time_to_return"] + sys.argv[1:]), "env_overrides": args.env_set,
            "train_overrides": args.train_set}
    print(f"device: {base['device']}")
    seeds = [int(x) for x in args.seeds.split(",")]
    runs = []
    for seed in seeds:
        runs.append(dict(ours_time_to_return(args.target, args.num_envs, args.max_steps, args.eval_every, ppo_cfg, args.impl,
                                             seed, parse_overrides(args.env_set), parse_overrides(args.train_set)),
                         seed=seed))
        _write(args.out, [dict(base, kind="time_to_return", ours_seeds=runs)])
    ours = runs[0]
    row = dict(base, kind="time_to_return", impl=ours["config"]["impl"], ours=ours)
    if len(runs) > 1:
        finals = [r["final_eval_return"] for r in runs]
        row.update(ours_seeds=runs, ours_final_eval_mean=float(np.mean(finals)), ours_final_eval_min=float(np.min(finals)))
        print(f"ours over seeds {seeds}: final eval {', '.join(f'{f:.0f}' for f in finals)} (mean {np.mean(finals):.0f})")
    _write(args.out, [row])
    if not args.no_anchor:
        ref = anchor_time_to_return(args.target, args.num_envs, args.anchor_steps, args.anchor_evals, ppo_cfg)
        row.update(anchor=ref)
        if ours["time_to_target_s"] and ref["time_to_target_s"]:
            row["ratio"] = ref["time_to_target_s"] / ours["time_to_target_s"]
    _write(args.out, [row])
    fmt = lambda r: f"{r['time_to_target_s']:.0f}s" if r and r["time_to_target_s"] else "not reached"  # noqa: E731
    print(f"time to eval return {args.target:.0f}: ours {fmt(ours)}, anchor {fmt(row.get('anchor'))}"
          + (f", speed-up {row['ratio']:.2f}x" if "ratio" in row else ""))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
