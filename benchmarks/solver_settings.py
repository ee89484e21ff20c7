"""Solver settings of a task, chosen by measurement: for each ``iterations/ls_iterations``
pair, how far the trajectory departs from the first (reference) pair under the same
random actions, whether it stays finite, and what a step costs.

Each row: ``K`` envs x ``T`` steps of uniform random actions from the same resets on
native MuJoCo (float64, so the deviation is the solver's, not float32's); deviation =
median over envs of each env's max |qpos difference| over the run, and the overall max
(contacts make single envs chaotic). Step rate: native at the same batch, and with
``--mjx`` MJX-JAX on the default device (the accelerator path, where the solver's loop
length is the cost: a vmapped while loop runs as long as its slowest env).

Usage::

    python -m benchmarks.solver_settings --env-id HandReach --variant hand
    python -m benchmarks.solver_settings --env-id FetchPush --settings 100/50,10/10,5/5 --out ...
"""

from __future__ import annotations

import time
from typing import Any

import jax
import numpy as np

from benchmarks.common import Results, add_env_set_argument, device_name, output_path, parse_env_sets, parser, versions
import mjxrl


def _print(r: dict[str, Any]) -> None:
    rates = "".join(f"{r[k]:>10,.0f}" if k in r else f"{'-':>10}" for k in ("native_steps_per_s", "mjx_steps_per_s"))
    print(f"{r['iterations']:>4}/{r['ls_iterations']:<3}{':' + r['solver_loop']:<7} {r['median_dev']:>11.2e} "
          f"{r['max_dev']:>9.2e} {str(r['finite']):>7} {rates}", flush=True)


def trajectory(env, keys, actions) -> tuple[np.ndarray, float]:
    """qpos per step (T, K, nq) of a jitted reset + scan, and the steady step rate."""

    @jax.jit
    def run(keys, actions):
        start = jax.vmap(env.reset)(keys)
        return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a),) * 2, start, actions)[1].data.qpos

    np.asarray(run(keys, actions))  # compile
    t = time.perf_counter()
    qpos = np.asarray(run(keys, actions))
    return qpos, keys.shape[0] * actions.shape[0] / (time.perf_counter() - t)


def _setting(text: str) -> tuple[int, int, str]:
    pair, _, loop = text.partition(":")
    it, ls = (int(x) for x in pair.split("/"))
    return it, ls, loop or "while"


def main(argv: list[str] | None = None) -> None:
    """Measure every setting, print a table, write JSON."""
    p = parser(__doc__)
    p.add_argument("--env-id", default="HandReach")
    p.add_argument("--settings", default="100/50,20/50,20/10,10/10,5/5,3/3,2/2",
                   help="iterations/ls_iterations[:solver_loop] (loop: MJX side only); the first is the reference")
    p.add_argument("--envs", type=int, default=32)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--mjx", action="store_true", help="also time MJX-JAX on the default device")
    add_env_set_argument(p)
    args = p.parse_args(argv)
    args.out = output_path(args, "solver_settings")
    pairs = [_setting(s) for s in args.settings.split(",")]
    base = {"device": device_name(), "versions": versions(), "env_id": args.env_id, "env_overrides": {}}
    keys = jax.random.split(jax.random.PRNGKey(0), args.envs)
    env_over = base["env_overrides"] = parse_env_sets(args.set)
    native_here = jax.default_backend() == "cpu"
    size = mjxrl.make(args.env_id, impl="jax" if not native_here else "native", **env_over).action_size
    actions = jax.random.uniform(jax.random.PRNGKey(1), (args.steps, args.envs, size), minval=-1.0, maxval=1.0)
    # deviations come from native float64 on a CPU; on an accelerator (no native backend) from MJX's float32
    base["deviation_from"] = "native" if native_here else "mjx"
    print(f"{args.env_id}: {args.envs} envs x {args.steps} random-action steps; reference {pairs[0][0]}/{pairs[0][1]} "
          f"(deviation from {base['deviation_from']})")
    print(f"{'setting':>14} {'median dev':>11} {'max dev':>9} {'finite':>7} {'native/s':>10} {'mjx/s':>9}")
    results = Results(args.out, _print, base)
    reference = None
    for it, ls, loop in pairs:
        row: dict[str, Any] = {"iterations": it, "ls_iterations": ls, "solver_loop": loop}
        solver = dict(solver_iterations=it, ls_iterations=ls)
        if native_here:
            native_env = mjxrl.make(args.env_id, impl="native", **env_over, **solver)
            qpos, row["native_steps_per_s"] = trajectory(native_env, keys, actions)
        if args.mjx or not native_here:
            mjx_qpos, row["mjx_steps_per_s"] = trajectory(
                mjxrl.make(args.env_id, impl="jax", **{**env_over, "solver_loop": loop}, **solver), keys, actions)
            qpos = qpos if native_here else mjx_qpos
        reference = qpos if reference is None else reference
        dev = np.abs(qpos - reference).max(axis=-1)  # (T, K)
        row.update(median_dev=float(np.median(dev.max(axis=0))), max_dev=float(dev.max()),
                   finite=bool(np.isfinite(qpos).all()))
        results.add(row)
    results.close()


if __name__ == "__main__":
    main()
