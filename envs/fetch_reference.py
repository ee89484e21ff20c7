"""The unmodified gymnasium-robotics Fetch models, stepped the reference's way on the installed MuJoCo.

A fidelity instrument, not a training env: it loads the reference MJCF as shipped (base
slides, every collision pair, 1 mm margins, MuJoCo's 100/50 solver), applies actions as
gymnasium-robotics' ``MujocoFetchEnv`` does (``_set_action``: relative position ctrl for
the fingers, the mocap re-anchored on the gripper and moved by ``0.05 a[:3]``; 20
``mj_step`` substeps; ``_step_callback``: blocked fingers set to 0 and forwarded) and reads
the reference's observation. Against the reference itself (its own MuJoCo) it isolates
the MuJoCo version; against :mod:`mjxrl.envs.fetch` (the same MuJoCo) it isolates mjxrl's
model edits. Native MuJoCo only (MJX-JAX cannot run these models); plain numpy, one
``MjData`` per episode.
"""

from __future__ import annotations

import mujoco
import numpy as np

from mjxrl.envs import fetch


def _mat2euler(mat: np.ndarray) -> np.ndarray:
    """gymnasium-robotics' ``rotations.mat2euler`` for one 3x3 matrix."""
    cy = np.sqrt(mat[2, 2] ** 2 + mat[1, 2] ** 2)
    ok = cy > fetch._EPS4  # noqa: SLF001 - the same threshold as the env's
    z = -np.arctan2(mat[0, 1], mat[0, 0]) if ok else -np.arctan2(-mat[1, 0], mat[1, 1])
    y = -np.arctan2(-mat[0, 2], cy)
    x = -np.arctan2(mat[1, 2], mat[2, 2]) if ok else 0.0
    return np.array([x, y, z])


class ReferenceFetch:
    """A batch of ``num_envs`` reference Fetch simulations of one task (module docstring).

    Args:
      env_id: ``FetchReach``, ``FetchPush``, ``FetchPickAndPlace`` or ``FetchSlide``.
      num_envs: simulations (one ``MjData`` each).
      edits: names of :data:`mjxrl.envs.fetch.MODEL_EDITS` to apply to the reference model
        (a prefix of that table measures each edit's effect; all of them give mjxrl's model);
        empty for the model as shipped.
    """

    def __init__(self, env_id: str, num_envs: int, edits: tuple[str, ...] = ()):
        if env_id not in fetch.TASKS:
            raise ValueError(f"unknown Fetch task {env_id!r}; valid: {', '.join(fetch.TASKS)}")
        self.env_id, self.task = env_id, fetch.TASKS[env_id]
        self.edits = tuple(edits)
        self.model = m = fetch.build_spec(self.task, fetch.FetchConfig(), self.edits).compile()
        for i in range(m.neq):  # reset_mocap_welds, as the reference's _env_setup
            if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                m.eq_data[i, :7] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        self.data = [mujoco.MjData(m) for _ in range(num_envs)]
        self.dt = fetch.N_SUBSTEPS * m.opt.timestep
        self._robot_joints = [j for j in range(m.njnt) if m.joint(j).name.startswith("robot")]
        self._fingers = [m.joint(f"robot0:{s}_gripper_finger_joint").id for s in "rl"]
        self._grip, self._gripper_body = m.site("robot0:grip").id, m.body("robot0:gripper_link").id
        self._obj = m.site("object0").id if self.task.has_object else None
        self.goal = np.zeros((num_envs, 3))

    def reset(self, qpos: np.ndarray, qvel: np.ndarray, goal: np.ndarray, time: float = 0.0) -> dict:
        """Start every simulation at the given states (K, nq) / (K, nv) and goals (K, 3), as
        the reference's ``_reset_sim`` does after choosing them; returns the observation.
        States are in the reference's layout (base slides first); with ``fixed_base`` the
        slides' entries are dropped."""
        qpos, qvel = np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)
        if "fixed_base" in self.edits:
            qpos, qvel = qpos[:, 3:], qvel[:, 3:]
        for d, q, v in zip(self.data, qpos, qvel):
            mujoco.mj_resetData(self.model, d)
            d.time, d.qpos[:], d.qvel[:] = time, q, v
            mujoco.mj_forward(self.model, d)
        self.goal = np.asarray(goal, np.float64).copy()
        return self.observation()

    def step(self, action: np.ndarray) -> dict:
        """One control step of every simulation (actions (K, 4)); returns the observation."""
        m = self.model
        for d, a in zip(self.data, np.clip(np.asarray(action, np.float64), -1.0, 1.0)):
            grip_ctrl = 0.0 if self.task.block_gripper else a[3]
            for i in range(m.nu):  # position actuators: targets relative to the joint's qpos
                d.ctrl[i] = (grip_ctrl if m.actuator_biastype[i] == 0
                             else d.qpos[m.jnt_qposadr[m.actuator_trnid[i, 0]]] + grip_ctrl)
            d.mocap_pos[0] = d.xpos[self._gripper_body] + fetch.MAX_POS_DELTA * a[:3]
            d.mocap_quat[0] = d.xquat[self._gripper_body] + np.asarray(fetch.ROT_INCREMENT)
            mujoco.mj_step(m, d, nstep=fetch.N_SUBSTEPS)
            if self.task.block_gripper:
                for j in self._fingers:
                    d.qpos[m.jnt_qposadr[j]] = 0.0
                mujoco.mj_forward(m, d)
        return self.observation()

    def _site_velocity(self, d: mujoco.MjData, site: int) -> np.ndarray:
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_SITE, site, vel, 0)
        return vel  # (angular, linear)

    def _observation(self, d: mujoco.MjData) -> np.ndarray:
        m, dt = self.model, self.dt
        grip = d.site_xpos[self._grip].copy()
        grip_velp = self._site_velocity(d, self._grip)[3:] * dt
        fingers = np.array([d.qpos[m.jnt_qposadr[j]] for j in self._robot_joints[-2:]])
        finger_vel = np.array([d.qvel[m.jnt_dofadr[j]] for j in self._robot_joints[-2:]]) * dt
        if self._obj is None:
            return np.concatenate([grip, fingers, grip_velp, finger_vel])
        obj = d.site_xpos[self._obj].copy()
        vel = self._site_velocity(d, self._obj)
        rot = _mat2euler(d.site_xmat[self._obj].reshape(3, 3))
        return np.concatenate([grip, obj, obj - grip, fingers, rot, vel[3:] * dt - grip_velp, vel[:3] * dt, grip_velp,
                               finger_vel])

    def observation(self) -> dict:
        """The reference's observation dict, stacked over simulations."""
        obs = np.stack([self._observation(d) for d in self.data])
        site = self._obj if self._obj is not None else self._grip
        achieved = np.stack([d.site_xpos[site].copy() for d in self.data])
        return {"observation": obs, "achieved_goal": achieved, "desired_goal": self.goal.copy()}

    def success(self) -> np.ndarray:
        """Goal distance below the task's threshold, per simulation (K,)."""
        achieved = self.observation()["achieved_goal"]
        return np.linalg.norm(achieved - self.goal, axis=-1) < self.task.distance_threshold
