"""Run folders never lose or mix data: the lock, interrupts (SIGINT, SIGTERM), a full disk,
damaged checkpoints (checksums, fallback), atomic writes and the CLI's exit codes.

Each fault test asserts that nothing is lost: the previous checkpoint restores and, after a
resume, ``metrics.csv`` holds every iteration exactly once.
"""

from __future__ import annotations

import csv
import errno
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mjxrl import checkpoint, cli, files, loops, run_folder

from conftest import small_run_args

CLI = [sys.executable, "-c", "import sys; from mjxrl.cli import main; sys.exit(main(sys.argv[1:]))"]
PER_ITERATION = 160  # env steps per iteration of small_run_args (8 envs x 10 steps x 2 minibatches)


def _iterations(out: pathlib.Path) -> list[int]:
    return [int(float(r["iteration"])) for r in csv.DictReader((out / "metrics.csv").open())]


def _leftovers(out: pathlib.Path) -> list[pathlib.Path]:
    """Partial files a failed write must not leave behind."""
    return [p for p in out.rglob("*") if ".tmp-" in p.name or "orbax-checkpoint-tmp" in p.name]


def _long_run(out: pathlib.Path, steps: int = PER_ITERATION * 2000) -> list[str]:
    args = small_run_args(out)
    args[args.index("--total-steps") + 1] = str(steps)
    return args


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> pathlib.Path:
    """One finished ``small_run_args`` run (iterations 2 and 4, a checkpoint each), trained once
    for the module; tests that start from a finished run copy it (:func:`_copy_run`) instead of
    training their own. Training itself is checked here and in the stale-lock test."""
    out = tmp_path_factory.mktemp("finished") / "run"
    assert cli.main(small_run_args(out)) == 0
    assert _iterations(out) == [2, 4] and checkpoint.all_steps(out / "checkpoints") == [2, 4]
    assert not (out / run_folder.LOCK_NAME).exists()
    return out


def _copy_run(finished: pathlib.Path, out: pathlib.Path) -> pathlib.Path:
    """A private copy of the module's finished run at ``out`` (``out`` may exist, empty)."""
    shutil.copytree(finished, out, dirs_exist_ok=True)
    return out


def _wait_for(predicate, proc: subprocess.Popen, what: str, timeout: float = 240) -> None:
    deadline = time.time() + timeout
    while not predicate():
        assert proc.poll() is None, f"the run ended before {what}: {proc.stderr.read()[-2000:]}"
        assert time.time() < deadline, f"no {what} within {timeout} s"
        time.sleep(0.2)


def test_a_second_writer_is_refused_while_the_first_trains(tmp_path, capsys):
    out = tmp_path / "run"
    first = subprocess.Popen(CLI + _long_run(out, PER_ITERATION * 40) + ["--seed", "1"], stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    _wait_for(lambda: (out / run_folder.LOCK_NAME).exists() and (out / run_folder.LOCK_NAME).stat().st_size, first,
              "lock")
    assert cli.main(small_run_args(out, "--seed", "2")) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert f"{out} is in use by another mjxrl run (pid {first.pid}" in err, err
    assert cli.main(small_run_args(out, "--seed", "2", "--overwrite")) == cli.EXIT_USAGE, "--overwrite is refused too"
    _, first_err = first.communicate(timeout=300)
    assert first.returncode == 0, first_err[-2000:]
    # the folder is the first run's alone: its config, each of its iterations once, its checkpoints
    assert json.loads((out / "config.json").read_text())["train"]["seed"] == 1
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert {r["seed"] for r in rows} == {"1"} and _iterations(out) == list(range(2, 41, 2))
    assert checkpoint.latest_step(out / "checkpoints") == 40
    assert not (out / run_folder.LOCK_NAME).exists(), "the lock is released on exit"
    assert cli.main(["eval", str(out), "--episodes", "2"]) == 0


def test_a_lock_left_by_a_dead_process_is_reported_and_taken_over(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (out / run_folder.LOCK_NAME).write_text(json.dumps({"pid": int(dead.stdout), "host": "h", "started": "then"}))
    assert cli.main(small_run_args(out)) == 0
    err = capsys.readouterr().err
    assert f"was locked by a run that did not exit cleanly (pid {int(dead.stdout)} on h" in err, err
    assert not (out / run_folder.LOCK_NAME).exists() and _iterations(out) == [2, 4]


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, cli.EXIT_SIGINT), (signal.SIGTERM, cli.EXIT_SIGTERM)])
def test_interrupt_checkpoints_says_how_to_resume_and_resumes(tmp_path, sig, code):
    out = tmp_path / "run"
    proc = subprocess.Popen(CLI + _long_run(out), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _wait_for(lambda: checkpoint.latest_step(out / "checkpoints") is not None, proc, "checkpoint")
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err[-2000:]
    assert f"Continue with: mjxrl train --resume {out}" in err and "Traceback" not in err, err[-2000:]
    # the chunk in flight finished and was checkpointed: the latest checkpoint has every logged row
    step = checkpoint.latest_step(out / "checkpoints")
    assert f"the last checkpoint is iteration {step}" in err
    assert _iterations(out)[-1] == step and json.loads((out / "config.json").read_text())["train"]["num_envs"] == 8
    assert not (out / run_folder.LOCK_NAME).exists()
    total = (step + 2) * PER_ITERATION
    assert cli.main(["train", "--resume", str(out), "--total-steps", str(total), "--quiet"]) == 0
    assert _iterations(out) == list(range(2, step + 3, 2)), "every iteration once after the resume"


def _resume_args(out: pathlib.Path, iterations: int) -> list[str]:
    return ["train", "--resume", str(out), "--total-steps", str(iterations * PER_ITERATION), "--quiet"]


def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def _orbax_enospc(self, *args, **kwargs):
    raise ValueError('RESOURCE_EXHAUSTED: Error writing "leaf_00000/0": No space left on device [os_error_code=28]')


@pytest.mark.parametrize("where", ["metrics", "checkpoint"])
def test_a_failed_write_is_one_line_and_loses_nothing(tmp_path, monkeypatch, capfd, where, finished_run):
    """A full disk injected at the metrics write (``os.replace`` in :mod:`mjxrl.files`) or inside
    orbax's save, after a first checkpoint. The real-disk version is the tmpfs test below."""
    out = _copy_run(finished_run, tmp_path / "run")
    csv_before = (out / "metrics.csv").read_bytes()
    with monkeypatch.context() as m:
        if where == "metrics":  # the first chunk's row after the resume (the first write rewrites the old rows)
            real, writes = os.replace, []

            def replace(src, dst):
                if str(dst).endswith("metrics.csv"):
                    writes.append(dst)
                    if len(writes) > 1:
                        _enospc()
                real(src, dst)

            m.setattr(files.os, "replace", replace)
        else:
            m.setattr(checkpoint.ocp.CheckpointManager, "save", _orbax_enospc)
        capfd.readouterr()
        assert cli.main(_resume_args(out, 8)) == cli.EXIT_FAILED
    err = capfd.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "No space left on device" in lines[0] and "Traceback" not in err, err
    assert (str(out / "metrics.csv") if where == "metrics" else "could not write checkpoint 6") in lines[0]
    assert not _leftovers(out), _leftovers(out)
    assert checkpoint.latest_step(out / "checkpoints") == 4, "the previous checkpoint is the newest"
    if where == "metrics":
        assert (out / "metrics.csv").read_bytes() == csv_before, "metrics.csv as it was"
    assert cli.main(_resume_args(out, 8)) == 0
    assert _iterations(out) == [2, 4, 6, 8]


def _mount_tmpfs(path: pathlib.Path, size: str) -> bool:
    path.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_a_full_disk_is_one_line_and_loses_nothing(tmp_path, finished_run):
    """A real full disk: a small tmpfs (needs root; the injected test above covers the rest)."""
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, "16m"):
        pytest.skip("cannot mount a tmpfs here (not root); the injected-error test covers the same paths")
    try:
        out = _copy_run(finished_run, disk / "run")
        filler = disk / "filler"
        # unbuffered: a buffered file would hold the bytes the last write could not place
        # and raise ENOSPC again when it is closed
        with open(filler, "wb", buffering=0) as f:  # fill the disk to the last byte
            try:
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
            except OSError:
                pass
        csv_before = (out / "metrics.csv").read_bytes()
        failed = subprocess.run(CLI + _resume_args(out, 8), capture_output=True, text=True, timeout=300)
        assert failed.returncode == cli.EXIT_FAILED, failed.stderr[-2000:]
        lines = [line for line in failed.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("mjxrl: error: ") and "space" in lines[0], failed.stderr[-3000:]
        assert not _leftovers(out) and (out / "metrics.csv").read_bytes() == csv_before
        filler.unlink()
        assert cli.main(_resume_args(out, 8)) == 0
        assert _iterations(out) == [2, 4, 6, 8]
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


def _damage(step_dir: pathlib.Path) -> None:
    """Overwrite 256 bytes in the middle of the checkpoint's largest data file."""
    data = max((p for p in step_dir.rglob("*") if p.is_file() and "/d/" in str(p)), key=lambda p: p.stat().st_size)
    with open(data, "r+b") as f:
        f.seek(data.stat().st_size // 2)
        f.write(np.random.default_rng(0).bytes(256))


def test_a_damaged_checkpoint_is_detected_and_the_newest_intact_one_used(tmp_path, capsys, finished_run):
    out = _copy_run(finished_run, tmp_path / "run")
    _damage(out / "checkpoints" / "4")
    setup, state = loops.load_run(out)  # eval path: falls back to 2, says so
    assert "checkpoint 4 in" in capsys.readouterr().err and int(state.iteration) == 2
    # bytes changed in stored (compressed) data fail either the checksum or the decompression
    with pytest.raises(checkpoint.CheckpointError, match="checkpoint 4 in .* is corrupt"):
        checkpoint.restore(out / "checkpoints", state)
    assert cli.main(["eval", str(out), "--episodes", "2"]) == 0
    assert "using checkpoint 2 instead" in capsys.readouterr().err
    # resuming moves the damaged step aside and trains it again
    assert cli.main(_resume_args(out, 6)) == 0
    assert ("moved it to" in capsys.readouterr().err
            and len(list((tmp_path / "run" / "checkpoints.damaged").iterdir())) == 1)
    assert _iterations(out) == [2, 4, 6] and checkpoint.all_steps(out / "checkpoints") == [2, 4, 6]
    for step in (2, 4, 6):
        _damage(out / "checkpoints" / str(step))
    assert cli.main(["eval", str(out)]) == cli.EXIT_FAILED
    assert "every checkpoint in" in capsys.readouterr().err


def test_content_that_does_not_match_its_checksum_is_refused(tmp_path, monkeypatch):
    state = {"w": np.arange(1000, dtype=np.float32), "b": np.ones(3, np.int32)}
    checkpoint.save(tmp_path, 1, state, {"iteration": 1})
    restored, _ = checkpoint.restore(tmp_path, state)
    np.testing.assert_array_equal(restored["w"], state["w"])
    # the stored content no longer matching its recorded checksum (silently altered data)
    monkeypatch.setattr(checkpoint, "checksum", lambda flat: "0" * 64)
    checkpoint.save(tmp_path, 2, state, {"iteration": 2})
    monkeypatch.undo()
    with pytest.raises(checkpoint.CheckpointError, match="checkpoint 2 in .* is corrupt .*does not match its checksum"):
        checkpoint.restore(tmp_path, state)
    restored, meta = checkpoint.restore(tmp_path, state, fallback=True)
    assert meta["iteration"] == 1 and meta["skipped"][0][0] == 2


def test_write_atomic_keeps_the_old_file_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "a.json"
    files.write_json(path, {"a": 1})

    def write_half(f):
        f.write('{"a": ')
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(files.WriteError, match=f"could not write {path}: No space left on device; free disk space"):
        files.write_atomic(path, write_half)
    assert json.loads(path.read_text()) == {"a": 1} and os.listdir(tmp_path) == ["a.json"]


def test_small_cli_promises(tmp_path, capsys, finished_run):
    out = tmp_path / "run"
    assert cli.main(_long_run(out, 100)) == cli.EXIT_USAGE
    assert "train.total_steps 100 is less than one iteration (160 env steps" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir()), "a refused run writes nothing"
    _copy_run(finished_run, out)  # as `train` into this (absent) folder leaves it: the fixture is that train
    assert cli.main(["train", "--resume", str(out), "--quiet"]) == 0
    assert f"the run in {out} is already complete (640 env steps" in capsys.readouterr().err
    assert _iterations(out) == [2, 4]
    cli._print_summary([{"seed": 0, "iteration": 4, "env_steps": 640, "episode_return": float("nan")}])
    assert "no episode ended in the last chunk" in capsys.readouterr().out
    assert cli.main(["eval", str(tmp_path / "nothing")]) == cli.EXIT_USAGE  # a path that is not a run
