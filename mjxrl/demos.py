"""Demonstration datasets: scripted-expert episodes with their recorded starts.

An episode stores its start (``EpisodeStart``: qpos, qvel, goal; reset to it with
``env.reset_to`` to replay it exactly), the observations (reset observation first:
``T + 1`` entries), the actions, rewards and success. Files are ``.npz`` with a JSON
header naming the env and the array shapes, checked on load.

Trivial episodes are filtered as in the adversarial-exploration paper (Hong et al.,
2019): an episode is trivial when its goal starts within ``TRIVIAL_DISTANCE`` of the
achieved goal (gripper for Reach, object otherwise); only successful episodes are kept
in either case.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mjxrl import core, experts, rollout

FORMAT_VERSION = 1
# initial goal distance below which an episode is trivial (achieved goal: gripper for
# Reach, the object for the object tasks); HandReach has no trivial-episode filter
TRIVIAL_DISTANCE = {"FetchReach": 0.2, "FetchPush": 0.2, "FetchPickAndPlace": 0.2, "FetchSlide": 0.1}


@dataclasses.dataclass
class Demos:
    """A set of episodes of one env, as host arrays (episode axis first)."""

    env_id: str
    start: dict[str, np.ndarray]  # qpos (N, nq), qvel (N, nv), goal (N, goal size)
    obs: dict[str, np.ndarray]  # each (N, T + 1, ...)
    actions: np.ndarray  # (N, T, action_size)
    rewards: np.ndarray  # (N, T)
    success: np.ndarray  # (N,) bool: the last step's success

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def select(self, idx: np.ndarray) -> "Demos":
        """The episodes at ``idx``."""
        pick = lambda d: {k: v[idx] for k, v in d.items()}  # noqa: E731
        return Demos(self.env_id, pick(self.start), pick(self.obs), self.actions[idx], self.rewards[idx], self.success[idx])

    def episode_start(self, i: int):
        """Episode ``i``'s start, for ``env.reset_to``."""
        return core.EpisodeStart(**{k: jnp.asarray(v[i]) for k, v in self.start.items()})


def trivial(env_id: str, start_obs: dict[str, np.ndarray]) -> np.ndarray:
    """Which episodes are trivial (module docstring), from their reset observations."""
    if env_id not in TRIVIAL_DISTANCE:
        return np.zeros(len(start_obs["desired_goal"]), bool)
    d = np.linalg.norm(start_obs["achieved_goal"] - start_obs["desired_goal"], axis=-1)
    return d < TRIVIAL_DISTANCE[env_id]


def collect(
    env: core.Env,
    env_id: str,
    episodes: int,
    *,
    filter_trivial: bool = False,
    seed: int = 0,
    batch: int = 1000,
    max_rounds: int = 100,
    verbose: bool = True,
) -> tuple[Demos, dict[str, Any]]:
    """Run the scripted expert until ``episodes`` episodes are kept.

    Returns the demos and counts: ``total`` episodes run, ``kept``, ``success_rate`` of
    the expert over all of them, ``trivial`` episodes dropped.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    policy = experts.get(env_id, env)
    batch = min(batch, max(4 * episodes, 64))  # filters can keep few of a round
    run = jax.jit(lambda k: rollout.expert_episodes(env, policy, k, batch))
    parts, total, n_success, n_trivial, kept = [], 0, 0, 0, 0
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    for _ in range(max_rounds):
        if kept >= episodes:
            break
        key, sub = jax.random.split(key)
        start, obs, acts, rews, succ = jax.device_get(run(sub))
        success = np.asarray(succ[:, -1]) > 0.5
        first = {k: v[:, 0] for k, v in obs.items()}
        is_trivial = trivial(env_id, first) if filter_trivial else np.zeros_like(success)
        keep = success & ~is_trivial
        total += len(success)
        n_success += int(success.sum())
        n_trivial += int(is_trivial.sum())
        kept += int(keep.sum())
        s = start.task.start
        parts.append(Demos(env_id, {"qpos": s.qpos, "qvel": s.qvel, "goal": s.goal}, obs, acts, rews, success).select(keep))
        if verbose:
            print(f"  {total:,} episodes run, {kept:,} kept, expert success {n_success / total:.3f} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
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
    )


def _header(demos: Demos) -> dict[str, Any]:
    shapes = {f"start/{k}": list(v.shape[1:]) for k, v in demos.start.items()}
    shapes.update({f"obs/{k}": list(v.shape[1:]) for k, v in demos.obs.items()})
    shapes.update(actions=list(demos.actions.shape[1:]), rewards=list(demos.rewards.shape[1:]), success=[])
    return {"format": FORMAT_VERSION, "env_id": demos.env_id, "episodes": len(demos), "shapes": shapes}


def save(demos: Demos, path: str | pathlib.Path) -> pathlib.Path:
    """Write ``demos`` to an ``.npz`` file (the folder is created)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"start/{k}": v for k, v in demos.start.items()}
    arrays.update({f"obs/{k}": v for k, v in demos.obs.items()})
    arrays.update(actions=demos.actions, rewards=demos.rewards, success=demos.success)
    arrays["header"] = np.frombuffer(json.dumps(_header(demos)).encode(), np.uint8)
    with open(path, "wb") as f:  # np.savez would append .npz to other suffixes
        np.savez_compressed(f, **arrays)
    return path


def load(path: str | pathlib.Path, env: core.Env | None = None, env_id: str | None = None) -> Demos:
    """Read a demos file; with ``env_id``/``env`` check that it belongs to that env and
    that its shapes match the env's observations and actions."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no demos file at {path}; write one with `mjxrl demos collect ENV_ID --out {path}`")
    with np.load(path) as z:
        if "header" not in z:
            raise ValueError(f"{path} is not an mjxrl demos file (no header); write one with `mjxrl demos collect`")
        header = json.loads(bytes(z["header"]).decode())
        arrays = {k: z[k] for k in z.files if k != "header"}
    if header.get("format") != FORMAT_VERSION:
        raise ValueError(f"{path}: demos format {header.get('format')} is not supported (this mjxrl reads {FORMAT_VERSION})")
    if env_id is not None and header["env_id"] != env_id:
        raise ValueError(f"{path} holds {header['env_id']} demos, not {env_id}")
    for name, shape in header["shapes"].items():
        if name not in arrays or list(arrays[name].shape[1:]) != shape or len(arrays[name]) != header["episodes"]:
            raise ValueError(f"{path}: array {name!r} is missing or has the wrong shape (header says (N={header['episodes']}, {shape}))")
    demos = Demos(
        header["env_id"],
        {k[6:]: v for k, v in arrays.items() if k.startswith("start/")},
        {k[4:]: v for k, v in arrays.items() if k.startswith("obs/")},
        arrays["actions"],
        arrays["rewards"],
        arrays["success"],
    )
    if env is not None:
        _check_env(path, demos, env)
    return demos


def _check_env(path, demos: Demos, env: core.Env) -> None:
    expected = env.observation_shapes()
    for k, shape in expected.items():
        got = demos.obs.get(k)
        if got is None or tuple(got.shape[2:]) != shape:
            raise ValueError(f"{path}: observation {k!r} has shape {None if got is None else got.shape[2:]}, env expects {shape}")
    if demos.actions.shape[-1] != env.action_size:
        raise ValueError(f"{path}: actions have size {demos.actions.shape[-1]}, env expects {env.action_size}")


def split(demos: Demos, test_fraction: float, seed: int) -> tuple[Demos, Demos]:
    """A reproducible (train, test) split of the episodes."""
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {test_fraction}")
    order = np.random.default_rng(seed).permutation(len(demos))
    n_test = int(round(test_fraction * len(demos)))
    return demos.select(np.sort(order[n_test:])), demos.select(np.sort(order[:n_test]))


CACHE = pathlib.Path.home() / ".cache" / "mjxrl" / "demos"


def cached_split(env: core.Env, env_id: str, train: int, held_out: int, *, seed: int = 0,
                 cache: pathlib.Path | None = None, verbose: bool = True) -> tuple[Demos, Demos]:
    """``train`` and ``held_out`` successful, non-trivial expert episodes (the paper's
    filter), collected once per (env, count, seed) and cached under ``cache`` (default
    ``~/.cache/mjxrl/demos``), split reproducibly."""
    n = train + held_out
    path = (cache or CACHE) / f"{env_id}_{n}_seed{seed}.npz"
    if path.exists():
        data = load(path, env=env, env_id=env_id)
    else:
        if verbose:
            print(f"collecting {n} {env_id} demonstrations (cached at {path})", flush=True)
        data, _ = collect(env, env_id, n, filter_trivial=True, seed=seed, verbose=False)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        save(data, tmp)
        os.replace(tmp, path)
    return split(data, held_out / n, seed=seed)
