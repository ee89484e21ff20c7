"""Where the time goes on the device: ``jax.profiler`` traces of CheetahRun, summarised.

For each case the compiled program runs once untraced (warm-up) and once under
``jax.profiler.trace``; the Perfetto trace is then reduced to: wall time, device busy time
(union of kernel intervals on the device's streams), idle fraction, kernel count per env
step (or per PPO iteration), host<->device copies, and the kernels that take the most time.
A low busy fraction means the step is bound by launches and host syncs, not by the math.

Cases (``--cases``):
  * ``raw:<loop>``: ``--steps`` raw env steps at ``--envs`` with the solver loop ``<loop>``
    (``while`` = MJX's early-exit loop, ``scan`` = fixed trip count, see ``physics.solve``);
  * ``ppo:<loop>``: one PPO iteration with Playground's CheetahRun config (``--set`` overrides);
  * ``update:<loop>``: the update of that iteration alone (the learner's ``update`` on one rollout's batch).

``--env-set`` / ``--train-set`` override the env and train configs (``ls_iterations=4``,
``reset_pool=4``). Ops are also summed by kind (GEMMs, copies, the rest).

Usage (device)::

    python -m benchmarks.gpu_profile --trace-dir $OUT/traces \\
        --cases raw:while,raw:scan,ppo:scan,update:scan --set matmul_precision=high
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import time
from typing import Any

import jax

from benchmarks.common import (add_output_arguments, add_set_arguments, block, device_name, output_path, parse_sets,
                               versions, write_rows)
from benchmarks.presets import PLAYGROUND_PPO, fit_batch
from benchmarks.train_throughput import compiled_chunk, raw_step_runner
from mjxrl import config as config_lib


def _device_pids(events: list[dict]) -> dict[int, str]:
    names = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    return {pid: n for pid, n in names.items() if "/device:" in n and "CPU" not in n}


def _union_length(intervals: list[tuple[float, float]]) -> float:
    total, end = 0.0, -float("inf")
    for a, b in sorted(intervals):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def summarise_trace(trace_dir: str, top: int = 25) -> dict[str, Any]:
    """Reduce the newest Perfetto trace under ``trace_dir`` to the numbers in the module docstring."""
    traces = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    path = sorted(traces, key=os.path.getmtime)[-1]
    with gzip.open(path) as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    pids = _device_pids(events)
    ops = [e for e in events if e.get("ph") == "X" and e.get("pid") in pids and "dur" in e]
    if not ops:
        return {"error": f"no device events in {path}", "processes": sorted(pids.values())}
    intervals = [(e["ts"], e["ts"] + e["dur"]) for e in ops]
    span_us = max(b for _, b in intervals) - min(a for a, _ in intervals)
    busy_us = _union_length(intervals)
    per_name: dict[str, list[float]] = collections.defaultdict(list)
    for e in ops:
        per_name[e["name"]].append(e["dur"])
    copies = [e for e in ops if "memcpy" in e["name"].lower() or "MemcpyD2H" in e["name"] or "MemcpyH2D" in e["name"]]
    gemms = [e for e in ops if any(t in e["name"].lower() for t in ("gemm", "xmma", "cutlass", "cublas"))]
    by_kind = {
        "gemm": {"count": len(gemms), "total_ms": sum(e["dur"] for e in gemms) * 1e-3},
        "copy": {"count": len(copies), "total_ms": sum(e["dur"] for e in copies) * 1e-3},
    }
    by_kind["other"] = {"count": len(ops) - len(gemms) - len(copies),
                        "total_ms": sum(e["dur"] for e in ops) * 1e-3 - by_kind["gemm"]["total_ms"]
                        - by_kind["copy"]["total_ms"]}
    ranked = sorted(per_name.items(), key=lambda kv: -sum(kv[1]))[:top]
    return {
        "trace": os.path.relpath(path, trace_dir),
        "device_span_s": span_us * 1e-6,
        "device_busy_s": busy_us * 1e-6,
        "busy_fraction": busy_us / span_us if span_us else 0.0,
        "device_ops": len(ops),
        "copies": len(copies),
        "by_kind": by_kind,
        "top_ops": [{"name": n[:120], "count": len(d), "total_ms": sum(d) * 1e-3} for n, d in ranked],
    }


def _traced(fn, trace_dir: str) -> tuple[float, dict[str, Any]]:
    """Wall seconds of one traced call of ``fn`` and the trace summary."""
    os.makedirs(trace_dir, exist_ok=True)
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        t = time.perf_counter()
        fn()
        wall = time.perf_counter() - t
    return wall, summarise_trace(trace_dir)


def profile_raw(loop: str, num_envs: int, steps: int, trace_dir: str, env_over: dict[str, Any]) -> dict[str, Any]:
    """Raw env steps with the given solver loop."""
    run, compile_s = raw_step_runner(num_envs, steps, env_over={**env_over, "solver_loop": loop})
    untraced = run()
    wall, summary = _traced(run, trace_dir)
    return dict(summary, compile_s=compile_s, untraced_s=untraced, traced_wall_s=wall,
                steps_per_s=num_envs * steps / untraced, ops_per_env_step=summary.get("device_ops", 0) / steps)


def profile_ppo(loop: str, num_envs: int, ppo_over: dict[str, Any], trace_dir: str, env_over: dict[str, Any],
                train_over: dict[str, Any], update_only: bool = False) -> dict[str, Any]:
    """One PPO iteration (rollout + update) of Playground's config, or its update alone."""
    ppo_cfg = config_lib.replace(fit_batch(PLAYGROUND_PPO, num_envs), ppo_over, what="ppo")
    setup, state, chunk, compile_s = compiled_chunk(num_envs, ppo_cfg, env_over={**env_over, "solver_loop": loop},
                                                    train_over=train_over)
    if update_only:
        extra = dict(ppo_overrides=ppo_over, chunk_compile_s=compile_s)
        return _profile_update(setup, block(chunk(state))[0], trace_dir, extra)
    box = [block(chunk(state))[0]]

    def once():
        box[0] = block(chunk(box[0]))[0]

    t = time.perf_counter()
    once()
    untraced = time.perf_counter() - t
    wall, summary = _traced(once, trace_dir)
    return dict(summary, compile_s=compile_s, untraced_s=untraced, traced_wall_s=wall,
                steps_per_s=setup.steps_per_iteration / untraced, ppo_overrides=ppo_over)


def _profile_update(setup, state, trace_dir: str, extra: dict[str, Any]) -> dict[str, Any]:
    from mjxrl import loops

    batch = block(jax.jit(lambda ts: loops.collect(setup, ts)[0])(state))
    t = time.perf_counter()
    update = jax.jit(lambda learner, b: setup.program.learner.update(learner, b, jax.random.PRNGKey(0))).lower(
        state.learner, batch).compile()
    compile_s = time.perf_counter() - t
    block(update(state.learner, batch))

    def once():
        block(update(state.learner, batch))

    t = time.perf_counter()
    once()
    untraced = time.perf_counter() - t
    wall, summary = _traced(once, trace_dir)
    pc = setup.config.learner
    minibatch_steps = pc.num_updates_per_batch * pc.num_minibatches
    return dict(summary, compile_s=compile_s, untraced_s=untraced, traced_wall_s=wall,
                steps_per_s=setup.steps_per_iteration / untraced, minibatch_steps=minibatch_steps,
                ms_per_minibatch_step=untraced * 1e3 / minibatch_steps,
                ops_per_minibatch_step=summary.get("device_ops", 0) / minibatch_steps, **extra)


def main(argv: list[str] | None = None) -> None:
    """CLI: see the module docstring."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_output_arguments(p)
    p.add_argument("--trace-dir", required=True)
    p.add_argument("--cases", default="raw:while,raw:scan,ppo:while")
    p.add_argument("--envs", type=int, default=2048)
    p.add_argument("--steps", type=int, default=30, help="raw env steps per traced call")
    add_set_arguments(p)
    p.add_argument("--top", type=int, default=12, help="heaviest ops listed per case")
    args = p.parse_args(argv)
    args.out = output_path(args, "gpu_profile")
    sets = parse_sets(args)
    env_over, train_over = sets["env"], sets["train"]
    base = {"device": device_name(), "versions": versions(),
            "num_envs": args.envs, "xla_flags": os.environ.get("XLA_FLAGS", ""), "env_overrides": env_over,
            "train_overrides": train_over}
    rows = []
    print(f"{'case':14s} {'steps/s':>12} {'busy':>6} {'ops/step':>9} {'copies':>7}  top op")
    for case in args.cases.split(","):
        kind, _, loop = case.partition(":")
        loop = loop or "while"
        trace_dir = os.path.join(args.trace_dir, f"{kind}_{loop}")
        if kind == "raw":
            r = profile_raw(loop, args.envs, args.steps, trace_dir, env_over)
        elif kind in ("ppo", "update"):
            r = profile_ppo(loop, args.envs, sets["learner"], trace_dir, env_over, train_over, kind == "update")
        else:
            raise SystemExit(f"unknown case kind {kind!r} in {case!r}; valid: raw:<loop>, ppo:<loop>, update:<loop>")
        rows.append(dict(base, case=case, **r))
        write_rows(args.out, rows)
        top = r.get("top_ops", [{}])[0].get("name", r.get("error", "?"))[:40]
        print(f"{case:14s} {r['steps_per_s']:>12,.0f} {r.get('busy_fraction', 0):>6.2f} "
              f"{r.get('ops_per_env_step', r.get('device_ops', 0)):>9,.0f} {r.get('copies', 0):>7}  {top}", flush=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
