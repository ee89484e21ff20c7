"""Scripted expert of the Kinova Jaco block tasks (``JacoLift``, ``JacoStack``, ``JacoClear``).

Registered in :mod:`mjxrl.experts`; its success rates and failure counts are measured by
``benchmarks.expert_success`` and read in ``benchmarks/notes/expert_success.md``.

JacoClear lifts the pair with a side grasp (:func:`expert`): a top-down grasp cannot reach
pink under orange (the palm collider, its lowest point 7.0 cm above the pinch site, the
palm mesh's 7.2 cm, rests on orange's top, and the one-hinge fingers' knuckle capsules touch
orange before the tips reach pink; it never succeeded, nor with a lower seam target, orange
set on pink turned or off centre, or a slow pair lift). How it fails: the pair is lifted but
lost before the end (it creeps round the finger contacts, which hold each block at nearly a
point per finger, until its tilt breaks the stack predicate's 1 cm gap, or pink slips out),
or both are never lifted (orange never lifted or never stacked, or the closing fingers tip
pink and lift orange alone). The hand turns to keep the pair level: without that the pair
falls far more often.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mjxrl import core
from mjxrl.envs import jaco as jaco_env
from mjxrl.envs import jaco_kinematics as kinematics

Policy = core.Policy

JACO_HOVER = 0.12  # travel height of the pinch site above a block's centre before descending
JACO_FUNNEL = 0.03  # horizontal distance over which the approach descends from the hover height
JACO_AT = 0.012  # pinch site this close (xy, and in height) to the grasp point: close the fingers
JACO_HELD = 0.03  # block centre this close to the pinch site with the fingers closed on it: held
JACO_SHUT = (0.55, 1.25)  # finger angles (rad, mean of 3) between which the fingers hold a block; above: empty
JACO_FINGER_STILL = 0.3  # finger speeds (rad/s) below which closed fingers have stopped on the block
JACO_LIFT = 0.15  # lift the block's centre this far above its resting height
# Clear: the side grasp's hand points this many degrees below the horizontal (Clear success, 16 episodes: 30 -> 0.81,
# 35 -> 0.75; 8: 12 -> 0.38, 20 -> 0.25, 40 -> 0.62, 50 -> 0)
JACO_SIDE_TILT = 30.0
# Clear: seam -> pinch site in the hand frame (the closed fingertips' centre on the seam)
JACO_SIDE_GRIP = (0.0, 0.015, 0.0175)
# Clear: ... and this much shallower along the approach (16 episodes: 0.005 -> 0.75, 0.01 -> 0.81, 0.02 -> 0.25)
JACO_SIDE_BACK = 0.01
# Clear, pair held: finger commands (thumb, fingers; stalled torque 50x, N m): balanced
JACO_SIDE_SQUEEZE = (0.02, 0.01, 0.01)
# Clear, pair held: finger command per rad of a finger's angle from the mean (keeps the pair centred)
JACO_SIDE_CENTRE = 0.05
# Clear: pinch site this close to the seam with the fingers closed (hand on its side): the pair held
JACO_SIDE_HELD = 0.06
JACO_SIDE_STANDOFF = 0.12  # Clear: distance in front of the grasp point from which the side grasp advances
JACO_SIDE_LIFT = 0.1  # Clear: lift pink's centre this far above its resting height
JACO_CARRY = 0.06  # carried block's lowest point this far above the other block's top while travelling
JACO_GAIN, JACO_MAX_SPEED, JACO_ROT_GAIN = 4.0, 0.3, 4.0  # Cartesian P gains (1/s) and speed limit (m/s)


def _yaw_of_cube(quat: jax.Array) -> jax.Array:
    """A cube's yaw about the vertical, modulo its quarter-turn symmetry, in [-pi/4, pi/4)."""
    w, x, y, z = quat
    yaw = jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return jnp.mod(yaw + jnp.pi / 4, jnp.pi / 2) - jnp.pi / 4


def _cube_up(quat: jax.Array) -> jax.Array:
    """The axis of a cube (unit quaternion) nearest to the vertical, pointing up."""
    w, x, y, z = quat
    third_row = jnp.array([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)])
    # rows: columns of R
    cols = jnp.array([[1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)],
                      [2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)],
                      [2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)]])
    i = jnp.argmax(jnp.abs(third_row))
    return cols[i] * jnp.sign(third_row[i])


def expert(env: jaco_env.JacoEnv) -> Policy:
    """Kinova Jaco expert for ``JacoLift``, ``JacoStack`` and ``JacoClear`` (the env's task).

    Reads ``state`` (the arm and finger angles) and ``object`` (block positions and
    quaternions). Pinch-site Cartesian velocity control: a proportional target velocity
    (saturating at ``JACO_MAX_SPEED``), with the hand pointing down and turned to the
    target block's yaw, mapped to arm joint velocities by damped least squares on the
    geometric Jacobian of :func:`mjxrl.envs.jaco_kinematics.jaco_forward` (forward
    kinematics of the arm's hinge chain in plain JAX, from the env's model: the same
    function on every backend and cheap under ``vmap``, where MJX's full kinematics is not
    on XLA:CPU).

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
    m = env.physics.mj_model
    kin = kinematics.jaco_kinematics(m)
    n = env.task.num_blocks
    arm_q = np.array([m.jnt_qposadr[m.joint(j).id] for j in jaco_env.ARM_JOINTS])
    finger_q = np.array([m.jnt_qposadr[m.joint(j).id] for j in jaco_env.FINGER_JOINTS])
    finger_v = np.array([m.jnt_dofadr[m.joint(j).id] for j in jaco_env.FINGER_JOINTS])
    ctrl_high = jnp.asarray(m.actuator_ctrlrange[:6, 1], jnp.float32)
    half = 0.5 * env.config.block_size  # nominal: observations do not carry the drawn size
    lift_z = half + JACO_LIFT
    cfg = env.config
    task = env.env_id  # the three tasks' phases differ (envs/ is where task ids are read)
    down = jnp.asarray(kinematics.quat2mat(jaco_env.DOWN_QUAT), jnp.float32)

    def arm_action(q, target, yaw, side=None):
        grip, mat, jac = kinematics.jaco_forward(kin, q)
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
        level = kinematics.axis_rot(axis / (sin + 1e-9), jnp.arcsin(jnp.minimum(sin, 1.0))) @ mat
        frame = jnp.where(held, level, frame)
        return target, cmd, ~over, frame, held

    def policy(obs: core.Obs, key: jax.Array) -> jax.Array:
        qpos = obs["state"][: m.nq]
        q, fingers = qpos[arm_q], qpos[finger_q]
        finger_vel = obs["state"][m.nq:][finger_v]
        blocks = obs["object"].reshape(n, jaco_env.BLOCK_OBS_SIZE)
        pos, quat = blocks[:, jaco_env.BLOCK_OBS["pos"]], blocks[:, jaco_env.BLOCK_OBS["quat"]]
        grip, mat, _ = kinematics.jaco_forward(kin, q)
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
