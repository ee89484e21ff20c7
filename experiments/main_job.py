"""The README's main job (``mjxrl train CheetahRun`` on its defaults), timed and summarised.

Runs the command as a subprocess in a fresh run folder, then reduces its ``metrics.csv`` to
the numbers the README quotes: wall time, steady env steps/s, the return curve, and the
final deterministic evaluation. Run it from a fresh clone's venv so the install is the one
a user gets::

    python -m experiments.main_job [--where "..."] [--variant seed1 -- --seed 1]

Writes ``<out>/main_job/CheetahRun[-<variant>].json`` and a PNG of the return curve beside it
(``--out`` default: ``experiments/results/<device-tag>``); arguments after the known ones go to
``mjxrl train``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.common import device_tag, source_commit, versions
from experiments import common

RESULTS = Path(__file__).resolve().parent / "results"


def summarise(run_dir: Path) -> dict:
    """The README's numbers from one run folder's ``metrics.csv`` and ``config.json``."""
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    num = lambda r, k: float(r[k]) if r.get(k) not in (None, "") else math.nan  # noqa: E731
    returns = [(int(r["env_steps"]), num(r, "episode_return")) for r in rows
               if not math.isnan(num(r, "episode_return"))]
    evals = [r for r in rows if not math.isnan(num(r, "eval_return"))]
    if not returns or not evals:
        raise SystemExit(f"{run_dir}/metrics.csv has no episode returns or no final evaluation")
    config = json.loads((run_dir / "config.json").read_text())
    return {
        "impl": config.get("train", {}).get("impl", "?"),
        "advantages": config.get("ppo", {}).get("advantages", "?"),
        "train_wall_s_to_last_chunk": num(rows[-1], "wall_s"),
        "env_steps": int(rows[-1]["env_steps"]),
        "steady_steps_per_s_median": statistics.median(num(r, "steps_per_s") for r in rows[len(rows) // 4:]),
        "first_chunk_return": returns[0][1],
        "last_chunk_return": returns[-1][1],
        "final_eval_return": num(evals[-1], "eval_return"),
        "final_eval_return_std": num(evals[-1], "eval_return_std"),
        "curve": [[s, round(r, 2)] for s, r in returns[:: max(1, len(returns) // 23)]],
    }


def write(out: Path, name: str, payload: dict[str, Any]) -> Path:
    """``out/main_job/name.json`` and a PNG of its return curve beside it."""
    folder = out / "main_job"
    path = common.write_json(folder, name, payload)
    curve = payload.get("curve") or []
    if curve:
        run = {"samples": [c[0] for c in curve], "mean": [c[1] for c in curve], "ci95": [0.0] * len(curve)}
        common.plot_curves(folder / f"{name}.png", f"{payload['command']}: episode return", {"training": run},
                           xlabel="env steps", ylabel="episode return", ylim=None)
    return path


def main(argv: list[str] | None = None) -> None:
    """CLI: see the module docstring."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=None, help="results folder (default experiments/results/<device-tag>)")
    p.add_argument("--variant", default="", help="suffix of the result's name (what differs from the default run)")
    p.add_argument("--where", default="", help="where it ran (fresh clone of which commit, machine)")
    p.add_argument("--env-id", default="CheetahRun")
    args, extra = p.parse_known_args(argv)
    run_dir = Path(tempfile.mkdtemp(prefix="mjxrl-main-job-")) / "run"
    mjxrl = shutil.which("mjxrl") or sys.exit("the `mjxrl` console script is not on PATH: pip install . first")
    cmd = [mjxrl, "train", args.env_id, "--out", str(run_dir), *extra]
    t = time.perf_counter()
    subprocess.run(cmd, check=True)
    wall = time.perf_counter() - t
    row = {"experiment": "main_job", "task": args.env_id, "command": " ".join(["mjxrl", "train", args.env_id, *extra]),
           "where": args.where, "commit": source_commit(), "device_tag": device_tag(), "versions": versions(),
           "date": time.strftime("%Y-%m-%d %H:%M:%S"), "train_command_wall_s": round(wall, 1), **summarise(run_dir)}
    out = Path(args.out) if args.out else RESULTS / device_tag()
    path = write(out, args.env_id + (f"-{args.variant}" if args.variant else ""), row)
    print(f"{row['command']}: {wall:.0f} s, {row['steady_steps_per_s_median']:,.0f} env steps/s, return "
          f"{row['first_chunk_return']:.0f} -> {row['last_chunk_return']:.0f}, final eval "
          f"{row['final_eval_return']:.0f} +- {row['final_eval_return_std']:.0f}; wrote {path}")


if __name__ == "__main__":
    main()
