"""The ``mjxrl`` command line: list, help, errors, train + eval on a tiny run."""

from __future__ import annotations

import csv

import pytest

from mjxrl import cli

from conftest import SMALL_ENV, SMALL_PPO, SMALL_TRAIN, small_run_args as _small_run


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


def test_existing_run_folder_is_refused_unless_resumed_or_overwritten(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(_small_run(out)) == 0
    rows = (out / "metrics.csv").read_text()
    assert cli.main(_small_run(out)) == 2
    assert f"{out} already holds a run; continue it with `mjxrl train --resume {out}`" in capsys.readouterr().err
    assert (out / "metrics.csv").read_text() == rows, "a refused run leaves the folder as it was"
    assert cli.main(_small_run(out, "--overwrite")) == 0
    (aside,) = tmp_path.glob("run.old-*")
    assert (aside / "metrics.csv").read_text() == rows and (out / "metrics.csv").exists()


def test_refused_resume_names_the_conflict_and_keeps_the_config(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(_small_run(out)) == 0
    saved = (out / "config.json").read_bytes()
    capsys.readouterr()
    assert cli.main(["train", "--resume", str(out), "--num-envs", "16", "--quiet", "--compile-cache", "none"]) == 2
    err = capsys.readouterr().err
    assert "train.num_envs: 8 (saved) -> 16 (requested)" in err, err
    assert (out / "config.json").read_bytes() == saved, "a refused resume does not rewrite config.json"
    assert cli.main(["eval", str(out), "--episodes", "2"]) == 0  # the folder still evaluates


@pytest.mark.parametrize("kv,message", [
    ("ppo.learning_rate=abc", "bad value 'abc' for ppo.learning_rate: expected a number"),
    ("ppo.policy_hidden=abc", "bad value 'abc' for ppo.policy_hidden: expected a list"),
    ("train.num_envs=7.9", "bad value '7.9' for train.num_envs: expected an integer"),
])
def test_bad_set_values_name_the_key_and_type(kv, message, capsys):
    assert cli.main(["train", "PointMassEasy", "--set", kv]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("text,message", [("{\"train\": {", "is not valid JSON"), ("{}", "holds no train.env_id")])
def test_broken_config_json_is_one_clear_line(tmp_path, text, message, capsys):
    (tmp_path / "config.json").write_text(text)
    assert cli.main(["eval", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "config.json") in err and message in err and "Traceback" not in err


def test_out_that_is_a_file_and_resume_with_another_out_are_refused(tmp_path, capsys):
    target = tmp_path / "afile"
    target.write_text("not a folder")
    assert cli.main(_small_run(target)) == 2
    assert f"--out {target} is a file, not a folder" in capsys.readouterr().err
    assert cli.main(["train", "--resume", str(tmp_path / "a"), "--out", str(tmp_path / "b")]) == 2
    assert "drop --out" in capsys.readouterr().err


def test_info_describes_one_env(capsys):
    assert cli.main(["info", "PointMassEasy"]) == 0
    out = capsys.readouterr().out
    for part in ("observations: state float32[4]", "actions: float32[2] in [-1, 1]",
                 "episode: 1000 control steps of 0.02 s (20 s)", "impl auto -> native here", "solver_iterations = 100"):
        assert part in out, (part, out)
    assert cli.main(["info", "NoSuchEnv"]) == 2
    err = capsys.readouterr().err
    assert "unknown env 'NoSuchEnv'; valid: " in err and "PointMassEasy" in err
    assert cli.main(["list"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split() == ["env", "episode", "steps", "task"]
    assert any(line.startswith("CheetahRunPixels") and "by protocol" in line for line in table)


def test_progress_is_lines_off_a_terminal_and_a_bar_on_request(monkeypatch):
    import io

    from mjxrl import progress

    stream = io.StringIO()
    p = progress.Progress(100, "job", stream=stream)
    p.update(50, "half way", "ignored off a terminal")
    p.close()
    assert stream.getvalue() == "half way\n" and not p.is_bar
    monkeypatch.setenv("MJXRL_PROGRESS", "bar")
    stream = io.StringIO()
    with progress.Progress(100, "job", stream=stream) as p:
        assert p.is_bar
        p.update(50, "half way", "return 1.5 | ETA 0m10s")
        p.write("a message")
    text = stream.getvalue()
    assert "job:  50%" in text and "return 1.5 | ETA 0m10s" in text and "a message" in text
    assert "half way" not in text
    quiet = io.StringIO()
    progress.Progress(100, "job", stream=quiet, enabled=False).update(50, "x", "y")
    assert quiet.getvalue() == ""
    monkeypatch.setenv("MJXRL_PROGRESS", "fancy")
    with pytest.raises(ValueError, match="MJXRL_PROGRESS='fancy' is not a progress mode; valid: auto, bar, lines"):
        progress.Progress(1, "job", stream=io.StringIO())


def test_mjx_jax_runs_get_the_cpu_xla_flag_and_others_do_not():
    asks = cli._asks_for_mjx_jax
    assert asks(["train", "PegInsertion", "--impl", "jax"]) and asks(["train", "X", "--impl=jax"])
    assert asks(["train", "X", "--set", "env.impl=jax"]) and asks(["demos", "collect", "X", "--impl", "jax"])
    assert not asks(["train", "CheetahRun"]) and not asks(["train", "X", "--impl", "native"])
