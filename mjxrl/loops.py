"""The training loop engine: jitted chunks of (collect -> update), a Python outer loop.

The engine runs any :class:`~mjxrl.program.Program` (a learner, an experience source,
an evaluation) that the registry (:mod:`mjxrl.registry`) builds for ``train.algo``. A
chunk is ``lax.scan`` over K iterations; each iteration collects one batch from the
source and runs one learner update. Several seeds run in one program by ``vmap`` over
a leading seed axis of the whole :class:`TrainState`. Between chunks the outer loop
logs (progress line, ``metrics.csv``, TensorBoard), checkpoints the whole state and
evaluates. Several devices: see :mod:`mjxrl.sharding`; one device is the same path with
a one-device mesh.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import pathlib
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjxrl import checkpoint, core, program as program_lib, progress as progress_lib, registry, run_config, run_folder
from mjxrl import sharding, wrappers
from mjxrl.algos.latent import models as latent_models
from mjxrl.run_config import ExperimentConfig, TrainConfig, make_config, parse_set  # noqa: F401 - the engine's API

SEED_AXIS = sharding.SEED_AXIS


@struct.dataclass
class TrainState:
    """The whole training state: learner, experience source (envs, policy carry), RNG and counters."""

    learner: Any
    source: Any
    key: jax.Array
    iteration: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class Setup:
    """Static pieces derived from a config: env, program, batch geometry, mesh."""

    config: ExperimentConfig
    env: core.Env
    program: program_lib.Program
    iterations_per_chunk: int
    steps_per_iteration: int
    total_iterations: int
    mesh: jax.sharding.Mesh


def build(config: ExperimentConfig) -> Setup:
    """Make the env and the program and work out the schedule (errors name the fix)."""
    tc = config.train
    env = core.make(tc.env_id, **config.env)
    if tc.action_repeat > 1:
        env = wrappers.ActionRepeat(env, tc.action_repeat)
    if tc.encoder:  # once per agent step, outside the repeat
        env = wrappers.Embed(env, latent_models.stack_embedder(tc.encoder))
    if tc.sim_to_real.enabled:  # outermost: rates count and actions drop per agent step
        env = wrappers.SimToReal(env, tc.sim_to_real)
    # Native physics is one host callback over the whole batch, which XLA runs on the
    # first device (gathering the batch there), so "every device" means one for it; an
    # explicit count still works (the policy and the update are sharded; tests use it).
    devices = 1 if tc.devices == 0 and env.physics.impl == "native" else tc.devices
    mesh = sharding.make_mesh(devices, tc.num_envs)
    program = registry.get(tc.algo).program(config.learner, env, tc, functools.partial(sharding.constraint, mesh))
    config = dataclasses.replace(config, learner=program.config)
    per_iter = program.source.steps_per_collect
    if tc.total_steps < per_iter:
        raise ValueError(f"train.total_steps {tc.total_steps:,} is less than one iteration ({per_iter:,} env steps "
                         f"per seed with these settings); pass --total-steps {per_iter:,} or more, or collect less "
                         "per iteration (fewer envs or a shorter unroll)")
    total_iters = math.ceil(tc.total_steps / per_iter)
    k = min(tc.iterations_per_chunk or program.iterations_per_chunk, total_iters)
    return Setup(config, env, program, k, per_iter, total_iters, mesh)


def init_state(setup: Setup, seed: int | jax.Array) -> TrainState:
    """Fresh training state for one seed (``seed`` may be traced, for vmapping)."""
    key = jax.random.PRNGKey(seed)
    k_learn, k_source, key = jax.random.split(key, 3)
    source = setup.program.source.init(k_source)
    learner = setup.program.learner.init(k_learn)
    return TrainState(learner, source, key, jnp.zeros((), jnp.int32))


def collect(setup: Setup, ts: TrainState, axis_names: tuple[str, ...] = ()):
    """One iteration's batch from the program's source: ``(batch, state after collecting, summary)``."""
    batch, source, key, summary = setup.program.source.collect(ts.source, ts.learner, ts.key, axis_names)
    return batch, ts.replace(source=source, key=key), summary


def _combine(chunk_metrics: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Aggregate per-iteration metrics over a chunk (episode means weighted by count)."""
    eps = chunk_metrics.get("episodes")
    total = eps.sum() if eps is not None else None
    out = {}
    for k, v in chunk_metrics.items():
        if v.ndim > 1:  # a per-iteration array (e.g. every sampled loss): kept whole, [K, ...]
            out[k] = v
        elif k in ("episodes", "nan_resets"):
            out[k] = v.sum()
        elif eps is not None and (k.startswith("episode_") or k.startswith("final_")):
            out[k] = jnp.where(total > 0, jnp.nansum(v * eps) / jnp.maximum(total, 1), jnp.nan)
        else:
            out[k] = v.mean()
    return out


def make_chunk_fn(setup: Setup, axis_names: tuple[str, ...] = ()) -> Callable[[TrainState], tuple[TrainState, dict]]:
    """A pure function running ``iterations_per_chunk`` (collect -> update) iterations."""
    # On several devices, keep the update's batch split like the rollout's: by sequence
    # (one exchange per iteration, as its order is unroll-major). Inside the seed vmap the
    # constraint applies per seed (vmap adds the unsplit seed axis).
    sequences = setup.program.source.batch_sequences
    split_batch = sharding.constraint(setup.mesh, 0, sequences) if sequences else None
    learner = setup.program.learner

    def iteration(ts: TrainState, _):
        batch, ts, summary = collect(setup, ts, axis_names)
        if split_batch is not None:
            batch = split_batch(batch)
        key, k_update = jax.random.split(ts.key)
        state, metrics = learner.update(ts.learner, batch, k_update)
        if summary is not None:
            metrics.update(summary.means())
        return ts.replace(learner=state, key=key, iteration=ts.iteration + 1), metrics

    def chunk(ts: TrainState):
        ts, metrics = jax.lax.scan(iteration, ts, None, length=setup.iterations_per_chunk)
        return ts, _combine(metrics)

    return chunk


def state_shardings(setup: Setup, like: TrainState) -> TrainState:
    """Where each leaf of a training state lives on ``setup.mesh`` (a pytree like ``like``).

    The source's state is per env (the source declares its env count) and split over the
    mesh; the learner, keys and counters are replicated. ``like`` may hold
    ``jax.ShapeDtypeStruct``s.
    """
    tc = setup.config.train
    env_axis = 0 if tc.num_seeds == 1 else 1
    rep = sharding.replicated(setup.mesh)
    num_envs = setup.program.source.num_envs
    source = (sharding.per_env(setup.mesh, like.source, env_axis, num_envs) if num_envs
              else jax.tree.map(lambda _: rep, like.source))
    return TrainState(learner=jax.tree.map(lambda _: rep, like.learner), source=source, key=rep, iteration=rep)


def compile_chunk(setup: Setup, num_seeds: int, like: TrainState | None = None):
    """The jitted chunk over ``setup.mesh``, vmapped over seeds when ``num_seeds > 1`` (state donated).

    The state keeps the layout of :func:`state_shardings` from call to call; metrics
    come back replicated. ``like``: a state of the right shapes (saves tracing a reset).
    """
    fn = make_chunk_fn(setup) if num_seeds == 1 else jax.vmap(make_chunk_fn(setup, (SEED_AXIS,)), axis_name=SEED_AXIS)
    shardings = state_shardings(setup, like if like is not None else jax.eval_shape(_init_fn(setup)))
    rep = sharding.replicated(setup.mesh)
    return jax.jit(fn, in_shardings=(shardings,), out_shardings=(shardings, rep), donate_argnums=0)


def _init_fn(setup: Setup) -> Callable[[], TrainState]:
    tc = setup.config.train
    if tc.num_seeds == 1:
        return lambda: init_state(setup, tc.seed)
    return lambda: jax.vmap(lambda s: init_state(setup, s))(jnp.arange(tc.seed, tc.seed + tc.num_seeds))


def init_states(setup: Setup) -> TrainState:
    """Initial state for every seed (leading seed axis when ``num_seeds > 1``), laid out on the mesh."""
    fn = _init_fn(setup)
    return jax.jit(fn, out_shardings=state_shardings(setup, jax.eval_shape(fn)))()


def place(setup: Setup, state: TrainState) -> TrainState:
    """A copy of ``state`` (e.g. host arrays from a checkpoint) in the layout of :func:`state_shardings`.

    Always a copy, so that the chunk's buffer donation never invalidates ``state``.
    """
    return jax.device_put(state, state_shardings(setup, state), may_alias=False)


def evaluate(setup: Setup, learner_state: Any, key: jax.Array) -> dict[str, jax.Array]:
    """The program's evaluation of one seed's learner state: ``{name: per-episode values}``."""
    if setup.program.evaluate is None:
        raise ValueError(f"--algo {setup.config.train.algo} has no evaluation")
    return setup.program.evaluate(learner_state, key)


# --- outer loop -------------------------------------------------------------------


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns: final state and per-chunk, per-seed metrics."""

    state: TrainState
    metrics: list[dict[str, Any]]
    out_dir: pathlib.Path | None
    setup: Setup


def _per_seed(metrics: dict[str, Any], num_seeds: int) -> list[dict[str, float]]:
    host = jax.device_get(metrics)
    value = lambda v: float(v) if np.ndim(v) == 0 else np.asarray(v)  # noqa: E731
    if num_seeds == 1:
        return [{k: value(v) for k, v in host.items()}]
    return [{k: value(v[i]) for k, v in host.items()} for i in range(num_seeds)]


def _fmt_time(s: float) -> str:
    s = int(max(0, s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def train(
    config: ExperimentConfig | None = None,
    out_dir: str | pathlib.Path | None = None,
    resume: bool = False,
    verbose: bool = True,
    stop_after_chunks: int | None = None,
    overwrite: bool = False,
) -> TrainResult:
    """Train until ``config.train.total_steps`` env steps, logging and checkpointing into ``out_dir``.

    With ``resume=True`` the latest checkpoint in ``out_dir/checkpoints`` is restored and
    training continues; the result equals never having stopped. A folder that already
    holds a run is refused without ``resume``, unless ``overwrite`` moves it aside (to
    ``<out_dir>.old-<time>``). ``stop_after_chunks`` ends early (tests, interactive use); a
    later ``resume`` continues.

    The folder is locked while training (:func:`mjxrl.run_folder.lock`: a second process is
    refused). SIGINT or SIGTERM stops after the chunk in flight and its checkpoint, raising
    :class:`mjxrl.run_folder.Interrupted`. Every file is written atomically; a full disk is
    a :class:`mjxrl.files.WriteError` or :class:`mjxrl.checkpoint.CheckpointError` that leaves
    the previous checkpoint and ``metrics.csv`` intact.
    """
    config = config or make_config()
    setup = build(config)
    if out_dir is None:
        if resume:
            raise ValueError("resume needs out_dir (the run folder)")
        return _train(setup, None, False, verbose, stop_after_chunks)
    out = pathlib.Path(out_dir)
    if resume and not (out / "checkpoints").is_dir():
        raise checkpoint.CheckpointError(f"no checkpoint found in {out / 'checkpoints'}; pass the folder of a run "
                                         "that has checkpointed, or train without resume")
    with run_folder.lock(out):
        if not resume:
            run_folder.claim(out, overwrite)
        return _train(setup, out, resume, verbose, stop_after_chunks)


def _train(setup: Setup, out: pathlib.Path | None, resume: bool, verbose: bool,
           stop_after_chunks: int | None) -> TrainResult:
    from mjxrl import logging as logs

    tc = setup.config.train
    t_start = time.time()
    state = init_states(setup)
    start_iter = 0
    logger = None
    if out is not None:
        if resume:
            state, start_iter = _restore_for_resume(setup, out, state, verbose)
            if start_iter >= setup.total_iterations:
                done = start_iter * setup.steps_per_iteration
                print(f"mjxrl: the run in {out} is already complete ({done:,} env steps, total_steps "
                      f"{tc.total_steps:,}); pass a larger --total-steps to train further", file=sys.stderr, flush=True)
                return TrainResult(state, [], out, setup)
        checkpoint.write_json(out / "config.json", setup.config.to_json())  # once the run is known to start
        logger = logs.RunLogger(out, keep_until_iteration=start_iter if resume else 0)

    chunk = compile_chunk(setup, tc.num_seeds, like=state)
    history: list[dict[str, Any]] = []
    k = setup.iterations_per_chunk
    iteration = start_iter
    chunks_done = 0
    videos = tc.video_every_chunks if out is not None else 0  # clips need a run folder
    t_loop = None
    if verbose:
        planned = setup.total_iterations * setup.steps_per_iteration
        if planned != tc.total_steps:
            print(f"mjxrl: total_steps {tc.total_steps:,} rounded up to whole iterations: "
                  f"{planned:,} env steps per seed",
                  file=sys.stderr, flush=True)
        print(
            f"mjxrl: {tc.env_id} | {tc.num_seeds} seed(s) x {tc.num_envs} envs | {setup.steps_per_iteration:,} "
            f"steps/iteration, {k} iterations/chunk | {setup.mesh.size} {jax.devices()[0].platform} device(s) | "
            f"impl {setup.env.physics.impl}",
            file=sys.stderr,
            flush=True,
        )
    progress = progress_lib.Progress(setup.total_iterations * setup.steps_per_iteration, tc.env_id, "steps",
                                     enabled=verbose)
    if progress.is_bar:  # the first chunk compiles before it runs
        progress.update(iteration * setup.steps_per_iteration, "", "compiling")
    if tc.eval_at_start and iteration == 0 and setup.program.evaluate is not None:
        rows = [{"seed": tc.seed + s, "iteration": 0, "env_steps": 0, "wall_s": time.time() - t_start}
                for s in range(tc.num_seeds)]
        _attach_eval(setup, state, rows)
        history.extend(rows)
        if logger is not None:
            logger.log(rows)
        if verbose:
            _progress(progress, rows, 0, setup, float("nan"), None, 0)
    with run_folder.deferred_interrupts() as interrupted:
        while iteration < setup.total_iterations:
            t0 = time.time()
            state, metrics = chunk(state)
            rows = _per_seed(metrics, tc.num_seeds)  # one host sync per chunk
            dt = time.time() - t0
            iteration += k
            chunks_done += 1
            env_steps = iteration * setup.steps_per_iteration
            sps = k * setup.steps_per_iteration * tc.num_seeds / dt
            if t_loop is None:
                t_loop = time.time()
                steady_from = iteration
            for s, row in enumerate(rows):
                row.update(seed=tc.seed + s, iteration=iteration, env_steps=env_steps, wall_s=time.time() - t_start,
                           steps_per_s=sps)
            if tc.eval_every_chunks and chunks_done % tc.eval_every_chunks == 0 and setup.program.evaluate is not None:
                _attach_eval(setup, state, rows)
            history.extend(rows)
            meta = {"iteration": iteration, "env_steps": env_steps}
            stop = interrupted()
            due = chunks_done % tc.checkpoint_every_chunks == 0 or iteration >= setup.total_iterations
            if logger is not None:
                logger.log(rows)
                if due or stop:
                    checkpoint.save(out / "checkpoints", iteration, state, meta)
                if videos and chunks_done % videos == 0 and not stop:
                    from mjxrl import video

                    if not video.log_training_video(setup, state, out, iteration, env_steps, logger):
                        videos = 0  # it warned once; later clips would most likely fail the same way
            if verbose:
                _progress(progress, rows, iteration, setup, sps, t_loop, steady_from)
            if stop:
                progress.close()
                if logger is not None:
                    logger.close()
                raise run_folder.Interrupted(stop, f"interrupted after iteration {iteration}")
            if stop_after_chunks is not None and chunks_done >= stop_after_chunks:
                break
    progress.close()
    if tc.eval_at_end and history and setup.program.evaluate is not None and not _has_eval(history[-1]):
        last = history[-tc.num_seeds :]
        _attach_eval(setup, state, last)
        if verbose:
            for r in last:
                scores = ", ".join(f"{k[5:]} {r[k]:.3f} +- {r[k + '_std']:.3f}" for k in _eval_keys(r))
                print(f"eval seed {int(r['seed'])}: {scores}", file=sys.stderr, flush=True)
        if logger is not None:
            logger.rewrite_last(last)
    if logger is not None:
        logger.close()
        logs.plot_curve(out / "metrics.csv", out / "curve.png", title=tc.env_id)
    return TrainResult(state, history, out, setup)


def _eval_keys(row: dict[str, Any]) -> list[str]:
    return [k for k in row if k.startswith("eval_") and not k.endswith("_std")]


def _has_eval(row: dict[str, Any]) -> bool:
    return bool(_eval_keys(row))


@functools.lru_cache(maxsize=8)
def _eval_fn(setup: Setup):
    # one compiled evaluation per setup (Setup hashes by identity); seeds vmapped, one key for all
    fn = functools.partial(evaluate, setup)
    if setup.config.train.num_seeds > 1:
        fn = jax.vmap(fn, in_axes=(0, None))
    return jax.jit(fn)


def _attach_eval(setup: Setup, state: TrainState, rows: list[dict[str, Any]]) -> None:
    """Evaluate every seed's learner and add ``eval_<name>`` (mean) and ``eval_<name>_std`` to its row."""
    tc = setup.config.train
    out = jax.device_get(_eval_fn(setup)(state.learner, jax.random.PRNGKey(10_000 + rows[0]["iteration"])))
    for s, row in enumerate(rows):
        for name, values in out.items():
            v = np.asarray(values if tc.num_seeds == 1 else values[s])
            row[f"eval_{name}"] = float(v.mean())
            row[f"eval_{name}_std"] = float(v.std())


def _progress(progress: progress_lib.Progress, rows, iteration, setup: Setup, sps, t_loop, steady_from) -> None:
    """One chunk's progress: the bar's status (return, evaluation, NaN resets), or the whole line."""
    total = setup.total_iterations
    rets = [r["episode_return"] for r in rows if not math.isnan(r.get("episode_return", math.nan))]
    ret = f"{np.mean(rets):8.2f}" if rets else "       -"
    done_iters = iteration - steady_from
    if t_loop is not None and done_iters > 0:
        per_iter = (time.time() - t_loop) / done_iters
        eta = _fmt_time(per_iter * (total - iteration))
    else:
        eta = "?"
    evals = "".join(f" | {k} {np.mean([r[k] for r in rows]):.3f}" for k in _eval_keys(rows[0]))
    rate = f"{sps:>9,.0f} steps/s" if not math.isnan(sps) else "        - steps/s"
    nan = int(sum(r.get("nan_resets", 0) for r in rows))
    line = (f"[{100 * min(iteration, total) / total:5.1f}%] steps {iteration * setup.steps_per_iteration:>11,} | "
            f"{rate} | return {ret}{evals} | nan resets {nan} | ETA {eta}")
    progress.update(iteration * setup.steps_per_iteration, line,
                    f"{rate.strip()} | return {ret.strip()}{evals} | nan resets {nan} | ETA {eta}")


def _restore_for_resume(setup: Setup, out: pathlib.Path, like: TrainState,
                        verbose: bool = True) -> tuple[TrainState, int]:
    """The newest intact checkpoint in ``out`` restored into ``like``'s structure (damaged newer
    ones are reported and moved aside, so their steps can be written again); a checkpoint that
    does not fit the requested config is an error naming every setting that differs from the
    saved one."""
    try:
        state, meta = checkpoint.restore(out / "checkpoints", like, fallback=True)
    except checkpoint.CheckpointError as exc:
        saved = run_config.read_saved(out) if (out / "config.json").exists() else {}
        diff = run_config.differences(saved, setup.config.to_json()) if saved else []
        if diff:
            raise checkpoint.ConfigMismatchError(f"{exc}. The requested config differs from the run's: "
                                                 + "; ".join(diff)) from None
        raise
    for step, reason in meta.get("skipped", []):
        where = checkpoint.move_aside(out / "checkpoints", step)
        print(f"mjxrl: {reason.split(';')[0]}; moved it to {where} and resuming from checkpoint {meta['iteration']}",
              file=sys.stderr, flush=True)
    return place(setup, state), int(meta["iteration"])


def load_run(run_dir: str | pathlib.Path) -> tuple[Setup, TrainState]:
    """Rebuild a run's setup from ``config.json`` and restore its newest intact checkpoint
    (a damaged newer one is reported on stderr and skipped)."""
    run_dir = pathlib.Path(run_dir)
    config = ExperimentConfig.from_json(run_config.read_saved(run_dir))
    setup = build(config)
    state, meta = checkpoint.restore(run_dir / "checkpoints", init_states(setup), fallback=True)
    for step, reason in meta.get("skipped", []):
        print(f"mjxrl: {reason.split(';')[0]}; using checkpoint {meta['iteration']} instead", file=sys.stderr,
              flush=True)
    return setup, place(setup, state)
