"""MuJoCo's own OpenGL renderer (``mujoco.Renderer``) as the reference for :mod:`mjxrl.render`.

Used by the correctness tests (tests/test_render.py) and the rendering benchmarks (through
``benchmarks.common.oracle_module``). Runs in a subprocess
because MuJoCo picks its GL backend (``MUJOCO_GL``) when it is first imported, and the
test process imports it without one. The client writes the model to an ``.mjb`` and the
states to an ``.npz``; the server renders RGB, depth and segmentation from the named
camera with sites hidden (the ray caster renders geoms only) and writes them back.

    python tests/render_oracle.py IN.npz OUT.npz
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import mujoco


def reference_frames(mj_model, camera: str, height: int, width: int, qpos: np.ndarray,
                     mocap_pos: np.ndarray | None = None, mocap_quat: np.ndarray | None = None,
                     hidden_geoms: tuple[int, ...] = (), gl: str = "egl",
                     timeout: float = 300) -> dict[str, np.ndarray]:
    """rgb [N, H, W, 3], depth [N, H, W], segmentation [N, H, W] (geom id, -1 elsewhere) of N states,
    and ``rgb_frames_per_s``: the RGB render-and-read-back rate of the one GL context.

    Raises ``RuntimeError`` with the subprocess's error when no GL context can be made
    (``gl``: ``egl`` or ``osmesa``; the tests install Mesa's EGL, see ``.ci/run``).
    """
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = os.path.join(tmp, "in.npz"), os.path.join(tmp, "out.npz")
        extra = {} if mocap_pos is None else {"mocap_pos": mocap_pos, "mocap_quat": mocap_quat}
        import mujoco

        mujoco.mj_saveModel(mj_model, os.path.join(tmp, "model.mjb"))
        meta = json.dumps(dict(model=os.path.join(tmp, "model.mjb"), camera=camera, height=height, width=width,
                               hidden=list(hidden_geoms)))
        np.savez(src, qpos=qpos, meta=np.array(meta), **extra)
        env = dict(os.environ, MUJOCO_GL=gl, PYOPENGL_PLATFORM=gl, JAX_PLATFORMS="cpu")
        # the server needs only MuJoCo and NumPy; cwd: a folder of its own
        res = subprocess.run([sys.executable, os.path.abspath(__file__), src, dst], env=env, cwd=tmp,
                             capture_output=True, text=True, timeout=timeout)
        if res.returncode:  # also: no GL context on this machine
            raise RuntimeError(f"native renderer failed (MUJOCO_GL={gl}):\n{res.stderr[-3000:]}")
        with np.load(dst) as f:
            out = {k: f[k] for k in f.files}
    out["rgb_frames_per_s"] = float(out["rgb_frames_per_s"][0])
    return out


def _serve(src: str, dst: str) -> None:
    import mujoco

    with np.load(src) as f:
        inputs = {k: f[k] for k in f.files}
    meta = json.loads(str(inputs["meta"]))
    m = mujoco.MjModel.from_binary_path(meta["model"])
    for g in meta["hidden"]:
        m.geom_rgba[g, 3] = 0.0  # alpha 0: MuJoCo's renderer skips the geom
    d = mujoco.MjData(m)
    opt = mujoco.MjvOption()
    opt.sitegroup[:] = 0
    out = {"rgb": [], "depth": [], "segmentation": []}
    with mujoco.Renderer(m, meta["height"], meta["width"]) as r:
        out["rgb_frames_per_s"] = [_rgb_rate(r, m, d, inputs, meta["camera"], opt)]
        for i, q in enumerate(inputs["qpos"]):
            d.qpos[:] = q
            if "mocap_pos" in inputs:
                d.mocap_pos[:] = inputs["mocap_pos"][i]
                d.mocap_quat[:] = inputs["mocap_quat"][i]
            mujoco.mj_forward(m, d)
            r.update_scene(d, meta["camera"], scene_option=opt)
            out["rgb"].append(r.render().copy())
            r.enable_depth_rendering()
            r.update_scene(d, meta["camera"], scene_option=opt)
            out["depth"].append(r.render().copy())
            r.disable_depth_rendering()
            r.enable_segmentation_rendering()
            r.update_scene(d, meta["camera"], scene_option=opt)
            seg = r.render()
            r.disable_segmentation_rendering()
            out["segmentation"].append(np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1))
    np.savez(dst, **{k: np.stack(v) for k, v in out.items()})


def _rgb_rate(r, m, d, inputs, camera, opt, seconds: float = 1.0) -> float:
    import time

    import mujoco

    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        d.qpos[:] = inputs["qpos"][n % len(inputs["qpos"])]
        mujoco.mj_forward(m, d)
        r.update_scene(d, camera, scene_option=opt)
        r.render()
        n += 1
    return n / (time.perf_counter() - t0)


if __name__ == "__main__":
    _serve(sys.argv[1], sys.argv[2])


def tabletop_model() -> "mujoco.MjModel":
    """The benchmark's tabletop scene: the Fetch arm (meshes) over its table with blocks and a
    primitive of every other kind (sphere, ellipsoid, cylinder, capsule) placed on the table top.

    ``qpos`` of ``FetchPickAndPlace`` applies unchanged (the added geoms are static).
    """
    import mujoco

    from mjxrl.envs import fetch

    spec = fetch.build_spec(fetch.TASKS["FetchPickAndPlace"], fetch.FetchConfig())
    top = np.asarray(spec.geom("table0_top").pos)
    G = mujoco.mjtGeom
    items = [  # (type, size, offset on the table top, rgba, euler z)
        (G.mjGEOM_BOX, [0.025, 0.025, 0.025], [-0.15, -0.20], [0.9, 0.2, 0.2, 1], 0.4),
        (G.mjGEOM_BOX, [0.03, 0.02, 0.02], [0.05, -0.25], [0.2, 0.8, 0.3, 1], -0.7),
        (G.mjGEOM_BOX, [0.02, 0.02, 0.04], [0.15, 0.22], [0.2, 0.3, 0.9, 1], 0.0),
        (G.mjGEOM_SPHERE, [0.03, 0, 0], [-0.05, 0.2], [0.9, 0.8, 0.1, 1], 0.0),
        (G.mjGEOM_ELLIPSOID, [0.04, 0.025, 0.02], [0.2, -0.05], [0.8, 0.3, 0.8, 1], 0.8),
        (G.mjGEOM_CYLINDER, [0.025, 0.035, 0], [-0.2, 0.05], [0.1, 0.8, 0.8, 1], 0.0),
        (G.mjGEOM_CAPSULE, [0.015, 0.05, 0], [0.12, 0.05], [0.9, 0.5, 0.1, 1], 0.0),
    ]
    for i, (gtype, size, xy, rgba, yaw) in enumerate(items):
        half_height = {G.mjGEOM_SPHERE: size[0], G.mjGEOM_CYLINDER: size[1],
                       G.mjGEOM_CAPSULE: size[0]}.get(gtype, size[2])
        quat = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        if gtype == G.mjGEOM_CAPSULE:  # lying on its side
            quat = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]
        spec.worldbody.add_geom(name=f"tabletop_item{i}", type=gtype, size=size, rgba=rgba, quat=quat,
                                pos=[top[0] + xy[0], top[1] + xy[1], top[2] + half_height], contype=0, conaffinity=0)
    return spec.compile()
