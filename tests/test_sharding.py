"""Several devices: sharded training matches one device; checkpoints move between device counts.

XLA fixes the number of CPU devices when JAX initialises, and this pytest process
already has one, so every multi-device check runs in one subprocess (this file run as
a script) with 4 fake CPU devices (``--xla_force_host_platform_device_count=4``); it
writes what it measured to a folder and the test compares. The whole loop
(``loops.train`` with logging and resume) is the same code on any mesh; its
one-device runs are tested in ``test_resume.py``. The default test uses
native physics (compiles in seconds; its host callback gathers the batch to one device,
while the policy, the update and the state stay sharded); the ``slow`` one repeats it on
MJX-JAX, where the physics state is sharded too (the accelerator path).
"""

from __future__ import annotations

import json
import os
import pathlib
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
    """Runs in the subprocess: train on 4 devices (with a seed axis) and on 1, move a checkpoint.

    Every compile costs about ten seconds on a 2-core CI machine, so there are three:
    one device (init and chunk) and 2 seeds on 4 devices, both seeds starting from the
    one-device start (placed on the mesh, no second init), so that each must match the
    one-device run.
    """
    import jax

    from conftest import SMALL_ENV, SMALL_PPO, SMALL_TRAIN
    from mjxrl import checkpoint, loops

    assert jax.device_count() == DEVICES, jax.devices()
    # 8 envs: 2 per device; iterations of 160 steps, one per chunk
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
    host = lambda tree: jax.tree.map(np.asarray, tree)  # noqa: E731 (device_get keeps some leaves on device)
    seed_axis = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    # one device: iterations 1 and 2
    setup1 = loops.build(cfg(devices=1))
    start = host(loops.init_states(setup1))
    chunk1 = loops.compile_chunk(setup1, 1, start)
    one1, m_one1 = chunk1(loops.place(setup1, start))
    one1_host = host(one1)
    one2, m_one2 = chunk1(one1)
    # 4 devices, 2 seeds (two copies of the start): envs sharded on axis 1, the learner replicated
    setup4 = loops.build(cfg(devices=DEVICES, num_seeds=2))
    four0 = loops.place(setup4, jax.tree.map(lambda x: np.stack([x, x]), start))
    four1, m_four1 = loops.compile_chunk(setup4, 2, four0)(four0)
    sharding = four1.source[0].obs["state"].sharding
    res["env_spec"] = list(sharding.spec)
    res["env_devices"] = len(sharding.device_set)
    res["params_replicated"] = all(x.sharding.is_fully_replicated for x in jax.tree.leaves(four1.learner))
    # the sharded state checkpointed, restored on one device (seed 0) and continued there
    checkpoint.save(out / "ckpt", 1, four1, {"iteration": 1})
    restored, _ = checkpoint.restore(out / "ckpt", host(four1))
    on_one = loops.place(setup1, seed_axis(restored, 0))
    res["restored_devices"] = len(on_one.source[0].obs["state"].sharding.device_set)
    on_one2, m_on_one2 = chunk1(on_one)
    res["metrics"] = jax.tree.map(float, {"one1": m_one1, "one2": m_one2, "on_one2": m_on_one2,
                                          "four1_seed0": seed_axis(m_four1, 0), "four1_seed1": seed_axis(m_four1, 1)})
    _save(out / "states.npz", four1=four1, restored=restored, one1=one1_host, one2=one2, on_one2=on_one2,
          four1_seed0=seed_axis(four1, 0), four1_seed1=seed_axis(four1, 1))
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
    assert res["default_devices"] == 1, "native physics: devices=0 means one device"
    assert res["env_spec"] == [None, "envs"] and res["env_devices"] == DEVICES
    assert res["params_replicated"]
    assert res["restored_devices"] == 1
    # the checkpoint written on 4 devices restores exactly
    for x, y in zip(states["four1"], states["restored"]):
        np.testing.assert_array_equal(x, y)
    # (a) each seed on 4 devices = the 1-device run with the same global batch (up to float
    # reduction order; the seed vmap's tolerance as in test_resume)
    for seed in (0, 1):
        _close(states[f"four1_seed{seed}"], states["one1"], f"seed {seed} on 4 devices vs 1", rtol=2e-4, atol=2e-5)
    # (b) continuing the 4-device checkpoint on 1 device = never having left 1 device
    _close(states["on_one2"], states["one2"], "resumed on 1 vs 1 throughout, iteration 2", rtol=2e-4, atol=2e-5)
    m = res["metrics"]
    for name, ref in (("four1_seed0", "one1"), ("four1_seed1", "one1"), ("on_one2", "one2")):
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
