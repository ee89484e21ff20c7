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
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

G = mujoco.mjtGeom
_SUPPORTED = tuple(int(t) for t in (G.mjGEOM_PLANE, G.mjGEOM_SPHERE, G.mjGEOM_CAPSULE, G.mjGEOM_ELLIPSOID,
                                     G.mjGEOM_CYLINDER, G.mjGEOM_BOX, G.mjGEOM_MESH))
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
_PRECISION = jax.lax.Precision.HIGHEST  # geometry in float32: rotations must not run at bf16 on tensor cores
_INF = jnp.inf
BACKENDS = ("jax", "warp")


class Frame(NamedTuple):
    """One rendered camera image."""

    rgb: jax.Array  # uint8[H, W, 3]
    depth: jax.Array  # float32[H, W], metres along the optical axis; ``Scene.far`` where nothing is hit
    segmentation: jax.Array  # int32[H, W], geom id, -1 for background


class Poses(NamedTuple):
    """The world poses a frame depends on (from ``mjx.Data`` or recomputed by :func:`poses`)."""

    geom_xpos: jax.Array  # [ngeom, 3]
    geom_xmat: jax.Array  # [ngeom, 3, 3]
    cam_xpos: jax.Array  # [3]
    cam_xmat: jax.Array  # [3, 3]


class Appearance(NamedTuple):
    """Per-simulation appearance: what domain randomisation varies (see :func:`randomise`)."""

    geom_rgb: jax.Array  # [G, 3] colours of the rendered geoms, in ``Scene.geom_ids`` order
    light_dir: jax.Array  # [L, 3] world directions the lights shine in
    light_diffuse: jax.Array  # [L, 3]
    ambient: jax.Array  # [3]
    cam_offset: jax.Array  # [3] camera position offset, camera frame
    cam_rotation: jax.Array  # [3, 3] extra camera rotation, camera frame


@dataclasses.dataclass(frozen=True)
class _Group:
    """The rendered geoms of one type (static)."""

    type: int
    index: np.ndarray  # positions in Scene.geom_ids
    size: np.ndarray  # [n, 3]
    planes: np.ndarray | None = None  # meshes: [n, K, 4] (normal, offset), n.x <= offset inside
    box: np.ndarray | None = None  # meshes: [n, 2, 3] centre and half-size of the local bounding box
    candidates: int = 0  # meshes: per ray, only this many nearest bounding boxes get the plane test (0: all)


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """Everything static about rendering one camera of one model (built once on the host)."""

    mj_model: mujoco.MjModel
    camera_id: int
    height: int
    width: int
    geom_ids: np.ndarray  # [G] rendered geom ids
    groups: tuple[_Group, ...]
    rays: np.ndarray  # [H*W, 3] unit directions in the camera frame
    axial: np.ndarray  # [H*W] cosine to the optical axis (depth = t * axial)
    rgb: np.ndarray  # [G, 3]
    texture: np.ndarray  # [T, th, tw, 3] float32 atlas of the plane textures (T >= 1)
    tex_of_geom: np.ndarray  # [G] texture index, -1 none
    tex_scale: np.ndarray  # [G, 2] texture repeats per metre of the plane's local x, y
    light_dir: np.ndarray  # [L, 3]
    light_diffuse: np.ndarray  # [L, 3]
    light_shadow: np.ndarray  # [L] bool
    ambient: np.ndarray  # [3]
    headlight_diffuse: np.ndarray  # [3]
    background: np.ndarray  # [3]
    far: float
    shadows: bool

    @property
    def num_geoms(self) -> int:
        """Number of rendered geoms."""
        return len(self.geom_ids)

    def default_appearance(self) -> Appearance:
        """The model's own colours, lights and camera pose."""
        return Appearance(jnp.asarray(self.rgb), jnp.asarray(self.light_dir), jnp.asarray(self.light_diffuse),
                          jnp.asarray(self.ambient), jnp.zeros(3), jnp.eye(3))


# --- building a scene (host) -------------------------------------------------------------


def camera_id(mj_model: mujoco.MjModel, camera: str | int) -> int:
    """Resolve a camera name or index; an unknown one lists the model's cameras."""
    names = [mj_model.camera(i).name for i in range(mj_model.ncam)]
    if isinstance(camera, (int, np.integer)) and 0 <= camera < mj_model.ncam:
        return int(camera)
    if isinstance(camera, str) and camera in names:
        return names.index(camera)
    raise ValueError(f"unknown camera {camera!r}; this model's cameras: {', '.join(names) or 'none'} "
                     f"(or an index 0..{mj_model.ncam - 1})")


def _geom_rgb(m: mujoco.MjModel, g: int) -> np.ndarray:
    rgba = m.geom_rgba[g]
    mat = m.geom_matid[g]
    if mat >= 0 and np.allclose(rgba, _DEFAULT_RGBA):
        return np.asarray(m.mat_rgba[mat][:3], np.float32)
    return np.asarray(rgba[:3], np.float32)


def _plane_texture(m: mujoco.MjModel, g: int) -> tuple[int, np.ndarray]:
    """(texture id, repeats per metre) of a plane's 2D RGB texture, or (-1, _)."""
    mat = m.geom_matid[g]
    if int(m.geom_type[g]) != int(G.mjGEOM_PLANE) or mat < 0:
        return -1, np.ones(2, np.float32)
    texid = np.atleast_1d(m.mat_texid[mat])
    tex = int(texid[int(mujoco.mjtTextureRole.mjTEXROLE_RGB)] if texid.size > 1 else texid[0])
    if tex < 0 or int(m.tex_type[tex]) != int(mujoco.mjtTexture.mjTEXTURE_2D):
        return -1, np.ones(2, np.float32)
    rep = np.asarray(m.mat_texrepeat[mat], np.float32)
    if not m.mat_texuniform[mat]:  # repeats over the whole plane instead of per metre
        size = np.where(m.geom_size[g][:2] > 0, 2 * m.geom_size[g][:2], 1.0)
        rep = rep / size
    return tex, rep


def _texture_atlas(m: mujoco.MjModel, tex_ids: Sequence[int]) -> np.ndarray:
    if not tex_ids:
        return np.zeros((1, 1, 1, 3), np.float32)
    th = max(int(m.tex_height[t]) for t in tex_ids)
    tw = max(int(m.tex_width[t]) for t in tex_ids)
    atlas = np.zeros((len(tex_ids), th, tw, 3), np.float32)
    for i, t in enumerate(tex_ids):
        h, w, c = int(m.tex_height[t]), int(m.tex_width[t]), int(m.tex_nchannel[t])
        img = np.asarray(m.tex_data[m.tex_adr[t]: m.tex_adr[t] + h * w * c], np.float32).reshape(h, w, c)[..., :3] / 255
        atlas[i, :h, :w] = img
    return atlas


def _background(m: mujoco.MjModel) -> np.ndarray:
    """Mean colour of the skybox texture (the ray caster draws no sky), black without one."""
    for t in range(m.ntex):
        if int(m.tex_type[t]) == int(mujoco.mjtTexture.mjTEXTURE_SKYBOX):
            h, w, c = int(m.tex_height[t]), int(m.tex_width[t]), int(m.tex_nchannel[t])
            img = np.asarray(m.tex_data[m.tex_adr[t]: m.tex_adr[t] + h * w * c], np.float32).reshape(-1, c)
            return img[:, :3].mean(0) / 255
    return np.zeros(3, np.float32)


def _kdop_directions() -> np.ndarray:
    """The 13 axes of a 26-plane discrete oriented polytope (faces, edges, corners of a cube)."""
    d = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, -1, 0), (1, 0, 1), (1, 0, -1), (0, 1, 1), (0, 1, -1),
         (1, 1, 1), (1, 1, -1), (1, -1, 1), (-1, 1, 1)]
    d = np.asarray(d, np.float64)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def mesh_proxy_planes(vertices: np.ndarray, max_planes: int = 64) -> np.ndarray:
    """Half-spaces ``n.x <= h`` of a convex proxy of a mesh (rows ``(n, h)``).

    The convex hull when it has at most ``max_planes`` distinct face planes; otherwise
    the hull's ``max_planes - 26`` largest faces intersected with the 26-plane bounding
    polytope of the vertices (a superset of the hull, tight where the big faces are).
    """
    from scipy.spatial import ConvexHull

    if max_planes < 26:
        raise ValueError(f"max_planes must be >= 26 (the bounding polytope), got {max_planes}")
    hull = ConvexHull(vertices)
    eq = hull.equations  # n.x + c <= 0 inside, unit n
    tri = vertices[hull.simplices]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    # coplanar triangles share a plane: merge them, summing their areas
    keys = np.round(eq / 1e-5).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    planes = np.concatenate([eq[first, :3], -eq[first, 3:]], axis=1)
    plane_area = np.bincount(inverse.ravel(), weights=area, minlength=len(first))
    if len(planes) <= max_planes:
        return planes.astype(np.float32)
    dirs = _kdop_directions()
    proj = vertices @ dirs.T
    kdop = np.concatenate([np.c_[dirs, proj.max(0)], np.c_[-dirs, -proj.min(0)]])
    keep = planes[np.argsort(-plane_area)[: max_planes - len(kdop)]]
    return np.concatenate([keep, kdop]).astype(np.float32)


def _mesh_planes(m: mujoco.MjModel, geoms: Sequence[int], max_planes: int) -> tuple[np.ndarray, np.ndarray]:
    """Padded proxy planes [n, K, 4] and local bounding boxes [n, 2, 3] (centre, half-size)."""
    per_geom, boxes = [], []
    for g in geoms:
        mesh = m.geom_dataid[g]
        adr, n = m.mesh_vertadr[mesh], m.mesh_vertnum[mesh]
        vert = np.asarray(m.mesh_vert[adr: adr + n], np.float64)
        per_geom.append(mesh_proxy_planes(vert, max_planes))
        lo, hi = vert.min(0), vert.max(0)
        boxes.append([(lo + hi) / 2, (hi - lo) / 2 + 1e-5])
    k = max(len(p) for p in per_geom)
    out = np.zeros((len(geoms), k, 4), np.float32)
    out[..., 3] = 1.0  # padding: 0.x <= 1 holds everywhere
    for i, p in enumerate(per_geom):
        out[i, : len(p)] = p
    return out, np.asarray(boxes, np.float32)


def _camera_rays(m: mujoco.MjModel, cam: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    if int(m.cam_projection[cam]) != 0:
        raise ValueError(f"camera {m.camera(cam).name!r} is orthographic; the ray caster renders perspective cameras")
    tan = np.tan(np.deg2rad(float(m.cam_fovy[cam])) / 2)
    x = (2 * (np.arange(width) + 0.5) / width - 1) * tan * width / height
    y = (1 - 2 * (np.arange(height) + 0.5) / height) * tan  # row 0 is the top of the image
    xx, yy = np.meshgrid(x, y)
    d = np.stack([xx, yy, -np.ones_like(xx)], -1).reshape(-1, 3)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    return (d / norm).astype(np.float32), (1 / norm[:, 0]).astype(np.float32)


def make_scene(
    mj_model: mujoco.MjModel,
    camera: str | int,
    height: int = 64,
    width: int = 64,
    *,
    hidden_geoms: Sequence[str | int] = (),
    geom_groups: Sequence[int] = (0, 1, 2),
    shadows: bool = False,
    max_mesh_planes: int = 40,
    mesh_candidates: int = 2,
    background: Sequence[float] | None = None,
) -> Scene:
    """Precompute what rendering ``camera`` of ``mj_model`` needs.

    Args:
      mj_model: the compiled model the physics runs.
      camera: camera name or index.
      height, width: image size in pixels.
      hidden_geoms: geom names or ids not to render (besides alpha-0 geoms and groups
        outside ``geom_groups``).
      geom_groups: the visible geom groups (MuJoCo's default: 0, 1, 2).
      shadows: cast hard shadows from the lights with ``castshadow`` (doubles the cost).
      max_mesh_planes: face budget of each mesh's convex proxy (>= 26).
      mesh_candidates: per ray, only the meshes whose bounding boxes it enters first (this
        many) get the exact proxy test; 0 tests every mesh. A ray that crosses more boxes
        than this before reaching its true hit can miss it (rare: boxes are tight).
      background: colour where no geom is hit, in [0, 1] (default: the mean colour of the
        model's skybox texture, black without one).
    """
    if height < 1 or width < 1:
        raise ValueError(f"image size must be positive, got {height}x{width}")
    m = mj_model
    cam = camera_id(m, camera)
    hidden = set()
    for h in hidden_geoms:
        gid = h if isinstance(h, (int, np.integer)) else mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, h)
        if not 0 <= gid < m.ngeom:
            names = [m.geom(i).name for i in range(m.ngeom) if m.geom(i).name]
            raise ValueError(f"unknown geom {h!r} in hidden_geoms; named geoms: {', '.join(names)}")
        hidden.add(int(gid))
    visible = [g for g in range(m.ngeom)
               if g not in hidden and int(m.geom_group[g]) in set(geom_groups) and m.geom_rgba[g][3] > 0]
    for g in visible:
        if int(m.geom_type[g]) not in _SUPPORTED:
            raise ValueError(f"geom {m.geom(g).name or g!r} has type {G(m.geom_type[g]).name}, which the ray caster "
                             "does not render; hide it with hidden_geoms=[...] or move it to an invisible group")
    geom_ids = np.asarray(visible, np.int32)
    groups = []
    for t in _SUPPORTED:
        idx = np.flatnonzero(m.geom_type[geom_ids] == t) if len(geom_ids) else np.zeros(0, np.int64)
        if not len(idx):
            continue
        size = np.asarray(m.geom_size[geom_ids[idx]], np.float32)
        if t == int(G.mjGEOM_MESH):
            planes, box = _mesh_planes(m, geom_ids[idx], max_mesh_planes)
            k = mesh_candidates if 0 < mesh_candidates < len(idx) else 0
            groups.append(_Group(int(t), idx, size, planes, box, k))
        else:
            groups.append(_Group(int(t), idx, size))
    tex = [_plane_texture(m, int(g)) for g in geom_ids]
    tex_ids = sorted({t for t, _ in tex if t >= 0})
    rays, axial = _camera_rays(m, cam, height, width)
    active = [i for i in range(m.nlight) if m.light_active[i]]
    hl = m.vis.headlight
    ambient = np.asarray(hl.ambient, np.float32) * bool(hl.active) + sum(
        (np.asarray(m.light_ambient[i], np.float32) for i in active), np.zeros(3, np.float32))
    return Scene(
        mj_model=m, camera_id=cam, height=height, width=width, geom_ids=geom_ids, groups=tuple(groups),
        rays=rays, axial=axial,
        rgb=np.stack([_geom_rgb(m, int(g)) for g in geom_ids]) if len(geom_ids) else np.zeros((0, 3), np.float32),
        texture=_texture_atlas(m, tex_ids),
        tex_of_geom=np.asarray([tex_ids.index(t) if t >= 0 else -1 for t, _ in tex], np.int32),
        tex_scale=np.asarray([s for _, s in tex], np.float32).reshape(-1, 2),
        light_dir=np.asarray([m.light_dir[i] for i in active], np.float32).reshape(-1, 3),
        light_diffuse=np.asarray([m.light_diffuse[i] for i in active], np.float32).reshape(-1, 3),
        light_shadow=np.asarray([bool(m.light_castshadow[i]) for i in active], bool),
        ambient=ambient, headlight_diffuse=np.asarray(hl.diffuse, np.float32) * bool(hl.active),
        background=_background(m) if background is None else np.asarray(background, np.float32), far=float(m.vis.map.zfar * m.stat.extent), shadows=shadows,
    )


# --- intersections (local frames; o, d broadcast [..., 3]; return the entering t or inf) ---


def _first_root(b: jax.Array, c: jax.Array, a: jax.Array | float = 1.0) -> jax.Array:
    """Smaller root of a t^2 + 2 b t + c = 0 when real and positive (the ray enters there)."""
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    return jnp.where((disc >= 0) & (t > 0), t, _INF)


def _hit_plane(o, d, size):
    t = -o[..., 2] / jnp.where(d[..., 2] < 0, d[..., 2], -1.0)
    p = o + t[..., None] * d
    inside = ((size[..., 0] <= 0) | (jnp.abs(p[..., 0]) <= size[..., 0])) & \
             ((size[..., 1] <= 0) | (jnp.abs(p[..., 1]) <= size[..., 1]))
    return jnp.where((d[..., 2] < 0) & (o[..., 2] > 0) & inside & (t > 0), t, _INF)


def _hit_sphere(o, d, size):
    r = size[..., 0]
    return _first_root(jnp.sum(o * d, -1), jnp.sum(o * o, -1) - r * r)


def _hit_ellipsoid(o, d, size):
    os, ds = o / size, d / size
    return _first_root(jnp.sum(os * ds, -1), jnp.sum(os * os, -1) - 1.0, jnp.sum(ds * ds, -1))


def _hit_side(o, d, r, h):
    """The lateral surface of the z-axis cylinder of radius r, |z| <= h."""
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - r * r
    t = _first_root(b, c, jnp.maximum(a, 1e-12))
    return jnp.where(jnp.abs(o[..., 2] + t * d[..., 2]) <= h, t, _INF)


def _hit_capsule(o, d, size):
    # the lateral surface first; where its hit lies beyond an end, only that end's sphere can be hit
    # (a ray parallel to the axis gives t -> -inf there, which picks the near end)
    r, h = size[..., 0], size[..., 1]
    a = jnp.maximum(d[..., 0] ** 2 + d[..., 1] ** 2, 1e-12)
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - r * r
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    z = o[..., 2] + t * d[..., 2]
    side = jnp.where((disc >= 0) & (t > 0) & (jnp.abs(z) <= h), t, _INF)
    oz = o[..., 2] - jnp.where(z > 0, h, -h)
    bs = b + oz * d[..., 2]
    cs = c + oz * oz  # |o - end|^2 - r^2
    return jnp.where(disc >= 0, jnp.minimum(side, _first_root(bs, cs)), _INF)


def _hit_cylinder(o, d, size):
    r, h = size[..., 0], size[..., 1]
    t = _hit_side(o, d, r, h)
    dz = jnp.where(jnp.abs(d[..., 2]) > 1e-12, d[..., 2], 1e-12)
    cap = (jnp.where(dz < 0, h, -h) - o[..., 2]) / dz  # the cap facing the ray
    p = o + cap[..., None] * d
    ok = (cap > 0) & (p[..., 0] ** 2 + p[..., 1] ** 2 <= r * r) & (jnp.abs(o[..., 2]) >= h)
    return jnp.minimum(t, jnp.where(ok, cap, _INF))


def _hit_box(o, d, size):
    inv = 1.0 / jnp.where(jnp.abs(d) > 1e-12, d, 1e-12)
    t1, t2 = (-size - o) * inv, (size - o) * inv
    near = jnp.max(jnp.minimum(t1, t2), -1)
    far = jnp.min(jnp.maximum(t1, t2), -1)
    return jnp.where((near <= far) & (near > 0), near, _INF)


def _dot3(a, b):
    """a.b over the last axis of length 3, written out: XLA fuses it into what consumes it
    (an einsum becomes a separate dot whose [rays, geoms, planes] output is materialised)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _hit_polytope(o, d, planes):
    """Convex polytopes {x: n.x <= h}: planes [..., K, 4]; o, d [..., 3] broadcast against planes[..., 0, :]."""
    n, h = planes[..., :3], planes[..., 3]
    den = _dot3(d[..., None, :], n)
    num = h - _dot3(o[..., None, :], n)
    t = num / jnp.where(den == 0, 1.0, den)
    enter = jnp.max(jnp.where(den < 0, t, -_INF), -1)
    leave = jnp.min(jnp.where(den > 0, t, _INF), -1)
    outside = jnp.any((den == 0) & (num < 0), -1)
    return jnp.where((enter <= leave) & (enter > 0) & ~outside, enter, _INF)


_HIT = {int(G.mjGEOM_PLANE): _hit_plane, int(G.mjGEOM_SPHERE): _hit_sphere, int(G.mjGEOM_CAPSULE): _hit_capsule,
        int(G.mjGEOM_ELLIPSOID): _hit_ellipsoid, int(G.mjGEOM_CYLINDER): _hit_cylinder, int(G.mjGEOM_BOX): _hit_box}


def _local_normal(gtype: jax.Array, p: jax.Array, size: jax.Array, planes: jax.Array | None, d: jax.Array):
    """Outward unit normal at local hit point ``p`` of the geom type ``gtype`` (per ray)."""
    r, h = size[..., 0:1], size[..., 1:2]
    axis = jnp.zeros_like(p).at[..., 2].set(1.0)
    seg = p - axis * jnp.clip(p[..., 2:3], -h, h)  # capsule: from the nearest point of its segment
    cyl_cap = jnp.abs(p[..., 2:3]) / jnp.maximum(h, 1e-9) > jnp.linalg.norm(p[..., :2], axis=-1, keepdims=True) / r
    cyl = jnp.where(cyl_cap, axis * jnp.sign(p[..., 2:3]), p * jnp.array([1.0, 1.0, 0.0]))
    rel = jnp.abs(p) / jnp.maximum(size, 1e-9)
    box = jax.nn.one_hot(jnp.argmax(rel, -1), 3) * jnp.sign(p)
    options = {G.mjGEOM_PLANE: axis, G.mjGEOM_SPHERE: p, G.mjGEOM_CAPSULE: seg,
               G.mjGEOM_ELLIPSOID: p / jnp.maximum(size, 1e-9) ** 2, G.mjGEOM_CYLINDER: cyl, G.mjGEOM_BOX: box}
    if planes is not None:
        n, off = planes[..., :3], planes[..., 3]
        den = jnp.einsum("rj,rkj->rk", d, n, precision=_PRECISION)
        num = off - jnp.einsum("rj,rkj->rk", p - d * 1e-3, n, precision=_PRECISION)
        t = jnp.where(den < 0, num / jnp.where(den == 0, 1.0, den), -_INF)
        options[G.mjGEOM_MESH] = jnp.take_along_axis(n, jnp.argmax(t, -1)[:, None, None], 1)[:, 0]
    out = jnp.zeros_like(p)
    for t_code, v in options.items():
        out = jnp.where((gtype == int(t_code))[..., None], v, out)
    return out / jnp.maximum(jnp.linalg.norm(out, axis=-1, keepdims=True), 1e-12)


# --- casting -----------------------------------------------------------------------------


def _geom_frames(scene: Scene, poses: Poses):
    ids = jnp.asarray(scene.geom_ids)
    return poses.geom_xpos[ids], poses.geom_xmat.reshape(-1, 3, 3)[ids]


def _to_local(rot, v):
    """R^T v for rotation matrices [..., 3, 3] and vectors [..., 3] (written out to fuse)."""
    return jnp.stack([_dot3(rot[..., :, j], v) for j in range(3)], -1)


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
            t = _HIT[grp.type](o, d, jnp.asarray(grp.size)[None])
        ts.append(t)
        idx.append(ids)
    if not ts:
        return jnp.full(dirs.shape[:1], _INF), jnp.zeros(dirs.shape[:1], jnp.int32)
    t_all = jnp.concatenate(ts, axis=-1)
    k = jnp.argmin(t_all, -1)[:, None]
    return jnp.take_along_axis(t_all, k, 1)[:, 0], jnp.take_along_axis(jnp.concatenate(idx, -1), k, 1)[:, 0]


def _box_entry(o, d, centre, half):
    """Where a ray enters an axis-aligned box (0 when it starts inside), inf on a miss."""
    inv = 1.0 / jnp.where(jnp.abs(d) > 1e-12, d, 1e-12)
    t1, t2 = (centre - half - o) * inv, (centre + half - o) * inv
    near = jnp.maximum(jnp.max(jnp.minimum(t1, t2), -1), 0.0)
    far = jnp.min(jnp.maximum(t1, t2), -1)
    return jnp.where(near <= far, near, _INF)


def _smallest(x: jax.Array, k: int) -> jax.Array:
    """Indices of the k smallest entries of the last axis, by k masked argmins (k is small:
    cheaper and more predictable than a sort-based top-k on an accelerator)."""
    out = []
    for _ in range(k):
        i = jnp.argmin(x, -1)
        out.append(i)
        x = jnp.where(jax.nn.one_hot(i, x.shape[-1], dtype=bool), _INF, x)
    return jnp.stack(out, -1)


def _hit_meshes(grp: _Group, o, d, ids):
    """Mesh proxies: o, d [R, n, 3] local; returns t and geom positions [R, c] (c = candidates or n)."""
    box = jnp.asarray(grp.box)
    planes = jnp.asarray(grp.planes)
    if not grp.candidates:  # the proxy lies inside its box: no box test needed
        return _hit_polytope(o, d, planes), ids
    entry = _box_entry(o, d, box[None, :, 0], box[None, :, 1])  # [R, n]
    cand = _smallest(entry, grp.candidates)  # [R, c] nearest boxes first
    take = lambda x: jnp.take_along_axis(x, cand[..., None], 1)  # noqa: E731
    t = _hit_polytope(take(o), take(d), planes[cand])  # planes [R, c, K, 4]
    t = jnp.where(jnp.isfinite(jnp.take_along_axis(entry, cand, 1)), t, _INF)
    return t, jnp.take_along_axis(ids, cand, 1)


def _shade_normals(scene: Scene, pos, mat, origin, dirs, t, w):
    """World normals at the hits (for the winners only)."""
    types = np.zeros(scene.num_geoms, np.int32)
    sizes = np.zeros((scene.num_geoms, 3), np.float32)
    for grp in scene.groups:
        types[grp.index] = grp.type
        sizes[grp.index] = grp.size
    rot = mat[w]  # [R, 3, 3]
    o = jnp.einsum("rkj,rk->rj", rot, origin[None] - pos[w], precision=_PRECISION)
    d = jnp.einsum("rkj,rk->rj", rot, dirs, precision=_PRECISION)
    p = o + jnp.where(jnp.isfinite(t), t, 0.0)[:, None] * d
    planes = None
    mesh = [g for g in scene.groups if g.type == int(G.mjGEOM_MESH)]
    if mesh:
        k = mesh[0].planes.shape[1]
        table = np.zeros((scene.num_geoms, k, 4), np.float32)
        table[mesh[0].index] = mesh[0].planes
        planes = jnp.asarray(table)[w]
    n_local = _local_normal(jnp.asarray(types)[w], p, jnp.asarray(sizes)[w], planes, d)
    return jnp.einsum("rjk,rk->rj", rot, n_local, precision=_PRECISION), p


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
    cam_rot = jnp.matmul(poses.cam_xmat.reshape(3, 3), app.cam_rotation, precision=_PRECISION)
    origin = poses.cam_xpos + jnp.matmul(poses.cam_xmat.reshape(3, 3), app.cam_offset, precision=_PRECISION)
    dirs = jnp.einsum("jk,rk->rj", cam_rot, jnp.asarray(scene.rays), precision=_PRECISION)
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
    ``qpos`` and the mocap poses with MJX's kinematics (cheap next to the rays).
    """
    cam = scene.camera_id
    try:
        gx, gm, cx, cm = data.geom_xpos, data.geom_xmat, data.cam_xpos, data.cam_xmat
    except AttributeError:
        from mujoco import mjx

        if scene.mj_model.nq == 0:  # a static scene (MJX cannot scan a model without dofs): host poses
            d = mujoco.MjData(scene.mj_model)
            mujoco.mj_forward(scene.mj_model, d)
            gx, gm, cx, cm = (jnp.asarray(x, jnp.float32) for x in (d.geom_xpos, d.geom_xmat, d.cam_xpos, d.cam_xmat))
            return Poses(gx, gm.reshape(-1, 3, 3), cx[cam], cm.reshape(-1, 3, 3)[cam])
        m = _mjx_model(scene)
        d = mjx.make_data(m).replace(qpos=data.qpos)
        if scene.mj_model.nmocap:
            d = d.replace(mocap_pos=data.mocap_pos, mocap_quat=data.mocap_quat)
        d = mjx.kinematics(m, d)
        d = mjx.com_pos(m, d)
        d = mjx.camlight(m, d)
        gx, gm, cx, cm = d.geom_xpos, d.geom_xmat, d.cam_xpos, d.cam_xmat
    return Poses(gx, gm.reshape(-1, 3, 3), cx[cam], cm.reshape(-1, 3, 3)[cam])


_MJX_MODELS: dict[int, Any] = {}


def _mjx_model(scene: Scene):
    key = id(scene.mj_model)
    if key not in _MJX_MODELS:
        from mujoco import mjx

        with jax.ensure_compile_time_eval():  # may be first called while tracing: keep the model concrete
            _MJX_MODELS[key] = (scene.mj_model, mjx.put_model(scene.mj_model))
    return _MJX_MODELS[key][1]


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
        from mujoco import mjx

        self.camera_id = camera_id(mj_model, camera)
        self.far = float(mj_model.vis.map.zfar * mj_model.stat.extent)
        self.model = mjx.put_model(mj_model, impl="warp")
        active = [i == self.camera_id for i in range(mj_model.ncam)]
        self.context = mjx.create_render_context(mj_model, num_worlds, cam_res=(width, height), render_rgb=True,
                                                 render_depth=True, cam_active=active)

    def __call__(self, data: Any) -> tuple[jax.Array, jax.Array]:
        """uint8 RGB [B, H, W, 3] and depth [B, H, W] of a batch of ``mjx.Data``."""
        from mujoco import mjx

        rgb, depth, _ = mjx.render(self.model, data, self.context)
        rgb = mjx.get_rgb(self.context, self.camera_id, rgb)
        # get_depth divides by a scale and clips to [0, 1]: scale by the far plane, then undo it
        depth = mjx.get_depth(self.context, self.camera_id, depth, self.far) * self.far
        return jnp.round(rgb * 255).astype(jnp.uint8), depth[..., 0]
