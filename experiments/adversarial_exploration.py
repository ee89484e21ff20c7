"""Hong et al. (CoRL 2019), "Adversarial Active Exploration for Inverse Dynamics Model
Learning", on mjxrl's Fetch and HandReach tasks (``--algo exploration``, ``mjxrl.algos.exploration``).

Experiments (one command each; JSON per task under ``experiments/results/<exp>/`` with
per-seed curves, final means and 95% confidence intervals, a PNG, and a printed table):

* ``fig2``: success rate vs collected samples, five methods per task.
* ``fig3``: density (KDE) of L_I over the first 2K model batches: ours with and without
  stabilisation, and random.
* ``fig4``: learning curves with and without stabilisation.
* ``fig5``: delta sweep {0, 0.1, 1.5, 10, 100}.

Each variant is one ``loops.train`` run of ``--algo exploration`` (seeds vmapped in one
jitted program) in its own run folder under ``<out>/<exp>/runs/<task>/<variant>``
(``--runs``; config, metrics.csv, TensorBoard, checkpoints after every evaluation): ``--resume``
continues killed runs from their last checkpoint and skips finished ones. ``--quick`` (3 seeds, 6K
samples, a 64-unit model, 50 evaluation episodes) runs on a CPU in minutes; the default
is the paper's setting (20 seeds, 100K samples, 256-unit model, 25 model batches per
episode, 500 evaluation episodes), sized for one GPU.

Usage::

    python -m experiments.adversarial_exploration fig2 --tasks FetchReach --quick
    python -m experiments.adversarial_exploration fig2 --tasks FetchPush   # on the GPU
    python -m experiments.adversarial_exploration fig2 --tasks FetchPush --resume   # after a kill
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time
from typing import Any

import numpy as np

from mjxrl import checkpoint, core, files, loops
from mjxrl import config as config_lib
from mjxrl.algos import exploration as ae
from mjxrl.algos import inverse_dynamics as idm

from experiments import common

TASKS = ("FetchReach", "FetchPush", "FetchPickAndPlace", "FetchSlide", "HandReach")
EXPERIMENTS = ("fig2", "fig3", "fig4", "fig5")
DELTAS = (0.0, 0.1, 1.5, 10.0, 100.0)
RESULTS = pathlib.Path(__file__).parent / "results"


@dataclasses.dataclass(frozen=True)
class Budget:
    """Run size: the paper's (default) or ``--quick``."""

    seeds: int = 20
    num_envs: int = 41  # episodes per round (Table 1: T_P = 2050 = 41 x 50)
    total_samples: int = 100_000  # Table 1: 200 iterations x 10 episodes x 50 steps
    eval_every: int = 10_000
    config: ae.ExplorationConfig = ae.ExplorationConfig()

    def rounds_per_eval(self, horizon: int) -> int:
        """Rounds between evaluations (``eval_every`` rounded to whole rounds, >= 1)."""
        return max(1, round(self.eval_every / (self.num_envs * horizon)))


def quick_budget() -> Budget:
    """CPU-sized: 3 seeds, 10 envs x 50 steps per round, 6K samples, small model."""
    cfg = ae.ExplorationConfig(
        model_batches_per_episode=5, warmup_samples=2000, train_demos=200, eval_demos=50,
        model=idm.InverseDynamicsConfig(hidden=(64, 64, 64), lstm_size=64),
        agent=dataclasses.replace(ae.default_agent(), num_updates_per_batch=4),
    )
    return Budget(seeds=3, num_envs=10, total_samples=6000, eval_every=2000, config=cfg)


def task_config(budget: Budget, task: str) -> ae.ExplorationConfig:
    """The budget's config; its warm-up applies only to tasks whose env warms its collectors
    up (``exploration_warmup``: HandReach, whose warm-up stays 30K in the full budget, as in
    the paper)."""
    cfg = budget.config
    if cfg.warmup_samples >= 0 and not getattr(core.make(task, impl="native"), "exploration_warmup", 0):
        cfg = dataclasses.replace(cfg, warmup_samples=0)
    return cfg


def run_config(task: str, cfg: ae.ExplorationConfig, budget: Budget, devices: int = 0) -> loops.ExperimentConfig:
    """The engine config of one variant: rounds of ``num_envs`` episodes, an evaluation
    (and a checkpoint) every ``eval_every`` samples and one before training."""
    horizon = 50  # every Fetch and HandReach episode
    train = {"env_id": task, "algo": "exploration", "num_envs": budget.num_envs, "num_seeds": budget.seeds,
             "total_steps": budget.total_samples, "iterations_per_chunk": budget.rounds_per_eval(horizon),
             "eval_every_chunks": 1, "eval_at_start": True, "devices": devices}
    return loops.make_config(train, config_lib.to_dict(cfg))


def run_methods(task: str, variants: dict[str, ae.ExplorationConfig], budget: Budget, quick: bool,
                runs: pathlib.Path, keep_losses: bool = False, resume: bool = False, devices: int = 0,
                on_result=None) -> dict[str, Any]:
    """Train every named variant on ``task`` (one engine run each); per-variant curves and
    summaries (``on_result(runs)`` after each variant, so a killed run keeps the finished ones)."""
    results: dict[str, Any] = {}
    for name, cfg in variants.items():
        cfg = dataclasses.replace(cfg, record_losses=keep_losses)
        config = run_config(task, cfg, budget, devices)
        run_dir = runs / task / common.slug(name)
        again = resume and checkpoint.latest_step(run_dir / "checkpoints") is not None
        print(f"{task} {name}: {'resuming' if again else 'training'} in {run_dir}", flush=True)
        t0 = time.perf_counter()
        res = loops.train(config, out_dir=run_dir, resume=again, overwrite=not again)
        seconds = time.perf_counter() - t0
        samples, success = common.curves(run_dir, budget.seeds)
        results[name] = {"method": cfg.method, "samples": samples, "success_per_seed": success.tolist(),
                         "mean": success.mean(0).tolist(), "ci95": common.ci95(success).tolist(),
                         "final_mean": float(success[:, -1].mean()), "final_ci95": float(common.ci95(success)[-1]),
                         "seconds": seconds, "run_dir": str(run_dir), "config": _config_dict(cfg)}
        if keep_losses:
            per_round = [r["batch_losses"] for r in res.metrics if "batch_losses" in r]
            results[name]["batch_losses"] = _stack_losses(per_round, budget.seeds)
        if on_result is not None:
            on_result(results)
    return results


def _stack_losses(rows: list[np.ndarray], seeds: int) -> np.ndarray:
    """Every sampled model loss as (seeds, rounds, batches, batch) from per-seed, per-chunk rows."""
    per_seed = [np.concatenate(rows[s::seeds]) for s in range(seeds)]  # chunks in order, [rounds, batches, batch]
    return np.stack(per_seed)


def _config_dict(cfg) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def plot_kde(path: pathlib.Path, title: str, losses: dict[str, np.ndarray], delta: float) -> dict[str, Any]:
    """KDE of L_I per variant; returns each density's mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import gaussian_kde

    fig, ax = plt.subplots(figsize=(5, 3.5))
    hi = max(np.quantile(v, 0.99) for v in losses.values())
    grid = np.linspace(0, hi, 400)
    modes = {}
    for name, v in losses.items():
        sample = v if v.size <= 20000 else np.random.default_rng(0).choice(v, 20000, replace=False)
        density = gaussian_kde(sample)(grid)
        modes[name] = float(grid[np.argmax(density)])
        ax.plot(grid, density, label=f"{name} (mode {modes[name]:.2f})")
    ax.axvline(delta, ls=":", c="k")
    ax.set(xlabel="L_I", ylabel="density", title=title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    files.write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=120), binary=True)
    plt.close(fig)
    return modes


def _meta(exp: str, task: str, budget: Budget, quick: bool) -> dict[str, Any]:
    return common.meta("experiments.adversarial_exploration", exp, task, budget.seeds, quick)


def _write(exp: str, task: str, payload: dict[str, Any], out: pathlib.Path) -> pathlib.Path:
    return common.write_json(out / exp, task, payload)


def _table(task: str, runs: dict[str, Any]) -> None:
    print(f"\n{task}: final success (mean +- 95% CI over seeds)")
    for name, r in sorted(runs.items(), key=lambda kv: -kv[1]["final_mean"]):
        print(f"  {name:>14} {r['final_mean']:.3f} +- {r['final_ci95']:.3f}  at {r['samples'][-1]:,} samples "
              f"({r['seconds']:.0f} s)")


def variants_for(exp: str, cfg: ae.ExplorationConfig, methods: list[str]) -> dict[str, ae.ExplorationConfig]:
    """The named configs an experiment compares."""
    if exp == "fig2":
        return {m: dataclasses.replace(cfg, method=m) for m in methods}
    if exp in ("fig3", "fig4"):
        out = {"ours (w stab)": dataclasses.replace(cfg, method="adversarial"),
               "ours (w/o stab)": dataclasses.replace(cfg, method="adversarial", stabilise=False)}
        if exp == "fig3":
            out["random"] = dataclasses.replace(cfg, method="random")
        return out
    return {f"ours ({d:g})": dataclasses.replace(cfg, method="adversarial", delta=d) for d in DELTAS}


def run_experiment(exp: str, task: str, budget: Budget, quick: bool, methods: list[str],
                   out: pathlib.Path = RESULTS, resume: bool = False, devices: int = 0,
                   runs: pathlib.Path | None = None) -> pathlib.Path:
    """Run one experiment on one task; write its JSON and PNG, print its table."""
    cfg = task_config(budget, task)
    variants = variants_for(exp, cfg, methods)
    t0 = time.perf_counter()

    def partial(runs: dict[str, Any]) -> None:  # finished variants survive a kill
        done = {k: {f: v for f, v in r.items() if f != "batch_losses"} for k, r in runs.items()}
        _write(exp, task, {**_meta(exp, task, budget, quick), "complete": False, "runs": done}, out)

    runs = run_methods(task, variants, budget, quick, runs or out / exp / "runs", keep_losses=exp == "fig3",
                       resume=resume, devices=devices, on_result=partial)
    payload = {**_meta(exp, task, budget, quick), "complete": True, "wall_seconds": time.perf_counter() - t0}
    folder = out / exp
    folder.mkdir(parents=True, exist_ok=True)
    if exp == "fig3":
        first = {}
        for name, r in runs.items():
            per_round = np.asarray(r.pop("batch_losses"))  # (seeds, rounds, batches, batch)
            first[name] = per_round.reshape(per_round.shape[0], -1, per_round.shape[-1])[:, :2000].ravel()
        payload["kde_modes"] = plot_kde(folder / f"{task}.png", f"{task}: L_I, first 2K batches", first, cfg.delta)
        payload["loss_quantiles"] = {k: np.quantile(v, [0.1, 0.5, 0.9]).tolist() for k, v in first.items()}
    else:
        common.plot_curves(folder / f"{task}.png", f"{task} ({exp})", runs)
    payload["runs"] = runs
    path = _write(exp, task, payload, out)
    _table(task, runs)
    print(f"wrote {path} and {path.with_suffix('.png')} ({payload['wall_seconds']:.0f} s)")
    return path


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiment", choices=EXPERIMENTS)
    p.add_argument("--tasks", default=",".join(TASKS), help=f"comma-separated, from {', '.join(TASKS)}")
    p.add_argument("--methods", default=",".join(ae.METHODS), help="fig2 only")
    p.add_argument("--seeds", type=int, default=0, help="0: the budget's (20, quick 3)")
    p.add_argument("--quick", action="store_true", help="CPU-sized budget")
    p.add_argument("--out", default=str(RESULTS), help="results folder (default experiments/results)")
    p.add_argument("--model-sample", choices=("transitions", "episodes"), default=None,
                   help="inverse-model minibatches: uniform transitions (default) or whole episodes")
    p.add_argument("--resume", action="store_true", help="continue killed variants from their checkpoints")
    p.add_argument("--runs", default=None, help="folder of the variants' run folders (default <out>/<exp>/runs)")
    p.add_argument("--devices", type=int, default=0, help="devices the envs are sharded over (0: every device)")
    args = p.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    bad = [t for t in tasks if t not in TASKS]
    if bad:
        p.error(f"unknown task(s) {', '.join(bad)}; valid: {', '.join(TASKS)}")
    methods = [m for m in args.methods.split(",") if m]
    if any(ae.ALIASES.get(m, m) not in ae.METHODS for m in methods):
        p.error(f"unknown method in {args.methods!r}; valid: {', '.join(ae.METHODS)} (ours = adversarial)")
    budget = quick_budget() if args.quick else Budget()
    if args.seeds:
        budget = dataclasses.replace(budget, seeds=args.seeds)
    if args.model_sample:
        model = dataclasses.replace(budget.config.model, sample=args.model_sample)
        budget = dataclasses.replace(budget, config=dataclasses.replace(budget.config, model=model))
    for task in tasks:
        run_experiment(args.experiment, task, budget, args.quick, methods, pathlib.Path(args.out), args.resume,
                       args.devices, pathlib.Path(args.runs) if args.runs else None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
