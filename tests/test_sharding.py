"""Several devices: sharded training matches one device; checkpoints move between device counts.

XLA fixes the number of CPU devices when JAX initialises, and this pytest process
already has one, so every multi-device check runs in one subprocess (this file run as
a script) with 4 fake CPU devices (``--xla_force_host_platform_device_count=4``); it
writes what it measured to a folder and the test compares. The default test uses
native physics (compiles in seconds; its host callback gathers the batch to one device,
while the policy, the update and the state stay sharded); the ``slow`` one repeats it on
MJX-JAX, where the physics state is sharded too (the accelerator path).
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

HERE = pathlib.Path(__file__).parent
DEVICES = 4


def _leaves(tree) -> list[np.ndarray]:
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(tree))]


def _save(path: pathlib.Path, **trees) -> None:
    np.savez(path, **{f"{name}/{i}": x for name, tree in trees.items() for i, x in enumerate(_leaves(tree))})


def _multi_device_checks(impl: str, out: pathlib.Path) -> None:
    """Runs in the subprocess: train on 4, 2 and 1 devices, move a checkpoint, write results.

    Every compile costs seconds on a 2-core CI machine (native-physics programs are never
    cache hits: their callbacks differ), so the reference runs reuse one compiled chunk
    per layout and start from one initial state placed on each mesh.
    """
    import jax

    from conftest import SMALL_ENV, SMALL_PPO, SMALL_TRAIN
    from mjxrl import checkpoint, loops

    assert jax.device_count() == DEVICES, jax.devices()
    # 8 envs: 2 per device; iterations of 160 steps, one per chunk (a checkpoint after each)
    base = {**SMALL_TRAIN, "impl": impl, "iterations_per_chunk": 1, "total_steps": 320}

    def cfg(**train):
        return loops.make_config({**base, **train}, SMALL_PPO, SMALL_ENV)

    def error(**train) -> str:
        try:
            loops.build(cfg(**train))
        except ValueError as exc:
            return str(exc)
        return ""

    res: dict = {
        "err_too_many": error(devices=8),
        "err_divisible": error(devices=4, num_envs=2),
        "default_devices": loops.build(cfg()).mesh.size,
    }
    # the whole loop on 4 devices for one chunk: train, log, checkpoint the sharded state
    four = loops.train(cfg(devices=DEVICES), out_dir=out / "four", verbose=False, stop_after_chunks=1)
    sharding = four.state.env_state.obs["state"].sharding
    res["env_spec"] = list(sharding.spec)
    res["env_devices"] = len(sharding.device_set)
    res["params_replicated"] = all(x.sharding.is_fully_replicated for x in jax.tree.leaves(four.state.learner))
    # one device from the same start: iterations 1 and 2
    setup1 = loops.build(cfg(devices=1))
    host = lambda tree: jax.tree.map(np.asarray, tree)  # noqa: E731 (device_get keeps some leaves on device)
    start = host(loops.init_states(setup1))
    chunk1 = loops.compile_chunk(setup1, 1, start)
    one1, m_one1 = chunk1(loops.place(setup1, start))
    one1_host = host(one1)
    one2, m_one2 = chunk1(one1)
    # the 4-device checkpoint restored on one device, then continued there
    restored, meta = checkpoint.restore(out / "four" / "checkpoints", start)
    res["restored_iteration"] = meta["iteration"]
    on_one = loops.place(setup1, restored)
    res["restored_devices"] = len(on_one.env_state.obs["state"].sharding.device_set)
    on_one2, m_on_one2 = chunk1(on_one)
    # seeds on 2 devices: two copies of the start under a seed axis, envs split on axis 1
    setup_s = loops.build(cfg(devices=2, num_seeds=2))
    seeds = loops.place(setup_s, jax.tree.map(lambda x: np.stack([x, x]), start))
    seeds1, m_seeds1 = loops.compile_chunk(setup_s, 2, seeds)(seeds)
    res["seed_env_spec"] = list(seeds1.env_state.obs["state"].sharding.spec)
    res["seed_env_devices"] = len(seeds1.env_state.obs["state"].sharding.device_set)
    res["metrics"] = {"four1": four.metrics[0], "one1": m_one1, "one2": m_one2, "on_one2": m_on_one2,
                      "seed0": jax.tree.map(lambda x: x[0], m_seeds1), "seed1": jax.tree.map(lambda x: x[1], m_seeds1)}
    res["metrics"] = jax.tree.map(float, res["metrics"])
    _save(out / "states.npz", four1=four.state, one1=one1_host, restored=restored, one2=one2, on_one2=on_one2,
          seed0=jax.tree.map(lambda x: x[0], seeds1), seed1=jax.tree.map(lambda x: x[1], seeds1))
    (out / "result.json").write_text(json.dumps(res))


def _run_checks(impl: str, tmp_path: pathlib.Path, timeout: int):
    import jax

    env = dict(
        os.environ,
        XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={DEVICES}".strip(),
        JAX_PLATFORMS="cpu",
        JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir or "",
        TF_CPP_MIN_LOG_LEVEL="2",  # XLA warns about the native callback's gather on every compile
    )
    proc = subprocess.run([sys.executable, __file__, impl, str(tmp_path)], env=env, cwd=HERE, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-4000:]
    res = json.loads((tmp_path / "result.json").read_text())
    raw = np.load(tmp_path / "states.npz")
    states: dict[str, list[np.ndarray]] = {}
    for key in sorted(raw.files, key=lambda k: (k.split("/")[0], int(k.split("/")[1]))):
        states.setdefault(key.split("/")[0], []).append(raw[key])
    return res, states


def _close(a: list[np.ndarray], b: list[np.ndarray], what: str, rtol: float = 1e-4, atol: float = 1e-6) -> None:
    assert len(a) == len(b), what
    for i, (x, y) in enumerate(zip(a, b)):
        if x.dtype == np.uint32 and x.ndim and x.shape[-1] % 2 == 0 and not np.array_equal(x, y):
            # native physics keeps its float64 state as uint32 pairs: compare the doubles
            x, y = np.ascontiguousarray(x).view(np.float64), np.ascontiguousarray(y).view(np.float64)
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=rtol, atol=atol, err_msg=f"{what}, leaf {i}")
        else:
            np.testing.assert_array_equal(x, y, err_msg=f"{what}, leaf {i}")


def _check(res: dict, states: dict[str, list[np.ndarray]]) -> None:
    assert "only 4 cpu device(s) exist; use --devices 4" in res["err_too_many"], res["err_too_many"]
    assert "num_envs = 2 must be divisible by the 4 devices" in res["err_divisible"], res["err_divisible"]
    assert res["env_spec"] == ["envs"] and res["env_devices"] == DEVICES
    assert res["params_replicated"]
    assert res["seed_env_spec"] == [None, "envs"] and res["seed_env_devices"] == 2
    assert res["restored_iteration"] == 1 and res["restored_devices"] == 1
    # the checkpoint written on 4 devices restores exactly on 1
    for x, y in zip(states["four1"], states["restored"]):
        np.testing.assert_array_equal(x, y)
    # (a) 4 devices = 1 device with the same global batch (up to float reduction order)
    _close(states["four1"], states["one1"], "4 devices vs 1, iteration 1")
    # (b) continuing the 4-device checkpoint on 1 device = never having left 1 device
    _close(states["on_one2"], states["one2"], "resumed on 1 vs 1 throughout, iteration 2")
    # seeds x devices: each seed of a 2-seed run on 2 devices = the 1-device run
    _close(states["seed0"], states["one1"], "seed 0 on 2 devices vs 1", rtol=2e-4, atol=2e-5)
    _close(states["seed1"], states["one1"], "seed 1 on 2 devices vs 1", rtol=2e-4, atol=2e-5)
    m = res["metrics"]
    for name, ref in (("four1", "one1"), ("on_one2", "one2"), ("seed0", "one1"), ("seed1", "one1")):
        for k in ("policy_loss", "value_loss", "entropy", "kl", "grad_norm", "nan_resets"):
            np.testing.assert_allclose(m[name][k], m[ref][k], rtol=1e-3, atol=1e-6, err_msg=f"{name} vs {ref}: {k}")


def test_devices_flag_errors_name_the_fix(capsys):
    from mjxrl import cli

    from conftest import SMALL_ENV

    sets = sum((["--set", f"env.{k}={v}"] for k, v in SMALL_ENV.items()), [])
    assert cli.main(["train", "PointMassEasy", "--devices", "64", "--out", "unused", "--quiet", *sets]) == 2
    assert "train.devices = 64 but only 1 cpu device(s) exist; use --devices 1" in capsys.readouterr().err
    assert cli.main(["train", "PointMassEasy", "--devices", "-1", "--quiet"]) == 2
    assert "train.devices must be >= 0" in capsys.readouterr().err


def test_sharded_training_and_checkpoints_native(tmp_path):
    _check(*_run_checks("native", tmp_path, timeout=300))


@pytest.mark.slow
def test_sharded_training_and_checkpoints_mjx_jax(tmp_path):
    _check(*_run_checks("jax", tmp_path, timeout=1200))


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    _multi_device_checks(sys.argv[1], pathlib.Path(sys.argv[2]))
