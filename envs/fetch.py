"""Fetch arm tasks: ``FetchReach``, ``FetchPush``, ``FetchPickAndPlace``, ``FetchSlide``.

Task semantics follow gymnasium-robotics' Fetch v4 (``fetch_env.py`` and the task
modules of gymnasium-robotics 1.4.2, read for every constant); the model is that
package's Fetch MJCF, loaded at run time from the installed package and edited with
``mujoco.MjSpec`` so that MJX-JAX can run it cheaply.

Spec (v4; r = range, h = height):

================  =======  =======  ============  ========
constant          Reach    Push     PickAndPlace  Slide
================  =======  =======  ============  ========
model file        reach    push     pick_and_place slide
base slides x,y   .4049,.48 .405,.48 .405,.48     .05,.48
has_object        no       yes      yes           yes
block_gripper     yes      yes      no            yes
gripper_extra_h   0.2      0.0      0.2           -0.02
target_in_the_air yes      no       yes           no
target_offset     0        0        0             (0.4,0,0)
obj_range         0.15     0.15     0.15          0.1
target_range      0.15     0.15     0.15          0.3
distance thresh.  0.05     0.05     0.05          0.05
================  =======  =======  ============  ========

Common: 20 substeps of 0.002 s (control dt 0.04 s); 50-step episodes, truncated only.
(Measured parity with the reference: ``tests/test_fetch_oracle.py``.)
Action ``a`` in [-1, 1]^4. Each step: the gripper actuators (PickAndPlace only) get
``ctrl = finger qpos + a[3]`` (position actuators are relative); the mocap is reset to
the gripper link's pose and moved by ``0.05 a[:3]`` with the quaternion increment
``[1, 0, 1, 0]`` added (MuJoCo normalises it); 20 physics steps; with a blocked gripper
the finger joints are then set to 0 and the state is forwarded. Observation (``observation``,
10-d Reach, 25-d otherwise): grip site position, [object position, object - grip,]
finger qpos (r, l), [object Euler xyz (``rotations.mat2euler``), object linear velocity
relative to the grip's, object angular velocity,] grip linear velocity, finger qvel;
every velocity multiplied by dt = 0.04. ``achieved_goal``: grip site (Reach) or object
site. ``object`` (mjxrl's, object-centric: a GAIL discriminator's input): achieved -
desired goal [, object - grip]. ``state``: ``observation`` and the goal. Goals:
``initial_gripper_xpos + U(-target_range, target_range)^3``; object tasks
add ``target_offset``, put z at the settled object height, and (PickAndPlace) lift it by
``U(0, 0.45)`` half the time. Object xy: ``initial_gripper_xy + U(-obj_range, obj_range)^2``
resampled while within 0.1 m of the gripper. Reward sparse ``-(d > 0.05)`` or dense
``-d``; ``success`` metric ``d < 0.05``. The start state is the reference's: the
initial joint values, the weld reset, the gripper moved to its start by 10 control
steps of mocap motion, computed once on the host with MuJoCo.

Deviations from the reference model (all for MJX; the same model on every backend):
  * Fixed base: the three base slide joints (damping 1e11) are removed and the base
    body placed where the slides held it. Observations do not include them.
  * Collisions: only the two finger boxes, the object, the table and the floor collide;
    the arm, head and torso meshes are visual only (163 candidate pairs, 576 contacts in
    the full scene; 6 pairs here). The reference arm never touches the table in these
    tasks' workspace, so this changes no contact the tasks rely on. The fingers meet the
    table as a plane at the table top (MJX-JAX's box-box contact point sits on a face,
    not mid-penetration as in MuJoCo, which moved the pressed-down gripper apart between
    backends; beyond the table's edge the plane still holds the fingers up: no task goes
    there); the floor meets only the object.
  * Mesh margins are 0 (MJX-JAX rejects them; the meshes do not collide anyway); the
    boxes keep the reference's 0.001, except the fingers in Slide (0: MJX-JAX has no
    margin for box-mesh pairs, and the puck is a mesh).
  * Static bodies are fused into the world (``compiler.fusestatic``): 33 -> 17 bodies,
    which makes MJX's level-by-level kinematics cheaper to compile and to run.
  * Slide's puck keeps the reference's cylinder (radius 0.025, half-height 0.02, mass 2,
    friction 0.1/0.005/0.0001), which rests on the table-top plane; MJX-JAX cannot
    collide a cylinder with the finger boxes, so the fingers hit a massless convex
    24-sided prism of the same size on the puck's body (``_add_puck_striker``). A puck
    struck past the table's edge slides on instead of falling (the episode fails either
    way unless it comes back to the goal).
  * Solver: Newton with ``solver_iterations``/``ls_iterations`` (defaults below, chosen by
    ``benchmarks/solver_settings.py``: 10/10 steps FetchPush identically to 100/50, 5/5 does not; the
    reference runs 100/50).
  * PickAndPlace (gripper not blocked): the reference reads poses and velocities after
    ``mj_step``, i.e. one 2 ms substep before the new state; here they describe the new
    state on every task (as after the forward pass of the blocked-gripper tasks). The
    mocap is then anchored on the new pose too, where the reference's is one substep old.

Each deviation is an entry of :data:`MODEL_EDITS` (``build_spec(task, config, edits)``
applies any subset), so its effect can be measured on the reference model itself.

Fidelity to the reference (``python -m benchmarks fidelity``: 200 episodes from the
reference's own resets, the scripted expert; ``benchmarks/results/cpu-2core/fidelity.json``,
``benchmarks/notes/fidelity.md``). "Version" is gymnasium-robotics on MuJoCo 3.3.7 against
its unmodified model stepped the same way on the installed MuJoCo; "edits" is that against
mjxrl's model. Expert success, closed loop (reference / its model on this MuJoCo / mjxrl)
and with mjxrl's expert actions replayed open loop (mjxrl's own / its model here /
reference), and the object's median final distance under the reference's actions:

============  =====================  =====================  ===============  =============
task          closed loop            mjxrl's actions        object: version  object: edits
============  =====================  =====================  ===============  =============
Push          0.920 / 0.885 / 0.915  0.915 / 0.870 / 0.755  13.3 mm          6.4 mm
PickAndPlace  0.990 / 0.975 / 0.965  0.965 / 0.965 / 0.965  3.9 mm           5.0 mm
Slide         0.255 / 0.350 / 0.410  0.410 / 0.315 / 0.145  57 mm            21 mm
============  =====================  =====================  ===============  =============

So the MuJoCo version accounts for most of the replay gap (Push 11.5 of 16 points, Slide
17 of 26.5). mjxrl's share: on Push it is the fixed base alone (every other edit leaves the
pushed object where it was, to 0.1 mm): the reference's base mesh rests in the floor on its
damped slides, and turning just that contact off moves the object as far (6.1 mm) and the
replays by as much (2.5-3.5 points) as fixing the base; closed loop mjxrl's expert succeeds
as often as the reference's (0.915 vs 0.92). On PickAndPlace the model edits move the object
0.5 mm; the rest is the substep-old mocap anchor above, with no effect on success. On Slide
the fixed base and the puck striker (MJX-JAX cannot collide a cylinder with a box) each move
the chaotic slide by centimetres; open-loop replays there swing by several points with any
change (the base contact alone: 4 points).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjxrl import core, physics
from mjxrl.envs import goal as goal_lib

N_SUBSTEPS = 20
MAX_POS_DELTA = 0.05
ROT_INCREMENT = (1.0, 0.0, 1.0, 0.0)
OBJECT_MIN_DIST = 0.1  # object start resampled while closer than this to the gripper (xy)
PUCK_SIDES = 24
_EPS4 = float(np.finfo(np.float64).eps * 4.0)
# collision bits: a pair collides when one's contype meets the other's conaffinity.
# Fingers hit the object and the table-top plane; the object hits the fingers, the
# table box and the floor; Slide's puck rests on the plane through its cylinder and is
# struck through its prism (see build_spec)
_OBJ, _TABLE, _TOP, _BASE = 1, 2, 4, 8
_GROUPS = {  # name: (contype, conaffinity)
    "fingers": (_TOP, _OBJ),
    "object": (_OBJ | _TABLE, 0),
    "table": (0, _TABLE),
    "table_top": (0, _TOP | _BASE),
    "puck_base": (_BASE, 0),
    "puck_strike": (_OBJ, 0),
}
# derived fields the env reads (native backend copies just these)
FIELDS = ("xpos", "xquat", "site_xpos", "site_xmat", "cvel", "subtree_com")
# the ``observation`` vector, in order: (name, size); the object's fields only on the object tasks
OBSERVATION_FIELDS = (
    ("grip", 3), ("object", 3), ("object_rel", 3), ("fingers", 2), ("object_rot", 3), ("object_velp", 3),
    ("object_velr", 3), ("grip_velp", 3), ("finger_vel", 2),
)
_OBJECT_FIELDS = ("object", "object_rel", "object_rot", "object_velp", "object_velr")


def observation_slices(has_object: bool) -> dict[str, slice]:
    """Where each named field lies in the ``observation`` vector of a task with or without
    an object (velocities are x dt, the object's linear one relative to the grip's)."""
    slices, at = {}, 0
    for name, size in OBSERVATION_FIELDS:
        if has_object or name not in _OBJECT_FIELDS:
            slices[name] = slice(at, at + size)
            at += size
    return slices


@dataclasses.dataclass(frozen=True)
class FetchTaskSpec:
    """The constants of one Fetch v4 task (see the module docstring's table)."""

    xml: str
    base_slides: tuple[float, float, float]
    object_qpos: tuple[float, ...] | None
    block_gripper: bool
    gripper_extra_height: float
    target_in_the_air: bool
    target_offset: tuple[float, float, float]
    obj_range: float
    target_range: float
    distance_threshold: float = 0.05
    trivial_distance: float = 0.2  # demos whose goal starts this close are trivial (Hong et al., 2019)

    @property
    def has_object(self) -> bool:
        """Whether the task moves an object (every task but Reach)."""
        return self.object_qpos is not None

    @property
    def kind(self) -> str:
        """The task's model name (``reach``, ``push``, ``pick_and_place``, ``slide``)."""
        return pathlib.Path(self.xml).stem


TASKS = {
    "FetchReach": FetchTaskSpec("reach.xml", (0.4049, 0.48, 0.0), None, True, 0.2, True, (0.0, 0.0, 0.0), 0.15, 0.15),
    "FetchPush": FetchTaskSpec(
        "push.xml", (0.405, 0.48, 0.0), (1.25, 0.53, 0.4, 1.0, 0.0, 0.0, 0.0), True, 0.0, False, (0.0, 0.0, 0.0),
        0.15, 0.15,
    ),
    "FetchPickAndPlace": FetchTaskSpec(
        "pick_and_place.xml", (0.405, 0.48, 0.0), (1.25, 0.53, 0.4, 1.0, 0.0, 0.0, 0.0), False, 0.2, True,
        (0.0, 0.0, 0.0), 0.15, 0.15,
    ),
    "FetchSlide": FetchTaskSpec(
        "slide.xml", (0.05, 0.48, 0.0), (1.7, 1.1, 0.41, 1.0, 0.0, 0.0, 0.0), True, -0.02, False, (0.4, 0.0, 0.0), 0.1,
        0.3, trivial_distance=0.1,
    ),
}
REWARD_TYPES = goal_lib.REWARD_TYPES
FetchTask = goal_lib.GoalTask  # per-episode fields: the (3,) goal and the episode's start


@dataclasses.dataclass(frozen=True)
class FetchConfig(goal_lib.GoalEnvConfig):
    """Fetch settings (task constants are fixed by the task id)."""

    solver_iterations: int = 10
    ls_iterations: int = 10


def assets_dir() -> pathlib.Path:
    """Folder of the Fetch MJCF files in the installed gymnasium-robotics."""
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError(
            "gymnasium-robotics is not installed; `pip install gymnasium-robotics` (a core dependency of mjxrl)"
        )
    return pathlib.Path(list(spec.submodule_search_locations)[0]) / "envs" / "assets" / "fetch"


def _prism_vertices(radius: float, half_height: float, sides: int) -> np.ndarray:
    angles = 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
    top = np.concatenate([ring, np.full((sides, 1), half_height)], axis=1)
    return np.concatenate([top, top * np.array([1.0, 1.0, -1.0])]).ravel()


def _add_puck_striker(spec: mujoco.MjSpec) -> None:
    """Slide's puck: MJX-JAX collides a cylinder with planes but not with boxes (the
    fingers), and a convex mesh with boxes, but its mesh-on-plane and mesh-on-box contacts
    made a resting prism rock and jump (0.3 m and 3 rad from native within 10 steps). So
    the reference's cylinder rests on the table-top plane and carries the mass, and a
    massless 24-sided prism of the same size, on the same body, is what the fingers hit."""
    puck = spec.geom("object0")
    radius, half_height = float(puck.size[0]), float(puck.size[1])
    spec.add_mesh(name="puck", uservert=_prism_vertices(radius, half_height, PUCK_SIDES))
    strike = puck.parent.add_geom(
        name="object0_strike", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="puck", mass=0.0,
        friction=puck.friction, condim=puck.condim, rgba=[0, 0, 0, 0],
    )
    strike.contype, strike.conaffinity = _GROUPS["puck_strike"]
    for side in "rl":  # MJX-JAX has no margin for box-mesh pairs
        spec.geom(f"robot0:{side}_gripper_finger_link").margin = 0.0


def _fix_base(spec: mujoco.MjSpec, task: FetchTaskSpec, config: FetchConfig) -> None:
    base = spec.body("robot0:base_link")
    base.pos = np.asarray(base.pos) + np.asarray(task.base_slides)
    for i in range(3):
        spec.delete(spec.joint(f"robot0:slide{i}"))


def _collision_set(spec: mujoco.MjSpec, task: FetchTaskSpec, config: FetchConfig) -> None:
    for geom in spec.geoms:
        geom.contype = geom.conaffinity = 0  # visual only unless given a group below
    table = next(g for g in spec.geoms if g.parent.name == "table0")  # unnamed in push/pick_and_place
    groups = [
        (spec.geom("robot0:r_gripper_finger_link"), "fingers"),
        (spec.geom("robot0:l_gripper_finger_link"), "fingers"),
        (table, "table"),
        (spec.geom("floor0"), "table"),
    ]
    if task.has_object:
        groups.append((spec.geom("object0"), "puck_base" if task.kind == "slide" else "object"))
    for geom, group in groups:
        geom.contype, geom.conaffinity = _GROUPS[group]
    # the fingers meet the table top as a plane: MJX's box-box contact puts the point on a
    # face instead of mid-penetration as MuJoCo does, and with the fingers pressed onto the
    # table (the reference's start pose) that alone moved the grip apart between backends
    # within one step (plane-box contacts agree)
    top = (
        np.asarray(table.pos) if table.parent.name == "world" else np.asarray(table.parent.pos) + np.asarray(table.pos)
    )
    plane = spec.worldbody.add_geom(
        name="table0_top", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[table.size[0], table.size[1], 1.0],
        pos=[top[0], top[1], top[2] + table.size[2]], rgba=[0, 0, 0, 0], friction=table.friction, condim=table.condim,
    )
    plane.contype, plane.conaffinity = _GROUPS["table_top"]


def _mesh_margins(spec: mujoco.MjSpec, task: FetchTaskSpec, config: FetchConfig) -> None:
    for geom in spec.geoms:
        if geom.type == mujoco.mjtGeom.mjGEOM_MESH:
            geom.margin = 0.0


def _puck_striker(spec: mujoco.MjSpec, task: FetchTaskSpec, config: FetchConfig) -> None:
    if task.kind == "slide":
        _add_puck_striker(spec)


def _fuse_static(spec: mujoco.MjSpec, task: FetchTaskSpec, config: FetchConfig) -> None:
    spec.compiler.fusestatic = True  # jointless bodies (cameras, table, ...) deepen MJX's kinematic tree


def _solver(spec: mujoco.MjSpec, task: FetchTaskSpec, config: FetchConfig) -> None:
    spec.option.iterations = config.solver_iterations
    spec.option.ls_iterations = config.ls_iterations


# mjxrl's edits of the reference MJCF, in the order they are applied (module docstring:
# deviations); each can be applied alone or in a prefix to the reference model to measure
# what it changes (benchmarks/fidelity.py)
MODEL_EDITS = {
    "fixed_base": _fix_base,
    "collision_set": _collision_set,
    "puck_striker": _puck_striker,  # Slide: what the fingers hit once the cylinder meets only the table top
    "mesh_margins": _mesh_margins,
    "fuse_static": _fuse_static,
    "solver": _solver,
}


def reference_spec(task: FetchTaskSpec) -> mujoco.MjSpec:
    """The reference MJCF as gymnasium-robotics ships it."""
    return mujoco.MjSpec.from_file(str(assets_dir() / task.xml))


def build_spec(task: FetchTaskSpec, config: FetchConfig, edits: tuple[str, ...] | None = None) -> mujoco.MjSpec:
    """The reference MJCF with ``edits`` (names of :data:`MODEL_EDITS`, applied in that
    table's order; default all of them: the model the envs run, edited for MJX)."""
    unknown = set(edits or ()) - set(MODEL_EDITS)
    if unknown:
        raise ValueError(f"unknown Fetch model edits {sorted(unknown)}; valid: {', '.join(MODEL_EDITS)}")
    spec = reference_spec(task)
    for name, edit in MODEL_EDITS.items():
        if edits is None or name in edits:
            edit(spec, task, config)
    return spec


def _settle(mj_model: mujoco.MjModel, task: FetchTaskSpec) -> tuple[goal_lib.StartState, np.ndarray, np.ndarray]:
    """The reference's ``_env_setup`` on the host: initial joints, weld reset, gripper
    moved to its start; returns the start state and the goal-sampling anchors (the
    gripper's start position, the settled object's height)."""
    data = mujoco.MjData(mj_model)
    if task.has_object:
        adr = mj_model.jnt_qposadr[mj_model.joint("object0:joint").id]
        data.qpos[adr : adr + 7] = task.object_qpos
    for i in range(mj_model.neq):  # reset_mocap_welds
        if mj_model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
            mj_model.eq_data[i, :7] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    mujoco.mj_forward(mj_model, data)
    grip = data.site("robot0:grip").xpos
    data.mocap_pos[0] = np.array([-0.498, 0.005, -0.431 + task.gripper_extra_height]) + grip
    data.mocap_quat[0] = ROT_INCREMENT
    for _ in range(10):
        mujoco.mj_step(mj_model, data, nstep=N_SUBSTEPS)
    height = np.array(data.site("object0").xpos[2] if task.has_object else 0.0)
    return goal_lib.capture_start(data), data.site("robot0:grip").xpos.copy(), height


def mat2euler(mat: jax.Array) -> jax.Array:
    """Relative xyz Euler angles of a rotation matrix (gymnasium-robotics' convention)."""
    cy = jnp.sqrt(mat[2, 2] ** 2 + mat[1, 2] ** 2)
    ok = cy > _EPS4
    z = jnp.where(ok, -jnp.arctan2(mat[0, 1], mat[0, 0]), -jnp.arctan2(-mat[1, 0], mat[1, 1]))
    y = -jnp.arctan2(-mat[0, 2], cy)
    x = jnp.where(ok, -jnp.arctan2(mat[1, 2], mat[2, 2]), 0.0)
    return jnp.stack([x, y, z])


class FetchEnv(goal_lib.GoalEnv):
    """One Fetch v4 task on MJX or native MuJoCo (module docstring).

    Attributes:
      task: the task's constants.
      observation_slices: where each named field lies in ``observation``
        (:func:`observation_slices`).
      initial_gripper_xpos, height_offset: the goal-sampling anchors.
    """

    def __init__(self, env_id: str, config: FetchConfig):
        self.env_id = env_id
        self.task = TASKS[env_id]
        self.config = config
        self.distance_threshold = self.task.distance_threshold
        self.trivial_distance = self.task.trivial_distance
        self.observation_slices = observation_slices(self.task.has_object)
        mj_model = build_spec(self.task, config).compile()
        start, gripper_xpos, height_offset = _settle(mj_model, self.task)
        self.physics = physics.load(mj_model, n_substeps=N_SUBSTEPS, **config.physics_options(), fields=FIELDS)
        m = mj_model
        self._grip_site = m.site("robot0:grip").id
        self._gripper_body = m.body("robot0:gripper_link").id
        self._grip_root = int(m.body_rootid[m.site_bodyid[self._grip_site]])
        self._fingers_qpos = np.array([m.jnt_qposadr[m.joint(f"robot0:{s}_gripper_finger_joint").id] for s in "rl"])
        self._fingers_dof = np.array([m.jnt_dofadr[m.joint(f"robot0:{s}_gripper_finger_joint").id] for s in "rl"])
        # position actuators (PickAndPlace): ctrl = qpos of the actuated joint + a[3]
        self._act_qpos = np.array([m.jnt_qposadr[m.actuator_trnid[i, 0]] for i in range(m.nu)], dtype=np.int32)
        if self.task.has_object:
            self._obj_site = m.site("object0").id
            self._obj_root = int(m.body_rootid[m.site_bodyid[self._obj_site]])
            self._obj_qpos = int(m.jnt_qposadr[m.joint("object0:joint").id])
        self.set_start(start)
        self.initial_gripper_xpos = jnp.asarray(gripper_xpos, jnp.float32)
        self.height_offset = jnp.asarray(height_offset, jnp.float32)

    @property
    def action_size(self) -> int:
        return 4

    @property
    def controlled_action_size(self) -> int:
        """3 where the gripper is blocked (the grip command a[3] moves nothing), else 4."""
        return 3 if self.task.block_gripper else 4

    # -- observation ----------------------------------------------------------------

    def _site_velocity(self, data, site: int, root: int) -> tuple[jax.Array, jax.Array]:
        """World linear and angular velocity of a site (``mj_objectVelocity``)."""
        body = int(self.physics.mj_model.site_bodyid[site])
        ang, lin = data.cvel[body, :3], data.cvel[body, 3:]
        return lin + jnp.cross(ang, data.site_xpos[site] - data.subtree_com[root]), ang

    def achieved_goal(self, data) -> jax.Array:
        """The grip site (Reach) or the object site."""
        return data.site_xpos[self._obj_site if self.task.has_object else self._grip_site]

    def observation(self, data) -> jax.Array:
        """The reference's ``observation`` (module docstring; fields: ``observation_slices``)."""
        dt = self.dt
        grip = data.site_xpos[self._grip_site]
        grip_velp = self._site_velocity(data, self._grip_site, self._grip_root)[0] * dt
        fingers = data.qpos[self._fingers_qpos]
        finger_vel = data.qvel[self._fingers_dof] * dt
        if not self.task.has_object:
            return jnp.concatenate([grip, fingers, grip_velp, finger_vel])
        obj = data.site_xpos[self._obj_site]
        rot = mat2euler(data.site_xmat[self._obj_site].reshape(3, 3))
        velp, velr = self._site_velocity(data, self._obj_site, self._obj_root)
        return jnp.concatenate(
            [grip, obj, obj - grip, fingers, rot, velp * dt - grip_velp, velr * dt, grip_velp, finger_vel]
        )

    def extra_obs(self, data, achieved: jax.Array, goal: jax.Array) -> core.Obs:
        """``object``: object-centric features (a GAIL discriminator's input): the goal
        relative to what must reach it, and on the object tasks the object relative to the
        gripper."""
        offsets = [achieved - goal]
        if self.task.has_object:
            offsets.append(achieved - data.site_xpos[self._grip_site])
        return {"object": jnp.concatenate(offsets)}

    # -- reset ----------------------------------------------------------------------

    def _sample_object_xy(self, key: jax.Array) -> jax.Array:
        anchor = self.initial_gripper_xpos[:2]
        r = self.task.obj_range

        def far_enough(carry):
            return jnp.linalg.norm(carry[1] - anchor) >= OBJECT_MIN_DIST

        def draw(carry):
            k, _ = carry
            k, sub = jax.random.split(k)
            return k, anchor + jax.random.uniform(sub, (2,), minval=-r, maxval=r)

        return jax.lax.while_loop(lambda c: ~far_enough(c), draw, (key, anchor))[1]

    def _sample_goal(self, key: jax.Array) -> jax.Array:
        k_xyz, k_air, k_h = jax.random.split(key, 3)
        r = self.task.target_range
        goal = self.initial_gripper_xpos + jax.random.uniform(k_xyz, (3,), minval=-r, maxval=r)
        if not self.task.has_object:
            return goal
        goal = (goal + jnp.asarray(self.task.target_offset)).at[2].set(self.height_offset)
        if self.task.target_in_the_air:
            lift = jnp.where(jax.random.uniform(k_air) < 0.5, jax.random.uniform(k_h, minval=0.0, maxval=0.45), 0.0)
            goal = goal.at[2].add(lift)
        return goal

    def sample_start(self, key: jax.Array) -> core.EpisodeStart:
        """A fresh episode start: object placement and goal, as the reference's reset."""
        k_obj, k_goal = jax.random.split(key)
        qpos = self.initial_qpos
        if self.task.has_object:
            qpos = qpos.at[self._obj_qpos : self._obj_qpos + 2].set(self._sample_object_xy(k_obj))
        return core.EpisodeStart(qpos=qpos, qvel=self.initial_qvel, goal=self._sample_goal(k_goal))

    # -- step -----------------------------------------------------------------------

    def advance(self, data, action: jax.Array):
        """Mocap motion and grip command of one control step (module docstring)."""
        ctrl = data.qpos[self._act_qpos] + action[3] if self.physics.mj_model.nu else jnp.zeros(0)
        mocap_pos = (data.xpos[self._gripper_body] + MAX_POS_DELTA * action[:3])[None]
        mocap_quat = (data.xquat[self._gripper_body] + jnp.asarray(ROT_INCREMENT))[None]
        pin = (self._fingers_qpos, jnp.zeros(2)) if self.task.block_gripper else None  # fingers held shut
        return physics.step(self.physics, data, ctrl, mocap_pos=mocap_pos, mocap_quat=mocap_quat, pin_qpos=pin)


def _factory(env_id: str):
    def make(config: FetchConfig) -> FetchEnv:
        return FetchEnv(env_id, config)

    return make


for _env_id in TASKS:
    core.register(_env_id, _factory(_env_id), FetchConfig)
