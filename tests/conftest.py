"""Shared test setup: a persistent XLA cache so identical programs compile once per CI run."""

from __future__ import annotations

import os
import pathlib

os.environ.setdefault("MUJOCO_GL", "disable")

import jax  # noqa: E402

_CACHE = pathlib.Path(os.environ.get("MJXRL_TEST_CACHE",
                                     pathlib.Path(__file__).parent.parent / ".pytest_cache" / "xla"))
_CACHE.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# A small, fast configuration shared by the loop tests (PointMassEasy has no contacts,
# so one solver iteration is exact).
SMALL_ENV = {"episode_length": 100, "solver_iterations": 1, "ls_iterations": 1}
SMALL_PPO = {
    "unroll_length": 10,
    "batch_size": 8,
    "num_minibatches": 2,
    "num_updates_per_batch": 2,
    "policy_hidden": (16, 16),
    "value_hidden": (32, 32),
}
SMALL_TRAIN = {
    "env_id": "PointMassEasy",
    "num_envs": 8,
    "iterations_per_chunk": 2,
    "total_steps": 640,
    "eval_at_end": False,
}


def small_run_args(out, *extra) -> list[str]:
    """``mjxrl train`` arguments for a tiny PointMassEasy run into ``out`` (SMALL_* settings:
    640 steps = 4 iterations of 160 = 2 chunks, one checkpoint each); ``extra`` appended."""
    sets = [f"env.{k}={v}" for k, v in SMALL_ENV.items()]
    sets += [f"ppo.{k}={list(v) if isinstance(v, tuple) else v}" for k, v in SMALL_PPO.items()]
    sets += [f"train.iterations_per_chunk={SMALL_TRAIN['iterations_per_chunk']}", "train.eval_at_end=false"]
    args = ["train", "PointMassEasy", "--num-envs", "8", "--total-steps", "640", "--out", str(out)]
    return args + sum((["--set", s] for s in sets), []) + ["--quiet", "--compile-cache", "none", *extra]
