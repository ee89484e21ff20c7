"""Jaco block tasks on native physics: model edits, stages and rewards on hand-placed
states, observation layout, exact replay, domain randomisation reaching the physics,
a scripted grasp. (MJX-JAX agreement: the slow test at the end.)"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import mjxrl
from mjxrl import physics
from mjxrl.envs import jaco

G = mujoco.mjtGeom


@pytest.fixture(scope="module")
def lift():
    return mjxrl.make("JacoLift", impl="native", pixels=False, randomise=True)


@pytest.fixture(scope="module")
def clear():
    return mjxrl.make("JacoClear", impl="native", pixels=False, randomise=True)


def _mjx():
    """MJX-JAX (a mujoco-mjx that cannot load this MuJoCo's models fails here: pyproject pins the pair)."""
    from mujoco import mjx

    return mjx


def test_model_edits(clear):
    m = clear.physics.mj_model
    colliding = [g for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]]
    types = {G(m.geom_type[g]) for g in colliding}
    assert types == {G.mjGEOM_PLANE, G.mjGEOM_CAPSULE, G.mjGEOM_SPHERE, G.mjGEOM_BOX}, "meshes and rings visual only"
    robot = [g for g in colliding if "_col" in m.geom(g).name]
    n_spheres = clear.config.fingertip_spheres
    assert len(robot) == len(jaco.COLLIDERS) + 3 * n_spheres
    assert all(m.geom_conaffinity[g] == 0 for g in robot), "no self-collision"

    def collide(a: str, b: str) -> bool:
        a, b = m.geom(a).id, m.geom(b).id
        return bool(m.geom_contype[a] & m.geom_conaffinity[b] or m.geom_contype[b] & m.geom_conaffinity[a])

    for i in (1, 2, 3):  # against blocks the fingertip's spheres, against the table its capsule
        spheres = [f"finger_tip_{i}_col_{j}" for j in range(n_spheres)]
        assert all(G(m.geom_type[m.geom(s).id]) == G.mjGEOM_SPHERE for s in spheres)
        assert all(collide(s, "block_0") and not collide(s, "table") for s in spheres)
        assert collide(f"finger_tip_{i}_col", "table") and not collide(f"finger_tip_{i}_col", "block_0")
    assert collide("palm_col", "block_0") and collide("palm_col", "table") and collide("block_0", "block_1")
    assert m.opt.noslip_iterations == 0 and m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert m.nu == 9 and m.njnt == 9 + 2 and clear.dt == pytest.approx(0.05) and clear.episode_length == 1000
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], [500] * 6 + [10] * 3)
    np.testing.assert_allclose(m.actuator_biasprm[:, 2], [-500] * 6 + [-10] * 3)
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], np.deg2rad([36] * 3 + [48] * 3).tolist() + [5] * 3,
                               rtol=1e-6)
    np.testing.assert_allclose(m.actuator_forcerange[:, 1], [30.5] * 3 + [6.8] * 3 + [1] * 3)
    assert [mjxrl.make(n, impl="native", pixels=False).episode_length for n in ("JacoLift", "JacoStack")] == [100, 500]
    # each capsule is fitted to its mesh: most vertices inside
    for mesh_geom, col in jaco.COLLIDERS.items():
        verts = jaco._mesh_vertices_in_body(m, m.geom(mesh_geom).id)
        a, b, r = jaco.fit_capsule(verts)
        seg = b - a
        t = np.clip((verts - a) @ seg / max(seg @ seg, 1e-12), 0, 1)
        inside = np.linalg.norm(verts - (a + t[:, None] * seg), axis=1) <= r + 1e-9
        assert inside.mean() > 0.6, col
        np.testing.assert_allclose(m.geom_size[m.geom(col).id, 0], r, rtol=1e-6)


def test_fingertip_spheres_are_validated():
    with pytest.raises(ValueError, match="fingertip_spheres must be 0"):
        mjxrl.make("JacoLift", impl="native", pixels=False, fingertip_spheres=1)
    centres = jaco.spheres_along(np.zeros(3), np.array([0.0, 0.0, 0.03]), 4)
    np.testing.assert_allclose(centres[:, 2], [0.0, 0.01, 0.02, 0.03])


def test_static_contact_budget(clear):
    mjx = _mjx()
    data = mjx.make_data(mjx.put_model(clear.physics.mj_model))
    assert data._impl.contact.dist.shape[0] <= 96


def _start(env, blocks, grip_target=None, fingers=0.15):
    """A start with blocks at (x, y, z) (no rotation) and the pinch site at
    ``grip_target`` (the reset pose when None), everything at rest."""
    m = env.physics.mj_model
    qpos = np.asarray(env.start_qpos).copy()
    if grip_target is not None:
        qpos[env._arm_qpos] = jaco.solve_start_pose(m, grip_target)
    qpos[env._finger_qpos] = fingers
    for i, xyz in enumerate(blocks):
        a = env._block_qpos[i]
        qpos[a : a + 7] = [*xyz, 1, 0, 0, 0]
    return jaco.JacoStart(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.zeros(m.nv),
                          block_half=jnp.full(len(blocks), 0.025), params=None, appearance=None)


def test_stages_and_rewards(clear):
    lift = mjxrl.make("JacoLift", impl="native", pixels=False)
    stack = mjxrl.make("JacoStack", impl="native", pixels=False)
    h = 0.025
    cases = [  # env, blocks, pinch-site target, stage
        (lift, [(0.08, 0.05, h)], None, 0),
        (lift, [(0.0, 0.0, h)], (0.0, 0.0, h), 1),
        (lift, [(0.0, 0.0, 0.2)], (0.0, 0.0, 0.2), 2),
        (lift, [(0.0, 0.0, 0.2)], None, 0),  # in the air but not held: not lifted
        (stack, [(0.0, 0.0, 0.2), (0.08, 0.0, h)], (0.0, 0.0, 0.2), 2),
        (stack, [(0.05, 0.0, 3 * h), (0.05, 0.0, h)], None, 3),
        (stack, [(0.08, 0.0, 3 * h), (0.05, 0.0, h)], None, 0),  # beside, not on
        (stack, [(0.05, 0.0, 3 * h + 0.02), (0.05, 0.0, h)], None, 0),  # above, not on
        (clear, [(0.05, 0.0, 3 * h), (0.05, 0.0, h)], None, 3),
        (clear, [(0.0, 0.0, 0.25), (0.0, 0.0, 0.2)], (0.0, 0.0, 0.25), 4),
        (clear, [(0.0, 0.0, 0.2), (0.08, 0.0, h)], (0.0, 0.0, 0.2), 2),
    ]
    reset_to = {env: jax.jit(env.reset_to) for env in (lift, stack, clear)}
    for env, blocks, target, want in cases:
        state = reset_to[env](_start(env, blocks, target), jax.random.key(0))
        assert int(state.task.stage) == want and float(state.metrics["stage"]) == want, (env.env_id, blocks, target)
        assert float(state.metrics["success"]) == float(want == env.task.stages - 1)
    assert [jaco.TASKS[n].stage_rewards for n in ("JacoLift", "JacoStack", "JacoClear")] == [
        (0.0, 0.125, 1.0), (0.0, 0.125, 0.25, 1.0), (0.0, 0.125, 0.25, 1.0, 2.0)]
    # the reward of a step is the constant of the stage it ends in; max_stage keeps the best
    held = reset_to[lift](_start(lift, [(0.0, 0.0, 0.2)], (0.0, 0.0, 0.2)), jax.random.key(0))
    after = jax.jit(lift.step)(held, jnp.zeros(9))
    assert int(after.task.stage) == 2 and float(after.reward) == 1.0
    dropped = after.replace(task=after.task.replace(max_stage=jnp.int32(2)))
    on_table = reset_to[lift](_start(lift, [(0.08, 0.05, h)]), jax.random.key(0))
    moved = jax.jit(lift.step)(on_table.replace(task=dropped.task.replace(start=on_table.task.start)), jnp.zeros(9))
    assert float(moved.reward) == 0.0 and int(moved.task.stage) == 0 and float(moved.metrics["max_stage"]) == 2


def test_observation_layout(clear):
    many = jax.jit(jax.vmap(clear.reset))(jax.random.split(jax.random.key(2), 64))
    state = jax.tree.map(lambda x: x[0], many)
    m = clear.physics.mj_model
    shapes = {k: (v.shape, v.dtype) for k, v in state.obs.items()}
    assert shapes == {"proprio": ((24,), jnp.float32), "state": ((m.nq + m.nv,), jnp.float32),
                      "object": ((20,), jnp.float32), "aux_target": ((6,), jnp.float32)}
    q = state.data.qpos
    arm, fingers = q[clear._arm_qpos], q[clear._finger_qpos]
    np.testing.assert_allclose(state.obs["proprio"][:12], np.concatenate([np.sin(arm), np.cos(arm)]), atol=1e-6)
    np.testing.assert_allclose(state.obs["proprio"][18:], np.concatenate([np.sin(fingers), np.cos(fingers)]), atol=1e-6)
    pos = np.stack([q[a : a + 3] for a in clear._block_qpos])
    np.testing.assert_allclose(state.obs["aux_target"], pos.ravel(), atol=1e-6)
    obj = np.asarray(state.obs["object"]).reshape(2, 10)
    np.testing.assert_allclose(obj[:, :3], pos - np.asarray(clear.grip(state.data)), atol=1e-6)
    np.testing.assert_allclose(obj[:, 3:6], pos, atol=1e-6)
    # resets: blocks on the table inside the workspace, apart; fingers in range
    xy = np.stack([np.asarray(many.data.qpos[:, a : a + 2]) for a in clear._block_qpos], 1)
    half = np.asarray(many.task.start.block_half)
    apart = np.linalg.norm(xy[:, 0] - xy[:, 1], axis=-1) >= np.sqrt(2) * half.sum(1) + clear.config.block_gap - 1e-6
    assert np.all(np.abs(xy) <= 0.1) and np.all(apart)
    assert np.all(np.asarray(many.task.stage) == 0)
    # randomisation draws: in their ranges, varied, kv in gain and bias together
    p, c, g = many.task.start.params, clear.config, clear._block_geoms
    size = 2 * np.asarray(p["geom_size"][:, g, 0])
    assert c.block_size_range[0] <= size.min() < size.max() <= c.block_size_range[1]
    np.testing.assert_allclose(size / 2, many.task.start.block_half, rtol=1e-6)
    ratio = np.asarray(p["actuator_gainprm"][:, :, 0] / m.actuator_gainprm[:, 0])
    np.testing.assert_allclose(-np.asarray(p["actuator_biasprm"][:, :, 2]), np.asarray(p["actuator_gainprm"][:, :, 0]))
    assert c.gain_scale[0] <= ratio.min() < ratio.max() <= c.gain_scale[1]
    mass = np.asarray(p["body_mass"][:, clear._block_bodies])
    assert c.block_mass_range[0] <= mass.min() < mass.max() <= c.block_mass_range[1]
    for name, rng in (("dof_damping", c.damping_scale), ("dof_armature", c.armature_scale),
                      ("dof_frictionloss", c.frictionloss_scale)):
        r = np.asarray(p[name][:, clear._robot_dof]) / getattr(m, name)[clear._robot_dof]
        assert rng[0] <= r.min() < r.max() <= rng[1], name


def test_pixels_layout():
    env = mjxrl.make("JacoLift", impl="native", randomise=True)
    shapes = jax.eval_shape(env.reset, jax.random.key(0)).obs
    assert shapes["pixels"].shape == (64, 64, 3) and shapes["pixels"].dtype == jnp.uint8
    assert {"proprio", "state", "object", "aux_target"} <= set(shapes)


@pytest.mark.slow  # compiling the ray caster over the arm's meshes takes most of a minute on 2 CPU cores
def test_pixels_render_randomised_episodes():
    _mjx()
    env = mjxrl.make("JacoLift", impl="native", randomise=True)
    reset = jax.jit(env.reset)
    px = reset(jax.random.key(0)).obs["pixels"]
    assert px.shape == (64, 64, 3) and px.dtype == jnp.uint8 and int(px.max()) > int(px.min())
    assert np.any(np.asarray(reset(jax.random.key(1)).obs["pixels"]) != np.asarray(px)), "episodes look different"


def test_exact_replay(lift):
    actions = jax.random.uniform(jax.random.key(5), (8, 9), minval=-1, maxval=1)

    @jax.jit
    def run(state):
        def body(s, a):
            s = lift.step(s, a)
            return s, (s.data.qpos, s.reward, s.obs["object"])

        return jax.lax.scan(body, state, actions)[1]

    sample, reset_to = jax.jit(lift.sample_start), jax.jit(lift.reset_to)
    first = reset_to(sample(jax.random.key(3)), jax.random.key(0))
    recorded = jax.tree.map(np.asarray, first.task.start)  # e.g. stored with a demonstration
    again = reset_to(jax.tree.map(jnp.asarray, recorded), jax.random.key(1))
    for x, y in zip(run(first), run(again)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    other = reset_to(sample(jax.random.key(4)), jax.random.key(0))
    assert np.any(np.asarray(run(other)[0]) != np.asarray(run(first)[0]))


def _variants(env):
    """Param sets that each change one randomised field, and an applied force per set."""
    m = env.physics.mj_model
    base = {k: jnp.asarray(v) for k, v in env._draw_params(jax.random.key(0), jnp.full(1, 0.025)).items()}
    nominal = {"geom_size": m.geom_size, "geom_friction": m.geom_friction, "body_mass": m.body_mass,
               "body_inertia": m.body_inertia, "dof_damping": m.dof_damping, "dof_armature": m.dof_armature,
               "dof_frictionloss": m.dof_frictionloss, "actuator_gainprm": m.actuator_gainprm,
               "actuator_biasprm": m.actuator_biasprm}
    base = {k: jnp.asarray(nominal[k], jnp.float32) for k in base}
    g, b, j1 = env._block_geoms[0], env._block_bodies[0], env._arm_dof[0]
    mass = float(m.body_mass[b])
    weight = mass * 9.81
    up = np.zeros((m.nbody, 6))
    up[b, 2] = 1.5 * weight
    side = np.zeros((m.nbody, 6))
    side[b, 0] = 0.5 * weight
    none = np.zeros((m.nbody, 6))
    edits = {
        "base": ({}, none),
        "small": ({"geom_size": base["geom_size"].at[g].set(0.0225)}, none),
        "large": ({"geom_size": base["geom_size"].at[g].set(0.0275)}, none),
        "lifted": ({}, up),
        "heavy": ({"body_mass": base["body_mass"].at[b].set(2 * mass),
                   "body_inertia": base["body_inertia"].at[b].multiply(2)}, up),
        "gripped": ({}, side),
        "slippery": ({"geom_friction": base["geom_friction"].at[g, 0].set(0.2)}, side),
        "damped": ({"dof_damping": base["dof_damping"].at[j1].set(20.0)}, none),
        "heavy_joint": ({"dof_armature": base["dof_armature"].at[j1].multiply(100)}, none),
        "stiff": ({"dof_frictionloss": base["dof_frictionloss"].at[j1].set(200.0)}, none),
        "weak": ({"actuator_gainprm": base["actuator_gainprm"].at[0, 0].multiply(0.01),
                  "actuator_biasprm": base["actuator_biasprm"].at[0, 2].multiply(0.01)}, none),
    }
    names = list(edits)
    params = {k: jnp.stack([edits[n][0].get(k, v) for n in names]) for k, v in base.items()}
    return names, params, jnp.asarray(np.stack([edits[n][1] for n in names]), jnp.float32)


def test_randomisation_reaches_the_physics(lift):
    env = lift
    names, params, forces = _variants(env)
    m = env.physics.mj_model
    qpos = np.asarray(_start(env, [(0.05, 0.0, 0.025)]).qpos)
    half = params["geom_size"][:, env._block_geoms[0], 0]
    ctrl = jnp.zeros(9).at[0].set(env._ctrl_high[0])

    @jax.jit
    def run(params, force, half):
        q = jnp.asarray(qpos).at[env._block_qpos[0] + 2].set(half)  # resting on the table at its size
        data = physics.reset_data(env.physics, q, params=params)

        def body(d, _):  # joint 1 (the vertical axis) at full commanded speed
            return physics.step(env.physics, d, ctrl, params=params, xfrc_applied=force), None

        last = jax.lax.scan(body, data, None, length=10)[0]
        return last.qvel[env._arm_dof[0]], last.qpos[env._block_qpos[0] : env._block_qpos[0] + 3]

    speed, block = jax.vmap(run)(params, forces, half)
    r = dict(zip(names, zip(np.asarray(speed), np.asarray(block))))
    top = float(m.actuator_ctrlrange[0, 1])
    assert r["base"][0] == pytest.approx(top, rel=0.02) and abs(r["base"][1][2] - 0.025) < 1e-3
    for size in ("small", "large"):  # a block rests on the table at its own size
        assert abs(r[size][1][2] - (0.0225 if size == "small" else 0.0275)) < 5e-4, size
    assert r["lifted"][1][2] > 0.1 and abs(r["heavy"][1][2] - 0.025) < 1e-3, "the same push lifts only the light block"
    assert abs(r["gripped"][1][0] - 0.05) < 1e-3 and r["slippery"][1][0] > 0.06, "lower friction lets it slide"
    kv, loss = 500.0, float(m.dof_frictionloss[env._arm_dof[0]])
    assert r["damped"][0] == pytest.approx((kv * top - loss) / (kv + 20.0), rel=0.01), "the servo against the damper"
    assert r["base"][0] - r["damped"][0] > 0.015
    assert r["heavy_joint"][0] < 0.5 * top and r["weak"][0] < 0.5 * top
    assert abs(r["stiff"][0]) < 0.05 * top, "friction loss above the torque limit holds the joint"


def test_scripted_grasp_lifts_the_block():
    env = mjxrl.make("JacoLift", impl="native", pixels=False, episode_length=200)

    @jax.jit
    def run(key):
        def body(s, _):
            s = env.step(s, jaco.scripted_grasp(env, s))
            return s, s.data.qpos[env._block_qpos[0] + 2]

        return jax.lax.scan(body, env.reset(key), None, length=120)

    state, z = run(jax.random.key(0))
    assert float(z[-1]) > 0.025 + 0.15 and int(state.task.max_stage) == 2 and float(state.reward) == 1.0


@pytest.mark.slow
def test_mjx_jax_matches_native_with_randomisation():
    """B = 1 on MJX-JAX: the same randomised start and grasp as native."""
    _mjx()
    envs = [mjxrl.make("JacoLift", impl=impl, pixels=False, randomise=True) for impl in ("native", "jax")]

    def run(env):
        @jax.jit
        def go(key):
            def body(s, _):
                s = env.step(s, jaco.scripted_grasp(env, s))
                return s, s.data.qpos[env._block_qpos[0] : env._block_qpos[0] + 3]

            return jax.lax.scan(body, env.reset(key), None, length=100)[1]

        return np.asarray(go(jax.random.key(0)))

    native, mjx_jax = run(envs[0]), run(envs[1])
    assert native[-1, 2] > 0.15
    np.testing.assert_allclose(mjx_jax[:, 2], native[:, 2], atol=5e-3)
