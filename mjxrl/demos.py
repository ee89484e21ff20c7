"""Demonstration datasets: scripted-expert episodes with their recorded starts.

An episode stores its start (the env's start pytree: ``EpisodeStart`` qpos, qvel, goal
for the goal envs; ``JacoStart`` qpos, qvel, block sizes and, when randomised, the
physics and appearance draws; reset to it with ``env.reset_to`` to replay it exactly),
the observations (reset observation first: ``T + 1`` entries), the physical state
``qpos``/``qvel`` at each of those steps (to start an episode mid-demonstration, the
curriculum of :class:`mjxrl.wrappers.DemoCurriculum`; absent in older files), the actions,
rewards, per-step metrics (e.g. the Jaco tasks' ``stage``; absent in older files) and success.
The start's leaves are stored flat under their pytree paths (``qpos``,
``params.geom_size``, ...). Files are ``.npz`` with a JSON header naming the env and the
array shapes, checked on load.

Trivial episodes are filtered as in the adversarial-exploration paper (Hong et al.,
2019): an episode is trivial when its goal starts within the env's ``trivial_distance``
of the achieved goal (gripper for Reach, object otherwise; envs without one, e.g.
HandReach, have no trivial episodes); only successful episodes are kept in either case.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mjxrl import core, experts, files, progress, rollout

FORMAT_VERSION = 1


@dataclasses.dataclass(frozen=True)
class CollectPreset:
    """How a paper recorded an env's demonstrations: the defaults of ``mjxrl demos collect``."""

    episodes: int = 1000
    expert_noise: float = 0.0
    keep_failures: bool = False


def preset(env: core.Env | str) -> CollectPreset:
    """The collection defaults of ``env`` (or an env id): its expert module's ``DEMO_PRESET``, beside
    the env (:data:`mjxrl.experts.EXPERT_MODULES`); the generic ones for envs without one."""
    module = experts.expert_module(env)
    return getattr(module, "DEMO_PRESET", None) or CollectPreset()


@dataclasses.dataclass
class Demos:
    """A set of episodes of one env, as host arrays (episode axis first)."""

    env_id: str
    start: dict[str, np.ndarray]  # the start's leaves by path: qpos (N, nq), qvel (N, nv), goal (N, goal size), ...
    obs: dict[str, np.ndarray]  # each (N, T + 1, ...)
    actions: np.ndarray  # (N, T, action_size)
    rewards: np.ndarray  # (N, T)
    success: np.ndarray  # (N,) bool: the last step's success
    metrics: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # each (N, T): after each step
    physics: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # qpos, qvel: each (N, T + 1, ...)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def select(self, idx: np.ndarray) -> "Demos":
        """The episodes at ``idx``."""
        pick = lambda d: {k: v[idx] for k, v in d.items()}  # noqa: E731
        return Demos(self.env_id, pick(self.start), pick(self.obs), self.actions[idx], self.rewards[idx],
                     self.success[idx], pick(self.metrics), pick(self.physics))

    def episode_start(self, i: int, env: core.Env | None = None):
        """Episode ``i``'s start, for ``env.reset_to``: rebuilt in the structure of
        ``env.sample_start`` (needed for starts other than ``EpisodeStart``, e.g. Jaco's);
        without ``env``, an ``EpisodeStart`` of qpos, qvel and goal."""
        return jax.tree.map(lambda x: x[i], self.starts(env))

    def starts(self, env: core.Env | None = None):
        """Every episode's start as one batched pytree (leading axis: episode), in the
        structure of ``env.sample_start`` (or an ``EpisodeStart`` without ``env``)."""
        if env is None or not hasattr(env, "sample_start"):
            return core.EpisodeStart(**{k: jnp.asarray(v) for k, v in self.start.items()})
        template = jax.eval_shape(env.sample_start, jax.random.key(0))
        paths, treedef = jax.tree_util.tree_flatten_with_path(template)
        names = [_path_name(p) for p, _ in paths]
        if set(names) != set(self.start):
            raise ValueError(f"the demos' start has fields {sorted(self.start)}, "
                             f"{self.env_id}'s env expects {sorted(names)} "
                             f"(another config, e.g. randomise?); collect the demos again with this env's config")
        return treedef.unflatten([jnp.asarray(self.start[n]) for n in names])


@dataclasses.dataclass(frozen=True)
class CurriculumPool:
    """Demonstration states to start episodes from, grouped in clusters (stages).

    Attributes (M states): ``episode`` (M,) the demo episode each state is from (its start
    supplies everything but the physical state), ``qpos``/``qvel`` (M, ...), ``cluster``
    (M,) the state's cluster id, ``clusters`` the distinct cluster ids.
    """

    episode: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    cluster: np.ndarray
    clusters: tuple[int, ...]


def curriculum_pool(demos: Demos, stage_metric: str = "stage") -> CurriculumPool:
    """The states of ``demos`` after each of their steps but the last, clustered by the
    per-step metric ``stage_metric`` (one cluster when the demos do not record it).

    The reset states themselves are left out: they are the env's own resets, which the
    curriculum draws with its probability ``eps`` anyway.
    """
    if not demos.physics:
        raise ValueError("these demos record no per-step physical states (an older file); collect them again with "
                         "`mjxrl demos collect ENV_ID`")
    n, horizon = demos.actions.shape[:2]
    if horizon < 2:
        raise ValueError("a curriculum needs demonstrations of at least 2 steps")
    steps = np.arange(1, horizon)  # physics[:, t]: the state after t steps; metrics[:, t - 1]: its stage
    episode = np.repeat(np.arange(n), len(steps))
    flat = lambda a: a[:, steps].reshape((n * len(steps),) + a.shape[2:])  # noqa: E731
    if stage_metric in demos.metrics:
        cluster = np.rint(demos.metrics[stage_metric][:, steps - 1]).astype(np.int32).reshape(-1)
    else:
        cluster = np.zeros(n * len(steps), np.int32)
    return CurriculumPool(episode, flat(demos.physics["qpos"]), flat(demos.physics["qvel"]), cluster,
                          tuple(int(c) for c in np.unique(cluster)))


def _path_name(path) -> str:
    """A pytree path as a flat field name: ``qpos``, ``params.geom_size``, ``appearance.geom_rgb``."""
    parts = []
    for k in path:
        for attr in ("name", "key", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
    return ".".join(parts)


def flatten_start(start) -> dict[str, np.ndarray]:
    """An episode start pytree (batched or not) as {path name: array} (the file layout)."""
    paths, _ = jax.tree_util.tree_flatten_with_path(start)
    return {_path_name(p): np.asarray(leaf) for p, leaf in paths}


def trivial(env: core.Env, start_obs: dict[str, np.ndarray]) -> np.ndarray:
    """Which episodes of ``env`` are trivial (module docstring), from their reset observations."""
    threshold = getattr(env, "trivial_distance", None)
    if threshold is None:
        return np.zeros(len(next(iter(start_obs.values()))), bool)
    d = np.linalg.norm(start_obs["achieved_goal"] - start_obs["desired_goal"], axis=-1)
    return d < threshold


def collect(
    env: core.Env,
    episodes: int,
    *,
    filter_trivial: bool = False,
    seed: int = 0,
    batch: int = 1000,
    max_rounds: int = 100,
    verbose: bool = True,
    expert_noise: float = 0.0,
    keep_failures: bool = False,
) -> tuple[Demos, dict[str, Any]]:
    """Run the scripted expert until ``episodes`` episodes are kept.

    Successful episodes are kept (and, with ``filter_trivial``, only non-trivial ones);
    ``keep_failures`` keeps every episode, for a paper's mix of good and bad
    demonstrations; ``expert_noise`` adds Gaussian action noise of that std
    (:func:`mjxrl.experts.with_noise`). Returns the demos and counts: ``total`` episodes
    run, ``kept``, ``success_rate`` of the expert over all of them, ``trivial`` episodes
    dropped. Every per-step metric of the env is recorded (``Demos.metrics``).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if expert_noise < 0:
        raise ValueError(f"expert_noise must be >= 0, got {expert_noise}")
    env_id = env.env_id
    policy = experts.with_noise(experts.get(env), expert_noise)
    batch = min(batch, max(4 * episodes, 64))  # filters can keep few of a round
    run = jax.jit(lambda k: rollout.expert_episodes(env, policy, k, batch))
    parts, total, n_success, n_trivial, kept = [], 0, 0, 0, 0
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    bar = progress.Progress(episodes, f"{env_id} demos", "episodes", enabled=verbose)
    for _ in range(max_rounds):
        if kept >= episodes:
            break
        key, sub = jax.random.split(key)
        start, obs, acts, rews, phys, metrics = jax.device_get(run(sub))
        succ = metrics["success"]
        success = np.asarray(succ[:, -1]) > 0.5
        first = {k: v[:, 0] for k, v in obs.items()}
        is_trivial = trivial(env, first) if filter_trivial else np.zeros_like(success)
        keep = ~is_trivial if keep_failures else success & ~is_trivial
        total += len(success)
        n_success += int(success.sum())
        n_trivial += int(is_trivial.sum())
        kept += int(keep.sum())
        parts.append(Demos(env_id, flatten_start(start.task.start), obs, acts, rews, success, metrics,
                           phys).select(keep))
        status = f"{total:,} episodes run, {kept:,} kept, expert success {n_success / total:.3f}"
        bar.update(min(kept, episodes), f"  {status} ({time.perf_counter() - t0:.0f} s)", status)
    bar.close()
    if kept < episodes:
        raise RuntimeError(f"only {kept} of {episodes} episodes kept after {total} runs; the expert fails too often")
    demos = concatenate(parts).select(np.arange(episodes))
    return demos, {"total": total, "kept": episodes, "success_rate": n_success / total, "trivial": n_trivial}


def concatenate(parts: list[Demos]) -> Demos:
    """Episodes of several sets of the same env, in order."""
    cat = lambda ds: {k: np.concatenate([d[k] for d in ds]) for k in ds[0]}  # noqa: E731
    return Demos(
        parts[0].env_id,
        cat([p.start for p in parts]),
        cat([p.obs for p in parts]),
        np.concatenate([p.actions for p in parts]),
        np.concatenate([p.rewards for p in parts]),
        np.concatenate([p.success for p in parts]),
        cat([p.metrics for p in parts]) if parts[0].metrics else {},
        cat([p.physics for p in parts]) if parts[0].physics else {},
    )


def _header(demos: Demos) -> dict[str, Any]:
    shapes = {f"start/{k}": list(v.shape[1:]) for k, v in demos.start.items()}
    shapes.update({f"obs/{k}": list(v.shape[1:]) for k, v in demos.obs.items()})
    shapes.update({f"metrics/{k}": list(v.shape[1:]) for k, v in demos.metrics.items()})
    shapes.update({f"physics/{k}": list(v.shape[1:]) for k, v in demos.physics.items()})
    shapes.update(actions=list(demos.actions.shape[1:]), rewards=list(demos.rewards.shape[1:]), success=[])
    return {"format": FORMAT_VERSION, "env_id": demos.env_id, "episodes": len(demos), "shapes": shapes}


def save(demos: Demos, path: str | pathlib.Path, extra_header: dict[str, Any] | None = None) -> pathlib.Path:
    """Write ``demos`` to an ``.npz`` file atomically (the folder is created); ``extra_header``
    adds JSON fields to the header (e.g. the expert's version, for caches)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"start/{k}": v for k, v in demos.start.items()}
    arrays.update({f"obs/{k}": v for k, v in demos.obs.items()})
    arrays.update({f"metrics/{k}": v for k, v in demos.metrics.items()})
    arrays.update({f"physics/{k}": v for k, v in demos.physics.items()})
    arrays.update(actions=demos.actions, rewards=demos.rewards, success=demos.success)
    header = {**(extra_header or {}), **_header(demos)}
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    # np.savez would append .npz to other suffixes: write through a file object
    return files.write_atomic(path, lambda f: np.savez_compressed(f, **arrays), binary=True)


def _unreadable(path: pathlib.Path, why: str) -> ValueError:
    return ValueError(f"{path} is not a readable mjxrl demos file ({why}); it may be truncated, overwritten or "
                      f"another kind of file: write it again with `mjxrl demos collect ENV_ID --out {path}`")


def read_header(path: str | pathlib.Path) -> dict[str, Any]:
    """The JSON header of a demos file (raises like :func:`load`)."""
    return _read(pathlib.Path(path), arrays=False)[0]


def _read(path: pathlib.Path, arrays: bool = True) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    if not path.exists():
        raise FileNotFoundError(f"no demos file at {path}; write one with `mjxrl demos collect ENV_ID --out {path}`")
    try:
        # never allow_pickle: a demos file holds plain arrays, and unpickling runs code
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise _unreadable(path, "a single array, not an .npz archive")
        with z:
            if "header" not in z.files:
                raise _unreadable(path, "no header")
            header = json.loads(bytes(z["header"]).decode())
            data = {k: z[k] for k in z.files if k != "header"} if arrays else {}
    except ValueError as exc:
        if str(exc).startswith(str(path)):
            raise
        why = "not an .npz archive of plain arrays" if "pickle" in str(exc) else f"{type(exc).__name__}: {exc}"
        raise _unreadable(path, why) from None
    except Exception as exc:  # BadZipFile, EOFError, zlib.error, OSError, ...: a damaged file
        raise _unreadable(path, f"{type(exc).__name__}: {exc}") from None
    if not isinstance(header, dict) or not {"format", "env_id", "episodes", "shapes"} <= set(header):
        raise _unreadable(path, "its header lacks format, env_id, episodes or shapes")
    return header, data


def load(path: str | pathlib.Path, env: core.Env | None = None, *, env_id: str | None = None) -> Demos:
    """Read a demos file; with ``env`` check that it belongs to that env (its ``env_id``) and
    that its shapes match the env's observations and actions; ``env_id`` checks the id alone
    (for a caller without an env).

    Raises:
      FileNotFoundError: no file at ``path``.
      ValueError: the file is damaged, not a demos file, of another format version or
        env, or has the wrong shapes; the message names the path and the fix.
    """
    path = pathlib.Path(path)
    header, arrays = _read(path)
    if header.get("format") != FORMAT_VERSION:
        raise ValueError(f"{path}: demos format {header.get('format')} is not supported (this mjxrl reads "
                         f"{FORMAT_VERSION}); write it again with `mjxrl demos collect ENV_ID --out {path}`")
    if env_id is None and env is not None:
        env_id = getattr(env, "env_id", None)
    if env_id is not None and header["env_id"] != env_id:
        raise ValueError(f"{path} holds {header['env_id']} demos, not {env_id}; pass a {env_id} demos file")
    for name in ("actions", "rewards", "success"):
        if name not in header["shapes"]:
            raise _unreadable(path, f"no {name!r} array in its header")
    for name, shape in header["shapes"].items():
        if name not in arrays or list(arrays[name].shape[1:]) != shape or len(arrays[name]) != header["episodes"]:
            raise ValueError(f"{path}: array {name!r} is missing or has the wrong shape "
                             f"(header says (N={header['episodes']}, {shape}))")
    demos = Demos(
        header["env_id"],
        {k[6:]: v for k, v in arrays.items() if k.startswith("start/")},
        {k[4:]: v for k, v in arrays.items() if k.startswith("obs/")},
        arrays["actions"],
        arrays["rewards"],
        arrays["success"],
        {k[8:]: v for k, v in arrays.items() if k.startswith("metrics/")},
        {k[8:]: v for k, v in arrays.items() if k.startswith("physics/")},
    )
    if env is not None:
        _check_env(path, demos, env)
    return demos


def _check_env(path, demos: Demos, env: core.Env) -> None:
    expected = env.observation_shapes()
    for k, shape in expected.items():
        got = demos.obs.get(k)
        if got is None or tuple(got.shape[2:]) != shape:
            raise ValueError(f"{path}: observation {k!r} has shape {None if got is None else got.shape[2:]}, "
                             f"env expects {shape}")
    if demos.actions.shape[-1] != env.action_size:
        raise ValueError(f"{path}: actions have size {demos.actions.shape[-1]}, env expects {env.action_size}")


def split(demos: Demos, test_fraction: float, seed: int) -> tuple[Demos, Demos]:
    """A reproducible (train, test) split of the episodes."""
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {test_fraction}")
    order = np.random.default_rng(seed).permutation(len(demos))
    n_test = int(round(test_fraction * len(demos)))
    return demos.select(np.sort(order[n_test:])), demos.select(np.sort(order[:n_test]))


CACHE = files.CACHE / "demos"


def _observation_digest(env: core.Env) -> str:
    """A short digest of the env's observation keys and shapes and of its config: the same
    task with other observations (pixels on or off) or another model setting (e.g. the
    fingertip colliders) caches its demonstrations in another file."""
    spec = sorted((k, tuple(v)) for k, v in env.observation_shapes().items())
    return hashlib.sha1(repr((spec, getattr(env, "config", None))).encode()).hexdigest()[:8]


def cached_split(env: core.Env, train: int, held_out: int, *, seed: int = 0,
                 cache: pathlib.Path | None = None, verbose: bool = True) -> tuple[Demos, Demos]:
    """``train`` and ``held_out`` successful, non-trivial expert episodes (the paper's
    filter), collected once per (env, count, seed, expert version) and cached under ``cache``
    (default ``$MJXRL_CACHE/demos``, ``~/.cache/mjxrl/demos``), split reproducibly.

    The expert's version (:func:`mjxrl.experts.version`: its code and the env's model) is in
    the file's name and header, so a changed expert or model collects afresh; a damaged
    cache file is reported and collected again."""
    n, env_id = train + held_out, env.env_id
    version = experts.version(env)
    path = (cache or CACHE) / f"{env_id}_{n}_seed{seed}_{version}_{_observation_digest(env)}.npz"
    data = None
    if path.exists():
        try:
            if read_header(path).get("expert_version") == version:
                data = load(path, env=env)
                if not data.physics:  # written before the per-step physical states were recorded
                    data = None
        except ValueError as exc:
            print(f"mjxrl: {exc}; collecting the demonstrations again", file=sys.stderr, flush=True)
    if data is None:
        if verbose:
            print(f"collecting {n} {env_id} demonstrations (cached at {path})", flush=True)
        data, _ = collect(env, n, filter_trivial=True, seed=seed, verbose=False)
        save(data, path, extra_header={"expert_version": version, "seed": seed})
    return split(data, held_out / n, seed=seed)
