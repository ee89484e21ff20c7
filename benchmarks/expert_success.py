"""Success rates of the scripted experts over many episodes (native physics, CPU).

Usage::

    python -m benchmarks.expert_success --episodes 1000
    python -m benchmarks.expert_success --env-ids JacoLift,JacoStack,JacoClear --episodes 100 \
        --variant jaco

Envs with staged rewards (Jaco) also report the mean highest stage reached
(``mean_max_stage``; success is the final stage at the last step). Envs with pixel
observations run without them (state only) unless ``--set pixels=true``.
"""

from __future__ import annotations

import argparse
import time

import dataclasses

import jax
import numpy as np

from benchmarks.common import add_output_arguments, parse_env_sets, device_name, output_path, versions, write_rows
import mjxrl
from mjxrl import experts, rollout


def main(argv: list[str] | None = None) -> None:
    """Measure each expert's success rate, print a table, write JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_output_arguments(p)
    p.add_argument("--env-ids", default=",".join(experts.available()))
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="[env.]KEY=VALUE",
                   help="env config override for every env, e.g. finger_contacts=true (repeatable)")
    args = p.parse_args(argv)
    args.out = output_path(args, "expert_success")
    overrides = parse_env_sets(args.set)
    base = {"device": device_name(), "versions": versions()}
    rows = []
    print(f"{'env':>18} {'episodes':>9} {'success':>8} {'max stage':>9} {'seconds':>8}")
    for env_id in args.env_ids.split(","):
        fields = {f.name for f in dataclasses.fields(mjxrl.env_config(env_id))}
        env_overrides = {**({"pixels": False} if "pixels" in fields else {}), **overrides}
        env = mjxrl.make(env_id, **env_overrides)
        t = time.perf_counter()
        policy, key = experts.get(env), jax.random.PRNGKey(args.seed)
        *_, metrics = jax.device_get(jax.jit(lambda k: rollout.expert_episodes(env, policy, k, args.episodes))(key))
        rate = float(np.mean(metrics["success"][:, -1]))
        row = dict(base, env_id=env_id, impl=env.physics.impl, episodes=args.episodes, seed=args.seed,
                   overrides=env_overrides, success_rate=rate, seconds=time.perf_counter() - t)
        stage = ""
        if "max_stage" in metrics:
            final = metrics["max_stage"][:, -1]
            row.update(mean_max_stage=float(np.mean(final)), final_stage=int(env.task.stages - 1),
                       max_stage_counts=np.bincount(final.astype(int), minlength=env.task.stages).tolist())
            stage = f"{row['mean_max_stage']:.2f}"
        rows.append(row)
        print(f"{env_id:>18} {args.episodes:>9} {rate:>8.3f} {stage:>9} {row['seconds']:>8.1f}", flush=True)
        write_rows(args.out, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
