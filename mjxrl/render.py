"""Pixels inside ``jit``: a pure-JAX ray caster for MuJoCo scenes (every device), and MJX-Warp's renderer.

One simulation per call (callers ``vmap``); every pixel is one primary ray from the
camera through the pixel centre, intersected with the scene's geoms in each geom's
local frame. What is rendered:

  * geoms: plane (finite or infinite), sphere, capsule, ellipsoid, cylinder, box, and
    meshes through a convex proxy (their convex hull, or, when the hull has more faces
    than ``max_mesh_planes``, its largest faces intersected with a 26-plane bounding
    polytope). Height fields and SDFs are an error, never silently skipped (hide them).
  * which geoms: those in ``geom_groups`` (MuJoCo's default visible groups 0-2) with
    non-zero alpha, minus ``hidden_geoms``; a task hides more by name.
  * colour: MuJoCo's rule (material colour unless the geom's own rgba differs from the
    default), 2D textures on planes (the checker floors), Lambert shading from the head
    light and the model's lights (directions only: no attenuation or spot cones),
    optional hard shadows from the lights that cast them.
  * outputs (:class:`Frame`): ``rgb`` uint8[H, W, 3], ``depth`` float32[H, W] (distance
    along the optical axis, as MuJoCo's depth rendering), ``segmentation`` int32[H, W]
    (geom id, -1 for background).

Only front faces are hit (as MuJoCo's rasteriser with back-face culling): a camera
inside a geom sees through it. Specular light, reflections, fog and skyboxes are not
rendered (the background is a constant colour: the skybox texture's mean).

Throughput: every primary ray of a frame shares the camera origin, so each geom's
local ray origin is one vector per frame and the per-ray work is a 3x3 rotation plus a
closed-form intersection; the expensive arrays are [rays, geoms of a type] and reduce
to the nearest hit before anything else is computed for the pixel.
"""

from __future__ import annotations

import dataclasses
import importlib.util
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjxrl import physics
from mjxrl.raycast import HIT, dot3, hit_polytope, local_normal
from mjxrl.scene import (  # noqa: F401 - the scene API is part of render's
    BACKENDS, INF, PRECISION, Appearance, Frame, G, Group, Poses, Scene, camera_id, make_scene, mesh_proxy_planes,
)


def _geom_frames(scene: Scene, poses: Poses):
    ids = jnp.asarray(scene.geom_ids)
    return poses.geom_xpos[ids], poses.geom_xmat.reshape(-1, 3, 3)[ids]


def _to_local(rot, v):
    """R^T v for rotation matrices [..., 3, 3] and vectors [..., 3] (written out to fuse)."""
    return jnp.stack([dot3(rot[..., :, j], v) for j in range(3)], -1)


def _nearest(scene: Scene, pos, mat, origin, dirs, shared_origin: bool):
    """Nearest hit over every rendered geom: (t [R], index into geom_ids [R]) with t = inf on a miss.

    ``origin`` is [3] when every ray starts there (primary rays), else [R, 3].
    """
    ts, idx = [], []
    for grp in scene.groups:
        p, rot = pos[grp.index], mat[grp.index]  # [n, 3], [n, 3, 3]
        if shared_origin:
            o = _to_local(rot, origin[None] - p)[None]  # [1, n, 3]
        else:
            o = _to_local(rot[None], origin[:, None] - p[None])
        d = _to_local(rot[None], dirs[:, None])  # [R, n, 3]
        ids = jnp.broadcast_to(jnp.asarray(grp.index, jnp.int32), d.shape[:2])
        if grp.type == int(G.mjGEOM_MESH):
            t, ids = _hit_meshes(grp, jnp.broadcast_to(o, d.shape), d, ids)
        else:
            t = HIT[grp.type](o, d, jnp.asarray(grp.size)[None])
        ts.append(t)
        idx.append(ids)
    if not ts:
        return jnp.full(dirs.shape[:1], INF), jnp.zeros(dirs.shape[:1], jnp.int32)
    t_all = jnp.concatenate(ts, axis=-1)
    k = jnp.argmin(t_all, -1)[:, None]
    return jnp.take_along_axis(t_all, k, 1)[:, 0], jnp.take_along_axis(jnp.concatenate(idx, -1), k, 1)[:, 0]


def _box_entry(o, d, centre, half):
    """Where a ray enters an axis-aligned box (0 when it starts inside), inf on a miss."""
    inv = 1.0 / jnp.where(jnp.abs(d) > 1e-12, d, 1e-12)
    t1, t2 = (centre - half - o) * inv, (centre + half - o) * inv
    near = jnp.maximum(jnp.max(jnp.minimum(t1, t2), -1), 0.0)
    far = jnp.min(jnp.maximum(t1, t2), -1)
    return jnp.where(near <= far, near, INF)


def _smallest(x: jax.Array, k: int) -> jax.Array:
    """Indices of the k smallest entries of the last axis, by k masked argmins (k is small:
    cheaper and more predictable than a sort-based top-k on an accelerator)."""
    out = []
    for _ in range(k):
        i = jnp.argmin(x, -1)
        out.append(i)
        x = jnp.where(jax.nn.one_hot(i, x.shape[-1], dtype=bool), INF, x)
    return jnp.stack(out, -1)


def _hit_meshes(grp: Group, o, d, ids):
    """Mesh proxies: o, d [R, n, 3] local; returns t and geom positions [R, c] (c = candidates or n)."""
    box = jnp.asarray(grp.box)
    planes = jnp.asarray(grp.planes)
    if not grp.candidates:  # the proxy lies inside its box: no box test needed
        return hit_polytope(o, d, planes), ids
    entry = _box_entry(o, d, box[None, :, 0], box[None, :, 1])  # [R, n]
    cand = _smallest(entry, grp.candidates)  # [R, c] nearest boxes first
    take = lambda x: jnp.take_along_axis(x, cand[..., None], 1)  # noqa: E731
    t = hit_polytope(take(o), take(d), planes[cand])  # planes [R, c, K, 4]
    t = jnp.where(jnp.isfinite(jnp.take_along_axis(entry, cand, 1)), t, INF)
    return t, jnp.take_along_axis(ids, cand, 1)


def _shade_normals(scene: Scene, pos, mat, origin, dirs, t, w):
    """World normals at the hits (for the winners only)."""
    types = np.zeros(scene.num_geoms, np.int32)
    sizes = np.zeros((scene.num_geoms, 3), np.float32)
    for grp in scene.groups:
        types[grp.index] = grp.type
        sizes[grp.index] = grp.size
    rot = mat[w]  # [R, 3, 3]
    o = jnp.einsum("rkj,rk->rj", rot, origin[None] - pos[w], precision=PRECISION)
    d = jnp.einsum("rkj,rk->rj", rot, dirs, precision=PRECISION)
    p = o + jnp.where(jnp.isfinite(t), t, 0.0)[:, None] * d
    planes = None
    mesh = [g for g in scene.groups if g.type == int(G.mjGEOM_MESH)]
    if mesh:
        k = mesh[0].planes.shape[1]
        table = np.zeros((scene.num_geoms, k, 4), np.float32)
        table[mesh[0].index] = mesh[0].planes
        planes = jnp.asarray(table)[w]
    n_local = local_normal(jnp.asarray(types)[w], p, jnp.asarray(sizes)[w], planes, d)
    return jnp.einsum("rjk,rk->rj", rot, n_local, precision=PRECISION), p


def _texture_colour(scene: Scene, w, p_local, base):
    tex = jnp.asarray(scene.tex_of_geom)[w]
    uv = p_local[:, :2] * jnp.asarray(scene.tex_scale)[w]
    atlas = jnp.asarray(scene.texture)
    th, tw = atlas.shape[1], atlas.shape[2]
    col = jnp.floor((uv[:, 0] - jnp.floor(uv[:, 0])) * tw).astype(jnp.int32)
    row = jnp.floor((uv[:, 1] - jnp.floor(uv[:, 1])) * th).astype(jnp.int32)
    sample = atlas[jnp.maximum(tex, 0), jnp.clip(row, 0, th - 1), jnp.clip(col, 0, tw - 1)]
    return jnp.where((tex >= 0)[:, None], sample, base)


def render_poses(scene: Scene, poses: Poses, appearance: Appearance | None = None) -> Frame:
    """Render one frame from world poses (pure JAX; ``vmap`` over simulations)."""
    app = scene.default_appearance() if appearance is None else appearance
    cam_rot = jnp.matmul(poses.cam_xmat.reshape(3, 3), app.cam_rotation, precision=PRECISION)
    origin = poses.cam_xpos + jnp.matmul(poses.cam_xmat.reshape(3, 3), app.cam_offset, precision=PRECISION)
    dirs = jnp.einsum("jk,rk->rj", cam_rot, jnp.asarray(scene.rays), precision=PRECISION)
    pos, mat = _geom_frames(scene, poses)
    t, w = _nearest(scene, pos, mat, origin, dirs, shared_origin=True)
    hit = jnp.isfinite(t)
    h, wd = scene.height, scene.width
    depth = jnp.where(hit, t * jnp.asarray(scene.axial), scene.far)
    seg = jnp.where(hit, jnp.asarray(scene.geom_ids)[w], -1)
    if scene.num_geoms == 0:
        rgb = jnp.broadcast_to(jnp.asarray(scene.background), (h * wd, 3))
        return _frame(rgb, depth, seg, h, wd)
    normal, p_local = _shade_normals(scene, pos, mat, origin, dirs, t, w)
    base = _texture_colour(scene, w, p_local, app.geom_rgb[w])
    light = app.ambient + jnp.asarray(scene.headlight_diffuse) * jnp.maximum(0.0, -jnp.sum(normal * dirs, -1))[:, None]
    point = origin + jnp.where(hit, t, 0.0)[:, None] * dirs
    for i in range(len(scene.light_dir)):
        ldir = app.light_dir[i] / jnp.linalg.norm(app.light_dir[i])
        lambert = jnp.maximum(0.0, -normal @ ldir)
        if scene.shadows and scene.light_shadow[i]:
            t_occ, _ = _nearest(scene, pos, mat, point + 1e-3 * normal, jnp.broadcast_to(-ldir, dirs.shape),
                                shared_origin=False)
            lambert = jnp.where(jnp.isfinite(t_occ), 0.0, lambert)
        light = light + app.light_diffuse[i] * lambert[:, None]
    rgb = jnp.where(hit[:, None], base * jnp.clip(light, 0.0, 1.0), jnp.asarray(scene.background))
    return _frame(rgb, depth, seg, h, wd)


def render_batch(scene: Scene, poses: Poses, appearance: Appearance | None = None, chunk: int = 0) -> Frame:
    """Frames of a batch of poses (leading axis), ``chunk`` simulations at a time (0: all at once).

    Chunking bounds the memory of the per-ray intermediates at large batches.
    """
    fn = lambda args: render_poses(scene, *args)  # noqa: E731
    args = (poses, appearance)
    if chunk and chunk < poses.geom_xpos.shape[0]:
        return jax.lax.map(fn, args, batch_size=chunk)
    return jax.vmap(fn)(args)


def _frame(rgb, depth, seg, h, w) -> Frame:
    pixels = jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255).astype(jnp.uint8).reshape(h, w, 3)
    return Frame(pixels, depth.reshape(h, w).astype(jnp.float32), seg.reshape(h, w).astype(jnp.int32))


# --- poses from physics data ---------------------------------------------------------------


def poses(scene: Scene, data: Any) -> Poses:
    """The poses a frame needs, from any backend's data.

    ``mjx.Data`` (``jax``/``warp``) carries them, current after ``mjxrl.physics.step``;
    native data carries only what its env asked for, so they are recomputed from
    ``qpos`` and the mocap poses (:func:`mjxrl.physics.kinematics`; cheap next to the rays).
    """
    cam = scene.camera_id
    try:
        gx, gm, cx, cm = data.geom_xpos, data.geom_xmat, data.cam_xpos, data.cam_xmat
    except AttributeError:
        mocap = (data.mocap_pos, data.mocap_quat) if scene.mj_model.nmocap else (None, None)
        gx, gm, cx, cm = physics.kinematics(scene.mj_model, data.qpos, *mocap)
    return Poses(gx, gm.reshape(-1, 3, 3), cx[cam], cm.reshape(-1, 3, 3)[cam])


def render_data(scene: Scene, data: Any, appearance: Appearance | None = None) -> Frame:
    """Render one frame of one simulation's physics data (``vmap`` over a batch)."""
    return render_poses(scene, poses(scene, data), appearance)


_SCENES: dict[tuple, Scene] = {}


def render(model: mujoco.MjModel, data: Any, camera: str | int, height: int = 64, width: int = 64,
           **scene_options: Any) -> Frame:
    """Render ``camera`` of one simulation: ``rgb`` uint8[H, W, 3], ``depth``, ``segmentation``.

    ``model`` is the host ``MjModel`` the physics runs (the scene is built once per
    model/camera/size/options and cached); ``data`` is that simulation's physics data
    on any backend (``mjx.Data`` or native data). Pure JAX: works under ``jit``,
    ``vmap`` and ``lax.scan``. ``scene_options`` go to :func:`make_scene`.
    """
    key = (id(model), camera, height, width, tuple(sorted((k, repr(v)) for k, v in scene_options.items())))
    if key not in _SCENES:
        _SCENES[key] = make_scene(model, camera, height, width, **scene_options)
    return render_data(_SCENES[key], data)


# --- domain randomisation ------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RandomiseConfig:
    """Ranges of per-episode appearance randomisation (0 disables a term).

    Attributes:
      rgb: each geom colour channel is scaled by U(1 - rgb, 1 + rgb) (clipped to [0, 1]).
      light: each light direction is perturbed by N(0, light) per axis and renormalised.
      ambient: the ambient light is scaled by U(1 - ambient, 1 + ambient).
      cam_pos: camera position offset N(0, cam_pos) metres per axis (camera frame).
      cam_rot: camera rotation of N(0, cam_rot) radians about each camera axis.
    """

    rgb: float = 0.0
    light: float = 0.0
    ambient: float = 0.0
    cam_pos: float = 0.0
    cam_rot: float = 0.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if getattr(self, f.name) < 0:
                raise ValueError(f"RandomiseConfig.{f.name} must be >= 0, got {getattr(self, f.name)}")


def _rotation(angles: jax.Array) -> jax.Array:
    """Rotation matrix of a small rotation vector (Rodrigues)."""
    theta = jnp.linalg.norm(angles) + 1e-12
    k = angles / theta
    kx = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return jnp.eye(3) + jnp.sin(theta) * kx + (1 - jnp.cos(theta)) * kx @ kx


def randomise(scene: Scene, key: jax.Array, config: RandomiseConfig) -> Appearance:
    """Draw one episode's appearance around the model's own."""
    base = scene.default_appearance()
    k = jax.random.split(key, 5)
    u = lambda kk, shape, s: jax.random.uniform(kk, shape, minval=1 - s, maxval=1 + s)  # noqa: E731
    rgb = jnp.clip(base.geom_rgb * u(k[0], base.geom_rgb.shape, config.rgb), 0.0, 1.0)
    ldir = base.light_dir + config.light * jax.random.normal(k[1], base.light_dir.shape)
    ambient = base.ambient * u(k[2], (), config.ambient)
    offset = config.cam_pos * jax.random.normal(k[3], (3,))
    rot = _rotation(config.cam_rot * jax.random.normal(k[4], (3,)))
    return Appearance(rgb, ldir, base.light_diffuse, ambient, offset, rot)


# --- MuJoCo Warp backend ---------------------------------------------------------------------


def warp_available() -> bool:
    """Whether MJX-Warp (``warp-lang``) is installed, which ``backend='warp'`` needs."""
    return importlib.util.find_spec("warp") is not None


class WarpRenderer:
    """MJX's own renderer (MuJoCo Warp) for a fixed batch of ``num_worlds`` simulations.

    Warp fixes the batch size at context creation, so this renders a whole batch per
    call (no ``vmap``); ``mjx.Data`` from ``impl='warp'`` physics only.
    """

    def __init__(self, mj_model: mujoco.MjModel, camera: str | int, num_worlds: int, height: int = 64,
                 width: int = 64):
        if not warp_available():
            raise ValueError("the warp render backend needs MJX-Warp: pip install warp-lang "
                             "(or use the JAX ray caster, backend='jax', which runs on every device)")
        self.camera_id = camera_id(mj_model, camera)
        self.far = float(mj_model.vis.map.zfar * mj_model.stat.extent)
        self.model, self.context = physics.warp_render_context(mj_model, num_worlds, width, height, self.camera_id)

    def __call__(self, data: Any) -> tuple[jax.Array, jax.Array]:
        """uint8 RGB [B, H, W, 3] and depth [B, H, W] of a batch of ``mjx.Data``."""
        rgb, depth = physics.warp_render(self.model, self.context, data, self.camera_id, self.far)
        return jnp.round(rgb * 255).astype(jnp.uint8), depth[..., 0]
