"""Every CPU benchmark still runs: each entry point on a tiny budget, with a ``--set`` override, writing its
result file (slow: every one compiles its own programs; the runner's table and the shared helpers are
covered by tests/test_benchmarks.py in the default run).

    pytest -m slow tests/test_benchmarks_smoke.py
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

# benchmark -> arguments of a run that finishes in seconds to a minute or two on a 2-core CPU
TINY = {
    "train_throughput": ["--impl", "native", "--no-anchor", "--raw-envs", "8", "--ppo-envs", "8", "--raw-steps", "5",
                         "--ppo-chunks", "1", "--set", "ppo.unroll_length=5"],
    "native_throughput": ["--envs", "8", "--steps", "5", "--rounds", "1", "--no-jax", "--set", "settle_steps=10"],
    "native_overhead": ["--envs", "8", "--steps", "5", "--rounds", "1", "--set", "settle_steps=10"],
    "backend_agreement": ["--env-ids", "FetchReach", "--steps", "2", "--envs", "2", "--set", "reward_type=dense"],
    # a whole expert episode on both backends (no shorter run exists): the slowest entry here
    "contact_parity": ["--env-id", "JacoLift", "--set", "fingertip_spheres=4"],
    "solver_settings": ["--env-id", "FetchReach", "--settings", "10/10,5/5", "--envs", "2", "--steps", "3",
                        "--set", "reward_type=dense"],
    "expert_success": ["--env-ids", "FetchReach", "--episodes", "2", "--set", "reward_type=dense"],
    "render_throughput": ["--scenes", "cheetah", "--batch", "2", "--mesh-configs", "40:2", "--no-reference",
                          "--set", "settle_steps=10"],
    "jaco_throughput": ["--mode", "cpu", "--env-ids", "JacoLift", "--envs", "2", "--step-budget", "8",
                        "--pixel-envs", "2", "--pixel-steps", "4", "--rounds", "1", "--set", "image_size=32"],
    "pixel_env_throughput": ["--env-ids", "CheetahRunPixels", "--envs", "2", "--step-budget", "4", "--rounds", "1",
                             "--no-reference", "--no-returns", "--set", "settle_steps=10"],
    "ddpg_throughput": ["--grad-steps", "2", "--batch", "8", "--envs", "2", "--horizons", "1",
                        "--linesearch-steps", "2", "--plan-batches", "0", "--set", "ddpg.tau=0.01"],
    "gail_throughput": ["--envs", "4", "--unroll", "4", "--chunks", "1", "--variants", "ppo_state,gail_state",
                        "--set", "gail.num_demos=2", "--set", "gail.ppo.num_updates_per_batch=1"],
    "gym_adapter": ["--env-ids", "PointMassEasy", "--envs", "4", "--step-budget", "64", "--rounds", "1"],
    "scan_conv": ["--rounds", "1", "--set", "batch=2", "--set", "image_size=16", "--set", "scan_length=2"],
    "exploration_throughput": ["--seeds", "2", "--num-envs", "2", "--repeats", "1", "--variants", "method=random",
                               "--demos", "4", "--parts", "collect,update", "--set", "exploration.model.lstm_size=8"],
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TINY))
def test_benchmark_runs_on_a_tiny_budget(name, tmp_path):
    out = tmp_path / f"{name}.json"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
               MUJOCO_GL="disable")
    proc = subprocess.run([sys.executable, "-m", f"benchmarks.{name}", *TINY[name], "--out", str(out)], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads(out.read_text())
    assert data["rows"], f"{name} wrote no rows"
    assert data["benchmark"] == name and data["command"].startswith(f"python -m benchmarks.{name}")


def test_every_cpu_benchmark_has_a_tiny_run():
    """A benchmark added to the ``cpu`` suite gets a tiny run here too."""
    sys.path.append(str(ROOT))
    from benchmarks.__main__ import SUITES

    modules = {s.module.rsplit(".", 1)[-1] for s in SUITES["cpu"].steps if s.module.startswith("benchmarks.")}
    assert modules - set(TINY) == set(), f"add a tiny run for {sorted(modules - set(TINY))}"
