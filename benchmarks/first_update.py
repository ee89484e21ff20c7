"""Time from process start to the first PPO update, cold and with the persistent compilation cache warm.

Each variant is a fresh Python process (imports, env build, XLA compilation and the first
training chunk all count); the clock starts in the launcher just before the process is
spawned. Variants:

  * ``cold``: an empty persistent compilation cache directory;
  * ``warm``: the same directory again (JAX reuses the compiled executables);
  * ``cold_autotune0``: empty cache, ``--xla_gpu_autotune_level=0`` (no GEMM autotuning:
    faster compiles, possibly slower kernels; the steady rate is reported too);
  * ``cold_parallel``: empty cache, ``--xla_gpu_enable_llvm_module_compilation_parallelism``
    (XLA splits the LLVM module and compiles the parts on all cores; off by default);
  * ``cold_fast``: both of the above.

    python -m benchmarks.first_update [--set SECTION.KEY=VALUE ...]
    bash benchmarks/device.sh gpu-scaling    # on the GPU machine
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from benchmarks.common import add_output_arguments, add_set_arguments, output_path, write_rows


def child(args: argparse.Namespace) -> None:
    """Build, compile and run the first chunk (``ours_ppo_rate``); print a JSON line with the timings."""
    t0 = float(os.environ["MJXRL_T0"])
    import jax

    from benchmarks.common import parse_sets
    from benchmarks.presets import PLAYGROUND_PPO, fit_batch
    from benchmarks.train_throughput import ours_ppo_rate
    from mjxrl import config as config_lib

    t_call = time.time()
    sets = parse_sets(args)
    ppo = config_lib.replace(fit_batch(PLAYGROUND_PPO, args.envs), sets["learner"], what="ppo")
    r = ours_ppo_rate(args.envs, ppo, chunks=1, env_over=sets["env"], train_over=sets["train"])
    print("RESULT " + json.dumps({"import_s": t_call - t0, "compile_s": r["compile_s"],
                                  "time_to_first_update_s": t_call - t0 + r["time_to_first_update_s"],
                                  "steady_steps_per_s": r["steps_per_s"], "device": str(jax.devices()[0])}), flush=True)


def launch(extra_env: dict[str, str], args: argparse.Namespace) -> dict:
    """Run one variant in a fresh process."""
    env = dict(os.environ, **extra_env, MJXRL_T0=repr(time.time()))
    cmd = [sys.executable, "-m", "benchmarks.first_update", "--child", "--envs", str(args.envs)]
    for kv in args.set:
        cmd += ["--set", kv]
    for kv in args.env_set:
        cmd += ["--env-set", kv]
    for kv in args.train_set:
        cmd += ["--train-set", kv]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout)
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("RESULT ")]
    if res.returncode or not lines:
        return {"error": res.stderr[-2000:]}
    return json.loads(lines[-1][len("RESULT "):])


def main(argv: list[str] | None = None) -> None:
    """CLI: see the module docstring."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_output_arguments(p)
    p.add_argument("--envs", type=int, default=2048)
    add_set_arguments(p)
    p.add_argument("--variants", default="cold,warm,cold_autotune0")
    p.add_argument("--timeout", type=float, default=400)
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return child(args)
    args.out = output_path(args, "first_update")

    cache = tempfile.mkdtemp(prefix="mjxrl-jax-cache-")
    base = {"JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
    def cold_with(flags: str) -> dict[str, str]:
        return dict(base, JAX_COMPILATION_CACHE_DIR=tempfile.mkdtemp(prefix="mjxrl-jax-cache-"),
                    XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + flags).strip())

    autotune0, parallel = "--xla_gpu_autotune_level=0", "--xla_gpu_enable_llvm_module_compilation_parallelism=true"
    variants = {
        "cold": base,
        "warm": base,
        "cold_autotune0": cold_with(autotune0),
        "cold_parallel": cold_with(parallel),
        "cold_fast": cold_with(f"{autotune0} {parallel}"),
    }
    unknown = set(args.variants.split(",")) - set(variants)
    if unknown:
        raise SystemExit(f"unknown variant(s) {', '.join(sorted(unknown))}; valid: {', '.join(variants)}")
    rows = []
    for name in args.variants.split(","):
        r = dict(variant=name, num_envs=args.envs, ppo_overrides=args.set, env_overrides=args.env_set,
                 train_overrides=args.train_set, **launch(variants[name], args))
        rows.append(r)
        print(f"{name:15s} first update {r.get('time_to_first_update_s', float('nan')):7.1f} s  compile "
              f"{r.get('compile_s', float('nan')):6.1f} s  import {r.get('import_s', float('nan')):5.1f} s  steady "
              f"{r.get('steady_steps_per_s', float('nan')):>10,.0f} steps/s  {r.get('error', '')[-300:]}", flush=True)
        write_rows(args.out, rows)


if __name__ == "__main__":
    main()
