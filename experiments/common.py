"""What every paper experiment shares: per-seed curves from a run folder, confidence
intervals, a plot of curves with CI bands, and the JSON payload's header and file."""

from __future__ import annotations

import csv
import json
import pathlib
import sys
import time
from typing import Any

import jax
import numpy as np

from mjxrl import files


def curves(run_dir: pathlib.Path, seeds: int, column: str = "eval_success") -> tuple[list[int], np.ndarray]:
    """(env steps, ``column`` per seed ``(seeds, evals)``) from a run folder's ``metrics.csv``
    (the rows where ``column`` was written: the evaluations)."""
    with (run_dir / "metrics.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r.get(column) not in (None, "")]
    if not rows:
        raise ValueError(f"{run_dir / 'metrics.csv'} has no {column!r} rows (did the run evaluate?)")
    steps = sorted({int(float(r["env_steps"])) for r in rows})
    first_seed = min(int(float(r["seed"])) for r in rows)
    values = np.full((seeds, len(steps)), np.nan)
    for r in rows:
        values[int(float(r["seed"])) - first_seed, steps.index(int(float(r["env_steps"])))] = float(r[column])
    return steps, values


def ci95(curves: np.ndarray) -> np.ndarray:
    """Half-width of the 95% normal confidence interval of the mean over seeds (axis 0)."""
    return 1.96 * curves.std(0, ddof=1) / np.sqrt(curves.shape[0]) if curves.shape[0] > 1 else np.zeros(curves.shape[1])


def select_variants(variants: dict[str, Any], only: list[str] | None, exp: str) -> dict[str, Any]:
    """``variants`` restricted to the names in ``only`` (all of them when empty); an unknown
    name is refused with the valid ones."""
    if not only:
        return variants
    unknown = [v for v in only if v not in variants]
    if unknown:
        raise ValueError(f"unknown variant(s) {unknown} of {exp}; valid: {', '.join(variants)}")
    return {k: v for k, v in variants.items() if k in only}


def add_run_arguments(p: Any, results: pathlib.Path) -> None:
    """The CLI options every variant-running experiment shares (``argparse`` parser ``p``):
    ``--variants``, ``--quick``, ``--out`` (default ``results``), ``--runs``, ``--resume``, ``--devices``."""
    p.add_argument("--variants", default="", help="comma-separated subset of the experiment's variants")
    p.add_argument("--quick", action="store_true", help="CPU-sized budget")
    shown = results.relative_to(results.parents[2])  # experiments/results/<name>
    p.add_argument("--out", default=str(results), help=f"results folder (default {shown})")
    p.add_argument("--runs", default=None, help="folder of the variants' run folders (default <out>/<exp>/runs)")
    p.add_argument("--resume", action="store_true", help="continue killed variants from their checkpoints")
    p.add_argument("--devices", type=int, default=0, help="devices the envs are sharded over (0: every device)")


def slug(name: str) -> str:
    """A variant's name as a folder name."""
    return "".join(c if c.isalnum() or c in "-." else "_" for c in name).strip("_")


def meta(module: str, exp: str, task: str, seeds: int, quick: bool) -> dict[str, Any]:
    """The header of an experiment's JSON: what ran, where, with which command."""
    return {"experiment": exp, "task": task, "quick": quick, "seeds": seeds, "device": str(jax.devices()[0]),
            "jax": jax.__version__, "command": " ".join([f"python -m {module}"] + sys.argv[1:]),
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


def write_json(folder: pathlib.Path, name: str, payload: dict[str, Any]) -> pathlib.Path:
    """``folder/name.json`` (atomically)."""
    folder.mkdir(parents=True, exist_ok=True)
    return files.write_text(folder / f"{name}.json", json.dumps(payload, indent=1))


def plot_curves(path: pathlib.Path, title: str, runs: dict[str, Any], xlabel: str = "collected samples",
                ylabel: str = "success rate", ylim: tuple[float, float] | None = (0, 1)) -> None:
    """Mean vs steps with a 95% CI band per variant (``runs[name]``: ``samples``, ``mean``, ``ci95``)."""
    plot_panels(path, [(title, runs)], xlabel, ylabel, ylim)


def plot_panels(path: pathlib.Path, panels: list[tuple[str, dict[str, Any]]], xlabel: str, ylabel: str,
                ylim: tuple[float, float] | None = None) -> None:
    """:func:`plot_curves`' curves for several (title, runs) panels side by side, sharing the y axis, in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(0.5 + 4.5 * len(panels), 3.5), sharey=True, squeeze=False)
    for ax, (title, runs) in zip(axes[0], panels):
        for name, r in runs.items():
            x, m, c = (np.asarray(r[k], float) for k in ("samples", "mean", "ci95"))
            ax.plot(x, m, label=name)
            ax.fill_between(x, m - c, m + c, alpha=0.2)
        ax.set(xlabel=xlabel, title=title)
        if ylim is not None:
            ax.set_ylim(*ylim)
    axes[0][0].set_ylabel(ylabel)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    files.write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=120), binary=True)
    plt.close(fig)
