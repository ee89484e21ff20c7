"""MuJoCo's own OpenGL renderer (``mujoco.Renderer``) on the host, in a short-lived worker process.

MuJoCo picks its OpenGL backend once, when ``mujoco`` is first imported (``MUJOCO_GL``), and
mjxrl imports it at start-up without asking for one (the tests even turn it off), so this
process cannot switch to a headless backend later. A worker that imports only ``mujoco``
and ``numpy`` (about half a second) can: it runs with ``MUJOCO_GL=egl`` unless the user chose
a backend, and a GL driver that fails or crashes takes down the worker, not the caller
(e.g. a training run writing videos).

The client writes the model to an ``.mjb`` and the states to an ``.npz`` in a temporary
folder; the worker sets each state (``qpos``, ``qvel``, mocap poses), runs ``mj_forward``,
renders one camera and writes the frames back as one ``.npy``.

    python -P mjxrl/gl_render.py FOLDER      # render FOLDER/states.npz -> FOLDER/frames.npy
    python -P mjxrl/gl_render.py --probe     # exit 0 if an OpenGL context can be made
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import platform
import subprocess
import sys
import tempfile
import warnings
from typing import Any, Iterator

import numpy as np

# The worker's exit status when no OpenGL context could be made (its stderr says why);
# any other failure is a plain error.
NO_CONTEXT_EXIT = 3
FREE_CAMERA = -1  # MuJoCo's free camera (mjv_defaultFreeCamera), for models without cameras
_OFF = ("disable", "disabled", "off", "false", "0")
_DEFAULT = ("", "enable", "enabled", "on", "true", "1")


class GLUnavailable(RuntimeError):
    """No OpenGL context can be made here; the message says why and what to do."""


def backend() -> str | None:
    """The ``MUJOCO_GL`` the worker runs with: the user's choice, else ``egl`` (headless) on
    Linux, else MuJoCo's platform default (``""``); ``None`` when the user turned GL off."""
    gl = os.environ.get("MUJOCO_GL", "").strip().lower()
    if gl in _OFF:
        return None
    if gl in _DEFAULT:
        return "egl" if platform.system() == "Linux" else ""
    return gl


def _worker_env(gl: str) -> dict[str, str]:
    env = dict(os.environ, MUJOCO_GL=gl)
    if gl in ("egl", "osmesa"):  # PyOpenGL must load the same platform, or mujoco.egl refuses to import
        env["PYOPENGL_PLATFORM"] = gl
    return env


@contextlib.contextmanager
def child_processes() -> Iterator[None]:
    """Silence JAX's warning about ``os.fork()`` while starting child processes (this worker,
    imageio's ffmpeg): ``subprocess`` forks and execs at once, in C, so the child never runs
    Python, let alone JAX's threads, and cannot deadlock the way the warning fears."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        yield


def _run_worker(args: list[str], gl: str, timeout: float) -> subprocess.CompletedProcess:
    # -P: the script's folder (mjxrl/, which holds a logging.py) stays off sys.path, so the
    # worker imports the standard library's modules, not the package's
    cmd = [sys.executable, "-P", os.path.abspath(__file__), *args]
    with child_processes():
        return subprocess.run(cmd, env=_worker_env(gl), cwd=tempfile.gettempdir(), capture_output=True, text=True,
                              timeout=timeout)


def _last_line(text: str) -> str:
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return lines[-1] if lines else "no output"


@functools.lru_cache(maxsize=4)
def _probe(gl: str) -> str | None:
    try:
        res = _run_worker(["--probe"], gl, timeout=120)
    except subprocess.TimeoutExpired:
        return f"creating an OpenGL context (MUJOCO_GL={gl}) did not finish in 120 s"
    if res.returncode == 0:
        return None
    return f"no OpenGL context (MUJOCO_GL={gl}): {_last_line(res.stderr)}"


def unavailable_reason() -> str | None:
    """Why MuJoCo's renderer cannot run here (one line), or ``None`` when it can.

    Probes once per process and ``MUJOCO_GL`` value (a worker creates a tiny context).
    """
    gl = backend()
    if gl is None:
        return f"MUJOCO_GL={os.environ.get('MUJOCO_GL')} turns OpenGL off (unset it or set MUJOCO_GL=egl)"
    return _probe(gl)


def render_states(mj_model: Any, qpos: np.ndarray, qvel: np.ndarray, camera: int, height: int, width: int,
                  mocap_pos: np.ndarray | None = None, mocap_quat: np.ndarray | None = None) -> np.ndarray:
    """Frames uint8[N, H, W, 3] of N states of ``mj_model`` seen from ``camera`` (an index;
    :data:`FREE_CAMERA` for MuJoCo's free camera), rendered by ``mujoco.Renderer``.

    Args:
      mj_model: the host ``MjModel`` the states belong to.
      qpos, qvel: [N, nq], [N, nv].
      mocap_pos, mocap_quat: [N, nmocap, 3], [N, nmocap, 4] for models with mocap bodies.

    Raises:
      GLUnavailable: no OpenGL context can be made (the message has the worker's reason).
      RuntimeError: the worker failed otherwise (its last error line).
    """
    import mujoco

    gl = backend()
    if gl is None:
        raise GLUnavailable(unavailable_reason())
    qpos = np.asarray(qpos, np.float64)
    with tempfile.TemporaryDirectory(prefix="mjxrl-gl-") as tmp:
        mujoco.mj_saveModel(mj_model, os.path.join(tmp, "model.mjb"))
        states = {"qpos": qpos, "qvel": np.asarray(qvel, np.float64)}
        if mocap_pos is not None:
            states.update(mocap_pos=np.asarray(mocap_pos, np.float64), mocap_quat=np.asarray(mocap_quat, np.float64))
        meta = {"camera": int(camera), "height": int(height), "width": int(width)}
        np.savez(os.path.join(tmp, "states.npz"), meta=np.array(json.dumps(meta)), **states)
        # software GL (Mesa's llvmpipe) is slow on a busy CPU: the budget grows with the frame count
        timeout = 120 + 1.0 * len(qpos)
        try:
            res = _run_worker([tmp], gl, timeout)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"MuJoCo's renderer did not finish {len(qpos)} frames in {timeout:.0f} s") from None
        if res.returncode == NO_CONTEXT_EXIT:
            raise GLUnavailable(f"no OpenGL context (MUJOCO_GL={gl}): {_last_line(res.stderr)}")
        if res.returncode:
            raise RuntimeError(f"MuJoCo's renderer failed (MUJOCO_GL={gl}, exit {res.returncode}): "
                               f"{_last_line(res.stderr)}")
        return np.load(os.path.join(tmp, "frames.npy"))


# --- the worker ------------------------------------------------------------------------------


def _renderer(mujoco, model, height: int, width: int):
    """A ``mujoco.Renderer``, or exit with :data:`NO_CONTEXT_EXIT` when no GL context can be made."""
    # the offscreen buffer bounds the image size; this copy of the model is the worker's own
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as exc:  # EGL/OSMesa/GLFW errors differ by backend; all mean "no context"
        print(f"{type(exc).__name__}: {exc}".replace("\n", " "), file=sys.stderr)
        sys.exit(NO_CONTEXT_EXIT)


def _serve(folder: str) -> None:
    import mujoco

    model = mujoco.MjModel.from_binary_path(os.path.join(folder, "model.mjb"))
    with np.load(os.path.join(folder, "states.npz")) as f:
        states = {k: f[k] for k in f.files}
    meta = json.loads(str(states.pop("meta")))
    n, h, w = len(states["qpos"]), meta["height"], meta["width"]
    data = mujoco.MjData(model)
    frames = np.lib.format.open_memmap(os.path.join(folder, "frames.npy"), mode="w+", dtype=np.uint8,
                                       shape=(n, h, w, 3))
    with _renderer(mujoco, model, h, w) as r:
        for i in range(n):
            for name, values in states.items():
                getattr(data, name)[:] = values[i]
            mujoco.mj_forward(model, data)
            r.update_scene(data, meta["camera"])
            frames[i] = r.render()
    frames.flush()


def _probe_context() -> None:
    import mujoco

    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='0.1'/></worldbody></mujoco>")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with _renderer(mujoco, model, 8, 8) as r:
        r.update_scene(data, FREE_CAMERA)
        r.render()


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python -P gl_render.py FOLDER | --probe")
    if sys.argv[1] == "--probe":
        _probe_context()
    else:
        _serve(sys.argv[1])
