"""Client of the gymnasium-robotics reference oracle (``tests/oracle_robotics.py``) and
its pytest fixtures, shared by the Fetch and HandReach parity tests.

The oracle venv is ``$MJXRL_ORACLE_PYTHON`` if set, else ``~/.cache/mjxrl/oracle-venv``,
created on first use with ``mujoco==3.3.7`` and ``gymnasium-robotics==1.4.2`` (network
needed once).
"""

from __future__ import annotations

import io
import os
import pathlib
import shutil
import struct
import subprocess
import sys
import tempfile

import numpy as np
import pytest

ORACLE_SCRIPT = pathlib.Path(__file__).with_name("oracle_robotics.py")
ORACLE_PINS = ("mujoco==3.3.7", "gymnasium-robotics==1.4.2")
CACHED_VENV = pathlib.Path.home() / ".cache" / "mjxrl" / "oracle-venv"


def _venv_python(venv: pathlib.Path) -> pathlib.Path:
    return venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def _create_venv(venv: pathlib.Path) -> None:
    """Build the oracle venv in a sibling temp folder and move it into place (atomic,
    so an interrupted build never leaves a half venv at ``venv``)."""
    venv.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="oracle-venv-", dir=venv.parent))
    try:
        subprocess.run([sys.executable, "-m", "venv", str(tmp)], check=True, capture_output=True, text=True)
        # the venv's python lives under tmp; venv scripts hard-code their path, so the
        # pip console script is avoided: `python -m pip` works after the move too
        subprocess.run([str(_venv_python(tmp)), "-m", "pip", "install", "-q", *ORACLE_PINS],
                       check=True, capture_output=True, text=True)
        tmp.rename(venv)
    except subprocess.CalledProcessError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise RuntimeError(f"{' '.join(map(str, e.cmd))} failed (rc {e.returncode}):\n{e.stdout}\n{e.stderr}") from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _send(proc, arrays: dict) -> None:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    data = buf.getvalue()
    proc.stdin.write(struct.pack("<Q", len(data)) + data)
    proc.stdin.flush()


def _receive(proc) -> dict:
    header = proc.stdout.read(8)
    if len(header) < 8:
        raise RuntimeError("the oracle process exited")
    (n,) = struct.unpack("<Q", header)
    with np.load(io.BytesIO(proc.stdout.read(n)), allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    if "error" in out:
        raise RuntimeError(f"oracle error:\n{out['error']}")
    return out


class Oracle:
    """Client of ``oracle_robotics.py`` (one process, one set of envs at a time)."""

    def __init__(self, python: str):
        self._stderr = tempfile.TemporaryFile()
        env = dict(os.environ, MUJOCO_GL="disable", OMP_NUM_THREADS="1")
        env.pop("PYTHONPATH", None)
        self.proc = subprocess.Popen([python, str(ORACLE_SCRIPT)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self._stderr, env=env)

    def call(self, cmd: str, **arrays) -> dict:
        try:
            _send(self.proc, {"cmd": np.array(cmd), **arrays})
            return _receive(self.proc)
        except (BrokenPipeError, RuntimeError) as e:
            self._stderr.seek(0)
            raise RuntimeError(f"{e}\noracle stderr:\n{self._stderr.read().decode(errors='replace')[-4000:]}") from e

    def reset(self, env_id: str, num_envs: int, seed: int) -> dict:
        return self.call("reset", env_id=np.array(env_id), num_envs=np.array(num_envs), seed=np.array(seed))

    def sample(self, env_id: str, num: int, seed: int) -> dict:
        return self.call("sample", env_id=np.array(env_id), num_envs=np.array(num), seed=np.array(seed))

    def step(self, action: np.ndarray) -> dict:
        return self.call("step", action=np.asarray(action, np.float64))

    def replay(self, actions: np.ndarray) -> dict:
        return self.call("replay", actions=np.asarray(actions, np.float64))

    def close(self) -> None:
        try:
            self.call("close")
        except Exception:
            pass
        self.proc.wait(timeout=10)
        self._stderr.close()


def ensure_oracle_python() -> str:
    """The oracle venv's python (``$MJXRL_ORACLE_PYTHON``, else the cached venv, made on
    first use): for scripts outside pytest, e.g. ``benchmarks/fidelity.py``."""
    python = os.environ.get("MJXRL_ORACLE_PYTHON")
    if python:
        return python
    if not _venv_python(CACHED_VENV).exists():
        _create_venv(CACHED_VENV)
    return str(_venv_python(CACHED_VENV))


@pytest.fixture(scope="module")
def oracle_python() -> str:
    """The oracle venv's python: ``$MJXRL_ORACLE_PYTHON``, else the cached venv (made
    on first use). Fails, never skips, when it cannot be had."""
    python = os.environ.get("MJXRL_ORACLE_PYTHON")
    if python:
        source = "MJXRL_ORACLE_PYTHON"
    else:
        source = str(CACHED_VENV)
        if not _venv_python(CACHED_VENV).exists():
            try:
                _create_venv(CACHED_VENV)
            except Exception as e:  # noqa: BLE001
                pytest.fail(
                    f"could not create the gymnasium-robotics reference-oracle venv at {CACHED_VENV} "
                    f"(python -m venv + pip install {' '.join(ORACLE_PINS)}): {e}\n"
                    "Point MJXRL_ORACLE_PYTHON at a python with those packages, or set MJXRL_SKIP_ORACLE=1 to skip.",
                    pytrace=False,
                )
        python = str(_venv_python(CACHED_VENV))
    check = subprocess.run([python, str(ORACLE_SCRIPT), "--selftest"], capture_output=True, timeout=300)
    if check.returncode != 0:
        pytest.fail(f"the oracle python from {source} ({python}) does not run the gymnasium-robotics reference:\n"
                    f"{check.stderr.decode(errors='replace')[-3000:]}", pytrace=False)
    (n,) = struct.unpack("<Q", check.stdout[:8])
    with np.load(io.BytesIO(check.stdout[8 : 8 + n])) as z:
        versions = {k: str(z[k]) for k in z.files}
    if versions["gymnasium_robotics"] != "1.4.2":
        pytest.fail(f"oracle at {python} has gymnasium-robotics {versions['gymnasium_robotics']}, need 1.4.2 "
                    "(Fetch v4 and HandReach v3 as envs/ were written against)", pytrace=False)
    return python


@pytest.fixture(scope="module")
def oracle(oracle_python):
    o = Oracle(oracle_python)
    yield o
    o.close()


# -- sampling statistics --------------------------------------------------------------

P_FALSE = 1e-6  # per compared statistic; the bounds below fail a correct env this rarely


def mean_tol(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """5 standard errors of the difference of two sample means (P(false alarm) ~6e-7)."""
    return 5.0 * np.sqrt(a.var(axis=0) / len(a) + b.var(axis=0) / len(b))


def extreme_tol(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bound on |min_a - min_b| (and max): for n uniform draws over a range of width w
    the sample minimum lies within w ln(1/p) / n of the true one with probability 1 - p
    (P(gap > t) = (1 - t/w)^n). Rejection sampling only raises the density at the
    edges, so this stays conservative for the object placement."""
    w = np.maximum(a.max(axis=0) - a.min(axis=0), b.max(axis=0) - b.min(axis=0))
    n = min(len(a), len(b))
    return w * np.log(1.0 / P_FALSE) / n


def compare_samples(name: str, ours: np.ndarray, ref: np.ndarray, failures: list) -> None:
    ours, ref = np.atleast_2d(ours.T).T, np.atleast_2d(ref.T).T
    mt, et = mean_tol(ours, ref), extreme_tol(ours, ref)
    stats = {"mean": (ours.mean(0), ref.mean(0), mt), "min": (ours.min(0), ref.min(0), et),
             "max": (ours.max(0), ref.max(0), et)}
    for stat, (a, b, t) in stats.items():
        print(f"  {name:14s} {stat:4s} ours {np.array2string(a, precision=4)} ref {np.array2string(b, precision=4)} "
              f"tol {np.array2string(t, precision=4)}")
        if not np.all(np.abs(a - b) <= t):
            failures.append(f"{name} {stat}: ours {a} ref {b} (tol {t})")
