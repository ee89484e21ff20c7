"""Scripted experts: jittable policies of the observation, ``policy(obs, key) -> action``.

They read only the observation dict (``observation``, ``achieved_goal``,
``desired_goal``), so the same function drives our envs and the gymnasium-robotics
reference (parity tests). Each is stateless: the phase (approach, descend, grasp, carry,
...) is decided from the geometry every step, so an expert recovers when a phase goes
wrong. The HandReach expert holds actuator targets calibrated once per model on the host
(``hand_reach``; cached under ``~/.cache/mjxrl``), so ``get("HandReach", env)`` takes
the env it will drive.

Measured success (native physics, 1000 episodes, seed 0; floors asserted in
``tests/test_fetch.py``; reproduce with ``python -m benchmarks.expert_success --episodes
1000 --out benchmarks/results/cpu_expert_success.json``):

==================  =======  =====
task                success  floor
==================  =======  =====
FetchReach          1.000    0.99
FetchPush           0.920    0.90
FetchPickAndPlace   0.977    0.90
FetchSlide          0.416    0.30
HandReach           0.910    0.85 (200 episodes)
==================  =======  =====

HandReach (``benchmarks/results/cpu_expert_success_hand.json``): per goal case over 1000
episodes, fore/middle/little finger meeting the thumb 0.98/1.00/1.00, the ring finger
0.60 (its joint limits end 8 mm short of the noise-free goal), "keep the initial tips"
1.00. With ``finger_contacts=True`` (the reference's finger contact pairs): 0.593
(``cpu_expert_success_hand_contacts.json``): the distal capsules stop the tips 12-14 mm
apart where the goals put them 4-8 mm apart.

Jaco block tasks (native physics, 100 episodes, seed 0; ``python -m benchmarks.expert_success
--env-ids JacoLift,JacoStack,JacoClear --episodes 100 --out
benchmarks/results/cpu_expert_success_jaco.json``; success = the final stage at the last step):

==========  =======  ==============================================
task        success  highest stage reached (episodes per stage)
==========  =======  ==============================================
JacoLift    1.00     lift 100
JacoStack   0.95     reach 3, lift 2, stacked 95
JacoClear   0.79     reach 1, lift 4, stacked 4, both lifted 91
==========  =======  ==============================================

JacoClear lifts the pair with a side grasp (:func:`jaco`): a top-down grasp cannot reach
pink under orange (the palm collider, its lowest point 7.0 cm above the pinch site, the
palm mesh's 7.2 cm, rests on orange's top, and the one-hinge fingers' knuckle capsules touch
orange before the tips reach pink; measured 0.00 with it, and with a lower seam target,
orange set on pink turned 45 degrees or 12 mm off centre, and a slow pair lift). Its
failures: 12 episodes lift the pair but lose it before the end (it creeps round the
finger contacts, which hold each block at nearly a point per finger, until its tilt,
above about 11 degrees, breaks the stack predicate's 1 cm gap, or pink slips out); 9
never lift both (1 never lifts orange, 4 never stack it, 4 stack it but the side grasp
does not lift the pair: in the one inspected the closing fingers tipped pink and lifted
orange alone). Without turning the hand to keep the pair level: 0.25 (16 episodes).

Failure modes: Push loses the object when a push starts off-centre and the object
turns away (the expert re-approaches, which can run out of steps); Slide strikes once
at the speed Coulomb friction needs, and goals more than ~0.6 m away need more than
the arm's 1.25 m/s.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import pathlib
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mjxrl import core, files

Policy = Callable[[core.Obs, jax.Array], jax.Array]

STEP = 0.05  # metres of mocap motion per unit action (Fetch v4)
TABLE_CLEARANCE = 0.05  # approach height above the object before descending to grasp
HOVER = 0.1  # travel height above the object while getting behind it (fingers reach 4 cm below the grip)


def _move(delta: jax.Array, gain: float = 1.0, max_action: float = 1.0) -> jax.Array:
    """Action that moves the grip by ``delta`` (saturating at ``max_action`` steps)."""
    return jnp.clip(gain * delta / STEP, -max_action, max_action)


def _unpack(obs: core.Obs):
    o = obs["observation"]
    return o[0:3], o[3:6], o[9:11], o[14:17], obs["desired_goal"]  # grip, object, fingers, object vel (rel, x dt), goal


def fetch_reach(obs: core.Obs, key: jax.Array) -> jax.Array:
    """Move the grip straight to the goal."""
    grip, goal = obs["observation"][:3], obs["desired_goal"]
    return jnp.concatenate([_move(goal - grip), jnp.zeros(1)])


def _approach_behind(grip, obj, u, standoff: float) -> tuple[jax.Array, jax.Array]:
    """Target for reaching the point ``standoff`` behind the object along ``u`` without
    sweeping it: climb, travel at hover height, descend. Returns (target, aligned)."""
    behind = obj - standoff * u
    rel = grip - obj
    along = jnp.dot(rel[:2], u[:2])
    lateral = jnp.abs(rel[0] * u[1] - rel[1] * u[0])
    low = grip[2] < obj[2] + 0.02
    aligned = (along < -0.5 * standoff) & (lateral < 0.02) & low
    over = jnp.linalg.norm((grip - behind)[:2]) < 0.012
    hover_z = obj[2] + HOVER
    climb = grip.at[2].set(hover_z)
    travel = behind.at[2].set(hover_z)
    clear = low & (along < -0.045)  # behind the object: slide sideways at table height
    target = jnp.where(over | clear, behind, jnp.where(grip[2] < hover_z - 0.03, climb, travel))
    return target, aligned


def _direction(obj, goal) -> jax.Array:
    d = (goal - obj).at[2].set(0.0)
    return d / (jnp.linalg.norm(d) + 1e-6)


def fetch_push(obs: core.Obs, key: jax.Array) -> jax.Array:
    """Get behind the object (relative to the goal) and push it there."""
    grip, obj, _, _, goal = _unpack(obs)
    u = _direction(obj, goal)
    target, aligned = _approach_behind(grip, obj, u, standoff=0.06)
    # pushing: move the grip by the object's remaining displacement, steering back
    # onto the line through the object towards the goal
    line = obj - 0.045 * u
    push = (goal - obj).at[2].set(0.0) + 0.5 * (line - grip).at[2].set(obj[2] - grip[2])
    arrived = jnp.linalg.norm((goal - obj)[:2]) < 0.02
    action = jnp.where(aligned, _move(push, max_action=0.4), _move(target - grip))
    return jnp.concatenate([jnp.where(arrived, 0.0, action), jnp.zeros(1)])


def fetch_pick_and_place(obs: core.Obs, key: jax.Array) -> jax.Array:
    """Open, go above the object, descend, grasp, carry it to the goal."""
    grip, obj, fingers, _, goal = _unpack(obs)
    rel = obj - grip
    near = jnp.linalg.norm(rel) < 0.012
    holding = near & (jnp.sum(fingers) < 0.06)
    above = jnp.linalg.norm(rel[:2]) < 0.01
    hover = obj.at[2].set(obj[2] + TABLE_CLEARANCE)
    approach = jnp.where(above, obj, jnp.where(grip[2] < obj[2] + 0.03, grip.at[2].set(hover[2]), hover))
    delta = jnp.where(holding, goal - obj, jnp.where(near, jnp.zeros(3), approach - grip))
    grasp = jnp.where(near, -1.0, 1.0)
    return jnp.concatenate([_move(delta), grasp[None]])


SLIDE_FRICTION_DECEL = 0.1 * 9.81  # puck on table, Coulomb friction 0.1
SLIDE_MARGIN = 0.85  # strike speed / the speed friction would stop at the goal


def fetch_slide(obs: core.Obs, key: jax.Array) -> jax.Array:
    """Get behind the puck, strike it towards the goal at the speed that makes friction
    stop it there, then hold still."""
    grip, obj, _, vel_rel, goal = _unpack(obs)
    grip_vel = obs["observation"][20:23]  # x dt
    puck_speed = jnp.linalg.norm((vel_rel + grip_vel)[:2]) / 0.04
    u = _direction(obj, goal)
    target, aligned = _approach_behind(grip, obj, u, standoff=0.08)
    dist = jnp.linalg.norm((goal - obj)[:2])
    speed = jnp.sqrt(2.0 * SLIDE_FRICTION_DECEL * dist)  # m/s the puck needs
    # keep accelerating the puck until it is as fast as the remaining distance needs
    fast_enough = puck_speed >= SLIDE_MARGIN * speed
    line = obj - 0.05 * u
    steer = 0.5 * (line - grip).at[2].set(obj[2] - grip[2])
    strike = u * (SLIDE_MARGIN * speed + 0.2) * 0.04 + steer
    delta = jnp.where(fast_enough | (dist < 0.02), jnp.zeros(3), jnp.where(aligned, strike, target - grip))
    return jnp.concatenate([_move(delta), jnp.zeros(1)])


# -- HandReach -------------------------------------------------------------------------

HAND_CALIBRATION_ITERS = 12
HAND_FD_STEP = 2e-3  # ctrl perturbation (rad) for the finite-difference sensitivity
HAND_GAIN_DAMPING = 1e-3  # Levenberg-Marquardt damping of the error-to-targets gain
HAND_FEEDBACK = 2.0  # gain on the observed tip error (1000 episodes: 0 -> 0.882, 1 -> 0.904, 2 -> 0.910, 4 -> 0.914)
HAND_MOVED = 1e-3  # a goal tip this far from its initial position marks the chosen finger
HAND_TABLES_VERSION = 4  # part of the cache key: bump when the calibration changes
CACHE = pathlib.Path(os.environ.get("MJXRL_CACHE", pathlib.Path.home() / ".cache" / "mjxrl"))
HAND_CACHE = CACHE


@struct.dataclass
class HandReachTables:
    """Per goal case (the four fingers meeting the thumb, then "keep the initial tips"):
    the noise-free goal, the calibrated constant actuator targets that end an episode
    there, and the targets' gain on a goal offset."""

    initial_goal: jax.Array  # (15,)
    goals: jax.Array  # (5, 15)
    ctrl: jax.Array  # (5, 20)
    gain: jax.Array  # (5, 20, 15): damped pseudo-inverse of d final tips / d ctrl
    centre: jax.Array  # (20,)
    half_range: jax.Array  # (20,)


def _final_tips(env, ctrls: np.ndarray) -> np.ndarray:
    """Fingertips after a whole episode of constant actuator targets, for each row of
    ``ctrls`` (host MuJoCo on the env's own model, from the env's start, every core)."""
    from mujoco import rollout

    m = env.physics.mj_model
    datas = [mujoco.MjData(m) for _ in range(max(1, os.cpu_count() or 1))]
    data = datas[0]
    data.qpos[:], data.qvel[:] = np.asarray(env.initial_qpos), np.asarray(env.initial_qvel)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, data, state0, spec)
    nstep = env.episode_length * env.physics.n_substeps
    states, _ = rollout.rollout(m, datas, state0[None], ctrls[:, None, :], nstep=nstep)
    tips = []
    for final in states[:, -1]:
        mujoco.mj_setState(m, data, final, spec)
        mujoco.mj_kinematics(m, data)
        tips.append(np.asarray(env.achieved_goal(data)))
    return np.stack(tips)


def _calibrate_case(env, goal: np.ndarray, ctrl: np.ndarray, low: np.ndarray, high: np.ndarray):
    """Levenberg-Marquardt on the constant actuator targets so that the episode's final
    tips hit ``goal`` (finite-difference Jacobians of whole rollouts; finger contacts
    make the map non-smooth, so steps are accepted only when they lower the residual).
    Returns (targets, final Jacobian)."""
    n = len(ctrl)
    tips = _final_tips(env, ctrl[None])[0]
    res, lam = float(np.linalg.norm(goal - tips)), 1e-3
    for _ in range(HAND_CALIBRATION_ITERS):
        jac = (_final_tips(env, ctrl[None] + HAND_FD_STEP * np.eye(n)) - tips).T / HAND_FD_STEP  # (15, 20)
        for _ in range(6):
            step = np.linalg.solve(jac.T @ jac + lam * np.eye(n), jac.T @ (goal - tips))
            cand = np.clip(ctrl + step, low, high)
            cand_tips = _final_tips(env, cand[None])[0]
            if np.linalg.norm(goal - cand_tips) < res:
                ctrl, tips, res, lam = cand, cand_tips, float(np.linalg.norm(goal - cand_tips)), max(lam / 3, 1e-6)
                break
            lam *= 4
        else:
            break  # no step lowers the residual: a contact-limited optimum
        if res < 1e-4:
            break
    return ctrl, jac


def _model_digest(env) -> str:
    m = env.physics.mj_model
    buf = np.empty(mujoco.mj_sizeModel(m), np.uint8)
    mujoco.mj_saveModel(m, None, buf)
    h = hashlib.sha256(buf.tobytes())
    start = getattr(env, "initial_qpos", None)  # Fetch, HandReach
    start = getattr(env, "start_qpos", None) if start is None else start  # Jaco
    if start is None:
        raise ValueError(f"{type(env).__name__} has no initial_qpos or start_qpos to key its expert data by")
    h.update(f"{HAND_TABLES_VERSION}:{env.episode_length}:{np.asarray(start).tobytes().hex()}:{mujoco.__version__}".encode())
    return h.hexdigest()[:16]


def version(env) -> str:
    """The scripted experts' version for ``env``: a digest of this module's code and of the
    env's model, start and episode length; caches of expert data are keyed by it."""
    import inspect
    import sys

    code = inspect.getsource(sys.modules[__name__]).encode()
    return hashlib.sha256(code + _model_digest(env).encode()).hexdigest()[:12]


def _hand_tables_cached(env) -> HandReachTables:
    """The calibration (about a minute on 2 cores) is cached on disk per exact model."""
    path = HAND_CACHE / f"hand_reach_expert_{_model_digest(env)}.npz"
    names = {f.name for f in dataclasses.fields(HandReachTables)}
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                if set(z.files) == names:
                    return HandReachTables(**{k: jnp.asarray(z[k]) for k in z.files})
        except Exception:  # a damaged cache file (e.g. from a killed process): calibrate again
            pass
    tables = _hand_tables(env)
    path.parent.mkdir(parents=True, exist_ok=True)
    files.write_atomic(path, lambda f: np.savez(f, **{k: np.asarray(getattr(tables, k)) for k in names}), binary=True)
    return tables


def _case_goal(initial_goal: np.ndarray, meeting: np.ndarray, finger: int | None) -> np.ndarray:
    """The goal of one case (``shadow_hand.HandReachEnv.sample_goal`` without the draw)."""
    from mjxrl.envs import shadow_hand

    goal = initial_goal.reshape(5, 3).copy()
    if finger is not None:
        for i in (finger, shadow_hand.THUMB):
            goal[i] = meeting - shadow_hand.TIP_BACKOFF * (meeting - goal[i]) / np.linalg.norm(meeting - goal[i])
    return goal.reshape(-1)


def _hand_tables(env) -> HandReachTables:
    from mjxrl.envs import shadow_hand

    init = np.asarray(env.initial_goal, np.float64)
    low, high = np.asarray(env.ctrl_low, np.float64), np.asarray(env.ctrl_high, np.float64)
    start_ctrl = np.clip(np.asarray(env.initial_qpos)[env._act_qpos], low, high)
    meeting = np.asarray(env.palm_xpos, np.float64) + np.asarray(shadow_hand.MEETING_OFFSET)
    goals, ctrls, gains = [], [], []
    for finger in list(range(shadow_hand.THUMB)) + [None]:
        goal = _case_goal(init, meeting, finger)
        ctrl, jac = _calibrate_case(env, goal, start_ctrl.copy(), low, high)
        gain = np.linalg.solve(jac.T @ jac + HAND_GAIN_DAMPING * np.eye(len(ctrl)), jac.T)
        goals.append(goal), ctrls.append(ctrl), gains.append(gain)
    f32 = lambda x: jnp.asarray(np.asarray(x), jnp.float32)  # noqa: E731
    return HandReachTables(initial_goal=f32(init), goals=f32(goals), ctrl=f32(ctrls), gain=f32(gains), centre=f32(env.ctrl_centre), half_range=f32(env.ctrl_half_range))


def hand_reach(env) -> Policy:
    """HandReach expert: hold the actuator targets that end an episode at the goal.

    The goal says which finger meets the thumb (the tips that moved from their initial
    positions; none: keep the initial tips) and where (the meeting point lies 5 mm past
    the thumb's goal, on the line from its initial tip). For each of the five cases the
    constant targets that end an episode at the noise-free goal are calibrated once on
    the host (Levenberg-Marquardt on whole-episode rollouts of the env's own model, so
    gravity, the coupling tendons, joint limits and finger contacts are accounted for),
    with their derivative with respect to the meeting point; a sampled goal's meeting
    point noise is then a linear correction. Under ``relative_control`` it asks for the
    same targets, but the reference's relative mapping (centre = J1 + J0 for the coupled
    actuators, reach +-half the range) cannot hold a distal joint curled past half its
    range, which the meeting poses need: success 0.10 there, vs 0.91 absolute.

    Limits: the ring finger cannot reach the thumb's meeting point within its joint
    limits (8 mm short at the noise-free goal: about 0.6 of its goals succeed, the other
    fingers' 0.98-1.0). With ``finger_contacts=True`` the distal capsules also stop the
    two tips 12-14 mm apart while their goals are 4-8 mm apart (measured rates in the
    module docstring)."""
    from mjxrl.envs import shadow_hand

    tables = _hand_tables_cached(env)
    relative = env.config.relative_control
    act_qpos, coupled_act, coupled_j0 = env._act_qpos, env._coupled_act, env._coupled_j0

    def policy(obs: core.Obs, key: jax.Array) -> jax.Array:
        goal = obs["desired_goal"]
        moved = jnp.linalg.norm((goal - tables.initial_goal).reshape(5, 3), axis=-1) > HAND_MOVED
        case = jnp.where(moved[: shadow_hand.THUMB].any(), jnp.argmax(moved[: shadow_hand.THUMB]), shadow_hand.THUMB)
        # feed-forward for the goal's offset from the case's noise-free goal, plus
        # proportional feedback on the observed tip error (helps where joint limits bend
        # the map: the ring finger's reach to the thumb ends 8 mm short at the nominal goal)
        error = goal - tables.goals[case] + HAND_FEEDBACK * (goal - obs["achieved_goal"])
        ctrl = tables.ctrl[case] + tables.gain[case] @ error
        if relative:
            qpos = obs["observation"][:24]
            centre = qpos[act_qpos].at[coupled_act].add(qpos[coupled_j0])
        else:
            centre = tables.centre
        return jnp.clip((ctrl - centre) / tables.half_range, -1.0, 1.0)

    return policy



# -- Kinova Jaco block tasks ------------------------------------------------------------

JACO_HOVER = 0.12  # travel height of the pinch site above a block's centre before descending
JACO_FUNNEL = 0.03  # horizontal distance over which the approach descends from the hover height
JACO_AT = 0.012  # pinch site this close (xy, and in height) to the grasp point: close the fingers
JACO_HELD = 0.03  # block centre this close to the pinch site with the fingers closed on it: held
JACO_SHUT = (0.55, 1.25)  # finger angles (rad, mean of 3) between which the fingers hold a block; above: empty
JACO_FINGER_STILL = 0.3  # finger speeds (rad/s) below which closed fingers have stopped on the block
JACO_LIFT = 0.15  # lift the block's centre this far above its resting height
JACO_SIDE_TILT = 30.0  # Clear: the side grasp's hand points this many degrees below the horizontal (Clear success, 16 episodes: 30 -> 0.81, 35 -> 0.75; 8: 12 -> 0.38, 20 -> 0.25, 40 -> 0.62, 50 -> 0)
JACO_SIDE_GRIP = (0.0, 0.015, 0.0175)  # Clear: seam -> pinch site in the hand frame (the closed fingertips' centre on the seam)
JACO_SIDE_BACK = 0.01  # Clear: ... and this much shallower along the approach (16 episodes: 0.005 -> 0.75, 0.01 -> 0.81, 0.02 -> 0.25)
JACO_SIDE_SQUEEZE = (0.02, 0.01, 0.01)  # Clear, pair held: finger commands (thumb, fingers; stalled torque 50x, N m): balanced
JACO_SIDE_CENTRE = 0.05  # Clear, pair held: finger command per rad of a finger's angle from the mean (keeps the pair centred)
JACO_SIDE_HELD = 0.06  # Clear: pinch site this close to the seam with the fingers closed (hand on its side): the pair held
JACO_SIDE_STANDOFF = 0.12  # Clear: distance in front of the grasp point from which the side grasp advances
JACO_SIDE_LIFT = 0.1  # Clear: lift pink's centre this far above its resting height
JACO_CARRY = 0.06  # carried block's lowest point this far above the other block's top while travelling
JACO_GAIN, JACO_MAX_SPEED, JACO_ROT_GAIN = 4.0, 0.3, 4.0  # Cartesian P gains (1/s) and speed limit (m/s)


@struct.dataclass
class JacoKinematics:
    """The arm's serial chain (``b_1`` ... ``b_6``, one hinge each) and the pinch site in
    ``b_6``, from the model: enough for the pinch site's pose and geometric Jacobian as a
    function of the 6 arm angles in plain JAX (cheap under ``vmap`` on any backend)."""

    body_pos: jax.Array  # (6, 3) in the parent frame
    body_mat: jax.Array  # (6, 3, 3)
    jnt_pos: jax.Array  # (6, 3) in the body frame
    jnt_axis: jax.Array  # (6, 3)
    base_pos: jax.Array  # (3,) frame of b_1's parent (the world: fused static bodies)
    base_mat: jax.Array  # (3, 3)
    site_pos: jax.Array  # (3,) in b_6
    site_mat: jax.Array  # (3, 3)


def _quat2mat(q) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(q, np.float64))
    return mat.reshape(3, 3)


def jaco_kinematics(m: mujoco.MjModel) -> JacoKinematics:
    """The chain of the arm joints' bodies in ``m`` (checked to be serial, one hinge per body)."""
    from mjxrl.envs import jaco

    joints = [m.joint(j).id for j in jaco.ARM_JOINTS]
    bodies = [int(m.jnt_bodyid[j]) for j in joints]
    for j, b, parent in zip(joints, bodies, [int(m.body_parentid[bodies[0]])] + bodies[:-1]):
        if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE or m.body_jntnum[b] != 1 or m.body_parentid[b] != parent:
            raise ValueError("the Jaco expert needs a serial chain of one hinge per arm body")
    if m.body_parentid[bodies[0]] != 0:
        raise ValueError("the Jaco arm's first joint body must hang from the world (fused static base)")
    site = m.site(jaco.TCP_SITE).id
    if m.site_bodyid[site] != bodies[-1]:
        raise ValueError(f"{jaco.TCP_SITE} must sit on the last arm body")
    f32 = lambda x: jnp.asarray(np.asarray(x), jnp.float32)  # noqa: E731
    return JacoKinematics(
        body_pos=f32(m.body_pos[bodies]), body_mat=f32([_quat2mat(m.body_quat[b]) for b in bodies]),
        jnt_pos=f32(m.jnt_pos[joints]), jnt_axis=f32(m.jnt_axis[joints]),
        base_pos=f32(np.zeros(3)), base_mat=f32(np.eye(3)),
        site_pos=f32(m.site_pos[site]), site_mat=f32(_quat2mat(m.site_quat[site])))


def _axis_rot(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rotation by ``angle`` about the unit ``axis`` (Rodrigues)."""
    k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def jaco_forward(kin: JacoKinematics, q: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Pinch site position (3,), rotation (3, 3) and geometric Jacobian (6, 6: linear
    rows, then angular) for arm angles ``q`` (6,): MuJoCo's forward kinematics of a hinge
    chain (a hinge turns its body about the joint's anchor)."""
    pos, mat = kin.base_pos, kin.base_mat
    anchors, axes = [], []
    for i in range(6):
        pos, mat = pos + mat @ kin.body_pos[i], mat @ kin.body_mat[i]
        anchor, axis = pos + mat @ kin.jnt_pos[i], mat @ kin.jnt_axis[i]
        rot = _axis_rot(axis, q[i])
        pos, mat = anchor + rot @ (pos - anchor), rot @ mat
        anchors.append(anchor), axes.append(axis)
    site = pos + mat @ kin.site_pos
    axes, anchors = jnp.stack(axes), jnp.stack(anchors)
    jac = jnp.concatenate([jnp.cross(axes, site - anchors).T, axes.T])
    return site, mat @ kin.site_mat, jac


def _yaw_of_cube(quat: jax.Array) -> jax.Array:
    """A cube's yaw about the vertical, modulo its quarter-turn symmetry, in [-pi/4, pi/4)."""
    w, x, y, z = quat
    yaw = jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return jnp.mod(yaw + jnp.pi / 4, jnp.pi / 2) - jnp.pi / 4


def _cube_up(quat: jax.Array) -> jax.Array:
    """The axis of a cube (unit quaternion) nearest to the vertical, pointing up."""
    w, x, y, z = quat
    third_row = jnp.array([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)])
    cols = jnp.array([[1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)],
                      [2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)],
                      [2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)]])  # rows: columns of R
    i = jnp.argmax(jnp.abs(third_row))
    return cols[i] * jnp.sign(third_row[i])


def jaco(env) -> Policy:
    """Kinova Jaco expert for ``JacoLift``, ``JacoStack`` and ``JacoClear`` (the env's task).

    Reads ``state`` (the arm and finger angles) and ``object`` (block positions and
    quaternions). Pinch-site Cartesian velocity control: a proportional target velocity
    (saturating at ``JACO_MAX_SPEED``), with the hand pointing down and turned to the
    target block's yaw, mapped to arm joint velocities by damped least squares on the
    geometric Jacobian of :func:`jaco_forward` (forward kinematics of the arm's hinge
    chain in plain JAX, from the env's model: the same function on every backend and
    cheap under ``vmap``, where MJX's full kinematics is not on XLA:CPU).

    Phases, from the geometry every step (so a dropped block is approached again):
      * pick(block): open hand above the block, descend until the pinch site is at the
        block's centre, close; held (fingers shut on it, the block at the pinch site):
        lift it (Lift) or carry it. Fingers shut past ``JACO_SHUT[1]`` hold nothing:
        open and approach again.
      * Stack / Clear, carrying orange: raise it ``JACO_CARRY`` over pink's top, travel
        over pink, lower it onto pink; once it rests there (the stack predicate), open
        and (Stack) back off upwards.
      * Clear, stacked: a side grasp of the pair (a top-down one cannot reach pink: the
        palm rests on orange). Climb off the stack pointing down, turn the hand on its
        side (pointing ``JACO_SIDE_TILT`` below the horizontal along pink's face normal
        nearest to the x axis, the closing axis horizontal), travel to a point
        ``JACO_SIDE_STANDOFF`` in front of the grasp point, descend, advance, close with
        the thumb on the seam and one finger on each block; held: squeeze with balanced
        finger torques, lift pink ``JACO_SIDE_LIFT`` and turn the hand to keep the pair
        level (it creeps round the contacts otherwise). A held pair stays held though
        its tilt spoils the stack predicate.
    """
    from mjxrl.envs import jaco as jaco_env

    m = env.physics.mj_model
    kin = jaco_kinematics(m)
    n = env.task.num_blocks
    arm_q = np.array([m.jnt_qposadr[m.joint(j).id] for j in jaco_env.ARM_JOINTS])
    finger_q = np.array([m.jnt_qposadr[m.joint(j).id] for j in jaco_env.FINGER_JOINTS])
    finger_v = np.array([m.jnt_dofadr[m.joint(j).id] for j in jaco_env.FINGER_JOINTS])
    ctrl_high = jnp.asarray(m.actuator_ctrlrange[:6, 1], jnp.float32)
    half = 0.5 * env.config.block_size  # nominal: observations do not carry the drawn size
    lift_z = half + JACO_LIFT
    cfg = env.config
    task = env.env_id
    down = jnp.asarray(_quat2mat(jaco_env.DOWN_QUAT), jnp.float32)

    def arm_action(q, target, yaw, side=None):
        grip, mat, jac = jaco_forward(kin, q)
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        want = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ down
        if side is not None:  # (use, frame): the hand's frame to reach instead of pointing down
            want = jnp.where(side[0], side[1], want)
        err_r = 0.5 * sum(jnp.cross(mat[:, i], want[:, i]) for i in range(3))
        vel = JACO_GAIN * (target - grip)
        vel = vel * jnp.minimum(1.0, JACO_MAX_SPEED / (jnp.linalg.norm(vel) + 1e-9))
        err = jnp.concatenate([vel, JACO_ROT_GAIN * err_r])
        dq = jac.T @ jnp.linalg.solve(jac @ jac.T + 1e-3 * jnp.eye(6), err)
        return dq / ctrl_high, grip, mat

    def hand_yaw(mat):
        """The hand's yaw about the vertical, relative to ``DOWN_QUAT``."""
        return jnp.arctan2(mat[1, 0], mat[0, 0]) - jnp.arctan2(down[1, 0], down[0, 0])

    def turn(yaw_from, yaw_to):
        """The least turn that brings a cube at ``yaw_from`` to a face of one at ``yaw_to``."""
        return jnp.mod(yaw_to - yaw_from + jnp.pi / 4, jnp.pi / 2) - jnp.pi / 4

    def pick(grip, fingers, finger_vel, grasp_point):
        """Target and finger command for grasping at ``grasp_point``; whether held."""
        rel = grasp_point - grip
        shut = jnp.mean(fingers)
        empty = shut > JACO_SHUT[1]
        at = (jnp.linalg.norm(rel[:2]) < JACO_AT) & (jnp.abs(rel[2]) < JACO_AT)
        # held: the fingers closed on the block and stopped there
        squeezed = (shut > JACO_SHUT[0]) & (jnp.max(jnp.abs(finger_vel)) < JACO_FINGER_STILL)
        held = (jnp.linalg.norm(rel) < JACO_HELD) & squeezed & ~empty
        # a funnel: the height to keep above the grasp point shrinks with the horizontal
        # distance to it (no switch between travelling and descending to chatter on)
        funnel = JACO_HOVER * jnp.clip((jnp.linalg.norm(rel[:2]) - 0.5 * JACO_AT) / JACO_FUNNEL, 0.0, 1.0)
        approach = grasp_point.at[2].add(funnel)
        target = jnp.where(held, grip, jnp.where(at, grasp_point, approach))
        close = (at | held) & ~(empty & ~held)
        return target, jnp.where(close, 1.0, -1.0), held

    up = jnp.array([0.0, 0.0, 1.0])
    tilt = jnp.deg2rad(JACO_SIDE_TILT)
    side_grip = jnp.asarray(JACO_SIDE_GRIP, jnp.float32)

    def side_grasp(grip, mat, fingers, finger_vel, pink, pink_top, pink_yaw, level_up):
        """Clear, orange on pink: grasp the pair from the side, the hand nearly horizontal
        (tilted ``JACO_SIDE_TILT`` down) and its closing axis horizontal, so the thumb
        presses the seam and the two fingers opposite it one block each. Returns target,
        finger command, whether to use the side frame, the frame."""
        seam = pink.at[2].set(pink_top)
        side_now = mat[2, 2] > -0.7  # the hand's z (towards the fingertips) is far from pointing down
        z_h = mat[:, 2].at[2].set(0.0)
        a_ref = jnp.where(side_now, z_h / (jnp.linalg.norm(z_h) + 1e-9),
                          jnp.array([jnp.where(seam[0] >= 0.0, 1.0, -1.0), 0.0, 0.0]))
        ang_ref = jnp.arctan2(a_ref[1], a_ref[0])

        def side_frame(ang):
            a = jnp.array([jnp.cos(ang), jnp.sin(ang), 0.0])
            x_s = jnp.cross(up, a)
            x_s = jnp.where(jnp.dot(x_s, mat[:, 0]) < 0.0, -x_s, x_s)
            z_s = jnp.cos(tilt) * a - jnp.sin(tilt) * up
            return a, jnp.stack([x_s, jnp.cross(z_s, x_s), z_s], axis=1)

        # approach along pink's face normal nearest to the reference
        a, frame = side_frame(pink_yaw + jnp.round((ang_ref - pink_yaw) / (jnp.pi / 2)) * (jnp.pi / 2))
        x_s, z_s = frame[:, 0], frame[:, 2]
        g = seam + frame @ side_grip - JACO_SIDE_BACK * a  # pinch site target: the tips' centre at the seam
        rel = grip - g
        along = jnp.dot(rel, a)  # < 0: outside the near face
        perp = jnp.linalg.norm(rel - along * a)
        aligned = (jnp.dot(mat[:, 2], z_s) > 0.97) & (jnp.dot(mat[:, 0], x_s) > 0.97)
        shut = jnp.mean(fingers)
        empty = shut > JACO_SHUT[1]
        at = (jnp.linalg.norm(rel) < JACO_AT) & aligned
        squeezed = (shut > JACO_SHUT[0]) & (jnp.max(jnp.abs(finger_vel)) < JACO_FINGER_STILL)
        held = (jnp.linalg.norm(rel) < JACO_HELD) & squeezed & ~empty
        held = held | (squeezed & ~empty & side_now & (jnp.linalg.norm(grip - seam) < JACO_SIDE_HELD))
        # in the corridor in front of the near face: advance (a funnel as the top-down approach)
        standoff = JACO_SIDE_STANDOFF * jnp.clip((perp - 0.5 * JACO_AT) / JACO_FUNNEL, 0.0, 1.0)
        corridor = (perp < JACO_FUNNEL) & (along < 0.02) & aligned
        behind_pt = g - JACO_SIDE_STANDOFF * a
        hover_z = seam[2] + JACO_HOVER + 0.03
        behind = along < -0.07
        free = jnp.where(behind, behind_pt, jnp.where(grip[2] < hover_z - 0.03, grip.at[2].set(hover_z),
                                                      behind_pt.at[2].set(hover_z)))
        target = jnp.where(corridor, g - standoff * a, free)
        target = jnp.where(at | held, g, target)
        target = jnp.where(held, grip.at[2].add(half + JACO_SIDE_LIFT - pink[2]), target)
        close = (at | held) & ~(empty & ~held)
        # held: squeeze gently with balanced torques (the two fingers would push the pair
        # out past the thumb at full force) and pull the fingers towards their mean angle
        hold = jnp.asarray(JACO_SIDE_SQUEEZE) + JACO_SIDE_CENTRE * (shut - fingers)
        cmd = jnp.where(held, hold, jnp.where(close, 1.0, -1.0) * jnp.ones(3))
        # keep pointing down while climbing off the stack (the open fingers around orange)
        over = (jnp.linalg.norm((grip - seam)[:2]) < 0.07) & (grip[2] < seam[2] + 0.1) & ~side_now
        # held: keep the hand's heading (turning it to the held pink's faces would chase them)
        # and turn it so as to keep the pair level (it creeps round the fingers' contacts)
        axis = jnp.cross(level_up, up)
        sin = jnp.linalg.norm(axis)
        level = _axis_rot(axis / (sin + 1e-9), jnp.arcsin(jnp.minimum(sin, 1.0))) @ mat
        frame = jnp.where(held, level, frame)
        return target, cmd, ~over, frame, held

    def policy(obs: core.Obs, key: jax.Array) -> jax.Array:
        qpos = obs["state"][: m.nq]
        q, fingers = qpos[arm_q], qpos[finger_q]
        finger_vel = obs["state"][m.nq:][finger_v]
        blocks = obs["object"].reshape(n, 10)
        pos, quat = blocks[:, 3:6], blocks[:, 6:10]
        grip, mat, _ = jaco_forward(kin, q)
        target, grasp, held = pick(grip, fingers, finger_vel, pos[0])
        hand = hand_yaw(mat)
        yaw_of = lambda i: _yaw_of_cube(quat[i])  # noqa: E731
        yaw = hand + jnp.where(held, 0.0, turn(hand, yaw_of(0)))  # fingers square to the block's faces
        side = None
        if task == "JacoLift":
            target = jnp.where(held, grip.at[2].add(lift_z - pos[0, 2]), target)
        else:
            pink_top = pos[1, 2] + half
            dxy = jnp.linalg.norm(pos[0, :2] - pos[1, :2])
            # the same funnel as the approach: lower orange as it comes over pink
            funnel = JACO_CARRY * jnp.clip((dxy - 0.2 * cfg.stack_xy) / JACO_FUNNEL, 0.0, 1.0)
            goal = pos[1].at[2].set(pink_top + half + 0.002 + funnel)
            target = jnp.where(held, grip + (goal - pos[0]), target)
            yaw = jnp.where(held, hand + turn(yaw_of(0), yaw_of(1)), yaw)  # carried: square to pink
            low0 = pos[0, 2] - half
            stacked = (dxy < cfg.stack_xy) & (jnp.abs(low0 - pink_top) < cfg.stack_gap)
            if task == "JacoStack":
                target = jnp.where(stacked, pos[0].at[2].add(JACO_HOVER), target)
                grasp = jnp.where(stacked, -1.0, grasp)
            else:
                level_up = _cube_up(quat[0]) + _cube_up(quat[1])
                level_up = level_up / jnp.linalg.norm(level_up)
                t2, g2, use_side, frame, held2 = side_grasp(grip, mat, fingers, finger_vel, pos[1], pink_top, yaw_of(1),
                                                            level_up)
                # the pair held (orange still above pink): keep it though a tilt may spoil the stack predicate
                pair = stacked | (held2 & (pos[0, 2] > pos[1, 2] + 0.03))
                target, grasp = jnp.where(pair, t2, target), jnp.where(pair, g2, grasp)
                side = (pair & use_side, frame)
        arm, _, _ = arm_action(q, target, yaw, side)
        return jnp.clip(jnp.concatenate([arm, jnp.broadcast_to(grasp, (3,))]), -1.0, 1.0)

    return policy


PEG_HOVER = 0.02  # the peg tip's clearance over the rim while aligning
PEG_ALIGN = 0.006  # tip within this of the opening's axis (8 mm clearance round the peg): descend
PEG_STEP = 0.03  # metres of pinch-site travel per agent step at most
PEG_BOTTOM = 0.004  # the tip's target height over the tube's floor


def peg_insertion(env) -> Policy:
    """Scripted insertion for ``PegInsertion`` (Luck et al.'s task; the env's geometry).

    Reads ``state`` (the arm angles) and ``object`` (the peg tip relative to the tube's
    top, the peg's axis). Each agent step: the pinch site's wanted displacement (at most
    ``PEG_STEP``) is mapped to joint deltas by damped least squares on the positional
    rows of the Jacobian of :func:`jaco_forward` (the string hangs from the pinch site:
    the hand's orientation does not matter), scaled as a whole into the env's
    ``max_delta`` so the direction survives the bound. Phases from the geometry: move the
    pinch site over the tube with the tip ``PEG_HOVER`` over the rim; hold there while the
    tip swings more than ``PEG_ALIGN`` off the opening's axis (the peg's damping calms it);
    descend once it is within, and keep descending once the tip is inside, correcting the
    tip's offset, until it is ``PEG_BOTTOM`` over the floor.
    """
    from mjxrl.envs import peg_insertion as peg

    kin = jaco_kinematics(env.physics.mj_model)
    cfg = env.config
    tube = jnp.asarray([*cfg.tube_pos, peg.TUBE_HEIGHT], jnp.float32)
    hang = cfg.string_length + 2 * peg.PEG_REACH  # pinch site above the tip when plumb

    def policy(obs: core.Obs, key: jax.Array) -> jax.Array:
        del key
        q = obs["state"][:6]
        grip, _, jac = jaco_forward(kin, q)
        tip = tube + obs["object"][:3]
        off = tip[:2] - tube[:2]  # the tip's miss of the opening's axis
        over = jnp.linalg.norm(grip[:2] - tube[:2]) < 2 * PEG_ALIGN
        inside = (tip[2] < tube[2]) & jnp.all(jnp.abs(off) < peg.TUBE_HALF)
        descend = inside | (over & (jnp.linalg.norm(off) < PEG_ALIGN))
        hover_z = tube[2] + PEG_HOVER + hang
        want_xy = jnp.where(descend, grip[:2] - off, tube[:2])
        want_z = jnp.where(descend, PEG_BOTTOM + hang, hover_z)
        move = jnp.concatenate([want_xy, want_z[None]]) - grip
        move = move * jnp.minimum(1.0, PEG_STEP / (jnp.linalg.norm(move) + 1e-9))
        jp = jac[:3]
        dq = jp.T @ jnp.linalg.solve(jp @ jp.T + 1e-4 * jnp.eye(3), move)
        return dq / jnp.maximum(cfg.max_delta, jnp.max(jnp.abs(dq)))

    return policy


def with_noise(policy: Policy, sigma: float) -> Policy:
    """``policy`` with Gaussian action noise of std ``sigma`` (clipped to [-1, 1]): the demo
    mixes of papers that record imperfect experts."""
    if sigma <= 0:
        return policy

    def noisy(obs: core.Obs, key: jax.Array) -> jax.Array:
        k_pol, k_noise = jax.random.split(key)
        action = policy(obs, k_pol)
        return jnp.clip(action + sigma * jax.random.normal(k_noise, action.shape), -1.0, 1.0)

    return noisy


EXPERTS: dict[str, Policy] = {
    "FetchReach": fetch_reach,
    "FetchPush": fetch_push,
    "FetchPickAndPlace": fetch_pick_and_place,
    "FetchSlide": fetch_slide,
}
# experts calibrated on the env's model: built from the env
EXPERT_FACTORIES: dict[str, Callable[[core.Env], Policy]] = {
    "HandReach": hand_reach, "JacoLift": jaco, "JacoStack": jaco, "JacoClear": jaco, "PegInsertion": peg_insertion,
}


def available() -> list[str]:
    """Env ids with a scripted expert."""
    return sorted([*EXPERTS, *EXPERT_FACTORIES])


def get(env_id: str, env: core.Env | None = None) -> Policy:
    """The scripted expert of ``env_id``. Experts calibrated on the model (HandReach)
    are built for ``env`` (default: ``mjxrl.make(env_id)``): pass the env you run."""
    if env_id in EXPERT_FACTORIES:
        return EXPERT_FACTORIES[env_id](env if env is not None else core.make(env_id))
    if env_id not in EXPERTS:
        raise ValueError(f"no scripted expert for {env_id!r}; experts exist for: {', '.join(available())}")
    return EXPERTS[env_id]


def evaluate(env: core.Env, policy: Policy, key: jax.Array, num_episodes: int) -> float:
    """Fraction of episodes that end in success (the last step's ``success`` metric)."""
    from mjxrl import rollout

    *_, metrics = jax.jit(lambda k: rollout.expert_episodes(env, policy, k, num_episodes))(key)
    return float(jnp.mean(metrics["success"][:, -1]))
