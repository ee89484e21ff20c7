"""Native vs MJX-JAX agreement on the goal tasks (Fetch, HandReach): max |obs difference|
per step over a short horizon of random actions from the same starts (4 envs), with
compile times.

Usage::

    python -m benchmarks.backend_agreement --variant fetch
    python -m benchmarks.backend_agreement --env-ids HandReach --variant hand
"""

from __future__ import annotations

import time

import jax
import numpy as np

from benchmarks.common import Results, add_env_set_argument, device_name, output_path, parse_env_sets, parser, versions
import mjxrl


def observations(env, keys, actions):
    """Observations of a jitted reset + scan of random actions, and the compile time."""

    def run(keys, actions):
        start = jax.vmap(env.reset)(keys)
        return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a),) * 2, start, actions)[1].obs["observation"]

    t = time.perf_counter()
    compiled = jax.jit(run).lower(keys, actions).compile()
    return np.asarray(compiled(keys, actions)), time.perf_counter() - t


def _print(r: dict) -> None:
    per_step = r["max_diff_per_step"]
    print(f"{r['env_id']:>18} step 1 {per_step[0]:.2e}  step {r['steps']} {per_step[-1]:.2e}  max {max(per_step):.2e}  "
          f"(MJX-JAX compile {r['jax_compile_s']:.0f} s)", flush=True)


def main(argv: list[str] | None = None) -> None:
    """Measure each task, print a table, write JSON."""
    p = parser(__doc__)
    p.add_argument("--env-ids", default="FetchReach,FetchPush,FetchPickAndPlace,FetchSlide")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--envs", type=int, default=4)
    add_env_set_argument(p)
    args = p.parse_args(argv)
    args.out = output_path(args, "backend_agreement")
    keys = jax.random.split(jax.random.PRNGKey(0), args.envs)
    env_over = parse_env_sets(args.set)
    results = Results(args.out, _print, {"device": device_name(), "versions": versions()}, env_overrides=env_over)
    for env_id in args.env_ids.split(","):
        native_env = mjxrl.make(env_id, impl="native", **env_over)
        shape = (args.steps, args.envs, native_env.action_size)
        actions = jax.random.uniform(jax.random.PRNGKey(1), shape, minval=-1.0, maxval=1.0)
        native_obs, _ = observations(native_env, keys, actions)
        jax_obs, compile_s = observations(mjxrl.make(env_id, impl="jax", **env_over), keys, actions)
        diff = np.abs(native_obs - jax_obs)
        results.add({"env_id": env_id, "num_envs": args.envs, "steps": args.steps, "jax_compile_s": compile_s,
                     "max_diff_per_step": diff.max(axis=(1, 2)).tolist(),
                     "max_diff_per_dim_last_step": diff[-1].max(axis=0).tolist()})
    results.close()


if __name__ == "__main__":
    main()
