"""Zhu et al. (RSS 2018), "Reinforcement and Imitation Learning for Diverse Visuomotor
Skills", on mjxrl's Jaco tasks (``--algo gail``, ``mjxrl.algos.gail``).

Experiments (one command each; JSON per task under ``experiments/results/rl_imitation/<exp>/`` with
per-seed curves of evaluation return and success, final means and 95% confidence
intervals, a PNG of the returns, and a printed table):

* ``fig4``: the full model (lambda 0.5, demonstration curriculum) against RL (lambda 0),
  GAIL (lambda 1) and RL without the curriculum, on lift, stack and clear.
* ``fig5a``: ablations on stack, one change each to the full model: RL only, GAIL only,
  no curriculum, value on proprioception instead of the physical state and no auxiliary
  head (pixels only),
  no discriminator mask (D on the full physical state), actions in D's input, no LSTM
  (state observations only: the pixel policy is recurrent), and no domain randomisation
  (when the budget randomises).
* ``fig5b``: lambda in {0, 0.3, 0.5, 0.7, 1} on stack.

Each variant is one ``loops.train`` run of ``--algo gail`` (seeds vmapped in one jitted
program) in its own run folder under ``<out>/<exp>/runs/<task>/<variant>`` (config,
metrics.csv, TensorBoard, a checkpoint after every evaluation): ``--resume`` continues killed
runs from their last checkpoint. ``--obs pixels`` (the paper's: the policy sees 64x64 pixels
and proprioception through the CNN + LSTM, the value the physical state) or ``--obs state``
(policy and value on the physical state: the same learners where pixels are too slow).
``--quick`` (3 seeds, 32 envs, 60K steps per seed, state observations unless ``--obs`` says
otherwise) runs on a CPU in minutes per variant; the default is sized for one GPU (5 seeds,
the paper's domain randomisation).

Deviation from the paper: it trains with 256 CPU workers for millions of iterations
(it gives no total); the default budget here is a fixed number of env steps per seed.

Usage::

    python -m experiments.rl_imitation fig4 --tasks JacoLift --quick
    python -m experiments.rl_imitation fig4                       # pixels, on the GPU
    python -m experiments.rl_imitation fig5b --resume              # after a kill
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import time
from typing import Any

from mjxrl import checkpoint, loops

from experiments import common

TASKS = ("JacoLift", "JacoStack", "JacoClear")
EXPERIMENTS = ("fig4", "fig5a", "fig5b")
LAMBDAS = (0.0, 0.3, 0.5, 0.7, 1.0)
OBS = ("pixels", "state")
RESULTS = pathlib.Path(__file__).parent / "results" / "rl_imitation"
MODULE = "experiments.rl_imitation"


# Not the paper's discriminator training (no penalty, 5 steps at 1e-4, r = -log(1 - D)): pure GAIL
# learnt FetchReach on the CPU only with a gradient penalty of 10 on D's normalised input and a
# near-optimal D each iteration (50 steps at 1e-3); the logit reward was the steadier form
# (experiments/results/cpu-2core/gail_attempts/FetchReach.json). Both budgets use these.
STRONG_DISCRIMINATOR = {"discriminator.gradient_penalty": 10.0, "discriminator.learning_rate": 1e-3,
                        "discriminator.updates_per_batch": 50, "discriminator.reward_form": "logit"}


@dataclasses.dataclass(frozen=True)
class Budget:
    """Run size: the GPU default or ``--quick``."""

    seeds: int = 5
    num_envs: int = 256
    total_steps: int = 20_000_000  # env steps per seed
    eval_every: int = 1_000_000
    obs: str = "pixels"
    randomise: bool = True  # the paper's domain randomisation (JacoConfig.randomise)
    # GAILConfig overrides for every variant: the paper's PPO, with an adaptive KL penalty
    # (objective "kl"), learning rates 1e-4 (policy) and 1e-3 (value), and K = 50: the LSTM's
    # truncated backpropagation is one 50-step unroll, and gae_lambda 1 makes each advantage a
    # K-step return bootstrapped from the value at the unroll's end
    learner: dict[str, Any] = dataclasses.field(default_factory=lambda: {
        "ppo.objective": "kl", "ppo.learning_rate": 1e-4, "ppo.value_learning_rate": 1e-3,
        "ppo.unroll_length": 50, "ppo.gae_lambda": 1.0, **STRONG_DISCRIMINATOR})


def quick_budget() -> Budget:
    """CPU-sized: 3 seeds x 32 envs, 60K steps per seed, state observations, no randomisation."""
    learner = {"ppo.batch_size": 32, "ppo.num_minibatches": 4, "ppo.unroll_length": 25, "num_demos": 30,
               **STRONG_DISCRIMINATOR}
    return Budget(seeds=3, num_envs=32, total_steps=60_000, eval_every=20_000, obs="state", randomise=False,
                  learner=learner)


def observation_overrides(obs: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(learner, env) overrides for an observation mode: ``pixels`` (the paper's visuomotor
    policy with the auxiliary head on ``aux_target``, value on ``state``) or ``state``
    (policy and value on ``state``)."""
    if obs == "pixels":
        return ({"ppo.policy_pixels_key": "pixels", "ppo.policy_obs_key": "proprio", "ppo.recurrent": True,
                 "ppo.value_obs_key": "state", "ppo.aux_obs_key": "aux_target"}, {"pixels": True})
    if obs == "state":
        return {"ppo.policy_obs_key": "state", "ppo.value_obs_key": "state"}, {"pixels": False}
    raise ValueError(f"unknown observation mode {obs!r}; valid: {', '.join(OBS)}")


FULL: dict[str, Any] = {"lam": 0.5, "curriculum_eps": 0.5}


def variants_for(exp: str, budget: Budget) -> dict[str, tuple[dict[str, Any], dict[str, Any]]]:
    """The named (learner overrides, env overrides) an experiment compares, on top of the
    budget's (a later key wins)."""
    if exp == "fig4":
        return {"ours": (FULL, {}), "RL": ({**FULL, "lam": 0.0}, {}), "GAIL": ({**FULL, "lam": 1.0}, {}),
                "RL w/o curriculum": ({**FULL, "lam": 0.0, "curriculum_eps": 1.0}, {})}
    if exp == "fig5b":
        return {f"lambda={lam:g}": ({**FULL, "lam": lam}, {}) for lam in LAMBDAS}
    if exp != "fig5a":
        raise ValueError(f"unknown experiment {exp!r}; valid: {', '.join(EXPERIMENTS)}")
    out = {"full": (FULL, {}), "RL only": ({**FULL, "lam": 0.0}, {}), "GAIL only": ({**FULL, "lam": 1.0}, {}),
           "no curriculum": ({**FULL, "curriculum_eps": 1.0}, {}),
           "no discriminator mask": ({**FULL, "discriminator.obs_keys": ("state",)}, {}),
           "D with actions": ({**FULL, "discriminator.use_action": True}, {})}
    if budget.obs == "pixels":
        out["value on proprio"] = ({**FULL, "ppo.value_obs_key": "proprio"}, {})
        out["no auxiliary head"] = ({**FULL, "ppo.aux_obs_key": ""}, {})
    else:
        out["LSTM policy"] = ({**FULL, "ppo.recurrent": True}, {})
    if budget.randomise:
        out["no randomisation"] = (FULL, {"randomise": False})
    return out


def run_config(task: str, learner: dict[str, Any], env: dict[str, Any], budget: Budget,
               devices: int = 0) -> loops.ExperimentConfig:
    """The engine config of one variant: an evaluation (and a checkpoint) every ``eval_every``
    env steps per seed, and one before training."""
    obs_learner, obs_env = observation_overrides(budget.obs)
    train = {"env_id": task, "algo": "gail", "num_envs": budget.num_envs, "num_seeds": budget.seeds,
             "total_steps": budget.total_steps, "devices": devices, "eval_every_chunks": 1, "eval_at_start": True}
    chunk = _steps_per_iteration({**obs_learner, **budget.learner, **learner})
    train["iterations_per_chunk"] = max(1, round(budget.eval_every / chunk))
    env = {"randomise": budget.randomise, **obs_env, **env}
    return loops.make_config(train, {**obs_learner, **budget.learner, **learner}, env)


def _steps_per_iteration(learner: dict[str, Any]) -> int:
    """Env steps per seed of one PPO iteration (``unroll_length x batch_size x num_minibatches``)."""
    from mjxrl.algos.ppo import PPOConfig

    defaults = PPOConfig()
    unroll = int(learner.get("ppo.unroll_length", defaults.unroll_length))
    sequences = int(learner.get("ppo.batch_size", defaults.batch_size)) * int(
        learner.get("ppo.num_minibatches", defaults.num_minibatches))
    return unroll * sequences


def summarise(run_dir: pathlib.Path, seeds: int) -> dict[str, Any]:
    """Per-seed eval return and success curves of a finished variant, with means and 95% CIs."""
    out: dict[str, Any] = {}
    for column, name in (("eval_return", "return"), ("eval_success", "success")):
        steps, values = common.curves(run_dir, seeds, column)
        ci = common.ci95(values)
        out[name] = {"per_seed": values.tolist(), "mean": values.mean(0).tolist(), "ci95": ci.tolist(),
                     "final_mean": float(values[:, -1].mean()), "final_ci95": float(ci[-1])}
        out["samples"] = steps
    return out


def run_variants(exp: str, task: str, budget: Budget, out: pathlib.Path, runs: pathlib.Path,
                 quick: bool = False, resume: bool = False, devices: int = 0,
                 only: list[str] | None = None) -> dict[str, Any]:
    """Train every variant of ``exp`` on ``task`` (one engine run each); the JSON is rewritten
    after each, so a killed experiment keeps the finished variants."""
    variants = common.select_variants(variants_for(exp, budget), only, exp)
    results: dict[str, Any] = {}
    header = {**common.meta(MODULE, exp, task, budget.seeds, quick),
              "obs": budget.obs, "budget": dataclasses.asdict(budget)}
    for name, (learner, env) in variants.items():
        config = run_config(task, learner, env, budget, devices)
        run_dir = runs / task / common.slug(name)
        again = resume and checkpoint.latest_step(run_dir / "checkpoints") is not None
        print(f"{task} {name}: {'resuming' if again else 'training'} in {run_dir}", flush=True)
        t0 = time.perf_counter()
        loops.train(config, out_dir=run_dir, resume=again, overwrite=not again)
        results[name] = {**summarise(run_dir, budget.seeds), "seconds": time.perf_counter() - t0,
                         "run_dir": str(run_dir), "overrides": {"learner": learner, "env": env}}
        common.write_json(out / exp, task, {**header, "complete": False, "runs": results})
    path = common.write_json(out / exp, task, {**header, "complete": True, "runs": results})
    curves = {k: {"samples": r["samples"], **r["return"]} for k, r in results.items()}
    common.plot_curves(path.with_suffix(".png"), f"{task} ({exp}, {budget.obs})", curves,
                       xlabel="env steps per seed", ylabel="mean episode return", ylim=None)
    _table(task, results)
    print(f"wrote {path} and {path.with_suffix('.png')}")
    return results


def _table(task: str, runs: dict[str, Any]) -> None:
    print(f"\n{task}: final evaluation (mean +- 95% CI over seeds)")
    for name, r in sorted(runs.items(), key=lambda kv: -kv[1]["return"]["final_mean"]):
        print(f"  {name:>22} return {r['return']['final_mean']:8.2f} +- {r['return']['final_ci95']:.2f}"
              f"  success {r['success']['final_mean']:.2f}  at {r['samples'][-1]:,} steps ({r['seconds']:.0f} s)")


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiment", choices=EXPERIMENTS)
    p.add_argument("--tasks", default=None, help=f"comma-separated, from {', '.join(TASKS)} "
                                                 "(default: all for fig4, JacoStack for fig5a/fig5b)")
    p.add_argument("--obs", choices=OBS, default=None, help="policy observations (default: pixels; quick: state)")
    p.add_argument("--seeds", type=int, default=0, help="0: the budget's (5, quick 3)")
    p.add_argument("--total-steps", type=int, default=0, help="env steps per seed (0: the budget's)")
    p.add_argument("--num-envs", type=int, default=0, help="envs per seed (0: the budget's)")
    common.add_run_arguments(p, RESULTS)
    args = p.parse_args(argv)
    tasks = [t for t in (args.tasks or ("JacoStack" if args.experiment != "fig4" else ",".join(TASKS))).split(",") if t]
    bad = [t for t in tasks if t not in TASKS]
    if bad:
        p.error(f"unknown task(s) {', '.join(bad)}; valid: {', '.join(TASKS)}")
    budget = quick_budget() if args.quick else Budget()
    changes = {k: v for k, v in (("seeds", args.seeds), ("total_steps", args.total_steps),
                                 ("num_envs", args.num_envs), ("obs", args.obs)) if v}
    budget = dataclasses.replace(budget, **changes)
    if budget.eval_every > budget.total_steps:
        budget = dataclasses.replace(budget, eval_every=budget.total_steps)
    out = pathlib.Path(args.out)
    only = [v for v in args.variants.split(",") if v]
    for task in tasks:
        run_variants(args.experiment, task, budget, out,
                     pathlib.Path(args.runs) if args.runs else out / args.experiment / "runs",
                     args.quick, args.resume, args.devices, only)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
