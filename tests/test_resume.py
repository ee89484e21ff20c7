"""Reliability: exact resume, resume after SIGKILL, clear errors for bad checkpoints, seeds."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from mjxrl import checkpoint, loops
from mjxrl import config as config_lib

from conftest import SMALL_ENV, SMALL_PPO, SMALL_TRAIN


def _config(**train):
    return loops.make_config({**SMALL_TRAIN, **train}, SMALL_PPO, SMALL_ENV)


def _params(state):
    return [np.asarray(x) for x in jax.tree.leaves(state.learner.params)]


def test_resume_is_exact(tmp_path):
    cfg = _config(total_steps=640 * 2)  # 8 iterations = 4 chunks
    straight = loops.train(cfg, out_dir=tmp_path / "a", verbose=False)
    loops.train(cfg, out_dir=tmp_path / "b", verbose=False, stop_after_chunks=2)
    assert checkpoint.latest_step(tmp_path / "b" / "checkpoints") == 4
    resumed = loops.train(cfg, out_dir=tmp_path / "b", resume=True, verbose=False)
    for x, y in zip(_params(straight.state), _params(resumed.state)):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(straight.state.source[0].obs["state"], resumed.state.source[0].obs["state"])
    rows = (tmp_path / "b" / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 4, "metrics.csv holds each chunk once after resume"


def test_vmapped_seeds_match_separate_runs():
    both = loops.train(_config(seed=0, num_seeds=2), verbose=False)
    one = loops.train(_config(seed=1), verbose=False)
    for x, y in zip(_params(both.state), _params(one.state)):
        np.testing.assert_allclose(x[1], y, rtol=2e-4, atol=2e-5)
    r_both = [r for r in both.metrics if r["seed"] == 1]
    for a, b in zip(r_both, one.metrics):
        np.testing.assert_allclose(a["value_loss"], b["value_loss"], rtol=1e-3)


def test_corrupt_checkpoint_gives_clear_error(tmp_path):
    cfg = _config()
    loops.train(cfg, out_dir=tmp_path, verbose=False)
    steps = checkpoint.all_steps(tmp_path / "checkpoints")
    files = [p for s in steps for p in (tmp_path / "checkpoints" / str(s)).rglob("*")
             if p.is_file() and p.stat().st_size > 64 and "meta" not in str(p)]
    assert len(steps) == 2 and files
    for p in files:  # every checkpoint truncated: nothing to fall back to
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 3])
    with pytest.raises(checkpoint.CheckpointError, match="every checkpoint in .* is damaged .*corrupt, truncated"):
        loops.train(cfg, out_dir=tmp_path, resume=True, verbose=False)


def test_missing_checkpoint_gives_clear_error(tmp_path):
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint found"):
        checkpoint.restore(tmp_path / "nothing", {"a": np.zeros(2)})


def test_sigkill_then_resume(tmp_path):
    out = tmp_path / "run"
    sets = [f"env.{k}={v}" for k, v in SMALL_ENV.items()] + [
        f"ppo.{k}={json.dumps(list(v)) if isinstance(v, tuple) else v}" for k, v in SMALL_PPO.items()
    ]
    train = {**SMALL_TRAIN, "total_steps": 640 * 200}
    cmd = [sys.executable, "-m", "mjxrl.cli", "train", train.pop("env_id"), "--out", str(out), "--quiet"]
    cmd += [f"--set=train.{k}={v}" for k, v in train.items()] + [f"--set={s}" for s in sets]
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir or "")
    proc = subprocess.Popen(cmd, env=env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ckpts = out / "checkpoints"
    deadline = time.time() + 240
    while time.time() < deadline and (checkpoint.latest_step(ckpts) or 0) < 6:
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = checkpoint.latest_step(ckpts)
    assert killed_at is not None and killed_at >= 6, "the run checkpointed before the kill"
    cfg = loops.ExperimentConfig.from_json(json.loads((out / "config.json").read_text()))
    per_iter = loops.build(cfg).steps_per_iteration
    train_cfg = {**config_lib.to_dict(cfg.train), "total_steps": (killed_at + 2) * per_iter}
    cfg = loops.make_config(train_cfg, config_lib.to_dict(cfg.learner), cfg.env)
    resumed = loops.train(cfg, out_dir=out, resume=True, verbose=False)
    assert int(resumed.state.iteration) == killed_at + 2
    assert resumed.metrics[0]["iteration"] == killed_at + 2
