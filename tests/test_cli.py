"""The ``mjxrl`` command line: list, help, errors, train + eval on a tiny run."""

from __future__ import annotations

import csv

import pytest

from mjxrl import cli

from conftest import SMALL_ENV, SMALL_PPO, SMALL_TRAIN


def test_list_prints_registered_envs(capsys):
    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out
    assert "CheetahRun" in out and "PointMassEasy" in out


@pytest.mark.parametrize("cmd", [["--help"], ["train", "--help"], ["eval", "--help"], ["list", "--help"]])
def test_help(cmd, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(cmd)
    assert exc.value.code == 0
    assert "usage: mjxrl" in capsys.readouterr().out


def test_unknown_env_and_key_are_clear_errors(capsys):
    assert cli.main(["train", "NoSuchEnv"]) == 2
    assert "unknown env 'NoSuchEnv'; valid:" in capsys.readouterr().err
    assert cli.main(["train", "PointMassEasy", "--set", "ppo.lr=1"]) == 2
    assert "unknown ppo key(s) lr; valid: unroll_length" in capsys.readouterr().err


def test_train_then_eval(tmp_path, capsys):
    sets = [f"env.{k}={v}" for k, v in SMALL_ENV.items()]
    sets += [f"ppo.{k}={list(v) if isinstance(v, tuple) else v}" for k, v in SMALL_PPO.items()]
    sets += [f"train.iterations_per_chunk={SMALL_TRAIN['iterations_per_chunk']}", "train.eval_envs=4"]
    args = ["train", "PointMassEasy", "--num-envs", "8", "--total-steps", "640", "--seeds", "2", "--out", str(tmp_path)]
    args += sum((["--set", s] for s in sets), [])
    assert cli.main(args + ["--quiet", "--compile-cache", "none"]) == 0
    for name in ("config.json", "metrics.csv", "curve.png"):
        assert (tmp_path / name).exists(), name
    assert list((tmp_path / "tb").iterdir()), "TensorBoard events written"
    assert list((tmp_path / "checkpoints").iterdir())
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert {r["seed"] for r in rows} == {"0", "1"}
    assert all(r["eval_return"] not in ("", "nan") for r in rows[-2:]), "final evaluation recorded per seed"
    capsys.readouterr()
    assert cli.main(["eval", str(tmp_path), "--episodes", "4"]) == 0
    out = capsys.readouterr().out
    assert out.count("return mean") == 2


def test_compile_cache_flag(tmp_path, monkeypatch):
    import jax

    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("MJXRL_COMPILE_CACHE", "none")
    before = jax.config.jax_compilation_cache_dir
    try:
        assert cli.enable_compile_cache(None) is None, "$MJXRL_COMPILE_CACHE=none turns the default off"
        assert jax.config.jax_compilation_cache_dir == before
        target = tmp_path / "cache"
        assert cli.enable_compile_cache(str(target)) == str(target)
        assert target.is_dir() and jax.config.jax_compilation_cache_dir == str(target)
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "theirs"))
        assert cli.enable_compile_cache(str(target)) == str(tmp_path / "theirs"), "JAX's own setting wins"
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
