"""The training loop engine: jitted chunks of (rollout -> update), a Python outer loop.

A chunk is ``lax.scan`` over K iterations; each iteration rolls the batched env out for
``num_unrolls x unroll_length`` steps and runs one learner update. Several seeds run in
one program by ``vmap`` over a leading seed axis of the whole :class:`TrainState`.
Between chunks the outer loop logs (progress line, ``metrics.csv``, TensorBoard),
checkpoints the whole state and evaluates.

Several devices (``train.devices``): the chunk is one ``jax.jit`` program over a
``Mesh`` of the devices with one axis, :data:`ENV_AXIS`. Every per-env leaf of the state
(env states, policy carry: the ``num_envs`` axis, axis 1 under a seed axis) is sharded
over it, the learner state, keys and counters are replicated, and XLA inserts the
collectives (gradient and statistics all-reduces, the minibatch shuffle's exchange).
The program's semantics are those of one device, so results agree with a one-device run
up to float reduction order, and a checkpoint (host arrays) restores on any device count.
One device is the same path with a one-device mesh.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import pathlib
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjxrl import checkpoint, core, wrappers
from mjxrl import config as config_lib
from mjxrl.algos import ppo

SEED_AXIS = "seed"
ENV_AXIS = "envs"  # mesh axis the env batch is sharded over


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """What to train and for how long (learner hyperparameters live in ``ppo``)."""

    env_id: str = "CheetahRun"
    algo: str = "ppo"
    num_envs: int = 128
    total_steps: int = 3_000_000
    seed: int = 0
    num_seeds: int = 1
    action_repeat: int = 1
    iterations_per_chunk: int = 0
    reset_pool: int = 0  # > 0: episodes restart from one of this many start states per env (wrappers.VecEnv)
    checkpoint_every_chunks: int = 1
    eval_envs: int = 16
    eval_every_chunks: int = 0
    eval_at_end: bool = True
    impl: str = "auto"
    threads: int = 0
    devices: int = 0  # devices the env batch is sharded over (all hosts'); 0 = every device (1 for native physics)

    def validate(self) -> None:
        """Raise ``ValueError`` on values that cannot work."""
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; valid: {', '.join(ALGOS)}")
        for name in ("num_envs", "total_steps", "num_seeds", "action_repeat", "checkpoint_every_chunks", "eval_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("iterations_per_chunk", "eval_every_chunks", "threads", "devices", "reset_pool"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name} must be >= 0, got {getattr(self, name)}")


ALGOS = {"ppo": ppo.PPOConfig}


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Everything a run needs: train settings, learner config, env overrides."""

    train: TrainConfig = TrainConfig()
    ppo: ppo.PPOConfig = ppo.PPOConfig()
    env: dict[str, Any] = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """A JSON-able dict (written to ``config.json``)."""
        return {"train": config_lib.to_dict(self.train), "ppo": config_lib.to_dict(self.ppo), "env": dict(self.env)}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "ExperimentConfig":
        """Inverse of :meth:`to_json`, validating every key."""
        return make_config(d.get("train", {}), d.get("ppo", {}), d.get("env", {}))


def make_config(train: dict | None = None, ppo_over: dict | None = None, env: dict | None = None) -> ExperimentConfig:
    """Build a validated :class:`ExperimentConfig` from override dicts."""
    tcfg = config_lib.replace(TrainConfig(), train or {}, what="train")
    tcfg.validate()
    pcfg = config_lib.replace(ppo.PPOConfig(), ppo_over or {}, what="ppo")
    pcfg.validate()
    env = dict(env or {})
    if tcfg.impl != "auto" and "impl" not in env:
        env["impl"] = tcfg.impl
    if tcfg.threads and "threads" not in env:
        env["threads"] = tcfg.threads
    core.env_config(tcfg.env_id, **env)  # validates the env id and overrides
    return ExperimentConfig(tcfg, pcfg, env)


def parse_set(pairs: list[str]) -> dict[str, dict[str, str]]:
    """Parse ``section.key=value`` strings (sections: train, ppo, env)."""
    out: dict[str, dict[str, str]] = {"train": {}, "ppo": {}, "env": {}}
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"--set expects key=value, got {pair!r}")
        key, value = pair.split("=", 1)
        section, _, name = key.partition(".")
        if not name:
            section, name = _guess_section(key)
        if section not in out:
            raise ValueError(f"unknown config section {section!r} in {key!r}; valid: train, ppo, env")
        out[section][name] = value
    return out


def _guess_section(key: str) -> tuple[str, str]:
    hits = [s for s, cls in (("train", TrainConfig), ("ppo", ppo.PPOConfig)) if key in config_lib.field_names(cls)]
    if len(hits) == 1:
        return hits[0], key
    valid = [f"train.{k}" for k in config_lib.field_names(TrainConfig)] + [
        f"ppo.{k}" for k in config_lib.field_names(ppo.PPOConfig)
    ]
    raise ValueError(f"unknown config key {key!r}; valid: {', '.join(valid)}, env.<env field>")


# --- state and compiled pieces ----------------------------------------------------


@struct.dataclass
class TrainState:
    """The whole training state: learner, envs, policy carry, RNG and counters."""

    learner: ppo.PPOState
    env_state: core.EnvState
    carry: Any
    key: jax.Array
    iteration: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class Setup:
    """Static pieces derived from a config: env, batch geometry, compiled functions."""

    config: ExperimentConfig
    env: core.Env
    vec: wrappers.VecEnv
    num_unrolls: int
    iterations_per_chunk: int
    steps_per_iteration: int
    total_iterations: int
    mesh: jax.sharding.Mesh


def make_mesh(devices: int, num_envs: int) -> jax.sharding.Mesh:
    """A one-axis (:data:`ENV_AXIS`) mesh of the first ``devices`` devices (0: all of them).

    Raises:
      ValueError: more devices asked for than exist, or ``num_envs`` does not split
        evenly over them (each message names the fix).
    """
    available = jax.devices()  # every host's devices once jax.distributed is initialised
    n = devices or len(available)
    if n > len(available):
        raise ValueError(
            f"train.devices = {devices} but only {len(available)} {available[0].platform} device(s) exist; "
            f"use --devices {len(available)} (or 0 for all of them)"
        )
    if num_envs % n:
        raise ValueError(
            f"train.num_envs = {num_envs} must be divisible by the {n} devices it is sharded over; "
            f"use --num-envs {max(n, num_envs // n * n)} or a --devices that divides {num_envs}"
        )
    return jax.sharding.Mesh(np.asarray(available[:n]), (ENV_AXIS,))


def build(config: ExperimentConfig) -> Setup:
    """Make the env and work out the batch geometry (errors name the fix)."""
    tc, pc = config.train, config.ppo
    env = core.make(tc.env_id, **config.env)
    if tc.action_repeat > 1:
        env = wrappers.ActionRepeat(env, tc.action_repeat)
    if pc.num_sequences % tc.num_envs:
        raise ValueError(
            f"ppo.batch_size * ppo.num_minibatches = {pc.num_sequences} must be a multiple of train.num_envs "
            f"= {tc.num_envs}; change one of them"
        )
    num_unrolls = pc.num_sequences // tc.num_envs
    per_iter = num_unrolls * pc.unroll_length * tc.num_envs
    k = tc.iterations_per_chunk or max(1, math.ceil(env.episode_length / (num_unrolls * pc.unroll_length)))
    total_iters = max(1, math.ceil(tc.total_steps / per_iter))
    k = min(k, total_iters)
    if pc.lr_schedule == "linear" and pc.schedule_updates == 0:
        config = dataclasses.replace(config, ppo=dataclasses.replace(pc, schedule_updates=total_iters))
    # Native physics is one host callback over the whole batch, which XLA runs on the
    # first device (gathering the batch there), so "every device" means one for it; an
    # explicit count still works (the policy and the update are sharded; tests use it).
    devices = 1 if tc.devices == 0 and env.physics.impl == "native" else tc.devices
    mesh = make_mesh(devices, tc.num_envs)
    vec = wrappers.VecEnv(env, tc.num_envs, tc.reset_pool)
    return Setup(config, env, vec, num_unrolls, k, per_iter, total_iters, mesh)


def init_state(setup: Setup, seed: int | jax.Array) -> TrainState:
    """Fresh training state for one seed (``seed`` may be traced, for vmapping)."""
    pc = setup.config.ppo
    key = jax.random.PRNGKey(seed)
    k_learn, k_env, key = jax.random.split(key, 3)
    env_state = setup.vec.reset(k_env)
    shapes = {k: tuple(v.shape[1:]) for k, v in env_state.obs.items()}
    learner = ppo.init(k_learn, shapes, setup.env.action_size, pc)
    carry = ppo.initial_carry(pc, (setup.config.train.num_envs,))
    return TrainState(learner, env_state, carry, key, jnp.zeros((), jnp.int32))


def _rollout(setup: Setup, ts: TrainState, axis_names: tuple[str, ...]):
    """``num_unrolls`` unrolls of ``unroll_length`` steps -> ([S, T] batch, new state, stats)."""
    pc = setup.config.ppo
    a_size = setup.env.action_size
    vec = setup.vec

    def env_step(carry, _):
        env_state, pcarry, key = carry
        key, k_act = jax.random.split(key)
        reset = env_state.terminated | env_state.truncated
        action, out, pcarry = ppo.act(ts.learner, env_state.obs, k_act, pc, a_size, pcarry, reset)
        nxt = vec.step(env_state, action, axis_names)
        step = dict(
            obs=env_state.obs,
            raw_action=out.raw_action,
            log_prob=out.log_prob,
            reward=nxt.reward,
            terminated=nxt.terminated,
            truncated=nxt.truncated,
            final_obs=nxt.final_obs,
            reset=reset,
        )
        stats = (nxt.done, nxt.stats.done_return, nxt.stats.done_length, nxt.stats.nan_reset, nxt.stats.done_metrics)
        return (nxt, pcarry, key), (step, stats)

    def unroll(carry, _):
        carry0 = carry[1]
        carry, (steps, stats) = jax.lax.scan(env_step, carry, None, length=pc.unroll_length)
        return carry, (steps, carry0, stats)

    init = (ts.env_state, ts.carry, ts.key)
    (env_state, pcarry, key), (steps, carry0, stats) = jax.lax.scan(unroll, init, None, length=setup.num_unrolls)
    # [U, T, N, ...] -> [U*N, T, ...]
    to_seq = lambda x: jnp.swapaxes(x, 1, 2).reshape((-1, x.shape[1]) + x.shape[3:])  # noqa: E731
    steps = jax.tree.map(to_seq, steps)
    carry0 = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), carry0)
    batch = ppo.Transition(**steps, carry0=carry0)
    return batch, ts.replace(env_state=env_state, carry=pcarry, key=key), stats


def _summarise(stats) -> dict[str, jax.Array]:
    done, ret, length, nan, metrics = stats
    n = done.sum()
    safe = jnp.maximum(n, 1)
    out = {
        "episodes": n,
        "episode_return": jnp.where(n > 0, (ret * done).sum() / safe, jnp.nan),
        "episode_length": jnp.where(n > 0, (length * done).sum() / safe, jnp.nan),
        "nan_resets": nan.sum(),
    }
    for k, v in metrics.items():
        out[f"final_{k}"] = jnp.where(n > 0, (v * done).sum() / safe, jnp.nan)
    return out


def _combine(chunk_metrics: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Aggregate per-iteration metrics over a chunk (episode means weighted by count)."""
    eps = chunk_metrics["episodes"]
    total = eps.sum()
    out = {}
    for k, v in chunk_metrics.items():
        if k == "episodes" or k == "nan_resets":
            out[k] = v.sum()
        elif k.startswith("episode_") or k.startswith("final_"):
            out[k] = jnp.where(total > 0, jnp.nansum(v * eps) / jnp.maximum(total, 1), jnp.nan)
        else:
            out[k] = v.mean()
    return out


def _split_axis(setup: Setup, axis: int, size: int) -> Callable[[Any], Any] | None:
    """A sharding constraint splitting ``axis`` (of ``size``) of every leaf over the mesh.

    ``None`` on one device, or when ``size`` does not divide evenly (then XLA picks the
    layout: same values, less parallel work).
    """
    n = setup.mesh.size
    if n == 1 or size % n:
        return None
    sharding = jax.sharding.NamedSharding(setup.mesh, jax.sharding.PartitionSpec(*(None,) * axis, ENV_AXIS))
    return lambda tree: jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, sharding), tree)


def make_chunk_fn(setup: Setup, axis_names: tuple[str, ...] = ()) -> Callable[[TrainState], tuple[TrainState, dict]]:
    """A pure function running ``iterations_per_chunk`` (rollout -> update) iterations."""
    pc = setup.config.ppo
    # On several devices, keep the update's batch work split like the rollout's: the
    # [U*N, T] batch by sequence (one exchange per iteration, as its order is unroll-major)
    # and each minibatch by sequence (local gradients, all-reduced by XLA). Inside the seed
    # vmap the constraints apply per seed (vmap adds the unsplit seed axis).
    split_batch = _split_axis(setup, 0, pc.num_sequences)
    split_minibatches = _split_axis(setup, 1, pc.batch_size)

    def iteration(ts: TrainState, _):
        batch, ts, stats = _rollout(setup, ts, axis_names)
        if split_batch is not None:
            batch = split_batch(batch)
        learner, metrics = ppo.update(ts.learner, batch, pc, setup.env.action_size, split_minibatches)
        metrics.update(_summarise(stats))
        return ts.replace(learner=learner, iteration=ts.iteration + 1), metrics

    def chunk(ts: TrainState):
        ts, metrics = jax.lax.scan(iteration, ts, None, length=setup.iterations_per_chunk)
        return ts, _combine(metrics)

    return chunk


def state_shardings(setup: Setup, like: TrainState) -> TrainState:
    """Where each leaf of a training state lives on ``setup.mesh`` (a pytree like ``like``).

    Leaves of the env state and the policy carry with a ``num_envs`` axis (axis 0, or 1
    under a seed axis) are split over :data:`ENV_AXIS`; everything else (learner, keys,
    counters, and env leaves shared by the batch) is replicated. ``like`` may hold
    ``jax.ShapeDtypeStruct``s.
    """
    tc = setup.config.train
    env_axis = 0 if tc.num_seeds == 1 else 1
    replicated = jax.sharding.NamedSharding(setup.mesh, jax.sharding.PartitionSpec())
    split = jax.sharding.NamedSharding(setup.mesh, jax.sharding.PartitionSpec(*(None,) * env_axis, ENV_AXIS))

    def per_env(x):
        return split if x.ndim > env_axis and x.shape[env_axis] == tc.num_envs else replicated

    rep = lambda tree: jax.tree.map(lambda _: replicated, tree)  # noqa: E731
    return TrainState(
        learner=rep(like.learner),
        env_state=jax.tree.map(per_env, like.env_state),
        carry=jax.tree.map(per_env, like.carry),
        key=replicated,
        iteration=replicated,
    )


def compile_chunk(setup: Setup, num_seeds: int, like: TrainState | None = None):
    """The jitted chunk over ``setup.mesh``, vmapped over seeds when ``num_seeds > 1`` (state donated).

    The state keeps the layout of :func:`state_shardings` from call to call; metrics
    come back replicated. ``like``: a state of the right shapes (saves tracing a reset).
    """
    fn = make_chunk_fn(setup) if num_seeds == 1 else jax.vmap(make_chunk_fn(setup, (SEED_AXIS,)), axis_name=SEED_AXIS)
    shardings = state_shardings(setup, like if like is not None else jax.eval_shape(_init_fn(setup)))
    replicated = jax.sharding.NamedSharding(setup.mesh, jax.sharding.PartitionSpec())
    return jax.jit(fn, in_shardings=(shardings,), out_shardings=(shardings, replicated), donate_argnums=0)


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


# --- evaluation -------------------------------------------------------------------


def evaluate(setup: Setup, learner: ppo.PPOState, key: jax.Array, num_envs: int, deterministic: bool = True):
    """Mean/std return of one episode per env with the (deterministic) policy."""
    pc = setup.config.ppo
    vec = wrappers.VecEnv(setup.env, num_envs)
    a_size = setup.env.action_size

    def body(carry, _):
        state, pcarry, key, ret, finished = carry
        key, k = jax.random.split(key)
        reset = state.terminated | state.truncated
        action, _, pcarry = ppo.act(learner, state.obs, k, pc, a_size, pcarry, reset, deterministic)
        state = vec.step(state, action)
        ret = jnp.where(finished, ret, ret + state.reward)
        return (state, pcarry, key, ret, finished | state.done), None

    key, k_env = jax.random.split(key)
    state = vec.reset(k_env)
    init = (state, ppo.initial_carry(pc, (num_envs,)), key, jnp.zeros(num_envs), jnp.zeros(num_envs, bool))
    (_, _, _, ret, _), _ = jax.lax.scan(body, init, None, length=setup.env.episode_length)
    return ret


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
    if num_seeds == 1:
        return [{k: float(v) for k, v in host.items()}]
    return [{k: float(v[i]) for k, v in host.items()} for i in range(num_seeds)]


def _fmt_time(s: float) -> str:
    s = int(max(0, s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def train(
    config: ExperimentConfig | None = None,
    out_dir: str | pathlib.Path | None = None,
    resume: bool = False,
    verbose: bool = True,
    stop_after_chunks: int | None = None,
) -> TrainResult:
    """Train until ``config.train.total_steps`` env steps, logging and checkpointing into ``out_dir``.

    With ``resume=True`` the latest checkpoint in ``out_dir/checkpoints`` is restored and
    training continues; the result equals never having stopped. ``stop_after_chunks``
    ends early (tests, interactive use); a later ``resume`` continues.
    """
    from mjxrl import logging as logs

    config = config or make_config()
    setup = build(config)
    tc = setup.config.train
    out = pathlib.Path(out_dir) if out_dir is not None else None
    t_start = time.time()
    state = init_states(setup)
    start_iter = 0
    logger = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        checkpoint.write_json(out / "config.json", setup.config.to_json())
        if resume:
            state, meta = checkpoint.restore(out / "checkpoints", state)
            state = place(setup, state)
            start_iter = int(meta["iteration"])
        logger = logs.RunLogger(out, keep_until_iteration=start_iter if resume else 0)
    elif resume:
        raise ValueError("resume needs out_dir (the run folder)")

    chunk = compile_chunk(setup, tc.num_seeds, like=state)
    history: list[dict[str, Any]] = []
    k = setup.iterations_per_chunk
    iteration = start_iter
    chunks_done = 0
    t_loop = None
    if verbose:
        print(
            f"mjxrl: {tc.env_id} | {tc.num_seeds} seed(s) x {tc.num_envs} envs | {setup.steps_per_iteration:,} "
            f"steps/iteration, {k} iterations/chunk | {setup.mesh.size} {jax.devices()[0].platform} device(s) | "
            f"impl {setup.env.physics.impl}",
            file=sys.stderr,
            flush=True,
        )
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
            row.update(seed=tc.seed + s, iteration=iteration, env_steps=env_steps, wall_s=time.time() - t_start, steps_per_s=sps)
        if tc.eval_every_chunks and chunks_done % tc.eval_every_chunks == 0:
            _attach_eval(setup, state, rows)
        history.extend(rows)
        if logger is not None:
            logger.log(rows)
            if chunks_done % tc.checkpoint_every_chunks == 0 or iteration >= setup.total_iterations:
                checkpoint.save(out / "checkpoints", iteration, state, {"iteration": iteration, "env_steps": env_steps})
        if verbose:
            _progress(rows, iteration, setup, sps, t_loop, steady_from)
        if stop_after_chunks is not None and chunks_done >= stop_after_chunks:
            break
    if tc.eval_at_end and history and "eval_return" not in history[-1]:
        last = history[-tc.num_seeds :]
        _attach_eval(setup, state, last)
        if verbose:
            for r in last:
                print(f"eval seed {int(r['seed'])}: return {r['eval_return']:.2f} +- {r['eval_return_std']:.2f} "
                      f"({tc.eval_envs} episodes, deterministic policy)", file=sys.stderr, flush=True)
        if logger is not None:
            logger.rewrite_last(last)
    if logger is not None:
        logger.close()
        logs.plot_curve(out / "metrics.csv", out / "curve.png", title=tc.env_id)
    return TrainResult(state, history, out, setup)


@functools.lru_cache(maxsize=8)
def _eval_fn(setup: Setup):
    # one compiled evaluation per setup (Setup hashes by identity)
    return jax.jit(lambda learner, key: evaluate(setup, learner, key, setup.config.train.eval_envs))


def _attach_eval(setup: Setup, state: TrainState, rows: list[dict[str, Any]]) -> None:
    tc = setup.config.train
    ev = _eval_fn(setup)
    for s, row in enumerate(rows):
        learner = state.learner if tc.num_seeds == 1 else jax.tree.map(lambda x: x[s], state.learner)
        ret = np.asarray(ev(learner, jax.random.PRNGKey(10_000 + row["iteration"])))
        row["eval_return"] = float(ret.mean())
        row["eval_return_std"] = float(ret.std())


def _progress(rows, iteration, setup: Setup, sps, t_loop, steady_from) -> None:
    total = setup.total_iterations
    rets = [r["episode_return"] for r in rows if not math.isnan(r["episode_return"])]
    ret = f"{np.mean(rets):8.2f}" if rets else "       -"
    done_iters = iteration - steady_from
    if done_iters > 0:
        per_iter = (time.time() - t_loop) / done_iters
        eta = _fmt_time(per_iter * (total - iteration))
    else:
        eta = "?"
    extra = f" | eval {np.mean([r['eval_return'] for r in rows]):8.2f}" if "eval_return" in rows[0] else ""
    print(
        f"[{100 * min(iteration, total) / total:5.1f}%] steps {iteration * setup.steps_per_iteration:>11,} | "
        f"{sps:>9,.0f} steps/s | return {ret}{extra} | nan resets {int(sum(r['nan_resets'] for r in rows))} | ETA {eta}",
        file=sys.stderr,
        flush=True,
    )


def load_run(run_dir: str | pathlib.Path) -> tuple[Setup, TrainState]:
    """Rebuild a run's setup from ``config.json`` and restore its latest checkpoint."""
    run_dir = pathlib.Path(run_dir)
    cfg_path = run_dir / "config.json"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{cfg_path} not found: pass a folder written by `mjxrl train --out`")
    config = ExperimentConfig.from_json(json.loads(cfg_path.read_text()))
    setup = build(config)
    state, _ = checkpoint.restore(run_dir / "checkpoints", init_states(setup))
    return setup, place(setup, state)
