"""Scenes for the ray caster (:mod:`mjxrl.render`): which geoms of a MuJoCo model are
drawn, their shapes, colours, textures and mesh proxies, and the camera's rays, as arrays."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

G = mujoco.mjtGeom
_SUPPORTED = tuple(int(t) for t in (G.mjGEOM_PLANE, G.mjGEOM_SPHERE, G.mjGEOM_CAPSULE, G.mjGEOM_ELLIPSOID,
                                     G.mjGEOM_CYLINDER, G.mjGEOM_BOX, G.mjGEOM_MESH))
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
PRECISION = jax.lax.Precision.HIGHEST  # geometry in float32: rotations must not run at bf16 on tensor cores
INF = jnp.inf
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
class Group:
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
    groups: tuple[Group, ...]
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
            groups.append(Group(int(t), idx, size, planes, box, k))
        else:
            groups.append(Group(int(t), idx, size))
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
        background=_background(m) if background is None else np.asarray(background, np.float32),
        far=float(m.vis.map.zfar * m.stat.extent), shadows=shadows,
    )
