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

Writes ``<out>/time_to_return/CheetahRun[-<variant>].json`` (every evaluation of every seed, the
config, the provenance) and a PNG of the evaluation return against wall time beside it
(``--out`` default: ``experiments/results/<device-tag>``).

Usage::

    python -m experiments.time_to_return
    # the GPU learning check: Playground's config, 20M steps, 3 seeds, no early stop (python -m benchmarks gpu-learning)
    python -m experiments.time_to_return --playground-config --num-envs 2048 --target 1e9 --max-steps 20000000 \
        --eval-every 5 --seeds 0,1,2 --no-anchor --set ppo.matmul_precision=high --variant 20m
"""

from __future__ import annotations

import argparse
import pathlib
import time
from typing import Any

import numpy as np

from benchmarks.common import add_set_arguments, device_tag, parse_sets, source_commit, versions
from benchmarks.presets import PPOConfig, as_dict, fit_batch, preset, to_brax
from experiments import common
from mjxrl import config as config_lib
from mjxrl import loops

RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def ours_time_to_return(target: float, num_envs: int, max_steps: int, eval_every: int, ppo_cfg: PPOConfig, impl: str,
                        seed: int = 0, env_over: dict[str, Any] | None = None,
                        train_over: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train until the evaluation return reaches ``target`` (or ``max_steps``)."""
    t0 = time.perf_counter()
    cfg = loops.make_config(
        {"env_id": "CheetahRun", "num_envs": num_envs, "total_steps": max_steps, "eval_envs": 32, "impl": impl,
         "eval_at_end": False, "seed": seed, **(train_over or {})},
        as_dict(ppo_cfg),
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
    config = setup.config.learner.__dict__ | {"num_envs": num_envs, "impl": setup.env.physics.impl}
    return _summary(curve, target, config)


def anchor_time_to_return(target: float, num_envs: int, steps: int, evals: int, ppo_cfg: PPOConfig) -> dict[str, Any]:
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


def write(out: pathlib.Path, name: str, payload: dict[str, Any]) -> pathlib.Path:
    """``out/time_to_return/name.json`` and a PNG of every curve (eval return against wall time) beside it."""
    folder = out / "time_to_return"
    path = common.write_json(folder, name, payload)
    curves = {f"ours seed {r['seed']}": r["curve"] for r in payload.get("ours_seeds", [])}
    if not curves and "ours" in payload:
        curves["ours"] = payload["ours"]["curve"]
    if payload.get("anchor"):
        curves["anchor"] = payload["anchor"]["curve"]
    runs = {k: {"samples": [c[0] for c in v], "mean": [c[2] for c in v], "ci95": [0.0] * len(v)}
            for k, v in curves.items() if v}
    if runs:
        common.plot_curves(folder / f"{name}.png", f"CheetahRun: eval return ({name})", runs, xlabel="wall seconds",
                           ylabel="eval return", ylim=None)
    return path


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: run both sides, print a table, write the JSON and the PNG."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=None, help="results folder (default experiments/results/<device-tag>)")
    p.add_argument("--variant", default="", help="suffix of the result's name (what differs from the default run)")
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
                   help="Playground's CheetahRun PPO config on both sides (the GPU comparison), not the CPU-sized one")
    # ppo.* applies to both sides, env.* and train.* (reset_pool, ...) to ours only
    add_set_arguments(p)
    args = p.parse_args(argv)
    out = pathlib.Path(args.out) if args.out else RESULTS / device_tag()
    name = "CheetahRun" + (f"-{args.variant}" if args.variant else "")
    sets = parse_sets(args)
    ppo_cfg = fit_batch(preset(not args.playground_config), args.num_envs)
    ppo_cfg = config_lib.replace(ppo_cfg, sets["learner"], what="ppo")
    base = {**common.meta("experiments.time_to_return", "time_to_return", "CheetahRun", len(args.seeds.split(",")),
                          quick=False),
            "commit": source_commit(), "versions": versions(), "num_envs": args.num_envs, "target": args.target,
            "ppo_overrides": sets["learner"],
            "env_overrides": sets["env"], "train_overrides": sets["train"]}
    print(f"device: {base['device']}")
    seeds = [int(x) for x in args.seeds.split(",")]
    runs = []
    for seed in seeds:
        run = ours_time_to_return(args.target, args.num_envs, args.max_steps, args.eval_every, ppo_cfg, args.impl, seed,
                                  sets["env"], sets["train"])
        runs.append(dict(run, seed=seed))
        write(out, name, dict(base, kind="time_to_return", complete=False, ours_seeds=runs))
    ours = runs[0]
    row = dict(base, kind="time_to_return", impl=ours["config"]["impl"], ours=ours)
    if len(runs) > 1:
        finals = [r["final_eval_return"] for r in runs]
        row.update(ours_seeds=runs, ours_final_eval_mean=float(np.mean(finals)),
                   ours_final_eval_min=float(np.min(finals)))
        print(f"ours over seeds {seeds}: final eval {', '.join(f'{f:.0f}' for f in finals)} "
              f"(mean {np.mean(finals):.0f})")
    write(out, name, dict(row, complete=args.no_anchor))
    if not args.no_anchor:
        ref = anchor_time_to_return(args.target, args.num_envs, args.anchor_steps, args.anchor_evals, ppo_cfg)
        row.update(anchor=ref)
        if ours["time_to_target_s"] and ref["time_to_target_s"]:
            row["ratio"] = ref["time_to_target_s"] / ours["time_to_target_s"]
    path = write(out, name, dict(row, complete=True))
    fmt = lambda r: f"{r['time_to_target_s']:.0f}s" if r and r["time_to_target_s"] else "not reached"  # noqa: E731
    print(f"time to eval return {args.target:.0f}: ours {fmt(ours)}, anchor {fmt(row.get('anchor'))}"
          + (f", speed-up {row['ratio']:.2f}x" if "ratio" in row else ""))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
