"""The Kinova Jaco arm's kinematics in plain JAX: the pinch site's pose and geometric
Jacobian as a function of the 6 arm angles (MuJoCo's forward kinematics of the hinge
chain, read from the model), the same function on every backend and cheap under
``vmap`` (where MJX's full kinematics is not, on XLA:CPU). Used by the Jaco and
peg-insertion experts and by the peg-insertion resets.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mjxrl.envs import jaco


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


def quat2mat(q) -> np.ndarray:
    """The rotation matrix of a unit quaternion (w, x, y, z), float64."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(q, np.float64))
    return mat.reshape(3, 3)


def jaco_kinematics(m: mujoco.MjModel) -> JacoKinematics:
    """The chain of the arm joints' bodies in ``m`` (checked to be serial, one hinge per body)."""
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
        body_pos=f32(m.body_pos[bodies]), body_mat=f32([quat2mat(m.body_quat[b]) for b in bodies]),
        jnt_pos=f32(m.jnt_pos[joints]), jnt_axis=f32(m.jnt_axis[joints]),
        base_pos=f32(np.zeros(3)), base_mat=f32(np.eye(3)),
        site_pos=f32(m.site_pos[site]), site_mat=f32(quat2mat(m.site_quat[site])))


def axis_rot(axis: jax.Array, angle: jax.Array) -> jax.Array:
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
        rot = axis_rot(axis, q[i])
        pos, mat = anchor + rot @ (pos - anchor), rot @ mat
        anchors.append(anchor), axes.append(axis)
    site = pos + mat @ kin.site_pos
    axes, anchors = jnp.stack(axes), jnp.stack(anchors)
    jac = jnp.concatenate([jnp.cross(axes, site - anchors).T, axes.T])
    return site, mat @ kin.site_mat, jac
