"""The JAX ray caster (mjxrl.render) against MuJoCo's own OpenGL renderer, and the pixel wrapper.

Reference frames come from ``mujoco.Renderer`` through Mesa's EGL in a subprocess
(``tests/render_oracle.py``). Depth tolerance: MuJoCo draws capsules, spheres and
cylinders as polygons (``vis.quality.numslices`` 28 around the axis), whose faces lie
up to r (1 - cos(pi / 28)) = 0.6 % of the radius inside the true surface: <= 0.3 mm for
the cheetah's 4.6 cm capsules and 0.2 mm for the tabletop's primitives; the 24-bit depth
buffer adds z^2 / (near * 2^24) <= 0.5 mm at these ranges. So on pixels where both see the
same primitive geom the median error must be < 0.1 mm and 99 % of pixels within 5 mm
(silhouette pixels, where a polygon edge and the true curve straddle the pixel centre,
take the rest). Mesh geoms are rendered through convex proxies: their depth is checked
only in the median.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjxrl import core, render, wrappers
from render_oracle import reference_frames, tabletop_model

H = W = 64


class _Qpos:
    """Native-style data that carries only qpos and mocap poses (forces the kinematics path)."""

    def __init__(self, qpos, mocap_pos, mocap_quat):
        self.qpos, self.mocap_pos, self.mocap_quat = qpos, mocap_pos, mocap_quat


def _states(env_id: str, n: int = 3, every: int = 8, seed: int = 0):
    """``n`` states of random-action episodes, and the env's newest frames there (if it renders)."""
    env = core.make(env_id, impl="native")
    step = jax.jit(env.step)
    key = jax.random.PRNGKey(seed)
    s = env.reset(key)
    out, frames = [], []
    for i in range(n * every):
        key, k = jax.random.split(key)
        s = step(s, jax.random.uniform(k, (env.action_size,), minval=-1, maxval=1))
        if i % every == every - 1:
            out.append(s.data)
            frames.append(np.asarray(s.obs["pixels"][..., -3:]) if "pixels" in s.obs else None)
    stack = lambda name: np.stack([np.asarray(getattr(d, name)) for d in out])  # noqa: E731
    m = env.physics.mj_model
    if m.nmocap:
        return stack("qpos"), stack("mocap_pos"), stack("mocap_quat"), frames
    return stack("qpos"), np.zeros((n, 0, 3), np.float32), np.zeros((n, 0, 4), np.float32), frames


def _ours(scene, qpos, mpos, mquat):
    fn = jax.jit(jax.vmap(lambda q, p, r: render.render_data(scene, _Qpos(q, p, r))))
    return jax.tree.map(np.asarray, fn(jnp.asarray(qpos), jnp.asarray(mpos), jnp.asarray(mquat)))


@functools.lru_cache(maxsize=None)
def _compare(name: str):
    if name == "cheetah":  # states and frames of the pixel env, whose camera and size these are
        model, camera, env_id = core.make("CheetahRun", impl="native").physics.mj_model, "side", "CheetahRunPixels"
    else:
        model, camera, env_id = tabletop_model(), "external_camera_0", "FetchPickAndPlace"
    qpos, mpos, mquat, frames = _states(env_id)
    scene = render.make_scene(model, camera, H, W)
    ours = _ours(scene, qpos, mpos, mquat)
    ref = reference_frames(model, camera, H, W, qpos, mpos if mpos.size else None, mquat if mquat.size else None)
    return model, scene, ours, ref, frames


@pytest.mark.parametrize("name", ["cheetah", "tabletop"])
def test_segmentation_and_depth_match_mujoco_renderer(name):
    model, scene, ours, ref, _ = _compare(name)
    seg, rseg = ours.segmentation, ref["segmentation"]
    assert seg.shape == rseg.shape == (3, H, W)
    agreement = (seg == rseg).mean()
    assert agreement >= 0.97, f"{name}: geom-id agreement {agreement:.4f} < 0.97"
    # every geom the reference shows is found by ours (no silently skipped type); a mesh
    # proxy may lose a sliver of a few pixels behind another mesh
    ids, counts = np.unique(rseg[rseg >= 0], return_counts=True)
    is_prim = model.geom_type[ids] != mujoco.mjtGeom.mjGEOM_MESH
    shown = set(ids[is_prim | (counts >= 10)].tolist())
    assert shown <= set(np.unique(seg[seg >= 0]).tolist())
    both = (seg == rseg) & (seg >= 0)
    is_mesh = model.geom_type[np.maximum(seg, 0)] == mujoco.mjtGeom.mjGEOM_MESH
    err = np.abs(ours.depth - ref["depth"])
    prim = err[both & ~is_mesh]
    assert np.median(prim) < 1e-4 and np.quantile(prim, 0.99) < 5e-3, (np.median(prim), np.quantile(prim, 0.99))
    if (both & is_mesh).any():
        assert np.median(err[both & is_mesh]) < 5e-3
    assert (ours.depth[seg < 0] == scene.far).all()


def test_cheetah_run_pixels_frames_are_the_reference_scene():
    """The pixel cheetah observes MuJoCo's view of its side camera: the frames it puts in
    ``obs["pixels"]`` are the ray caster's for its physics state, whose geom ids agree with
    MuJoCo's renderer on >= 99.9 % of pixels."""
    _, _, ours, ref, frames = _compare("cheetah")
    assert (ours.segmentation == ref["segmentation"]).mean() >= 0.999
    frames = np.stack(frames)
    assert frames.shape == ours.rgb.shape == (3, H, W, 3)
    # the env's own native data and the kinematics path differ only in float rounding
    assert (frames == ours.rgb).mean() >= 0.999
    assert np.abs(frames.astype(int) - ours.rgb).max() <= 2


def test_cheetah_run_pixels_repeats_actions_stacks_frames_and_ends_on_time():
    pix = core.make("CheetahRunPixels", impl="native")
    base = core.make("CheetahRun", impl="native", episode_length=840)
    assert pix.episode_length == 420 and pix.dt == pytest.approx(2 * base.dt)
    assert core.make("CheetahRunPixels", protocol="benchmark").episode_length == 500
    assert core.make("CheetahRunPixels", protocol="benchmark", episode_length=100).episode_length == 50
    with pytest.raises(ValueError, match="unknown protocol 'dmc'; valid: paper, benchmark"):
        core.make("CheetahRunPixels", protocol="dmc")
    a, b = jnp.linspace(-1, 1, 6), -jnp.linspace(-1, 1, 6)
    key = jax.random.PRNGKey(3)

    @jax.jit
    def run():
        s0 = pix.reset(key)
        s1 = pix.step(s0, a)
        s2 = pix.step(s1, b)
        r0 = base.reset(key)
        r1 = base.step(r0, a)
        r2 = base.step(r1, a)
        late = pix.step(s2.replace(t=jnp.int32(838)), a)
        return s0, s1, s2, r1, r2, late

    s0, s1, s2, r1, r2, late = jax.tree.map(np.asarray, run())
    assert s0.obs["pixels"].shape == (H, W, 9) and s0.obs["pixels"].dtype == np.uint8
    assert (s0.obs["pixels"][..., :3] == s0.obs["pixels"][..., 6:]).all()  # a reset repeats its first frame
    np.testing.assert_array_equal(s1.obs["state"], r2.obs["state"])  # one agent step = two physics steps
    assert s1.reward == pytest.approx(r1.reward + r2.reward, rel=1e-6)
    assert (s2.obs["pixels"][..., :6] == s1.obs["pixels"][..., 3:]).all()  # oldest frame first, shifted
    assert (s2.obs["pixels"][..., 6:] != s1.obs["pixels"][..., 6:]).any()
    assert not s2.truncated and late.truncated and not late.terminated


def test_tabletop_scene_covers_every_geom_type():
    model, _, ours, ref, _ = _compare("tabletop")
    seen = {int(model.geom_type[g]) for g in np.unique(ours.segmentation) if g >= 0}
    G = mujoco.mjtGeom
    want = {G.mjGEOM_PLANE, G.mjGEOM_BOX, G.mjGEOM_SPHERE, G.mjGEOM_ELLIPSOID, G.mjGEOM_CYLINDER,
            G.mjGEOM_CAPSULE, G.mjGEOM_MESH}
    assert {int(t) for t in want} <= seen, f"types in view: {sorted(seen)}"


def test_rgb_shading_and_colours():
    _, scene, ours, ref, _ = _compare("cheetah")
    rgb = ours.rgb.astype(np.float32)
    assert ours.rgb.dtype == np.uint8 and ours.rgb.shape == (3, H, W, 3)
    bg = ours.segmentation < 0
    assert np.allclose(rgb[bg], scene.background * 255, atol=1)
    body = ours.segmentation >= 1  # the cheetah's capsules share one material colour
    body_col = np.median(rgb[body], axis=0)
    ref_col = np.median(ref["rgb"][(ref["segmentation"] >= 1)].astype(np.float32), axis=0)
    # same hue as MuJoCo's (no specular here, so only the hue is compared)
    cos = body_col @ ref_col / np.linalg.norm(body_col) / np.linalg.norm(ref_col)
    assert cos > 0.98, (body_col, ref_col)
    # Lambert: brightness varies across a capsule (lit side vs grazing)
    assert rgb[body].std(axis=0).max() > 5


def test_poses_from_data_fields_match_the_kinematics_path():
    # mjx.Data (jax/warp backends) carries the poses; native data is recomputed from qpos
    m = core.make("CheetahRun", impl="native").physics.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.random.default_rng(0).normal(size=m.nq) * 0.3
    mujoco.mj_forward(m, d)

    class Full(_Qpos):
        geom_xpos, geom_xmat = jnp.asarray(d.geom_xpos), jnp.asarray(d.geom_xmat)
        cam_xpos, cam_xmat = jnp.asarray(d.cam_xpos), jnp.asarray(d.cam_xmat)

    scene = render.make_scene(m, "side", 32, 32)
    q = jnp.asarray(d.qpos, jnp.float32)
    direct = render.poses(scene, Full(q, None, None))
    recomputed = jax.jit(lambda q: render.poses(scene, _Qpos(q, jnp.zeros((0, 3)), jnp.zeros((0, 4)))))(q)
    for a, b in zip(direct, recomputed):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-5)


def test_render_convenience_call_and_errors():
    m = core.make("CheetahRun", impl="native").physics.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    frame = jax.jit(lambda q: render.render(m, _Qpos(q, jnp.zeros((0, 3)), jnp.zeros((0, 4))), "side", 16, 24))(
        jnp.asarray(d.qpos))
    assert frame.rgb.shape == (16, 24, 3) and frame.depth.shape == (16, 24) and frame.segmentation.shape == (16, 24)
    with pytest.raises(ValueError, match="cameras: side, back"):
        render.make_scene(m, "nope")
    with pytest.raises(ValueError, match="unknown geom"):
        render.make_scene(m, "side", hidden_geoms=["nope"])
    hidden = render.make_scene(m, "side", hidden_geoms=["ground"])
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ground") not in hidden.geom_ids
    spec = mujoco.MjSpec.from_string('<mujoco><asset><hfield name="h" nrow="2" ncol="2" size="1 1 1 1"/></asset>'
                                     '<worldbody><geom type="hfield" hfield="h"/><camera name="c"/></worldbody>'
                                     '</mujoco>')
    with pytest.raises(ValueError, match="does not render; hide it"):
        render.make_scene(spec.compile(), "c")
    if not render.warp_available():
        with pytest.raises(ValueError, match="pip install warp-lang"):
            render.WarpRenderer(m, "side", 4)


def test_mesh_proxy_is_exact_for_a_convex_mesh_and_bounded_otherwise():
    rng = np.random.default_rng(0)
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    planes = render.mesh_proxy_planes(cube, 64)
    assert len(planes) == 6  # coplanar hull triangles merged into the cube's faces
    pts = rng.normal(size=(2000, 3))
    proxy = render.mesh_proxy_planes(pts, 30)
    assert len(proxy) == 30
    inside = (pts @ proxy[:, :3].T <= proxy[:, 3] + 1e-5).all(1)
    assert inside.all()  # a superset of the hull: no vertex is cut away


def test_pixels_wrapper_stacks_frames_and_randomises_per_episode():
    base = core.make("CheetahRun", impl="native")
    env = wrappers.Pixels(base, "side", 24, 24, frame_stack=3,
                          randomise=render.RandomiseConfig(rgb=0.3, light=0.3, cam_pos=0.05, cam_rot=0.05))
    action = jnp.ones(base.action_size)

    @jax.jit
    def run(keys):
        def one(e, k):
            s0 = e.reset(k)
            return s0, e.step(s0, action)
        return jax.vmap(lambda k: one(env, k))(keys), jax.vmap(lambda k: one(base, k))(keys)

    (s, s1), (_, plain1) = run(jax.random.split(jax.random.PRNGKey(0), 2))
    px, p1 = np.asarray(s.obs["pixels"]), np.asarray(s1.obs["pixels"])
    assert px.shape == (2, 24, 24, 9) and px.dtype == np.uint8 and "state" in s.obs
    assert (px[..., :3] == px[..., 6:]).all()  # a reset fills the stack with its first frame
    assert np.abs(px[0].astype(int) - px[1]).mean() > 1  # two episodes, two appearances
    assert (p1[..., :6] == px[..., 3:]).all()  # shifted by one frame
    assert (p1[..., 6:] != px[..., 6:]).any()  # and the new frame shows the moved body
    np.testing.assert_array_equal(np.asarray(s.task.appearance.geom_rgb), np.asarray(s1.task.appearance.geom_rgb))
    # the env's own dynamics and observations are untouched by the wrapper
    np.testing.assert_array_equal(np.asarray(plain1.obs["state"]), np.asarray(s1.obs["state"]))
    with pytest.raises(ValueError, match="frame_stack"):
        wrappers.Pixels(base, "side", frame_stack=0)


_SHADOW_SCENE = """
<mujoco>
  <visual><headlight active="0"/></visual>
  <worldbody>
    <light directional="true" dir="0 0 -1" pos="0 0 3" castshadow="true" diffuse="0.8 0.8 0.8" ambient="0.2 0.2 0.2"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.8 0.8 0.8 1"/>
    <geom name="block" type="box" pos="0 0 0.5" size="0.2 0.2 0.2" rgba="0.9 0.1 0.1 1"/>
    <geom name="rod" type="cylinder" pos="0.8 0 0.3" size="0.05 0.3" rgba="0.1 0.9 0.1 1"/>
    <geom name="egg" type="ellipsoid" pos="-0.8 0 0.3" size="0.1 0.15 0.25" rgba="0.1 0.1 0.9 1"/>
    <camera name="top" pos="0 -1.2 3" xyaxes="1 0 0 0 0.93 0.37"/>
  </worldbody>
</mujoco>
"""


def test_shadows_darken_the_floor_under_a_block():
    m = mujoco.MjModel.from_xml_string(_SHADOW_SCENE)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    poses = render.Poses(jnp.asarray(d.geom_xpos), jnp.asarray(d.geom_xmat).reshape(-1, 3, 3),
                         jnp.asarray(d.cam_xpos[0]), jnp.asarray(d.cam_xmat[0]).reshape(3, 3))
    lit = jax.jit(lambda p: render.render_poses(render.make_scene(m, "top", 48, 48), p))(poses)
    shaded = jax.jit(lambda p: render.render_poses(render.make_scene(m, "top", 48, 48, shadows=True), p))(poses)
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    seg = np.asarray(lit.segmentation)
    assert (seg == np.asarray(shaded.segmentation)).all()
    # a static scene renders from data without poses too (host kinematics, no MJX scan)
    static = jax.jit(lambda q: render.render_data(render.make_scene(m, "top", 48, 48), _Qpos(q, None, None)))(
        jnp.zeros(0))
    np.testing.assert_array_equal(np.asarray(static.segmentation), np.asarray(lit.segmentation))
    lum_lit = np.asarray(lit.rgb, np.float32).sum(-1)
    lum_shaded = np.asarray(shaded.rgb, np.float32).sum(-1)
    on_floor = seg == floor
    darker = on_floor & (lum_shaded < lum_lit - 30)
    # the block's shadow falls straight down: a patch of floor, nowhere else changes
    assert 10 < darker.sum() < on_floor.sum() / 2, darker.sum()
    assert (lum_shaded[~on_floor] == lum_lit[~on_floor]).all()
    # the floor is flat and lit head-on: unshadowed floor pixels keep one colour
    assert np.ptp(lum_lit[on_floor]) <= 3
    # every primitive of the scene is in view (cylinder and ellipsoid included)
    ids = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("block", "rod", "egg", "floor")}
    assert ids <= set(np.unique(seg).tolist())
