"""Native vs MJX-JAX agreement on the goal tasks (Fetch, HandReach): max |obs difference|
per step over a short horizon of random actions from the same starts (4 envs), with
compile times.

Usage::

    python -m benchmarks.backend_agreement --variant fetch
    python -m benchmarks.backend_agreement --env-ids HandReach --variant hand
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from benchmarks.common import (add_env_set_argument, add_output_arguments, device_name, output_path, parse_env_sets,
                               versions, write_rows)
import mjxrl


def observations(env, keys, actions):
    """Observations of a jitted reset + scan of random actions, and the compile time."""

    def run(keys, actions):
        start = jax.vmap(env.reset)(keys)
        return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a),) * 2, start, actions)[1].obs["observation"]

    t = time.perf_counter()
    compiled = jax.jit(run).lower(keys, actions).compile()
    return np.asarray(compiled(keys, actions)), time.perf_counter() - t


def main(argv: list[str] | None = None) -> None:
    """Measure each task, print a table, write JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_output_arguments(p)
    p.add_argument("--env-ids", default="FetchReach,FetchPush,FetchPickAndPlace,FetchSlide")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--envs", type=int, default=4)
    add_env_set_argument(p)
    args = p.parse_args(argv)
    args.out = output_path(args, "backend_agreement")
    base = {"device": device_name(), "versions": versions()}
    keys = jax.random.split(jax.random.PRNGKey(0), args.envs)
    env_over = parse_env_sets(args.set)
    rows = []
    for env_id in args.env_ids.split(","):
        native_env = mjxrl.make(env_id, impl="native", **env_over)
        shape = (args.steps, args.envs, native_env.action_size)
        actions = jax.random.uniform(jax.random.PRNGKey(1), shape, minval=-1.0, maxval=1.0)
        native_obs, _ = observations(native_env, keys, actions)
        jax_obs, compile_s = observations(mjxrl.make(env_id, impl="jax", **env_over), keys, actions)
        diff = np.abs(native_obs - jax_obs)
        per_step = diff.max(axis=(1, 2))
        rows.append(dict(base, env_id=env_id, num_envs=args.envs, steps=args.steps, jax_compile_s=compile_s,
                         max_diff_per_step=per_step.tolist(), max_diff_per_dim_last_step=diff[-1].max(axis=0).tolist()))
        print(f"{env_id:>18} step 1 {per_step[0]:.2e}  step {args.steps} {per_step[-1]:.2e}  max {per_step.max():.2e}  "
              f"(MJX-JAX compile {compile_s:.0f} s)", flush=True)
        write_rows(args.out, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
