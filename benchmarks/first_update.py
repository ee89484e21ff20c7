"""Time from process start to the first PPO update (issue 8), cold and with the persistent compilation cache warm.

Each variant is a fresh Python process (imports, env build, XLA compilation and the first
training chunk all count); the clock starts in the launcher just before the process is
spawned. Variants:

  * ``cold``: an empty persistent compilation cache directory;
  * ``warm``: the same directory again (JAX reuses the compiled executables);
  * ``cold_autotune0``: empty cache, ``--xla_gpu_autotune_level=0`` (no GEMM autotuning:
    faster compiles, possibly slower kernels; the steady rate is reported too).

    python -m benchmarks.first_update --out benchmarks/results/gpu_first_update.json [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time


def child(args: argparse.Namespace) -> None:
    """Build, compile and run one chunk; print a JSON line with the timings."""
    t0 = float(os.environ["MJXRL_T0"])
    import jax

    from benchmarks.train_throughput import PLAYGROUND_PPO, _block, fit_batch
    from mjxrl import loops

    t_import = time.time() - t0
    ppo = fit_batch(dict(PLAYGROUND_PPO), args.envs)
    for kv in args.set:
        k, v = kv.split("=", 1)
        try:
            ppo[k] = json.loads(v)
        except json.JSONDecodeError:
            ppo[k] = v
    cfg = loops.make_config({"env_id": "CheetahRun", "num_envs": args.envs, "iterations_per_chunk": 1, "impl": "jax",
                             "total_steps": 10**12}, ppo)
    setup = loops.build(cfg)
    state = _block(loops.init_states(setup))
    t = time.time()
    chunk = jax.jit(loops.make_chunk_fn(setup), donate_argnums=0).lower(state).compile()
    compile_s = time.time() - t
    state, _ = _block(chunk(state))
    first = time.time() - t0
    t = time.time()
    state, _ = _block(chunk(state))
    steady = setup.steps_per_iteration / (time.time() - t)
    print("RESULT " + json.dumps({"import_s": t_import, "compile_s": compile_s, "time_to_first_update_s": first,
                                  "steady_steps_per_s": steady, "device": str(jax.devices()[0])}), flush=True)


def launch(extra_env: dict[str, str], args: argparse.Namespace) -> dict:
    """Run one variant in a fresh process."""
    env = dict(os.environ, **extra_env, MJXRL_T0=repr(time.time()))
    cmd = [sys.executable, "-m", "benchmarks.first_update", "--child", "--envs", str(args.envs)]
    for kv in args.set:
        cmd += ["--set", kv]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout)
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("RESULT ")]
    if res.returncode or not lines:
        return {"error": res.stderr[-2000:]}
    return json.loads(lines[-1][len("RESULT "):])


def main(argv: list[str] | None = None) -> None:
    """CLI: see the module docstring."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=None)
    p.add_argument("--envs", type=int, default=2048)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="PPO config override")
    p.add_argument("--variants", default="cold,warm,cold_autotune0")
    p.add_argument("--timeout", type=float, default=400)
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return child(args)
    from benchmarks.train_throughput import versions

    cache = tempfile.mkdtemp(prefix="mjxrl-jax-cache-")
    base = {"JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
    variants = {
        "cold": base,
        "warm": base,
        "cold_autotune0": dict(base, JAX_COMPILATION_CACHE_DIR=tempfile.mkdtemp(prefix="mjxrl-jax-cache-"),
                               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_gpu_autotune_level=0").strip()),
    }
    rows = []
    for name in args.variants.split(","):
        r = dict(variant=name, num_envs=args.envs, ppo_overrides=args.set, command=" ".join(sys.argv),
                 versions=versions(), **launch(variants[name], args))
        rows.append(r)
        print(f"{name:15s} first update {r.get('time_to_first_update_s', float('nan')):7.1f} s  compile "
              f"{r.get('compile_s', float('nan')):6.1f} s  import {r.get('import_s', float('nan')):5.1f} s  steady "
              f"{r.get('steady_steps_per_s', float('nan')):>10,.0f} steps/s  {r.get('error', '')[-300:]}", flush=True)
        if args.out:
            with open(args.out, "w") as f:
                json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
