"""Gymnasium adapter (``mjxrl.gym.VectorEnv``) against the jitted ``VecEnv`` it wraps, same env, same process.

Rows per env and batch size: env steps/s of (a) the reference, a Python loop of the jitted
``VecEnv.step`` on device arrays (synchronised once per round, as a JAX training loop drives
it), and (b) the adapter, ``VectorEnv.step`` on a NumPy action batch (copied to the device
each step) and its one device-to-host copy of the results (observations,
rewards, flags, final observations, metrics) plus the ``info`` dict. ``ratio`` = adapter /
reference: the price of leaving JAX every step. Both sides step the same fixed uniform-random
action batch (physics costs depend on the actions). Rounds alternate the two sides; medians.

    python -m benchmarks.gym_adapter
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import (add_env_set_argument, add_output_arguments, device_name, output_path, parse_env_sets,
                               source_commit, versions, write_rows)
import mjxrl
import mjxrl.gym as mjxrl_gym
from mjxrl import wrappers


def _reference_rate(vec: wrappers.VecEnv, steps: int, actions: np.ndarray) -> float:
    step = jax.jit(vec.step)
    state = jax.block_until_ready(jax.jit(vec.reset)(jax.random.PRNGKey(0)))
    action = jnp.asarray(actions)
    state = jax.block_until_ready(step(state, action))  # compile
    t = time.perf_counter()
    for _ in range(steps):
        state = step(state, action)
    jax.block_until_ready(state)
    return vec.num_envs * steps / (time.perf_counter() - t)


def _adapter_rate(envs: mjxrl_gym.VectorEnv, steps: int, actions: np.ndarray) -> float:
    envs.reset(seed=0)
    envs.step(actions)  # compile
    t = time.perf_counter()
    for _ in range(steps):
        envs.step(actions)
    return envs.num_envs * steps / (time.perf_counter() - t)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure, print a table, write JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_output_arguments(p)
    p.add_argument("--env-ids", default="PointMassEasy,CheetahRun")
    p.add_argument("--envs", default="64,1024", help="batch sizes")
    p.add_argument("--step-budget", type=int, default=65536, help="env steps per side per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--impl", default="auto", help="physics backend (auto: native on a CPU)")
    add_env_set_argument(p)
    args = p.parse_args(argv)
    args.out = output_path(args, "gym_adapter")
    jax.config.update("jax_default_matmul_precision", "float32")
    command = " ".join(["python -m benchmarks.gym_adapter"] + (sys.argv[1:] if argv is None else argv))
    base = {"device": device_name(), "jax_backend": jax.default_backend(), "versions": versions(),
            "commit": source_commit(), "command": command, "rounds": args.rounds}
    rows, rng = [], np.random.default_rng(0)
    print(f"device: {base['device']}")
    print(f"{'env':>14} {'envs':>6} {'VecEnv (jit)':>14} {'gym adapter':>12} {'ratio':>6}")
    for env_id in args.env_ids.split(","):
        env = mjxrl.make(env_id, impl=args.impl, **parse_env_sets(args.set))
        for n in (int(x) for x in args.envs.split(",")):
            steps = max(8, args.step_budget // n)
            vec, envs = wrappers.VecEnv(env, n), mjxrl_gym.VectorEnv(env, n)
            actions, ref, ada = rng.uniform(-1, 1, (n, env.action_size)).astype(np.float32), [], []
            for _ in range(args.rounds):
                ref.append(_reference_rate(vec, steps, actions))
                ada.append(_adapter_rate(envs, steps, actions))
            r, a = statistics.median(ref), statistics.median(ada)
            rows.append({**base, "env_id": env_id, "impl": env.physics.impl, "num_envs": n, "steps_per_round": steps,
                         "vecenv_steps_per_s": r, "adapter_steps_per_s": a, "ratio": a / r,
                         "vecenv_rounds": ref, "adapter_rounds": ada})
            print(f"{env_id:>14} {n:>6} {r:>14,.0f} {a:>12,.0f} {a / r:>6.2f}", flush=True)
            write_rows(args.out, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
