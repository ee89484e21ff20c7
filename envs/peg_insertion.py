"""``PegInsertion``: insert a peg that hangs on a string into a tube (Luck et al., Sec. IV-B).

The paper's task runs on a real Baxter: a 3D-printed cylinder hangs on a string from the
end effector, the policy sees the wrist camera and moves 6 joints by at most 0.05 rad per
step, and a time-of-flight sensor in the tube measures the insertion. This env rebuilds it
in simulation on dm_control's Kinova Jaco (:func:`mjxrl.envs.jaco.build_arm_scene`: the
same MJX-ready arm as the block tasks, fingers fixed) with mjxrl's own objects
(``envs/peg_insertion.xml``: the peg and a square tube of four boxes).

Robot: the 6 arm hinges under position servos (``kp`` 3600 / 1800 N m/rad on joints 1-3 / 4-6,
damping ``kv`` 200 / 100, the Jaco's torque limits), gravity compensated (``gravcomp`` on the
arm's bodies, as a position-controlled arm's firmware does). The finger joints are removed
(the hand is rigid). An action ``a`` in [-1, 1]^6 sets each servo's target to the joint's
angle at the start of the step plus ``max_delta * a`` (0.05 rad, the paper's bound; clipped to
the joint range); the servos then get ``settle_time`` (0.2 s = 100 physics steps of 2 ms)
to reach it, so consecutive frames stay correlated, as the paper argues. No servo target is
carried between steps: the physical state (qpos, qvel) is the whole state.

String (``string``):
  * ``"tendon"`` (default): a spatial tendon from ``string_anchor`` (at the pinch site) to
    the peg's top, limited to ``string_length`` with a stiff ``solreflimit`` (at MuJoCo's
    default the string stretches by millimetres under the swinging peg); it pulls, never
    pushes, as a string (dm_control's ball-in-cup models its string so).
  * ``"chain"``: ``chain_links`` capsules joined by ball joints hanging from the anchor,
    the peg on a ball joint at the end (bends and twists; each link 5 g, armature and
    damping small enough to swing freely and large enough to stay stable at 2 ms).
  MJX-JAX follows native MuJoCo's peg tip within 0.005 mm (tendon) and 0.010 mm (chain)
  over 500 physics steps of a swinging peg (``tests/test_peg_insertion.py``). On a CPU the
  chain needs XLA's fusion emitters off (:data:`mjxrl.physics.CPU_XLA_FLAG`; the ``mjxrl``
  command sets it): with them its MJX forward pass takes seconds instead of milliseconds.
  The peg's free motion is damped (air drag, the knot's friction): a swing decays within about a second.

Scene: the tube's opening (``TUBE_HALF`` = 20 mm half width, ``TUBE_HEIGHT`` = 80 mm tall)
centred at ``tube_pos`` on the table; the peg (radius 12 mm, 104 mm long) hangs
``string_length`` (0.1 m) below the anchor. Camera ``ee_cam`` on the hand, 6 cm behind
and 2 cm above the pinch site, looking down at the start pose (the peg and the tube in view).

Episode: 20 agent steps. Reset: the arm at ``START_POSE`` (the pinch site pointing down,
``start_offset`` from above the tube, solved by inverse kinematics once) plus Gaussian joint
noise with the paper's sigmas (0.05 rad, 0.1 on the last joint); the peg hangs at rest.
Reward (the paper's): 0, except
  * the peg's tip inside the opening and below the rim: the insertion depth as a fraction
    of the tube height, in [0, 1]; the episode ends (``terminated``, ``success``) at >= 0.9;
  * the pinch site outside the workspace box (``workspace_low`` .. ``workspace_high``,
    relative to the tube): -1, and the episode ends.

Observations: ``pixels`` (uint8 64x64x3 from ``ee_cam``, one frame as the paper's insertion
runs; ``pixels=False`` drops it), ``proprio`` (sin, cos of the 6 angles, their velocities),
``state`` (qpos, qvel: the physical state, for critics and the scripted expert), ``object``
(peg tip - tube top, peg top - peg tip).
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mjxrl import core, physics, render
from mjxrl.envs import jaco, jaco_kinematics

MODEL_XML = pathlib.Path(__file__).with_name("peg_insertion.xml")
TUBE_HALF, TUBE_HEIGHT = 0.02, 0.08
PEG_RADIUS, PEG_HALF = 0.012, 0.04
PEG_REACH = PEG_HALF + PEG_RADIUS  # peg centre to its top / tip sites
# the ``object`` observation: the peg tip relative to the tube's top centre, the peg's axis (top - tip)
OBJECT_OBS = {"tip": slice(0, 3), "axis": slice(3, 6)}
# ~30 rad/s servos on the Jaco's rotor armature (4 / 2 kg m^2), slightly underdamped; the
# torque limits bound a full 0.05 rad step to about 0.2 s
SERVO_KP = (3600.0,) * 3 + (1800.0,) * 3
SERVO_KV = (200.0,) * 3 + (100.0,) * 3
PEG_DAMPING = 0.05  # the peg's free motion (air drag, the knot's friction): a swing decays in ~1 s
CHAIN_LINK_MASS, CHAIN_ARMATURE, CHAIN_DAMPING = 0.005, 1e-5, 3e-3
ARM_BODIES = tuple(f"b_{i}" for i in range(1, 7))
EE_CAM_OFFSET = (0.0, -0.06, 0.02)  # world frame at the start pose, from the pinch site
STRINGS = ("tendon", "chain")
FIELDS = ("xpos", "xquat", "xmat", "site_xpos", "site_xmat", "xanchor", "xaxis")


@dataclasses.dataclass(frozen=True)
class PegInsertionConfig(core.EnvConfig):
    """PegInsertion settings (module docstring). Lengths in metres, relative to the tube
    where they say so."""

    episode_length: int = 20
    solver_iterations: int = 10
    ls_iterations: int = 10
    string: str = "tendon"
    string_length: float = 0.1
    chain_links: int = 8
    string_solref: tuple[float, float] = (0.004, 1.0)
    pixels: bool = True
    image_size: int = 64
    max_delta: float = 0.05
    settle_time: float = 0.2
    tube_pos: tuple[float, float] = (0.0, 0.0)
    start_offset: tuple[float, float, float] = (-0.06, -0.06, 0.36)  # pinch site at the start pose
    start_noise: tuple[float, ...] = (0.05, 0.05, 0.05, 0.05, 0.05, 0.1)
    workspace_low: tuple[float, float, float] = (-0.2, -0.2, 0.15)
    workspace_high: tuple[float, float, float] = (0.2, 0.2, 0.55)
    success_depth: float = 0.9

    def validate(self) -> None:
        super().validate()
        if self.string not in STRINGS:
            raise ValueError(f"unknown string {self.string!r}; valid: {', '.join(STRINGS)}")
        for name in ("string_length", "max_delta", "settle_time", "image_size", "chain_links"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if len(self.start_noise) != 6 or min(self.start_noise) < 0:
            raise ValueError(f"start_noise needs 6 sigmas >= 0 (one per arm joint), got {self.start_noise}")
        if not all(lo < hi for lo, hi in zip(self.workspace_low, self.workspace_high)):
            raise ValueError(f"workspace_low must be below workspace_high, got {self.workspace_low}, "
                             f"{self.workspace_high}")
        if not 0 < self.success_depth <= 1:
            raise ValueError(f"success_depth must be in (0, 1], got {self.success_depth}")


def _add_servos(spec: mujoco.MjSpec) -> None:
    for act in list(spec.actuators):
        spec.delete(act)
    for joint in jaco.FINGER_JOINTS:  # a rigid hand
        spec.delete(spec.joint(joint))
    for joint, kp, kv, force in zip(jaco.ARM_JOINTS, SERVO_KP, SERVO_KV, jaco.ARM_TORQUE):
        act = spec.add_actuator(name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        act.gainprm[0] = kp
        act.biasprm[:3] = [0.0, -kp, -kv]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-force, force]
    for name in ARM_BODIES:
        spec.body(name).gravcomp = 1.0
    for body in spec.body(ARM_BODIES[-1]).bodies:  # the hand and the fingers it carries
        _gravcomp_subtree(body)


def _gravcomp_subtree(body) -> None:
    body.gravcomp = 1.0
    for child in body.bodies:
        _gravcomp_subtree(child)


_PREFIX = "objects/"  # attached under a prefix (MuJoCo warns on an empty one), then named back


def _strip_prefix(spec: mujoco.MjSpec) -> None:
    for group in (spec.bodies, spec.geoms, spec.joints, spec.sites):
        for element in group:
            if element.name.startswith(_PREFIX):
                element.name = element.name[len(_PREFIX):]


def _add_objects(spec: mujoco.MjSpec, config: PegInsertionConfig) -> None:
    objects = mujoco.MjSpec.from_file(str(MODEL_XML))
    tube = spec.worldbody.add_frame(pos=[*config.tube_pos, 0.0]).attach_body(objects.body("tube"), _PREFIX, "")
    for geom in tube.geoms:
        geom.contype, geom.conaffinity = jaco._GROUPS["table"]
    anchor_body = spec.site(jaco.TCP_SITE).parent
    anchor_body.add_site(name="string_anchor", pos=spec.site(jaco.TCP_SITE).pos, size=[0.004, 0, 0])
    _strip_prefix(spec)
    if config.string == "tendon":
        peg = spec.worldbody.add_frame().attach_body(objects.body("peg"), _PREFIX, "")
        _strip_prefix(spec)
        peg.joints[0].damping = [PEG_DAMPING, 0.0, 0.0]
        tendon = spec.add_tendon(name="string", limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                                 range=[0.0, config.string_length], solref_limit=list(config.string_solref),
                                 width=0.002, rgba=[0.1, 0.1, 0.1, 1])
        tendon.wrap_site("string_anchor")
        tendon.wrap_site("peg_top")
    else:
        peg = _add_chain(spec, objects, anchor_body, config)
    _strip_prefix(spec)
    peg.geoms[0].contype, peg.geoms[0].conaffinity = jaco._GROUPS["block"]


def _add_chain(spec, objects, anchor_body, config: PegInsertionConfig):
    """A capsule chain from the anchor, straight along the anchor body's -z at qpos0 (reset
    turns its first joint to hang it plumb); returns the peg body."""
    n, link = config.chain_links, config.string_length / config.chain_links
    parent = anchor_body.add_body(name="string_0", pos=spec.site("string_anchor").pos)
    for i in range(n):
        if i:
            parent = parent.add_body(name=f"string_{i}", pos=[0, 0, -link])
        parent.add_joint(name=f"string_{i}", type=mujoco.mjtJoint.mjJNT_BALL, armature=CHAIN_ARMATURE,
                         damping=[CHAIN_DAMPING, 0.0, 0.0])
        g = parent.add_geom(name=f"string_{i}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, 0, -link],
                            size=[0.002, 0, 0], mass=CHAIN_LINK_MASS, rgba=[0.1, 0.1, 0.1, 1])
        g.contype = g.conaffinity = 0
    frame = parent.add_frame(pos=[0, 0, -link - PEG_REACH])
    peg = frame.attach_body(objects.body("peg"), _PREFIX, "")
    peg.pos = [0.0, 0.0, 0.0]  # the frame places it (the file's pos is a free body's)
    spec.delete(peg.joints[0])  # the free joint: the chain's last ball joint holds the peg
    peg.add_joint(name="peg", type=mujoco.mjtJoint.mjJNT_BALL, pos=[0, 0, PEG_REACH], armature=CHAIN_ARMATURE,
                  damping=[CHAIN_DAMPING, 0.0, 0.0])
    return peg


def build_scene(config: PegInsertionConfig) -> mujoco.MjModel:
    """The compiled PegInsertion model (module docstring), camera ``ee_cam`` included."""
    spec = jaco.build_arm_scene((), solver_iterations=config.solver_iterations, ls_iterations=config.ls_iterations)
    _add_servos(spec)
    for name in jaco.COLLIDERS.values():  # the workspace box keeps the hand above the rim
        spec.geom(name).contype = spec.geom(name).conaffinity = 0
    _add_objects(spec, config)
    m = spec.compile()
    q = start_pose(m, config)
    d = mujoco.MjData(m)
    d.qpos[_arm_qpos(m)] = q
    mujoco.mj_kinematics(m, d)
    site = m.site(jaco.TCP_SITE).id
    body = m.site_bodyid[site]
    # the camera in its body's frame: world pose (looking straight down, image up = +y) at the start
    cam_world = d.site_xpos[site] + np.asarray(EE_CAM_OFFSET)
    rot = d.xmat[body].reshape(3, 3)
    cam_quat = np.zeros(4)
    mujoco.mju_mat2Quat(cam_quat, (rot.T @ np.eye(3)).ravel())
    spec.body(m.body(body).name).add_camera(name="ee_cam", pos=rot.T @ (cam_world - d.xpos[body]), quat=cam_quat,
                                            fovy=70.0)
    return spec.compile()


def _arm_qpos(m: mujoco.MjModel) -> np.ndarray:
    return np.array([m.jnt_qposadr[m.joint(j).id] for j in jaco.ARM_JOINTS])


def start_pose(m: mujoco.MjModel, config: PegInsertionConfig) -> np.ndarray:
    """Arm angles with the pinch site at ``start_offset`` from the tube, pointing down."""
    target = np.array([config.tube_pos[0], config.tube_pos[1], 0.0]) + np.asarray(config.start_offset)
    return jaco.solve_start_pose(m, target=tuple(target))


@struct.dataclass
class PegStart:
    """A recorded episode start (``reset_to(start, key)`` replays an episode exactly)."""

    qpos: jax.Array
    qvel: jax.Array
    appearance: object = None


@struct.dataclass
class PegTask:
    """Per-episode task fields."""

    start: PegStart


class PegInsertion(core.Env):
    """Insert a peg hanging on a string into a tube (module docstring)."""

    def __init__(self, config: PegInsertionConfig):
        self.config = config
        m = build_scene(config)
        n_substeps = max(1, round(config.settle_time / m.opt.timestep))
        self.physics = physics.load(m, n_substeps=n_substeps, **config.physics_options(), fields=FIELDS)
        self._arm_q = _arm_qpos(m)
        self._arm_v = np.array([m.jnt_dofadr[m.joint(j).id] for j in jaco.ARM_JOINTS])
        lo, hi = m.jnt_range[[m.joint(j).id for j in jaco.ARM_JOINTS]].T
        limited = hi > lo
        self._q_lo = jnp.asarray(np.where(limited, lo, -np.inf), jnp.float32)
        self._q_hi = jnp.asarray(np.where(limited, hi, np.inf), jnp.float32)
        self._tcp = m.site(jaco.TCP_SITE).id
        self._anchor = m.site("string_anchor").id
        self._tip = m.site("peg_tip").id
        self._top = m.site("peg_top").id
        self._peg_body = m.body("peg").id
        self._tube_top = jnp.asarray([*config.tube_pos, TUBE_HEIGHT], jnp.float32)
        self._ws_lo = jnp.asarray(config.workspace_low, jnp.float32) + jnp.asarray([*config.tube_pos, 0.0])
        self._ws_hi = jnp.asarray(config.workspace_high, jnp.float32) + jnp.asarray([*config.tube_pos, 0.0])
        self.start_arm = jnp.asarray(start_pose(m, config), jnp.float32)
        self._kin = _kinematics(m)
        if config.string == "chain":  # the first link's frame in the pinch site's (fixed: both on the hand)
            d = mujoco.MjData(m)
            mujoco.mj_kinematics(m, d)
            site_mat, link_mat = d.site_xmat[self._tcp].reshape(3, 3), d.xmat[m.body("string_0").id].reshape(3, 3)
            self._site_to_chain = jnp.asarray(site_mat.T @ link_mat, jnp.float32)
        self.scene = render.make_scene(m, "ee_cam", config.image_size, config.image_size) if config.pixels else None

    @property
    def action_size(self) -> int:
        return 6

    # -- geometry ----------------------------------------------------------------------

    def grip(self, data) -> jax.Array:
        """Pinch site position."""
        return data.site_xpos[self._tcp]

    def peg_tip(self, data) -> jax.Array:
        """The peg's lowest point on its axis (its tip site)."""
        return data.site_xpos[self._tip]

    def insertion(self, data) -> jax.Array:
        """Insertion depth as a fraction of the tube height: 0 unless the tip is inside the
        opening, 1 at the bottom."""
        tip = self.peg_tip(data)
        rel = tip - self._tube_top
        inside = jnp.all(jnp.abs(rel[:2]) < TUBE_HALF) & (rel[2] < 0)
        return jnp.where(inside, jnp.clip(-rel[2] / TUBE_HEIGHT, 0.0, 1.0), 0.0)

    def in_workspace(self, data) -> jax.Array:
        grip = self.grip(data)
        return jnp.all((grip >= self._ws_lo) & (grip <= self._ws_hi))

    # -- observation, reward -------------------------------------------------------------

    def _obs(self, data, start: PegStart) -> core.Obs:
        arm = data.qpos[self._arm_q]
        tip, top = self.peg_tip(data), data.site_xpos[self._top]
        obs = {
            "proprio": jnp.concatenate([jnp.sin(arm), jnp.cos(arm), data.qvel[self._arm_v]]),
            "state": jnp.concatenate([data.qpos, data.qvel]),
            "object": jnp.concatenate([tip - self._tube_top, top - tip]),
        }
        if self.scene is not None:
            obs["pixels"] = render.render_data(self.scene, data, start.appearance).rgb
        return obs

    def outcome(self, data) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(reward, terminated, success) of a physical state (module docstring)."""
        depth = self.insertion(data)
        success = depth >= self.config.success_depth
        left = ~self.in_workspace(data)
        reward = jnp.where(left, -1.0, depth)
        return reward, success | left, success & ~left

    # -- reset ---------------------------------------------------------------------------

    def hanging_qpos(self, arm: jax.Array) -> jax.Array:
        """Full qpos with the arm at ``arm`` and the peg hanging plumb at rest below the anchor."""
        qpos = jnp.asarray(self.physics.mj_model.qpos0, jnp.float32).at[self._arm_q].set(arm)
        anchor, site_mat = _anchor_pose(self._kin, arm)
        if self.config.string == "tendon":
            centre = anchor - jnp.array([0.0, 0.0, self.config.string_length + PEG_REACH])
            return qpos.at[-7:].set(jnp.concatenate([centre, jnp.array([1.0, 0.0, 0.0, 0.0])]))
        # chain: the first ball joint undoes its body's world rotation, so the chain (along
        # that body's -z) hangs plumb; the rest stay at identity
        link_mat = site_mat @ self._site_to_chain
        return qpos.at[self._chain_qpos0 : self._chain_qpos0 + 4].set(_mat2quat(link_mat.T))

    @property
    def start_qpos(self) -> np.ndarray:
        """The noise-free start (the arm's start pose, the peg hanging at rest): caches of
        expert data are keyed by it (:func:`mjxrl.experts.version`)."""
        return np.asarray(self.hanging_qpos(self.start_arm))

    def sample_start(self, key: jax.Array) -> PegStart:
        """A fresh start: the arm's Gaussian noise around the start pose, the peg at rest."""
        noise = jnp.asarray(self.config.start_noise, jnp.float32) * jax.random.normal(key, (6,))
        arm = jnp.clip(self.start_arm + noise, self._q_lo, self._q_hi)
        return PegStart(qpos=self.hanging_qpos(arm), qvel=jnp.zeros(self.physics.mj_model.nv))

    @property
    def _chain_qpos0(self) -> int:
        m = self.physics.mj_model
        return int(m.jnt_qposadr[m.joint("string_0").id])

    def reset_to(self, start: PegStart, key: jax.Array) -> core.EnvState:
        """Begin an episode at a recorded start (exact on every backend)."""
        data = physics.reset_data(self.physics, start.qpos, start.qvel)
        return core.EnvState.initial(data, self._obs(data, start), key, task=PegTask(start),
                                     metrics=self._metrics(data, jnp.zeros(())))

    def _reset(self, key: jax.Array) -> core.EnvState:
        key, sub = jax.random.split(key)
        return self.reset_to(self.sample_start(sub), key)

    def _metrics(self, data, success) -> dict[str, jax.Array]:
        return {"success": success.astype(jnp.float32), "depth": self.insertion(data),
                "string_length": _string_length(self, data)}

    # -- step ----------------------------------------------------------------------------

    def _step(self, state: core.EnvState, action: jax.Array) -> core.EnvState:
        arm = state.data.qpos[self._arm_q]
        target = jnp.clip(arm + self.config.max_delta * jnp.clip(action, -1.0, 1.0), self._q_lo, self._q_hi)
        data = physics.step(self.physics, state.data, target)
        reward, done, success = self.outcome(data)
        return state.replace(data=data, obs=self._obs(data, state.task.start), reward=reward, terminated=done,
                             metrics=self._metrics(data, success))


def _string_length(env: PegInsertion, data) -> jax.Array:
    """Straight-line distance from the anchor to the peg's top (the string's span)."""
    return jnp.linalg.norm(data.site_xpos[env._anchor] - data.site_xpos[env._top])


# --- the arm's kinematics in plain JAX (resets, the expert) ------------------------------


def _kinematics(m: mujoco.MjModel):
    return jaco_kinematics.jaco_kinematics(m)


def _anchor_pose(kin, arm: jax.Array) -> tuple[jax.Array, jax.Array]:
    pos, mat, _ = jaco_kinematics.jaco_forward(kin, arm)
    return pos, mat


def _mat2quat(mat: jax.Array) -> jax.Array:
    """Unit quaternion (w, x, y, z) of a rotation matrix: Shepperd's method, each of its four
    cases computed and the best conditioned one (largest diagonal term) selected."""
    t = jnp.trace(mat)
    d = jnp.diagonal(mat)
    r = jnp.sqrt(jnp.maximum(1.0 + jnp.stack([t, 2 * d[0] - t, 2 * d[1] - t, 2 * d[2] - t]), 1e-12))
    a, b, c = mat[2, 1] - mat[1, 2], mat[0, 2] - mat[2, 0], mat[1, 0] - mat[0, 1]
    e, f, g = mat[0, 1] + mat[1, 0], mat[0, 2] + mat[2, 0], mat[1, 2] + mat[2, 1]
    cases = jnp.stack([
        jnp.stack([r[0] * r[0], a, b, c]) / (2 * r[0]),
        jnp.stack([a, r[1] * r[1], e, f]) / (2 * r[1]),
        jnp.stack([b, e, r[2] * r[2], g]) / (2 * r[2]),
        jnp.stack([c, f, g, r[3] * r[3]]) / (2 * r[3]),
    ])
    q = cases[jnp.argmax(jnp.stack([t, d[0], d[1], d[2]]))]
    return q / jnp.linalg.norm(q) * jnp.sign(q[0] + (q[0] == 0))


core.register("PegInsertion", PegInsertion, PegInsertionConfig)
