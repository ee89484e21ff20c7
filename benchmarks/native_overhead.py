"""Where a native env step's time goes beyond ``Batch.step`` (the bound on native/bare:
benchmarks/notes/native_overhead.md).

For each env count, three timings of ``jit(scan(vmap(env.step)))`` on ``--env-id`` (CheetahRun;
random actions; ``--set env.KEY=VALUE`` overrides its config):

* ``step_ms``: the whole native step, with ``host_ms`` (time inside ``Simulator.host_op``) and
  ``batch_step_ms`` (time inside ``mujoco.batch.Batch.step``) measured in the same calls;
  ``host_python_ms`` = host_ms - batch_step_ms;
* ``jax_side_ms``: the same program with the host op replaced by its cached first result (the
  callback, the env's XLA code and the runner's random actions; no physics, no host work);
* ``empty_callback_ms``: a scan of bare ``jax.pure_callback`` calls with the native shapes.

Usage::

    python -m benchmarks.native_overhead
    python -m benchmarks.native_overhead --env-id FetchPush --set solver_iterations=10 --variant fetch_push
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import batch as mj_batch

from benchmarks.common import Results, add_env_set_argument, device_name, output_path, parse_env_sets, parser, versions
import mjxrl
from benchmarks.train_throughput import raw_step_runner
from mjxrl import native


def _median_ms(run, steps: int, rounds: int) -> float:
    return float(np.median([run() for _ in range(rounds)]) / steps * 1e3)


def step_split(num_envs: int, steps: int, rounds: int, threads: int, env_id: str = "CheetahRun",
               env_over: dict[str, Any] | None = None) -> dict[str, float]:
    """Whole native step vs the time inside ``host_op`` and ``Batch.step`` (same calls)."""
    acc = {"host": 0.0, "batch": 0.0, "calls": 0}
    host_op, batch_step = native.Simulator.host_op, mj_batch.Batch.step

    def timed_host(self, *a, **k):
        t = time.perf_counter()
        out = host_op(self, *a, **k)
        acc["host"] += time.perf_counter() - t
        acc["calls"] += 1
        return out

    def timed_step(self, *a, **k):
        t = time.perf_counter()
        out = batch_step(self, *a, **k)
        acc["batch"] += time.perf_counter() - t
        return out

    native.Simulator.host_op, mj_batch.Batch.step = timed_host, timed_step
    try:
        run, _ = raw_step_runner(num_envs, steps, "native", threads, env_id=env_id, env_over=env_over)
        rows = []
        for _ in range(rounds):
            acc.update(host=0.0, batch=0.0, calls=0)
            wall = run()
            rows.append((wall / steps, acc["host"] / acc["calls"], acc["batch"] / acc["calls"]))
    finally:
        native.Simulator.host_op, mj_batch.Batch.step = host_op, batch_step
    step, host, batch = (float(np.median(c)) * 1e3 for c in zip(*rows))
    return {"step_ms": step, "host_ms": host, "batch_step_ms": batch, "host_python_ms": host - batch}


def jax_side(num_envs: int, steps: int, rounds: int, threads: int, env_id: str = "CheetahRun",
             env_over: dict[str, Any] | None = None) -> float:
    """The native step with the host op answering from a cache: everything but the host work."""
    host_op, cache = native.Simulator.host_op, {}

    def cached(self, op, state, wvals, pvals):
        key = (op, state.shape)
        if key not in cache:
            cache[key] = host_op(self, op, state, wvals, pvals)
        return cache[key]

    native.Simulator.host_op = cached
    try:
        run, _ = raw_step_runner(num_envs, steps, "native", threads, env_id=env_id, env_over=env_over)
        return _median_ms(run, steps, rounds)
    finally:
        native.Simulator.host_op = host_op


def empty_callback(num_envs: int, steps: int, rounds: int, sim: native.Simulator) -> float:
    """A scan of ``pure_callback`` calls with the native step's input and output shapes."""
    shapes = (jax.ShapeDtypeStruct((num_envs, 2 * sim.nstate), jnp.uint32),
              jax.ShapeDtypeStruct((num_envs, sim.packed_size), jnp.float32))
    outs = tuple(np.zeros(s.shape, s.dtype) for s in shapes)

    def body(carry, _):
        rows, acc = carry
        new_rows, packed = jax.pure_callback(lambda r, a: outs, shapes, rows, acc)
        return (new_rows, acc + packed[:, :1]), None

    f = jax.jit(lambda r, a: jax.lax.scan(body, (r, a), None, length=steps)[0])
    args = (jnp.zeros(shapes[0].shape, jnp.uint32), jnp.zeros((num_envs, 1)))
    jax.block_until_ready(f(*args))

    def run() -> float:
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        return time.perf_counter() - t

    return _median_ms(run, steps, rounds)


def _print(r: dict[str, Any]) -> None:
    print(f"{r['num_envs']:>6} {r['step_ms']:>8.3f} {r['batch_step_ms']:>10.3f} {r['host_python_ms']:>8.3f} "
          f"{r['jax_side_ms']:>8.3f} {r['empty_callback_ms']:>8.3f}", flush=True)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure, print a table, write JSON."""
    p = parser(__doc__)
    p.add_argument("--envs", default="256,1024,4096")
    p.add_argument("--steps", type=int, default=100, help="timed steps per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=0, help="0: every available core")
    p.add_argument("--env-id", default="CheetahRun")
    add_env_set_argument(p)
    args = p.parse_args(argv)
    args.out = output_path(args, "native_overhead")
    threads = args.threads or native.default_threads()
    env_over = parse_env_sets(args.set)
    sim = mjxrl.make(args.env_id, impl="native", threads=threads, **env_over).physics.sim
    base = {"device": device_name(), "versions": versions(), "env_id": args.env_id, "env_overrides": env_over,
            "threads": threads}
    results = Results(args.out, _print, base)
    print(f"device: {base['device']}")
    print(f"{'envs':>6} {'step ms':>8} {'Batch.step':>10} {'host py':>8} {'jax side':>8} {'empty cb':>8}")
    for n in [int(x) for x in args.envs.split(",") if x]:
        results.add({"num_envs": n, **step_split(n, args.steps, args.rounds, threads, args.env_id, env_over),
                     "jax_side_ms": jax_side(n, args.steps, args.rounds, threads, args.env_id, env_over),
                     "empty_callback_ms": empty_callback(n, args.steps, args.rounds, sim)})
    results.close()


if __name__ == "__main__":
    main()
