"""Raw env-step rate of the native backend against bare ``mujoco.batch.Batch`` and MJX-JAX.

All three sides step DM Control's cheetah with our CheetahRun model (solver 4/8) on
the same CPU, in one process, from the same reset states, with random actions:

* ``native``: mjxrl's ``CheetahRun`` on ``impl="native"``, ``jit(scan(vmap(env.step)))``
  (observation, reward and the clock computed in JAX every step, as in training);
* ``bare``: the reference, a Python loop over ``Batch.step()`` on the same model with
  the same thread count, writing controls each step and computing nothing else; a
  second reference column steps with ``stage=mjSTAGE_VEL`` (derived fields at the
  new state, which the env needs for its reward);
* ``jax``: mjxrl's ``CheetahRun`` on ``impl="jax"`` (MJX-JAX), stepped like native.

Usage::

    python -m benchmarks.native_throughput --out benchmarks/results/cpu_native_throughput.json
    python -m benchmarks.native_throughput --envs 256,1024,4096 --threads 16 --out gpu_host.json
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import jax
import mujoco
import numpy as np
from mujoco import batch as mj_batch

import mjxrl
from benchmarks.train_throughput import _block, _write, device_name, versions
from mjxrl import native


def env_step_rate(impl: str, num_envs: int, steps: int, threads: int, seed: int = 0) -> dict[str, float]:
    """Steps/s of ``jit(scan(vmap(env.step)))`` with random actions (compile excluded)."""
    env = mjxrl.make("CheetahRun", impl=impl, threads=threads)
    keys = jax.random.split(jax.random.PRNGKey(seed), num_envs)
    state = _block(jax.jit(jax.vmap(env.reset))(keys))
    step = jax.vmap(env.step)

    def rollout(state, key):
        def body(carry, _):
            s, k = carry
            k, k_act = jax.random.split(k)
            a = jax.random.uniform(k_act, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            return (step(s, a), k), None

        return jax.lax.scan(body, (state, key), None, length=steps)[0]

    key = jax.random.PRNGKey(seed + 1)
    t = time.perf_counter()
    compiled = jax.jit(rollout).lower(state, key).compile()
    compile_s = time.perf_counter() - t
    state, key = _block(compiled(state, key))  # warm-up
    t = time.perf_counter()
    _block(compiled(state, key))
    run_s = time.perf_counter() - t
    return {"steps_per_s": num_envs * steps / run_s, "compile_s": compile_s, "run_s": run_s}


def bare_batch_rate(num_envs: int, steps: int, threads: int, stage: int, seed: int = 0) -> dict[str, float]:
    """Steps/s of a bare ``Batch.step`` loop on the same model and start states."""
    env = mjxrl.make("CheetahRun", impl="native", threads=threads)
    start = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), num_envs)).data
    b = mj_batch.Batch(env.physics.mj_model, num_envs, env.physics.sim.threads)
    b.state[:] = np.asarray(start.state).view(np.float64)
    ctrl = b.bind("ctrl")
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, num_envs, env.action_size))
    for a in actions[: max(1, steps // 10)]:  # warm-up: thread pool, caches
        ctrl[:] = a
        b.step(stage=stage)
    t = time.perf_counter()
    for a in actions:
        ctrl[:] = a
        b.step(stage=stage)
    run_s = time.perf_counter() - t
    return {"steps_per_s": num_envs * steps / run_s, "run_s": run_s}


def measure(num_envs: int, steps: int, jax_steps: int, threads: int, with_jax: bool) -> dict[str, Any]:
    """One row: native, both bare references and (optionally) MJX-JAX at ``num_envs``."""
    threads = threads or native.default_threads()
    row: dict[str, Any] = {"kind": "raw_step", "impl": "native", "num_envs": num_envs, "threads": threads}
    ours = env_step_rate("native", num_envs, steps, threads)
    bare = bare_batch_rate(num_envs, steps, threads, int(mujoco.mjtStage.mjSTAGE_NONE))
    bare_vel = bare_batch_rate(num_envs, steps, threads, int(mujoco.mjtStage.mjSTAGE_VEL))
    row.update(
        ours_steps_per_s=ours["steps_per_s"],
        reference_steps_per_s=bare["steps_per_s"],
        ratio=ours["steps_per_s"] / bare["steps_per_s"],
        reference="mujoco.batch.Batch.step() loop, same model, same threads",
        reference_vel_steps_per_s=bare_vel["steps_per_s"],
        ratio_vs_reference_vel=ours["steps_per_s"] / bare_vel["steps_per_s"],
        native_compile_s=ours["compile_s"],
    )
    if with_jax:
        mjx_jax = env_step_rate("jax", num_envs, jax_steps, threads)
        row.update(jax_steps_per_s=mjx_jax["steps_per_s"], jax_compile_s=mjx_jax["compile_s"],
                   ratio_vs_jax=ours["steps_per_s"] / mjx_jax["steps_per_s"])
    return row


def _print_row(r: dict[str, Any]) -> None:
    jax_cols = (f"{r['jax_steps_per_s']:>10,.0f} {r['ratio_vs_jax']:>7.1f}x" if "jax_steps_per_s" in r
                else f"{'-':>10} {'-':>8}")
    print(f"{r['num_envs']:>6} {r['threads']:>4} {r['ours_steps_per_s']:>11,.0f} {r['reference_steps_per_s']:>11,.0f} "
          f"{r['ratio']:>6.2f}x {r['reference_vel_steps_per_s']:>11,.0f} {r['ratio_vs_reference_vel']:>6.2f}x {jax_cols}",
          flush=True)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure, print a table, write JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--envs", default="256,1024,4096")
    p.add_argument("--threads", type=int, default=0, help="0: every available core")
    p.add_argument("--steps", type=int, default=300, help="timed steps per native/bare measurement")
    p.add_argument("--jax-steps", type=int, default=50, help="timed steps per MJX-JAX measurement")
    p.add_argument("--no-jax", action="store_true", help="skip the MJX-JAX column")
    args = p.parse_args(argv)
    base = {"device": device_name(), "versions": versions(), "command": " ".join(["python -m benchmarks.native_throughput"] + sys.argv[1:])}
    print(f"device: {base['device']}")
    print(f"{'envs':>6} {'thr':>4} {'native':>11} {'bare':>11} {'ratio':>7} {'bare+vel':>11} {'ratio':>7} {'mjx-jax':>10} {'native/jax':>8}")
    rows = []
    for n in [int(x) for x in args.envs.split(",") if x]:
        rows.append(dict(base, **measure(n, args.steps, args.jax_steps, args.threads, not args.no_jax)))
        _print_row(rows[-1])
        _write(args.out, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
