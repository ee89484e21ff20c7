"""Kinova Jaco block tasks of Zhu et al. (2018): ``JacoLift``, ``JacoStack``, ``JacoClear``.

The model is dm_control's Jaco (``dm_control/third_party/kinova``: ``jaco_arm.xml`` with
``jaco_hand.xml`` attached at the arm's ``wristsite``), loaded at run time from the
installed dm_control package and edited with ``mujoco.MjSpec`` (:func:`build_arm_scene`,
which later arm tasks reuse). Its license (BSD-3, Kinova inc. and the dm_control
authors) is ``envs/jaco_LICENSE``; the wheel does not ship it, so it lives here.

Actuators, as dm_control's ``jaco_arm.py``/``jaco_hand.py`` add them in Python: velocity
servos on the 9 hinges; arm ``kv`` 500, ctrlrange +-36 deg/s (joints 1-3) and +-48 deg/s
(4-6), forcerange +-30.5 / +-6.8 N m; fingers ``kv`` 10, ctrlrange +-5 rad/s, forcerange
+-1 N m. An action ``a`` in [-1, 1]^9 is ``ctrl = a * ctrlrange``.

Scene, as dm_control's manipulation arena: the arm's base at (0, 0.4, 0) on the floor
plane (the "table", z = 0), a light above, camera ``front_close`` (pos (0, -0.6, 0.75),
xyaxes (1 0 0, 0 0.7 0.75), fovy 45), 0.002 s physics steps. Control at 20 Hz (25 physics
steps, as the paper's controller). Reset: the arm at dm_control's lift start (the
pinch site, dm_control's tool centre point, at the centre (0, 0, 0.3) of its TCP box
pointing down, solved once by inverse kinematics on the host) plus U(-arm_noise,
arm_noise) per arm joint; each finger closed by a factor U(0, 1) as dm_control's
``set_grasp``; blocks at rest on the table, uniform in the square |x|, |y| <=
``workspace`` with a uniform yaw, at least ``block_gap`` apart edge to edge (rejection).

Tasks (paper, Appendix C; a stage is a function of the physical state, the reward is
the stage's constant; orange is block 0, pink block 1):

==========  =====  =========================================================  ==========================
task        steps  stages                                                     rewards
==========  =====  =========================================================  ==========================
JacoLift    100    initial, reach, lift                                       0, 0.125, 1
JacoStack   500    initial, reach orange, lift orange, orange on pink         0, 0.125, 0.25, 1
JacoClear   1000   initial, reach, lift, stacked, both blocks lifted          0, 0.125, 0.25, 1, 2
==========  =====  =========================================================  ==========================

A state's stage is the highest stage whose predicate holds (:func:`stage_predicates`).
``metrics``: ``stage`` (this step's) and ``max_stage`` (highest so far in the episode;
both also in ``state.task``), ``success`` (the final stage reached now).

Observations: ``proprio`` (24: sin, cos of the 6 arm joints, their 6 velocities, sin,
cos of the 3 finger joints), ``state`` (qpos, qvel: the full physical state, for a value
function), ``object`` (per block: block - pinch site, block position, block quaternion),
``aux_target`` (block positions), and with ``pixels=True`` ``pixels`` (uint8 64x64x3 from
``front_close``, :mod:`mjxrl.render`'s ray caster on every backend).

Domain randomisation (``randomise=True``; drawn at reset inside jit into the episode's
start, passed as ``params`` to every physics call, on every backend): block edge length,
mass (inertia follows), sliding friction; per robot dof: damping, armature, friction
loss, and the actuator gain ``kv`` (``gainprm[0]`` and ``-biasprm[2]`` together, so the
servo still tracks its velocity); appearance (colours of every geom including the table,
light direction, ambient light, camera pose) through :class:`mjxrl.render.RandomiseConfig`
plus a per-block colour jitter.

Deviations from dm_control's model (all for MJX-JAX, the same model on every backend):
  * Collisions: every mesh and the ``ring_*`` cylinders are visual only (MJX-JAX has no
    cylinder-mesh or mesh margin support, and meshes are costly). The robot collides
    through invisible capsules fitted to each link's, the palm's and each finger segment's
    mesh vertices (:func:`fit_capsule`); box fingertips let the block slip, capsules do not.
    Against the blocks each fingertip is a row of ``fingertip_spheres`` (4) spheres along
    its capsule instead (the capsule still meets the table): MJX-JAX's capsule-box test
    (``capsule_convex``) drops shallow fingertip contacts native MuJoCo keeps, and the grasp
    then differs between backends by millimetres; sphere-box is exact on both
    (``benchmarks/notes/contact_parity.md``). Four keeps the static contact budget at 96.
    The robot does not collide with itself (dm_control excludes only adjacent bodies);
    it collides with the blocks and the table, the blocks with each other and the table.
  * Friction: robot colliders have sliding friction 0.5 and the table 0.4 (dm_control's
    ground), below the blocks' range, so MuJoCo's max-combination makes the block's own
    friction (randomised) govern every contact it takes part in.
  * ``noslip_iterations`` is 0 (dm_control: 5) on every backend: MJX-JAX ignores it, and
    the same model must run everywhere. The elliptic cone is kept.
  * Static bodies are fused into the world (``compiler.fusestatic``), which makes MJX's
    level-by-level kinematics cheaper.
  * Solver: Newton with ``solver_iterations``/``ls_iterations`` (10/10 by default, as
    Fetch; dm_control uses MuJoCo's 100/50); the scripted grasp test lifts the block with it.
  * The blocks' collision bounds (``geom_rbound``, ``geom_aabb``) are compiled for the
    largest size the randomisation can draw, so a drawn size never escapes the broad phase.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mjxrl import core, physics, render

ARM_JOINTS = tuple(f"joint_{i}" for i in range(1, 7))
FINGER_JOINTS = ("finger_1", "finger_2", "finger_3")
ARM_KV, FINGER_KV = 500.0, 10.0
ARM_VELOCITY = (np.deg2rad(36.0),) * 3 + (np.deg2rad(48.0),) * 3
ARM_TORQUE = (30.5,) * 3 + (6.8,) * 3
FINGER_VELOCITY, FINGER_FORCE = 5.0, 1.0
ARM_OFFSET = (0.0, 0.4, 0.0)
FRONT_CLOSE = ((0.0, -0.6, 0.75), (1.0, 0.0, 0.0, 0.0, 0.7, 0.75))
DOWN_QUAT = (0.0, 0.70710678118, 0.70710678118, 0.0)
TCP_START = (0.0, 0.0, 0.3)  # centre of dm_control's lift TCP box
TCP_SITE = "pinchsite"
# each block's entries in the ``object`` observation: offset from the pinch site, position, quaternion
BLOCK_OBS = {"rel": slice(0, 3), "pos": slice(3, 6), "quat": slice(6, 10)}
BLOCK_OBS_SIZE = 10
TIMESTEP, N_SUBSTEPS = 0.002, 25
BLOCK_RGBA = ((1.0, 0.5, 0.1, 1.0), (1.0, 0.45, 0.75, 1.0))  # orange, pink
ROBOT_FRICTION, TABLE_FRICTION = 0.5, 0.4
HARD_SOLIMP, HARD_SOLREF = (0.99, 0.999, 0.001, 0.5, 2.0), (0.01, 1.0)  # dm_control's common.xml
# collision bits: a pair collides when one's contype meets the other's conaffinity
_ROBOT, _BLOCK, _TIP_ON_BLOCK, _TIP_ON_TABLE = 1, 2, 4, 8
_GROUPS = {"robot": (_ROBOT, 0), "block": (_BLOCK, _ROBOT | _BLOCK | _TIP_ON_BLOCK),
           "table": (0, _ROBOT | _BLOCK | _TIP_ON_TABLE), "tip_on_block": (_TIP_ON_BLOCK, 0),
           "tip_on_table": (_TIP_ON_TABLE, 0)}
_COLLIDER_GROUP = 3  # invisible by default (MuJoCo shows groups 0-2)
# mesh geom -> collider name; every robot mesh with volume gets a capsule (the base is
# fused into the world and never moves, the insert lies inside the palm)
COLLIDERS = {
    "link_1": "link_1_col", "link_2": "link_2_col", "link_3": "link_3_col", "link_4": "link_4_col",
    "link_5": "link_5_col", "link_6_main": "palm_col",
    **{f"finger_knuckle_{i}": f"finger_knuckle_{i}_col" for i in (1, 2, 3)},
    **{f"finger_tip_{i}": f"finger_tip_{i}_col" for i in (1, 2, 3)},
}
FIELDS = ("xpos", "xquat", "xmat", "site_xpos", "site_xmat", "xanchor", "xaxis")


def kinova_dir() -> pathlib.Path:
    """Folder of dm_control's Kinova Jaco model in the installed package."""
    spec = importlib.util.find_spec("dm_control")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("dm_control is not installed; `pip install dm_control` (a core dependency of mjxrl)")
    return pathlib.Path(list(spec.submodule_search_locations)[0]) / "third_party" / "kinova"


def fit_capsule(vertices: np.ndarray, quantile: float = 0.95) -> tuple[np.ndarray, np.ndarray, float]:
    """A capsule around a mesh's vertices (body frame): its axis is their principal
    direction, its radius the ``quantile`` of their distances from that axis (a thin
    outlying flange does not fatten the whole link), its end caps reach the extreme
    vertices along the axis. Returns (from, to, radius)."""
    centre = vertices.mean(0)
    _, _, vt = np.linalg.svd(vertices - centre, full_matrices=False)
    axis = vt[0]
    t = (vertices - centre) @ axis
    perp = np.linalg.norm((vertices - centre) - t[:, None] * axis, axis=1)
    radius = float(np.quantile(perp, quantile))
    lo, hi = t.min() + radius, t.max() - radius
    if lo > hi:  # shorter than wide: a sphere-like capsule at the middle
        lo = hi = 0.5 * (t.min() + t.max())
    return centre + lo * axis, centre + hi * axis, radius


def _mesh_vertices_in_body(m: mujoco.MjModel, geom: int) -> np.ndarray:
    mesh = m.geom_dataid[geom]
    adr, num = m.mesh_vertadr[mesh], m.mesh_vertnum[mesh]
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, m.geom_quat[geom])
    return m.mesh_vert[adr : adr + num] @ rot.reshape(3, 3).T + m.geom_pos[geom]


def _xyaxes_quat(xyaxes) -> np.ndarray:
    x = np.asarray(xyaxes[:3], float)
    x /= np.linalg.norm(x)
    y = np.asarray(xyaxes[3:], float)
    y -= (y @ x) * x
    y /= np.linalg.norm(y)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack([x, y, np.cross(x, y)], axis=1).ravel())
    return quat


_HAND_PREFIX = "jaco_hand/"


def _load_robot() -> mujoco.MjSpec:
    """dm_control's arm with its hand attached at ``wristsite`` (no actuators yet)."""
    root = kinova_dir()
    arm = mujoco.MjSpec.from_file(str(root / "jaco_arm.xml"))
    hand = mujoco.MjSpec.from_file(str(root / "jaco_hand.xml"))
    arm.site("wristsite").attach_body(hand.body("hand"), _HAND_PREFIX, "")
    for exclude in list(arm.excludes):  # they name bodies by string; the robot has no self-collision anyway
        arm.delete(exclude)
    for group in (arm.bodies, arm.geoms, arm.joints, arm.sites):  # back to dm_control's names
        for element in group:
            if element.name.startswith(_HAND_PREFIX):
                element.name = element.name[len(_HAND_PREFIX):]
    return arm


def _add_actuators(spec: mujoco.MjSpec) -> None:
    specs = [(j, ARM_KV, v, f) for j, v, f in zip(ARM_JOINTS, ARM_VELOCITY, ARM_TORQUE)]
    specs += [(j, FINGER_KV, FINGER_VELOCITY, FINGER_FORCE) for j in FINGER_JOINTS]
    for joint, kv, vel, force in specs:
        act = spec.add_actuator(name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        act.gainprm[0] = kv
        act.biasprm[:3] = [0.0, 0.0, -kv]
        act.ctrllimited = act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [-vel, vel]
        act.forcerange = [-force, force]


def spheres_along(start: np.ndarray, end: np.ndarray, n: int) -> np.ndarray:
    """``n`` >= 2 sphere centres evenly spaced from ``start`` to ``end`` (n, 3)."""
    if n < 2:
        raise ValueError(f"fingertip_spheres must be 0 (capsules) or >= 2, got {n}")
    return start + np.linspace(0.0, 1.0, n)[:, None] * (end - start)


def _add_collider(body, name: str, kind, radius: float, group: str, **where) -> None:
    finger = "finger" in name
    col = body.add_geom(
        name=name, type=kind, size=[radius, 0, 0], mass=0.0, group=_COLLIDER_GROUP, rgba=[0.9, 0.2, 0.2, 0.5],
        friction=[ROBOT_FRICTION, 0.005, 0.0001], solimp=HARD_SOLIMP, solref=HARD_SOLREF, condim=4 if finger else 3,
        margin=0.0, **where,
    )
    col.contype, col.conaffinity = _GROUPS[group]
    col.material = col.meshname = ""


def build_arm_scene(
    block_sizes: tuple[float, ...] = (0.05,),
    block_masses: tuple[float, ...] | None = None,
    *,
    solver_iterations: int = 10,
    ls_iterations: int = 10,
    fingertip_spheres: int = 0,
) -> mujoco.MjSpec:
    """dm_control's Jaco on a table with cube blocks, edited for MJX (module docstring).

    Args:
      block_sizes: edge length of each cube block (free bodies ``block_<i>`` with box
        geoms of the same name, coloured orange, pink, ...); empty for none.
      block_masses: mass of each block (default 0.1 kg each).
      solver_iterations, ls_iterations: Newton solver limits.
      fingertip_spheres: 0 for capsule fingertips; n >= 2: against the blocks each fingertip
        is n spheres of its capsule's radius spaced evenly along its segment
        (:func:`spheres_along`, named ``finger_tip_<i>_col_<j>``), and the capsule collides
        with the table only.

    Returns the spec (compile it, or add task objects first: a peg, a string, ...). Robot
    colliders are named ``<link>_col`` (:data:`COLLIDERS`); the table geom ``table``.
    """
    spec = _load_robot()
    # capsule colliders fitted to the compiled meshes (MuJoCo re-centres meshes at compile)
    probe = spec.compile()
    for geom in spec.geoms:
        geom.contype = geom.conaffinity = 0
        if geom.type == mujoco.mjtGeom.mjGEOM_MESH:
            geom.margin = 0.0
    for mesh_geom, name in COLLIDERS.items():
        start, end, radius = fit_capsule(_mesh_vertices_in_body(probe, probe.geom(mesh_geom).id))
        body = spec.geom(mesh_geom).parent
        if fingertip_spheres and name.startswith("finger_tip"):
            for j, centre in enumerate(spheres_along(start, end, fingertip_spheres)):
                _add_collider(body, f"{name}_{j}", mujoco.mjtGeom.mjGEOM_SPHERE, radius, "tip_on_block", pos=centre)
            _add_collider(body, name, mujoco.mjtGeom.mjGEOM_CAPSULE, radius, "tip_on_table",
                          fromto=np.concatenate([start, end]))
        else:
            _add_collider(body, name, mujoco.mjtGeom.mjGEOM_CAPSULE, radius, "robot",
                          fromto=np.concatenate([start, end]))
    _add_actuators(spec)
    spec.body("b_base").pos = ARM_OFFSET
    world = spec.worldbody
    table = world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.0, 1.0, 0.1],
                           rgba=[0.25, 0.3, 0.35, 1], friction=[TABLE_FRICTION, 0.005, 0.0001],
                           solimp=[0.95, 0.99, 0.001, 0.5, 2.0], solref=[0.002, 1.0])
    table.contype, table.conaffinity = _GROUPS["table"]
    table.material = ""
    world.add_light(name="top", pos=[0, 0, 1.5], dir=[0, 0, -1], diffuse=[0.7, 0.7, 0.7], specular=[0.3, 0.3, 0.3],
                    castshadow=True)
    world.add_camera(name="front_close", pos=FRONT_CLOSE[0], quat=_xyaxes_quat(FRONT_CLOSE[1]), fovy=45.0)
    masses = block_masses if block_masses is not None else (0.1,) * len(block_sizes)
    for i, (size, mass) in enumerate(zip(block_sizes, masses)):
        body = world.add_body(name=f"block_{i}", pos=[0.1 * i, 0.0, size / 2])
        body.add_freejoint(name=f"block_{i}")
        h = size / 2
        g = body.add_geom(name=f"block_{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[h, h, h], mass=mass,
                          rgba=BLOCK_RGBA[i % len(BLOCK_RGBA)], friction=[1.0, 0.005, 0.0001], condim=4)
        g.contype, g.conaffinity = _GROUPS["block"]
        g.material = ""
    spec.option.timestep = TIMESTEP
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.noslip_iterations = 0  # MJX-JAX ignores noslip: off on every backend
    spec.option.iterations = solver_iterations
    spec.option.ls_iterations = ls_iterations
    spec.compiler.fusestatic = True
    spec.visual.headlight.diffuse = [0.6, 0.6, 0.6]
    spec.visual.headlight.ambient = [0.3, 0.3, 0.3]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    return spec


def solve_start_pose(m: mujoco.MjModel, target=TCP_START, quat=DOWN_QUAT, iterations: int = 200,
                     restarts: int = 20) -> np.ndarray:
    """Arm joint angles that put the pinch site at ``target`` with orientation ``quat``:
    damped least squares on the host from seeded random starts, as dm_control's TCP
    initialiser (which also retries from random joint angles); deterministic."""
    d = mujoco.MjData(m)
    joints = [m.joint(j).id for j in ARM_JOINTS]
    arm_dofs, arm_qpos = m.jnt_dofadr[joints], m.jnt_qposadr[joints]
    lo, hi = m.jnt_range[joints].T
    limited = hi > lo
    site = m.site(TCP_SITE).id
    target_mat = np.zeros(9)
    mujoco.mju_quat2Mat(target_mat, np.asarray(quat, float))
    target_mat = target_mat.reshape(3, 3)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    rng = np.random.default_rng(0)
    for _ in range(restarts):
        d.qpos[arm_qpos] = np.where(limited, rng.uniform(lo, hi), rng.uniform(-np.pi, np.pi, 6))
        for _ in range(iterations):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            cur = d.site_xmat[site].reshape(3, 3)
            err = np.concatenate([np.asarray(target) - d.site_xpos[site],
                                  0.5 * sum(np.cross(cur[:, i], target_mat[:, i]) for i in range(3))])
            mujoco.mj_jacSite(m, d, jacp, jacr, site)
            jac = np.concatenate([jacp, jacr])[:, arm_dofs]
            dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-3 * np.eye(6), err)
            dq *= min(1.0, 0.2 / (np.linalg.norm(dq) + 1e-12))  # bounded steps
            d.qpos[arm_qpos] = np.where(limited, np.clip(d.qpos[arm_qpos] + dq, lo, hi), d.qpos[arm_qpos] + dq)
        if np.linalg.norm(err[:3]) < 1e-4 and np.linalg.norm(err[3:]) < 1e-3:
            q = d.qpos[arm_qpos].copy()
            q[~limited] = (q[~limited] + np.pi) % (2 * np.pi) - np.pi  # unlimited joints in [-pi, pi)
            return q
    raise RuntimeError(f"no inverse-kinematics solution puts {TCP_SITE} at {target}")


# --- tasks -------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class JacoTaskSpec:
    """One task: its blocks, episode length and the reward of each stage."""

    num_blocks: int
    episode_length: int
    stage_rewards: tuple[float, ...]

    @property
    def stages(self) -> int:
        return len(self.stage_rewards)


TASKS = {
    "JacoLift": JacoTaskSpec(1, 100, (0.0, 0.125, 1.0)),
    "JacoStack": JacoTaskSpec(2, 500, (0.0, 0.125, 0.25, 1.0)),
    "JacoClear": JacoTaskSpec(2, 1000, (0.0, 0.125, 0.25, 1.0, 2.0)),
}


@dataclasses.dataclass(frozen=True)
class JacoConfig(core.EnvConfig):
    """Jaco block-task settings (task constants are fixed by the task id; each task's
    config subclass sets its episode length).

    Stage thresholds (metres; block centre = its geom centre, the pinch site is the grip):
      reach_distance: 0.05: the pinch site within a block edge length of the orange block's
        centre (a hand around a 5 cm block has its pinch site inside it).
      lift_height: 0.05: the orange block's lowest corner a block height above the table
        while reached (held, not knocked over: a toppled block's corner stays at 0); in
        Clear both blocks' lowest corners (the pink one held under the orange).
      stack_xy: 0.02: orange centre over pink within 2 cm (its centre is over the pink's
        top face, so it rests on it even with a 5 % size change).
      stack_gap: 0.01: orange's lowest corner within 1 cm of pink's highest (resting on it;
        a tilted cube or a small bounce still counts).

    Collision: fingertip_spheres: spheres per fingertip against the blocks (0: the fitted
      capsule, which MJX-JAX collides less exactly; module docstring).
    """

    episode_length: int = 100
    solver_iterations: int = 10
    ls_iterations: int = 10
    pixels: bool = True
    image_size: int = 64
    block_size: float = 0.05
    block_mass: float = 0.1
    workspace: float = 0.1
    block_gap: float = 0.02
    arm_noise: float = 0.1
    reach_distance: float = 0.05
    lift_height: float = 0.05
    stack_xy: float = 0.02
    stack_gap: float = 0.01
    fingertip_spheres: int = 4
    # domain randomisation (off by default): ranges are absolute (size, mass, friction)
    # or scale factors of the model's values (dynamics)
    randomise: bool = False
    block_size_range: tuple[float, float] = (0.045, 0.055)
    block_mass_range: tuple[float, float] = (0.05, 0.2)
    block_friction_range: tuple[float, float] = (0.7, 1.3)
    damping_scale: tuple[float, float] = (0.5, 2.0)
    armature_scale: tuple[float, float] = (0.8, 1.2)
    frictionloss_scale: tuple[float, float] = (0.5, 1.5)
    gain_scale: tuple[float, float] = (0.8, 1.2)
    block_rgb: float = 0.1
    # the rendered scene's per-episode ranges (with randomise; --set env.appearance.rgb=0.1)
    appearance: render.RandomiseConfig = render.RandomiseConfig(rgb=0.2, light=0.3, ambient=0.3, cam_pos=0.01,
                                                                cam_rot=0.02)

    def validate(self) -> None:
        super().validate()
        if self.solver_iterations < 1 or self.ls_iterations < 1:
            raise ValueError("solver_iterations and ls_iterations must be >= 1")
        if self.fingertip_spheres == 1 or self.fingertip_spheres < 0:
            raise ValueError(f"fingertip_spheres must be 0 (capsules) or >= 2, got {self.fingertip_spheres}")
        if self.image_size < 1:
            raise ValueError(f"image_size must be >= 1, got {self.image_size}")
        for name in ("block_size", "block_mass", "reach_distance", "lift_height", "stack_xy", "stack_gap"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("workspace", "block_gap", "arm_noise", "block_rgb"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("block_size_range", "block_mass_range", "block_friction_range", "damping_scale", "armature_scale",
                     "frictionloss_scale", "gain_scale"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be (low, high) with 0 < low <= high, got {(lo, hi)}")


@dataclasses.dataclass(frozen=True)
class JacoLiftConfig(JacoConfig):
    episode_length: int = TASKS["JacoLift"].episode_length


@dataclasses.dataclass(frozen=True)
class JacoStackConfig(JacoConfig):
    episode_length: int = TASKS["JacoStack"].episode_length


@dataclasses.dataclass(frozen=True)
class JacoClearConfig(JacoConfig):
    episode_length: int = TASKS["JacoClear"].episode_length


CONFIGS = {"JacoLift": JacoLiftConfig, "JacoStack": JacoStackConfig, "JacoClear": JacoClearConfig}


@struct.dataclass
class JacoStart:
    """A recorded episode start: reset to it with ``reset_to(start, key)`` to replay an
    episode exactly. ``params`` (physics fields, :mod:`mjxrl.physics`) and ``appearance``
    are ``None`` unless randomised."""

    qpos: jax.Array
    qvel: jax.Array
    block_half: jax.Array  # (num_blocks,) half edge lengths
    params: Any = None
    appearance: Any = None


@struct.dataclass
class JacoTask:
    """Per-episode task fields: the start, this step's stage and the highest so far."""

    start: JacoStart
    stage: jax.Array  # int32
    max_stage: jax.Array  # int32


def block_corners_z(pos: jax.Array, mat: jax.Array, half: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Lowest and highest corner heights of a cube (centre, 3x3 rotation, half edge)."""
    reach = half * jnp.sum(jnp.abs(mat[2]))
    return pos[2] - reach, pos[2] + reach


def stage_predicates(grip: jax.Array, pos: jax.Array, mat: jax.Array, half: jax.Array, config: JacoConfig) -> dict:
    """The stage predicates of the physical state (module docstring), as booleans.

    Args:
      grip: pinch site position (3,).
      pos, mat, half: block centres (n, 3), rotations (n, 3, 3), half edge lengths (n,).
    """
    low, high = jax.vmap(block_corners_z)(pos, mat, half)
    reached = jnp.linalg.norm(grip - pos[0]) < config.reach_distance
    out = {"reach": reached, "lift": reached & (low[0] > config.lift_height)}
    if pos.shape[0] > 1:
        over = jnp.linalg.norm(pos[0, :2] - pos[1, :2]) < config.stack_xy
        out["stack"] = over & (jnp.abs(low[0] - high[1]) < config.stack_gap)
        out["both_lifted"] = out["stack"] & (low[1] > config.lift_height)
    return out


class JacoEnv(core.Env):
    """One Jaco block task on MJX or native MuJoCo (module docstring)."""

    def __init__(self, env_id: str, config: JacoConfig):
        self.env_id = env_id
        self.task = TASKS[env_id]
        self.config = config
        n = self.task.num_blocks
        largest = max(config.block_size, config.block_size_range[1]) if config.randomise else config.block_size
        spec = build_arm_scene((largest,) * n, (config.block_mass,) * n, solver_iterations=config.solver_iterations,
                               ls_iterations=config.ls_iterations, fingertip_spheres=config.fingertip_spheres)
        m = spec.compile()
        self._block_geoms = np.array([m.geom(f"block_{i}").id for i in range(n)])
        self._block_bodies = np.array([m.body(f"block_{i}").id for i in range(n)])
        self._block_qpos = np.array([m.jnt_qposadr[m.joint(f"block_{i}").id] for i in range(n)])
        # nominal size and inertia; collision bounds stay those of the largest size
        h = config.block_size / 2
        m.geom_size[self._block_geoms] = h
        m.body_inertia[self._block_bodies] = 2.0 / 3.0 * config.block_mass * h * h
        mujoco.mj_setConst(m, mujoco.MjData(m))
        self.physics = physics.load(m, n_substeps=N_SUBSTEPS, **config.physics_options(), fields=FIELDS)
        self._tcp = m.site(TCP_SITE).id
        self._arm_joints = np.array([m.joint(j).id for j in ARM_JOINTS])
        self._arm_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self._arm_dof = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self._finger_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in FINGER_JOINTS])
        self._robot_dof = np.concatenate([self._arm_dof, [m.jnt_dofadr[m.joint(j).id] for j in FINGER_JOINTS]])
        self._finger_range = m.jnt_range[[m.joint(j).id for j in FINGER_JOINTS]]
        self._ctrl_high = jnp.asarray(m.actuator_ctrlrange[:, 1], jnp.float32)
        self._stage_rewards = jnp.asarray(self.task.stage_rewards, jnp.float32)
        q0 = np.zeros(m.nq)
        q0[self._arm_qpos] = solve_start_pose(m)
        q0[self._finger_qpos] = self._finger_range[:, 0]
        self.start_qpos = jnp.asarray(q0, jnp.float32)
        self.scene = (render.make_scene(m, "front_close", config.image_size, config.image_size)
                      if config.pixels else None)
        if self.scene is not None:
            self._block_render = np.array([list(self.scene.geom_ids).index(g) for g in self._block_geoms])

    # -- observation and stages ------------------------------------------------------

    def blocks(self, data) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Block centres (n, 3), quaternions (n, 4), rotations (n, 3, 3)."""
        b = self._block_bodies
        return data.xpos[b], data.xquat[b], data.xmat[b].reshape(-1, 3, 3)

    def grip(self, data) -> jax.Array:
        """Pinch site position (dm_control's tool centre point)."""
        return data.site_xpos[self._tcp]

    def stage(self, data, block_half: jax.Array) -> jax.Array:
        """The stage of a physical state (int32): the highest whose predicate holds."""
        pos, _, mat = self.blocks(data)
        preds = stage_predicates(self.grip(data), pos, mat, block_half, self.config)
        order = ["reach", "lift", "stack", "both_lifted"][: self.task.stages - 1]
        stage = jnp.zeros((), jnp.int32)
        for i, name in enumerate(order):
            stage = jnp.where(preds[name], i + 1, stage)
        return stage

    def _obs(self, data, start: JacoStart) -> core.Obs:
        arm, fingers = data.qpos[self._arm_qpos], data.qpos[self._finger_qpos]
        pos, quat, _ = self.blocks(data)
        grip = self.grip(data)
        obs = {
            "proprio": jnp.concatenate([jnp.sin(arm), jnp.cos(arm), data.qvel[self._arm_dof], jnp.sin(fingers),
                                        jnp.cos(fingers)]),
            "state": jnp.concatenate([data.qpos, data.qvel]),
            "object": jnp.concatenate([pos - grip, pos, quat], axis=1).ravel(),
            "aux_target": pos.ravel(),
        }
        if self.scene is not None:
            obs["pixels"] = render.render_data(self.scene, data, start.appearance).rgb
        return obs

    # -- reset ------------------------------------------------------------------------

    def _block_xy(self, key: jax.Array, half: jax.Array) -> jax.Array:
        n, w = self.task.num_blocks, self.config.workspace
        # centres this far apart keep any two yawed cubes apart by block_gap
        min_dist = jnp.sqrt(2.0) * (half[:, None] + half[None, :]) + self.config.block_gap

        def too_close(carry):
            xy = carry[1]
            d = jnp.linalg.norm(xy[:, None] - xy[None, :], axis=-1)
            return jnp.any((d < min_dist) & ~jnp.eye(n, dtype=bool))

        def draw(carry):
            k, _ = carry
            k, sub = jax.random.split(k)
            return k, jax.random.uniform(sub, (n, 2), minval=-w, maxval=w)

        return jax.lax.while_loop(too_close, draw, draw((key, jnp.zeros((n, 2)))))[1]

    def _draw_params(self, key: jax.Array, half: jax.Array) -> dict[str, jax.Array]:
        m, c = self.physics.mj_model, self.config
        k = jax.random.split(key, 6)
        u = lambda kk, shape, r: jax.random.uniform(kk, shape, minval=r[0], maxval=r[1])  # noqa: E731
        n, dofs = self.task.num_blocks, self._robot_dof
        mass = u(k[0], (n,), c.block_mass_range)
        geoms, bodies = self._block_geoms, self._block_bodies
        gain = jnp.asarray(m.actuator_gainprm, jnp.float32)
        bias = jnp.asarray(m.actuator_biasprm, jnp.float32)
        kv_scale = u(k[5], (m.nu,), c.gain_scale)
        scale = lambda field, kk, r: jnp.asarray(field, jnp.float32).at[dofs].multiply(u(kk, (len(dofs),), r))  # noqa: E731
        return {
            "geom_size": jnp.asarray(m.geom_size, jnp.float32).at[geoms].set(jnp.repeat(half[:, None], 3, 1)),
            "geom_friction": jnp.asarray(m.geom_friction, jnp.float32).at[geoms, 0].set(
                u(k[1], (n,), c.block_friction_range)),
            "body_mass": jnp.asarray(m.body_mass, jnp.float32).at[bodies].set(mass),
            "body_inertia": jnp.asarray(m.body_inertia, jnp.float32).at[bodies].set(
                jnp.repeat((2.0 / 3.0 * mass * half * half)[:, None], 3, 1)),
            "dof_damping": scale(m.dof_damping, k[2], c.damping_scale),
            "dof_armature": scale(m.dof_armature, k[3], c.armature_scale),
            "dof_frictionloss": scale(m.dof_frictionloss, k[4], c.frictionloss_scale),
            "actuator_gainprm": gain.at[:, 0].multiply(kv_scale),
            "actuator_biasprm": bias.at[:, 2].multiply(kv_scale),
        }

    def _draw_appearance(self, key: jax.Array):
        k_scene, k_block = jax.random.split(key)
        app = render.randomise(self.scene, k_scene, self.config.appearance)
        base = jnp.asarray(self.scene.rgb)[self._block_render]
        c = self.config.block_rgb
        jitter = jax.random.uniform(k_block, base.shape, minval=-c, maxval=c)
        return app._replace(geom_rgb=app.geom_rgb.at[self._block_render].set(jnp.clip(base + jitter, 0.0, 1.0)))

    def sample_start(self, key: jax.Array) -> JacoStart:
        """A fresh episode start: arm and finger noise, block placement, randomisation."""
        c, n = self.config, self.task.num_blocks
        k_arm, k_fing, k_size, k_xy, k_yaw, k_par, k_app = jax.random.split(key, 7)
        qpos = self.start_qpos
        arm = qpos[self._arm_qpos] + jax.random.uniform(k_arm, (6,), minval=-c.arm_noise, maxval=c.arm_noise)
        lo, hi = self._finger_range.T
        fingers = lo + (hi - lo) * jax.random.uniform(k_fing, (3,))
        qpos = qpos.at[self._arm_qpos].set(arm).at[self._finger_qpos].set(fingers)
        if c.randomise:
            half = 0.5 * jax.random.uniform(k_size, (n,), minval=c.block_size_range[0], maxval=c.block_size_range[1])
        else:
            half = jnp.full((n,), 0.5 * c.block_size)
        xy = self._block_xy(k_xy, half)
        yaw = jax.random.uniform(k_yaw, (n,), minval=-jnp.pi, maxval=jnp.pi)
        quat = jnp.stack([jnp.cos(yaw / 2), jnp.zeros(n), jnp.zeros(n), jnp.sin(yaw / 2)], axis=1)
        for i in range(n):
            a = int(self._block_qpos[i])
            qpos = qpos.at[a : a + 7].set(jnp.concatenate([xy[i], half[i : i + 1], quat[i]]))
        params = self._draw_params(k_par, half) if c.randomise else None
        appearance = self._draw_appearance(k_app) if c.randomise and self.scene is not None else None
        return JacoStart(qpos=qpos, qvel=jnp.zeros(self.physics.mj_model.nv), block_half=half, params=params,
                         appearance=appearance)

    def reset_to(self, start: JacoStart, key: jax.Array) -> core.EnvState:
        """Begin an episode at a recorded start (exact on every backend)."""
        data = physics.reset_data(self.physics, start.qpos, start.qvel, params=start.params)
        stage = self.stage(data, start.block_half)
        task = JacoTask(start=start, stage=stage, max_stage=stage)
        return core.EnvState.initial(data, self._obs(data, start), key, task=task, metrics=self._metrics(stage, stage))

    def _reset(self, key: jax.Array) -> core.EnvState:
        key, sub = jax.random.split(key)
        return self.reset_to(self.sample_start(sub), key)

    # -- step -------------------------------------------------------------------------

    def _metrics(self, stage: jax.Array, max_stage: jax.Array) -> dict[str, jax.Array]:
        final = self.task.stages - 1
        return {"stage": stage.astype(jnp.float32), "max_stage": max_stage.astype(jnp.float32),
                "success": (stage == final).astype(jnp.float32)}

    def _step(self, state: core.EnvState, action: jax.Array) -> core.EnvState:
        start = state.task.start
        data = physics.step(self.physics, state.data, action * self._ctrl_high, params=start.params)
        stage = self.stage(data, start.block_half)
        max_stage = jnp.maximum(state.task.max_stage, stage)
        return state.replace(
            data=data,
            obs=self._obs(data, start),
            reward=self._stage_rewards[stage],
            task=JacoTask(start=start, stage=stage, max_stage=max_stage),
            metrics=self._metrics(stage, max_stage),
        )


def scripted_grasp(env: JacoEnv, state: core.EnvState, block: int = 0, lift: float = 0.2,
                   phases: tuple[int, int, int] = (30, 55, 75)) -> jax.Array:
    """A top-down grasp of ``block`` as an action (jittable, any backend): until step
    ``phases[0]`` move the open hand above the block, then lower the pinch site to the
    block's centre, from ``phases[1]`` close the fingers, from ``phases[2]`` lift by
    ``lift``. Cartesian velocity control of the pinch site (position and a downward
    hand) through the arm's geometric Jacobian (damped least squares)."""
    data = state.data
    pos, _, _ = env.blocks(data)
    t = state.t
    grip = env.grip(data)
    above = pos[block] + jnp.array([0.0, 0.0, 0.1])
    target = jnp.where(t < phases[0], above, pos[block])
    target = jnp.where(t >= phases[2], pos[block].at[2].set(state.task.start.block_half[block] + lift), target)
    cur = data.site_xmat[env._tcp].reshape(3, 3)
    want = jnp.asarray(_quat_mat(DOWN_QUAT))
    err_r = 0.5 * sum(jnp.cross(cur[:, i], want[:, i]) for i in range(3))
    err = jnp.concatenate([jnp.clip(4.0 * (target - grip), -0.3, 0.3), 4.0 * err_r])
    joints = env._arm_joints
    axis, anchor = data.xaxis[joints], data.xanchor[joints]
    jac = jnp.concatenate([jnp.cross(axis, grip - anchor).T, axis.T])  # (6, 6)
    dq = jac.T @ jnp.linalg.solve(jac @ jac.T + 1e-3 * jnp.eye(6), err)
    arm = dq / env._ctrl_high[:6]
    fingers = jnp.where(t >= phases[1], 1.0, -1.0) * jnp.ones(3)
    return jnp.clip(jnp.concatenate([arm, fingers]), -1.0, 1.0)


def _quat_mat(quat) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, float))
    return mat.reshape(3, 3)


def _factory(env_id: str):
    def make(config: JacoConfig) -> JacoEnv:
        return JacoEnv(env_id, config)

    return make


for _env_id in TASKS:
    core.register(_env_id, _factory(_env_id), CONFIGS[_env_id])
