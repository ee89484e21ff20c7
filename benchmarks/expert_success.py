"""Success rates of the scripted experts over many episodes (native physics, CPU).

Usage::

    python -m benchmarks.expert_success --episodes 1000 --out benchmarks/results/cpu_expert_success.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax

import mjxrl
from benchmarks.train_throughput import _write, device_name, versions
from mjxrl import experts


def _parse_override(kv: str) -> tuple[str, object]:
    key, sep, value = kv.partition("=")
    if not sep:
        raise SystemExit(f"--set expects KEY=VALUE, got {kv!r}")
    return key, json.loads(value.lower()) if value.lower() in ("true", "false") else json.loads(value) if value[:1].isdigit() else value


def main(argv: list[str] | None = None) -> None:
    """Measure each expert's success rate, print a table, write JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--env-ids", default=",".join(experts.available()))
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="env config override for every env, e.g. finger_contacts=true (repeatable)")
    args = p.parse_args(argv)
    overrides = dict(_parse_override(kv) for kv in args.set)
    base = {"device": device_name(), "versions": versions(), "command": " ".join(["python -m benchmarks.expert_success"] + sys.argv[1:])}
    rows = []
    print(f"{'env':>18} {'episodes':>9} {'success':>8} {'seconds':>8}")
    for env_id in args.env_ids.split(","):
        env = mjxrl.make(env_id, **overrides)
        t = time.perf_counter()
        rate = experts.evaluate(env, experts.get(env_id, env), jax.random.PRNGKey(args.seed), args.episodes)
        row = dict(base, env_id=env_id, impl=env.physics.impl, episodes=args.episodes, seed=args.seed, overrides=overrides,
                   success_rate=rate, seconds=time.perf_counter() - t)
        rows.append(row)
        print(f"{env_id:>18} {args.episodes:>9} {rate:>8.3f} {row['seconds']:>8.1f}", flush=True)
        _write(args.out, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
