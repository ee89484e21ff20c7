"""Luck et al. (ICRA 2019), "Improved Exploration through Latent Trajectory Optimization in
Deep Deterministic Policy Gradient", on mjxrl (``--algo ddpg``, ``mjxrl.algos.ddpg`` and
``mjxrl.algos.latent``).

Experiments (one command each; JSON + PNG per experiment under
``experiments/results/latent_ddpg/<exp>/``, per-seed curves, means and 95% confidence
intervals, a printed table):

* ``state``: DDPG from CheetahRun's physical state (the sanity run: Lillicrap et al.'s
  OU sigma 0.2, 1 gradient step per env step, 500K env steps).
* ``fig5``: pixel cheetah (``CheetahRunPixels``, the paper's protocol: 420 agent steps,
  action repeat 2, 3 stacked 64x64 frames embedded by a frozen time-contrastive encoder into
  3 x 20-d latents), OU noise against trajectory optimisation (H = 10, f_Q), with a Q critic
  and with a V critic through the latent dynamics; 1000 gradient steps per episode. Exploit
  (the deterministic actor's evaluation after each episode) and explore (the training
  episodes' returns) curves.
* ``fig6``: the V critic with 3000 gradient steps per episode.
* ``fig7``: planning horizons H in {1, 3, 5, 10, 15, 20} (Q critic, f_Q).
* ``fig8``: the objectives f_Q, f_r+Q and final-Q (Q critic, H = 10).
* ``table1``: PegInsertion from ``ee_cam`` pixels (one frame's 20-d latent), V critic, OU
  against H = 1, 3, 5, 15; 5 of the expert's successful demonstrations in the replay buffer
  at the start; success over the best window of 50 consecutive training episodes. The budget is
  500 x 20 agent steps per seed: at least the paper's 500 episodes, more where episodes end
  early (an insertion, or the hand leaving the workspace).

The encoder is trained once per task (reused by every variant, as the paper: the comparison is
of exploration, not of embeddings) and saved next to the results (``encoder_<task>.msgpack``).
Its data: cheetah, episodes of Ornstein-Uhlenbeck random actions (sigma 0.5) - the paper used
50 episodes of a state-trained DDPG; PegInsertion, the demo preset's 50 noisy expert episodes
(as the paper: 50 demonstrations, some successful).

Each variant is one ``loops.train`` run (seeds vmapped in one jitted program) in its own run
folder under ``<out>/<exp>/runs/<variant>``; ``--resume`` continues killed runs. ``--quick``
shrinks seeds, episodes and gradient steps to CPU minutes per variant; the default is sized
for one GPU (25 seeds for the cheetah figures, 5 for Table I, as the paper).

Usage::

    python -m experiments.latent_ddpg state --quick
    python -m experiments.latent_ddpg fig5                 # on the GPU
    python -m experiments.latent_ddpg table1 --resume      # after a kill
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mjxrl import checkpoint, core, experts, loops
from mjxrl import demos as demos_lib
from mjxrl.algos.ddpg import noise
from mjxrl.algos.latent import models

from experiments import common

EXPERIMENTS = ("state", "fig5", "fig6", "fig7", "fig8", "table1")
HORIZONS = (1, 3, 5, 10, 15, 20)
TABLE_HORIZONS = (1, 3, 5, 15)
RESULTS = pathlib.Path(__file__).parent / "results" / "latent_ddpg"
MODULE = "experiments.latent_ddpg"
TASKS = {"state": "CheetahRun", "table1": "PegInsertion"}  # the rest: CheetahRunPixels


@dataclasses.dataclass(frozen=True)
class Budget:
    """Run size: the GPU default or ``--quick``."""

    seeds: int = 25
    table_seeds: int = 5
    episodes: int = 100  # training episodes per seed (pixel cheetah)
    table_episodes: int = 500  # PegInsertion (the paper's)
    grad_steps: int = 1000  # per cheetah episode (the paper's); fig6 triples it
    table_grad_steps: int = 20  # per PegInsertion iteration (20 agent steps)
    state_steps: int = 500_000  # env steps per seed of the state run
    state_envs: int = 8
    state_updates_per_step: float = 1.0  # gradient steps per env step of the state run
    batch_size: int = 256
    eval_envs: int = 8
    encoder_episodes: int = 50
    encoder_steps: int = 5000
    window: int = 50  # Table I's window of consecutive episodes
    plan_batch: int = 0  # ddpg.plan_batch: one vmap over all envs (the GPU's way); the CPU plans one at a time


def quick_budget() -> Budget:
    """CPU-sized: 3 seeds, short runs, fewer gradient steps."""
    return Budget(seeds=3, table_seeds=3, episodes=8, table_episodes=100, grad_steps=200, table_grad_steps=10,
                  state_steps=100_000, state_envs=8, state_updates_per_step=0.25, batch_size=128, eval_envs=2,
                  encoder_episodes=12, encoder_steps=1500, window=20, plan_batch=1)


# the paper's DDPG on latents: OU sigma 0.5, theta 0.15 (its Sec. IV-A); dynamics on the newest
# 20-d latent of the stack, no observation normalisation (the stack rotates raw latents)
PIXEL_LEARNER: dict[str, Any] = {"obs_key": "latent", "normalize_observations": False, "noise_sigma": 0.5,
                                 "ou_theta": 0.15, "horizon": 10}


def variants_for(exp: str) -> dict[str, dict[str, Any]]:
    """The named DDPG overrides an experiment compares (on top of the budget's)."""
    ou, plan = {"exploration": "ou"}, {"exploration": "trajopt"}
    if exp == "state":
        return {"DDPG (state)": {}}
    if exp == "fig5":
        return {"OU-Q": {**ou, "critic": "q"}, "trajopt-Q": {**plan, "critic": "q"},
                "OU-V": {**ou, "critic": "v"}, "trajopt-V": {**plan, "critic": "v"}}
    if exp == "fig6":
        return {"OU-V": {**ou, "critic": "v"}, "trajopt-V": {**plan, "critic": "v"}}
    if exp == "fig7":
        return {f"H={h}": {**plan, "horizon": h} for h in HORIZONS}
    if exp == "fig8":
        return {name: {**plan, "objective": obj} for name, obj in (("f_Q", "q"), ("f_r+Q", "r+q"),
                                                                   ("final Q", "final_q"))}
    if exp == "table1":
        out = {"OU": {**ou, "critic": "v"}}
        out.update({f"H={h}": {**plan, "critic": "v", "horizon": h} for h in TABLE_HORIZONS})
        return out
    raise ValueError(f"unknown experiment {exp!r}; valid: {', '.join(EXPERIMENTS)}")


def task_of(exp: str) -> str:
    """The env an experiment trains on."""
    return TASKS.get(exp, "CheetahRunPixels")


# -- the frozen encoder ------------------------------------------------------------------------


def newest_frames(stack: jax.Array) -> jax.Array:
    """The newest frame ``[..., H, W, 3]`` of a stack ``[..., H, W, 3k]`` (or the frame itself)."""
    return stack[..., -3:]


def random_frames(env: core.Env, episodes: int, key: jax.Array, sigma: float = 0.5) -> np.ndarray:
    """``[episodes, T + 1, H, W, 3]`` uint8 frames of ``env`` under Ornstein-Uhlenbeck random
    actions (correlated, so the body moves further than under white noise)."""

    def episode(k):
        k_reset, k_noise = jax.random.split(k)

        def step(carry, kk):
            state, x = carry
            x = noise.ou_step(x, kk, 0.15, sigma, 1e-2 * 50)  # dt 0.5: OU draws that move
            nxt = env.step(state, jnp.clip(x, -1.0, 1.0))
            return (nxt, x), newest_frames(nxt.obs["pixels"])

        s0 = env.reset(k_reset)
        x0 = jnp.zeros(env.action_size)
        _, frames = jax.lax.scan(step, (s0, x0), jax.random.split(k_noise, env.episode_length))
        return jnp.concatenate([newest_frames(s0.obs["pixels"])[None], frames])

    return np.asarray(jax.jit(jax.vmap(episode))(jax.random.split(key, episodes)))


def encoder_data(task: str, episodes: int, seed: int = 0) -> np.ndarray:
    """The autoencoder's training frames ``[N, T + 1, H, W, 3]`` for ``task`` (module docstring):
    a task with a scripted expert (PegInsertion) records its demo preset's episodes, the others
    (cheetah) random-action episodes."""
    if task in experts.available():
        env = core.make(task)
        preset = demos_lib.preset(env)
        demos, _ = demos_lib.collect(env, episodes, seed=seed, verbose=False, expert_noise=preset.expert_noise,
                                     keep_failures=preset.keep_failures, batch=episodes)  # all kept: no spare frames
        return np.asarray(demos.obs["pixels"])
    env = core.make(task, protocol="paper")
    return random_frames(env, episodes, jax.random.PRNGKey(seed))


def ensure_encoder(task: str, budget: Budget, folder: pathlib.Path, verbose: bool = True) -> pathlib.Path:
    """``folder/encoder_<task>.msgpack``: trained once (time-contrastive loss, margin 0.5) and reused."""
    path = folder / f"encoder_{task}.msgpack"
    if path.exists():
        models.load_encoder(path)  # a clear error if the file is damaged
        return path
    t0 = time.perf_counter()
    frames = encoder_data(task, budget.encoder_episodes)
    encoder, params, metrics = models.train_autoencoder(jnp.asarray(frames), jax.random.PRNGKey(0),
                                                        steps=budget.encoder_steps)
    folder.mkdir(parents=True, exist_ok=True)
    models.save_encoder(path, encoder, params)
    if verbose:
        last = {k: float(np.asarray(v)[-100:].mean()) for k, v in metrics.items()}
        print(f"{task}: encoder trained on {frames.shape[0]} x {frames.shape[1]} frames, {budget.encoder_steps} steps "
              f"in {time.perf_counter() - t0:.0f} s (last 100 steps: {last}); saved {path}", flush=True)
    return path


# -- runs ------------------------------------------------------------------------------------


def run_config(exp: str, learner: dict[str, Any], budget: Budget, encoder: pathlib.Path | None,
               devices: int = 0) -> loops.ExperimentConfig:
    """The engine config of one variant."""
    task = task_of(exp)
    if exp == "state":
        steps = budget.state_steps
        # chunks of 125 iterations (1,000 env steps per seed at 8 envs), so that progress shows often; evaluations
        # and checkpoints every 40 chunks (every 40,000 env steps per seed)
        train = {"env_id": task, "algo": "ddpg", "num_envs": budget.state_envs, "num_seeds": budget.seeds,
                 "total_steps": steps, "iterations_per_chunk": 125, "eval_every_chunks": 40, "eval_at_start": True,
                 "eval_envs": budget.eval_envs, "checkpoint_every_chunks": 40, "devices": devices}
        ddpg = {"batch_size": budget.batch_size, "warmup_steps": 10_000, "buffer_size": steps, "unroll_length": 1,
                "grad_steps": max(1, round(budget.state_envs * budget.state_updates_per_step))}
        return loops.make_config(train, {**ddpg, **learner})
    if exp == "table1":
        env = {}
        length = core.make(task, pixels=False).episode_length
        episodes, grad_steps, seeds = budget.table_episodes, budget.table_grad_steps, budget.table_seeds
        extra = {"demo_episodes": 5, "warmup_steps": length}
        every = 25  # iterations between evaluations and checkpoints
    else:
        env = {"protocol": "paper"}
        length = core.make(task, pixels=False, protocol="paper").episode_length
        episodes, grad_steps, seeds = budget.episodes, budget.grad_steps * (3 if exp == "fig6" else 1), budget.seeds
        extra = {"warmup_steps": length}  # the first episode's actions are uniform random
        every = 1  # the paper evaluates after each episode
    train = {"env_id": task, "algo": "ddpg", "num_envs": 1, "num_seeds": seeds, "total_steps": episodes * length,
             "encoder": str(encoder), "eval_every_chunks": every, "eval_at_start": True, "eval_envs": budget.eval_envs,
             "checkpoint_every_chunks": every, "iterations_per_chunk": 1, "devices": devices}
    ddpg = {**PIXEL_LEARNER, **extra, "plan_batch": budget.plan_batch, "batch_size": budget.batch_size,
            "unroll_length": length, "grad_steps": grad_steps, "buffer_size": episodes * length + 5 * length}
    if exp == "table1":
        ddpg["dynamics_substate"] = 0  # one frame's latent: the model predicts all of it
    else:
        ddpg["dynamics_substate"] = models.LATENT_SIZE
    return loops.make_config(train, {**ddpg, **learner}, env)


def best_window(run_dir: pathlib.Path, seeds: int, window: int) -> np.ndarray:
    """Per seed, the best success rate over ``window`` consecutive training episodes (Table I),
    from the per-iteration episode counts and mean final successes in ``metrics.csv``."""
    _, counts = common.curves(run_dir, seeds, "episodes")
    _, success = common.curves(run_dir, seeds, "final_success")
    out = np.zeros(seeds)
    for s in range(seeds):
        n = np.nan_to_num(counts[s])
        wins = np.nan_to_num(success[s]) * n
        best = 0.0
        for i in range(len(n)):  # windows start at iteration i and end once they hold `window` episodes
            j = np.searchsorted(np.cumsum(n[i:]), window)
            if j >= len(n) - i:
                break
            best = max(best, wins[i:i + j + 1].sum() / n[i:i + j + 1].sum())
        out[s] = best
    return out


def summarise(exp: str, run_dir: pathlib.Path, seeds: int, window: int) -> dict[str, Any]:
    """Exploit (evaluation) and explore (training-episode) return curves, with means and 95% CIs;
    Table I's best-window success."""
    out: dict[str, Any] = {}
    for column, name in (("eval_return", "exploit"), ("episode_return", "explore")):
        steps, values = common.curves(run_dir, seeds, column)
        ci = common.ci95(values)
        out[name] = {"samples": steps, "per_seed": values.tolist(), "mean": np.nanmean(values, 0).tolist(),
                     "ci95": ci.tolist(), "final_mean": float(np.nanmean(values[:, -1])), "final_ci95": float(ci[-1])}
    if exp == "table1":
        best = best_window(run_dir, seeds, window)
        out["best_window_success"] = {"per_seed": best.tolist(), "mean": float(best.mean()),
                                      "std": float(best.std(ddof=1)) if seeds > 1 else 0.0, "window": window}
    return out


def run_variants(exp: str, budget: Budget, out: pathlib.Path, runs: pathlib.Path, quick: bool = False,
                 resume: bool = False, devices: int = 0, only: list[str] | None = None) -> dict[str, Any]:
    """Train every variant of ``exp`` (one engine run each); the JSON is rewritten after each."""
    variants = common.select_variants(variants_for(exp), only, exp)
    task = task_of(exp)
    encoder = None if exp == "state" else ensure_encoder(task, budget, out)
    seeds = budget.table_seeds if exp == "table1" else budget.seeds
    header = {**common.meta(MODULE, exp, task, seeds, quick), "budget": dataclasses.asdict(budget),
              "encoder": str(encoder) if encoder else None}
    results: dict[str, Any] = {}
    for name, learner in variants.items():
        config = run_config(exp, learner, budget, encoder, devices)
        run_dir = runs / common.slug(name)
        again = resume and checkpoint.latest_step(run_dir / "checkpoints") is not None
        print(f"{exp} {name}: {'resuming' if again else 'training'} in {run_dir}", flush=True)
        t0 = time.perf_counter()
        loops.train(config, out_dir=run_dir, resume=again, overwrite=not again)
        results[name] = {**summarise(exp, run_dir, seeds, budget.window), "seconds": time.perf_counter() - t0,
                         "run_dir": str(run_dir), "overrides": learner}
        common.write_json(out / exp, task, {**header, "complete": False, "runs": results})
    path = common.write_json(out / exp, task, {**header, "complete": True, "runs": results})
    _plot(path.with_suffix(".png"), f"{task} ({exp})", results)
    _table(exp, task, results)
    print(f"wrote {path} and {path.with_suffix('.png')}")
    return results


def _plot(path: pathlib.Path, title: str, results: dict[str, Any]) -> None:
    """Exploit and explore curves side by side (one PNG)."""
    common.plot_panels(path, [(f"{title}: {kind}", {name: r[kind] for name, r in results.items()})
                              for kind in ("exploit", "explore")], "env steps per seed", "episode return")


def _table(exp: str, task: str, runs: dict[str, Any]) -> None:
    print(f"\n{task} ({exp}): final exploit / explore return (mean +- 95% CI over seeds)")
    for name, r in runs.items():
        line = (f"  {name:>14} exploit {r['exploit']['final_mean']:8.2f} +- {r['exploit']['final_ci95']:6.2f}"
                f"  explore {r['explore']['final_mean']:8.2f} +- {r['explore']['final_ci95']:6.2f}")
        if "best_window_success" in r:
            b = r["best_window_success"]
            line += f"  best {b['window']}-episode success {100 * b['mean']:.1f}% +- {100 * b['std']:.1f}"
        print(f"{line}  ({r['seconds']:.0f} s)")


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiment", choices=EXPERIMENTS)
    p.add_argument("--seeds", type=int, default=0, help="0: the budget's")
    p.add_argument("--episodes", type=int, default=0, help="training episodes per seed (0: the budget's)")
    p.add_argument("--state-steps", type=int, default=0, help="env steps per seed of the state run (0: the budget's)")
    common.add_run_arguments(p, RESULTS)
    args = p.parse_args(argv)
    budget = quick_budget() if args.quick else Budget()
    changes: dict[str, Any] = {}
    if args.seeds:
        changes.update(seeds=args.seeds, table_seeds=args.seeds)
    if args.episodes:
        changes.update(episodes=args.episodes, table_episodes=args.episodes)
    if args.state_steps:
        changes["state_steps"] = args.state_steps
    budget = dataclasses.replace(budget, **changes)
    out = pathlib.Path(args.out)
    only = [v for v in args.variants.split(",") if v]
    run_variants(args.experiment, budget, out, pathlib.Path(args.runs) if args.runs else out / args.experiment / "runs",
                 args.quick, args.resume, args.devices, only)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
