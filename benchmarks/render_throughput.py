"""Frames/s of the JAX ray caster (mjxrl.render) vs batch size, with MuJoCo's own renderer beside it.

Scenes: ``cheetah`` (CheetahRun, camera ``side``: a plane and 8 capsules) and ``tabletop``
(the Fetch arm's meshes over its table with blocks and one primitive of each other kind,
``tests/render_oracle.py``'s ``tabletop_model``, camera ``external_camera_0``). States: random
joint positions around the model's reference pose, forward kinematics on the host; the
timed function is ``jit(vmap(render_poses))`` returning the uint8 RGB frames (what the
pixel wrapper costs per step once poses exist). The reference is ``mujoco.Renderer``
(OpenGL, one context, through EGL) rendering and reading back RGB frames of the same
scene and size in a subprocess, measured in the same run; ``agreement`` is the fraction
of pixels whose geom id matches the reference's segmentation on 8 of the states.

    python -m benchmarks.render_throughput
    python -m benchmarks.render_throughput --scenes cheetah --set eulerdamp=False  # the cheetah scene's env config
    (GPU: bash benchmarks/device.sh gpu-render)
"""

from __future__ import annotations

import os
import subprocess
import time
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from benchmarks.common import (add_env_set_argument, device_name, output_path, parse_env_sets, parser, oracle_module,
                               versions, write_rows)
from mjxrl import core, render

_oracle = oracle_module("render_oracle")  # MuJoCo's renderer and the tabletop scene, the tests' oracle
reference_frames, tabletop_model = _oracle.reference_frames, _oracle.tabletop_model
SCENES = ("cheetah", "tabletop")


def scene_model(name: str, env_over: dict[str, Any] | None = None) -> tuple[mujoco.MjModel, str]:
    """(model, camera) of a benchmark scene; ``env_over``: config overrides of the cheetah scene's env."""
    if name == "cheetah":
        return core.make("CheetahRun", **{"impl": "auto", **(env_over or {})}).physics.mj_model, "side"
    if name == "tabletop":
        return tabletop_model(), "external_camera_0"
    raise ValueError(f"unknown scene {name!r}; valid: {', '.join(SCENES)}")


def random_states(m: mujoco.MjModel, n: int, seed: int = 0) -> tuple[np.ndarray, render.Poses]:
    """qpos [n, nq] (joint noise of 0.2 rad/m around qpos0, free joints kept) and their poses."""
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    free = np.zeros(m.nq, bool)
    for j in range(m.njnt):
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            free[m.jnt_qposadr[j]: m.jnt_qposadr[j] + 7] = True
    qs, gx, gm, cx, cm = [], [], [], [], []
    for _ in range(n):
        d.qpos[:] = m.qpos0 + np.where(free, 0.0, 0.2 * rng.normal(size=m.nq))
        mujoco.mj_forward(m, d)
        qs.append(d.qpos.copy())
        gx.append(d.geom_xpos.copy()), gm.append(d.geom_xmat.reshape(-1, 3, 3).copy())
        cx.append(d.cam_xpos.copy()), cm.append(d.cam_xmat.reshape(-1, 3, 3).copy())
    f32 = lambda x: jnp.asarray(np.stack(x), jnp.float32)  # noqa: E731
    return np.stack(qs), render.Poses(f32(gx), f32(gm), f32(cx), f32(cm))


def _camera_poses(poses: render.Poses, cam: int) -> render.Poses:
    return poses._replace(cam_xpos=poses.cam_xpos[:, cam], cam_xmat=poses.cam_xmat[:, cam])


def ours_rate(scene: render.Scene, poses: render.Poses, batch: int, repeats: int = 3,
              chunk: int = 0) -> dict[str, float]:
    """Steady frames/s of one jitted batched call, and its compile time."""
    n = poses.geom_xpos.shape[0]
    idx = np.arange(batch) % n
    batch_poses = jax.tree.map(lambda x: jnp.asarray(x[idx]), poses)
    fn = jax.jit(lambda p: render.render_batch(scene, p, chunk=chunk).rgb)
    t = time.perf_counter()
    compiled = fn.lower(batch_poses).compile()
    compile_s = time.perf_counter() - t
    compiled(batch_poses).block_until_ready()
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        compiled(batch_poses).block_until_ready()
        best = min(best, time.perf_counter() - t)
    return {"frames_per_s": batch / best, "compile_s": compile_s, "call_s": best}


def agreement(scene: render.Scene, poses: render.Poses, ref: dict[str, np.ndarray]) -> float:
    """Fraction of pixels whose geom id matches MuJoCo's segmentation."""
    n = len(ref["segmentation"])
    seg = jax.jit(jax.vmap(lambda p: render.render_poses(scene, p).segmentation))(jax.tree.map(lambda x: x[:n], poses))
    return float((np.asarray(seg) == ref["segmentation"]).mean())


def save_grid(path: str, panels: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """Rows of (ours | MuJoCo) frame pairs, upscaled 4x, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [np.concatenate([a, np.full((a.shape[0], 2, 3), 255, np.uint8), b], 1) for a, b in panels]
    img = np.concatenate([np.concatenate([r, np.full((2, r.shape[1], 3), 255, np.uint8)]) for r in rows])
    plt.imsave(path, np.kron(img, np.ones((4, 4, 1), np.uint8)))


def run(scenes: list[str], batches: list[int], size: int, mesh_configs: list[tuple[int, int]], out: str | None,
        reference: bool, grid: str | None, chunk: int = 0, env_over: dict[str, Any] | None = None
        ) -> list[dict[str, Any]]:
    """Measure every (scene, mesh proxy config, batch) row; the reference once per scene."""
    base = {"device": device_name(), "versions": versions(), "height": size, "width": size,
            "env_overrides": dict(env_over or {})}
    rows, panels = [], []
    for name in scenes:
        m, camera = scene_model(name, env_over)
        cam = render.camera_id(m, camera)
        qpos, poses = random_states(m, max(64, min(max(batches), 512)))
        poses = _camera_poses(poses, cam)
        ref, ref_error = None, None
        if reference:
            try:
                ref = reference_frames(m, camera, size, size, qpos[:8], timeout=180)
            except (RuntimeError, subprocess.TimeoutExpired) as e:  # no GL context on this machine
                ref_error = str(e).splitlines()[-1] if str(e) else "no GL context"
        for planes, cands in mesh_configs if m.nmesh else mesh_configs[:1]:
            scene = render.make_scene(m, camera, size, size, max_mesh_planes=planes, mesh_candidates=cands)
            agree = agreement(scene, poses, ref) if ref is not None else None
            if ref is not None and (planes, cands) == mesh_configs[0]:
                ours = jax.vmap(lambda p: render.render_poses(scene, p).rgb)(jax.tree.map(lambda x: x[:2], poses))
                panels += [(np.asarray(ours[i]), ref["rgb"][i]) for i in range(2)]
            for b in batches:
                r = ours_rate(scene, poses, b, chunk=chunk)
                row = dict(base, scene=name, camera=camera, batch=b, max_mesh_planes=planes if m.nmesh else None,
                           mesh_candidates=cands if m.nmesh else None, chunk=chunk,
                           ours_frames_per_s=r["frames_per_s"], compile_s=r["compile_s"], agreement=agree,
                           reference="mujoco.Renderer (OpenGL via EGL, one context, RGB read back)",
                           reference_frames_per_s=ref["rgb_frames_per_s"] if ref is not None else None,
                           reference_error=ref_error)
                if ref is not None:
                    row["ratio"] = r["frames_per_s"] / ref["rgb_frames_per_s"]
                rows.append(row)
                ratio = f"{row['ratio']:8.1f}x" if "ratio" in row else f"{'-':>9}"
                agr = f"{agree:.4f}" if agree is not None else "-"
                mesh = f"{planes}:{cands}" if m.nmesh else "-"
                print(f"{name:9s} mesh {mesh:>5} batch {b:>6}  {r['frames_per_s']:>12,.0f} "
                      f"frames/s  ref {row['reference_frames_per_s'] or 0:>8,.0f}  {ratio}  agree {agr}  "
                      f"compile {r['compile_s']:5.1f}s", flush=True)
                if out:
                    write_rows(out, rows)
    if grid and panels:
        save_grid(grid, panels)
    return rows


def main(argv: list[str] | None = None) -> None:
    """CLI: see the module docstring."""
    on_cpu = jax.default_backend() == "cpu"
    p = parser(__doc__)
    p.add_argument("--scenes", default=",".join(SCENES))
    p.add_argument("--batch", default="1,16,64,256" if on_cpu else "256,1024,4096,16384")
    p.add_argument("--size", type=int, default=64, help="image height = width")
    p.add_argument("--mesh-configs", default="40:2,40:0,26:2,64:2",
                   help="mesh proxy PLANES:CANDIDATES per ray (0: every mesh), first = make_scene's default")
    p.add_argument("--chunk", type=int, default=0 if on_cpu else 4096, help="simulations per vmapped call (0: all)")
    p.add_argument("--no-reference", action="store_true", help="skip MuJoCo's renderer (no GL on this machine)")
    p.add_argument("--grid", default=None, help="PNG of ours beside MuJoCo's frames")
    add_env_set_argument(p)
    args = a = p.parse_args(argv)
    args.out = output_path(args, "render_throughput")
    scenes = [s for s in a.scenes.split(",") if s]
    for s in scenes:
        if s not in SCENES:
            p.error(f"unknown scene {s!r}; valid: {', '.join(SCENES)}")
    configs = [tuple(int(v) for v in c.split(":")) for c in a.mesh_configs.split(",")]
    run(scenes, [int(b) for b in a.batch.split(",")], a.size, configs, a.out, not a.no_reference, a.grid, a.chunk,
        parse_env_sets(a.set))


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "disable")
    main()
