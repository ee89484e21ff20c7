"""Shadow Dexterous Hand: ``HandReach``.

Task semantics follow gymnasium-robotics' HandReach v3 (``shadow_dexterous_hand/
reach.py``, ``hand_env.py`` and ``robot_env.py`` of gymnasium-robotics 1.4.2, read for
every constant); the model is that package's ``hand/reach.xml``, loaded at run time from
the installed package and edited with ``mujoco.MjSpec`` for MJX.

Spec (v3):

=========================  ==================================================================
model                      24 hinge joints (wrist 2, fingers 4 x 4 + little-finger J4,
                           thumb 5), 20 position actuators (kp 1, wrist 5; force-limited),
                           44 limited fixed tendons: per finger the distal J0 is coupled to
                           the middle J1 by ``T_xxJ1c`` (``0.00705 J0 - 0.00805 J1`` within
                           +-0.001), the others bound joint ranges; joints damped 0.1 (wrist
                           0.5), armature 0.001, frictionloss 0.001, limit margin 0.01
control                    20 substeps of 0.002 s (dt 0.04 s); action in [-1, 1]^20;
                           absolute (default): ``ctrl = centre + a * range / 2``, clipped to
                           the control range; relative: ``centre`` = the actuated joint's
                           qpos (+ the J0 qpos for the FF/MF/RF/LF J1 actuators)
start                      ``DEFAULT_INITIAL_QPOS`` (below), zero velocity, forwarded; the
                           same every episode (only the goal is random)
observation (63)           24 joint positions, 24 joint velocities (as-is, not x dt),
                           15 fingertip site positions (ff, mf, rf, lf, th)
achieved_goal (15)         the fingertip positions
goal (15)                  thumb + one other finger (uniform over ff/mf/rf/lf) meet at
                           ``palm + (0, -0.09, 0.05) + N(0, 0.005^2)``: each of the two tips'
                           goal is 5 mm short of that point on the line from its initial
                           position; the other tips keep their initial positions; with
                           probability 0.1 the whole goal is the initial tips
reward                     sparse ``-(d > 0.01)`` or dense ``-d``, ``d`` = norm of the 15-d
                           difference; ``success`` metric ``d < 0.01``
episode                    50 steps, truncated only
=========================  ==================================================================

Expert (``mjxrl.envs.shadow_hand_expert``): success 0.910 over 1000 episodes (native, seed 0;
``benchmarks/results/cpu-2core/expert_success-hand.json``); 0.593 with ``finger_contacts=True``.
Parity with the reference: ``tests/test_hand_oracle.py``; native vs MJX-JAX: joints
5.5e-6 rad after one step, 2.8e-5 after ten (``tests/test_shadow_hand.py``).

Deviations from the reference model (the same model on every backend):
  * No contacts (default): every geom has ``contype = conaffinity = 0`` and margin 0 and
    the reference's 19 explicit contact pairs (finger and thumb capsules, the palm box
    against the thumb; condim 1) are deleted; meshes are visual only. The cost: the
    reference *does* make contact in HandReach (when fingers close on each other or the
    thumb meets a finger), so from the same states and actions our joints depart from the
    reference's. ``finger_contacts=True`` keeps the 19 pairs (still nothing else collides):
    then our model steps bit-identically to the reference XML on the same MuJoCo version
    and agrees with the oracle to float32 rounding; it compiles and steps slower, and the
    scripted expert succeeds less often with them. The numbers:
    ``benchmarks/notes/backend_agreement.md`` and ``benchmarks/notes/expert_success.md``.
  * Sensors are deleted (the 24 joint-position sensors duplicate qpos; the 5 touch
    sensors need contacts). Observations never read them.
  * Static bodies are fused into the world (``compiler.fusestatic``): the forearm mount
    and the target-site body.
  * Solver: Newton with ``solver_iterations``/``ls_iterations`` (defaults below; the
    reference runs 20/50). With contacts gone, the constraints are the joint and
    tendon limits only.
  * The reference reads its observation after ``mj_step``, i.e. positions one 2 ms
    substep before the new state; here they describe the new state (as every
    mjxrl env).

Why a naive MJX-JAX port did not compile: MJX-JAX rejects the 0.0005 margins of the
collision geoms outright (box-mesh margin not implemented), and with the margins zeroed
but the reference's collision bits kept it builds a collision function for every
candidate geom pair the broad phase allows (the hand's capsules, boxes and the
forearm's convex mesh against the floor and each other): several times the constraint
rows of the 19 explicit pairs, with a compile and a step to match
(``benchmarks/notes/backend_agreement.md``, HandReach; GPU rates of the default model:
``benchmarks/notes/mjx_throughput.md``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjxrl import core, physics
from mjxrl.envs import fetch
from mjxrl.envs import goal as goal_lib

N_SUBSTEPS = 20
DISTANCE_THRESHOLD = 0.01
MEETING_OFFSET = (0.0, -0.09, 0.05)  # meeting point relative to the palm body
MEETING_NOISE = 0.005  # std of the meeting point, per axis
TIP_BACKOFF = 0.005  # each tip's goal stops this short of the meeting point
P_INITIAL_GOAL = 0.1
FINGERTIPS = ("robot0:S_fftip", "robot0:S_mftip", "robot0:S_rftip", "robot0:S_lftip", "robot0:S_thtip")
THUMB = 4
COUPLED_FINGERS = ("FF", "MF", "RF", "LF")  # J1 actuator's relative centre adds the J0 qpos
DEFAULT_INITIAL_QPOS = {  # reach.py, v3
    "robot0:WRJ1": -0.16514339750464327,
    "robot0:WRJ0": -0.31973286565062153,
    "robot0:FFJ3": 0.14340512546557435,
    "robot0:FFJ2": 0.32028208333591573,
    "robot0:FFJ1": 0.7126053607727917,
    "robot0:FFJ0": 0.6705281001412586,
    "robot0:MFJ3": 0.000246444303701037,
    "robot0:MFJ2": 0.3152655251085491,
    "robot0:MFJ1": 0.7659800313729842,
    "robot0:MFJ0": 0.7323156897425923,
    "robot0:RFJ3": 0.00038520700007378114,
    "robot0:RFJ2": 0.36743546201985233,
    "robot0:RFJ1": 0.7119514095008576,
    "robot0:RFJ0": 0.6699446327514138,
    "robot0:LFJ4": 0.0525442258033891,
    "robot0:LFJ3": -0.13615534724474673,
    "robot0:LFJ2": 0.39872030433433003,
    "robot0:LFJ1": 0.7415570009679252,
    "robot0:LFJ0": 0.704096378652974,
    "robot0:THJ4": 0.003673823825070126,
    "robot0:THJ3": 0.5506291436028695,
    "robot0:THJ2": -0.014515151997119306,
    "robot0:THJ1": -0.0015229223564485414,
    "robot0:THJ0": -0.7894883021600622,
}
REWARD_TYPES = goal_lib.REWARD_TYPES
FIELDS = ("site_xpos",)  # derived fields the env reads (native backend copies just these)
N_JOINTS = 24
# the ``observation`` vector: joint positions, joint velocities, fingertip positions
OBSERVATION_SLICES = {"qpos": slice(0, N_JOINTS), "qvel": slice(N_JOINTS, 2 * N_JOINTS),
                      "tips": slice(2 * N_JOINTS, 2 * N_JOINTS + 3 * len(FINGERTIPS))}
# Hong et al. (2019) start their exploration collectors on HandReach with random actions
EXPLORATION_WARMUP = 30_000


@dataclasses.dataclass(frozen=True)
class HandReachConfig(goal_lib.GoalEnvConfig):
    """HandReach settings."""

    relative_control: bool = False
    finger_contacts: bool = False
    solver_iterations: int = 20
    ls_iterations: int = 10


HandTask = goal_lib.GoalTask  # per-episode fields: the (15,) goal and the episode's start


@dataclasses.dataclass(frozen=True)
class ActuatorLayout:
    """Where the actuators act, for code that maps targets to actions (the expert).

    ``qpos[act_qpos]`` is each actuator's joint; under relative control the actuators at
    ``coupled_act`` (the J1 of the coupled fingers) also count ``qpos[coupled_j0]``."""

    act_qpos: np.ndarray  # (20,)
    coupled_act: np.ndarray  # (4,)
    coupled_j0: np.ndarray  # (4,)

    def centre(self, qpos: jax.Array) -> jax.Array:
        """Relative control's centre of each actuator's range at joint positions ``qpos``."""
        return qpos[self.act_qpos].at[self.coupled_act].add(qpos[self.coupled_j0])


def assets_dir():
    """Folder of the Shadow hand MJCF files in the installed gymnasium-robotics."""
    return fetch.assets_dir().parent / "hand"


def build_spec(config: HandReachConfig) -> mujoco.MjSpec:
    """The reference ``reach.xml`` edited for MJX (module docstring: deviations)."""
    spec = mujoco.MjSpec.from_file(str(assets_dir() / "reach.xml"))
    for geom in spec.geoms:
        geom.contype = geom.conaffinity = 0
        geom.margin = 0.0
    if not config.finger_contacts:
        for pair in list(spec.pairs):
            spec.delete(pair)
    for sensor in list(spec.sensors):
        spec.delete(sensor)
    spec.compiler.fusestatic = True
    spec.option.iterations = config.solver_iterations
    spec.option.ls_iterations = config.ls_iterations
    return spec


def _initial_state(mj_model: mujoco.MjModel) -> tuple[goal_lib.StartState, np.ndarray, np.ndarray]:
    """The reference's ``_env_setup`` on the host: initial joints, forward; returns the
    start state and the goal-sampling anchors (initial tips, palm position)."""
    data = mujoco.MjData(mj_model)
    for name, value in DEFAULT_INITIAL_QPOS.items():
        data.qpos[mj_model.jnt_qposadr[mj_model.joint(name).id]] = value
    mujoco.mj_forward(mj_model, data)
    tips = np.concatenate([data.site(s).xpos for s in FINGERTIPS])
    return goal_lib.capture_start(data), tips, data.body("robot0:palm").xpos.copy()


class HandReachEnv(goal_lib.GoalEnv):
    """HandReach v3 on MJX or native MuJoCo (module docstring).

    Attributes:
      observation_slices: where each named field lies in ``observation``.
      actuators: where the actuators act (:class:`ActuatorLayout`).
      ctrl_low, ctrl_high, ctrl_centre, ctrl_half_range: the actuators' control ranges.
      initial_goal, palm_xpos: the goal-sampling anchors (the initial tips, the palm).
    """

    env_id = "HandReach"
    distance_threshold = DISTANCE_THRESHOLD
    exploration_warmup = EXPLORATION_WARMUP
    observation_slices = OBSERVATION_SLICES

    def __init__(self, config: HandReachConfig):
        self.config = config
        mj_model = build_spec(config).compile()
        start, initial_goal, palm_xpos = _initial_state(mj_model)
        self.physics = physics.load(mj_model, n_substeps=N_SUBSTEPS, **config.physics_options(), fields=FIELDS)
        m = mj_model
        self._tips = np.array([m.site(s).id for s in FINGERTIPS])
        lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
        self.ctrl_low, self.ctrl_high = jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)
        self.ctrl_centre = jnp.asarray((lo + hi) / 2.0, jnp.float32)
        self.ctrl_half_range = jnp.asarray((hi - lo) / 2.0, jnp.float32)
        # relative control: the J1 actuators of the coupled fingers also count their J0
        self.actuators = ActuatorLayout(
            act_qpos=np.array([m.jnt_qposadr[m.actuator_trnid[i, 0]] for i in range(m.nu)]),
            coupled_act=np.array([m.actuator(f"robot0:A_{f}J1").id for f in COUPLED_FINGERS]),
            coupled_j0=np.array([m.jnt_qposadr[m.joint(f"robot0:{f}J0").id] for f in COUPLED_FINGERS]),
        )
        self.set_start(start)
        self.initial_goal = jnp.asarray(initial_goal, jnp.float32)
        self.palm_xpos = jnp.asarray(palm_xpos, jnp.float32)

    # -- observation ----------------------------------------------------------------

    def achieved_goal(self, data) -> jax.Array:
        """The five fingertip positions, (15,)."""
        return data.site_xpos[self._tips].reshape(-1)

    def observation(self, data) -> jax.Array:
        """Joint positions and velocities, then the fingertips (``observation_slices``)."""
        return jnp.concatenate([data.qpos, data.qvel, self.achieved_goal(data)])

    # -- reset ----------------------------------------------------------------------

    def sample_goal(self, key: jax.Array) -> jax.Array:
        """The reference's ``_sample_goal`` (module docstring)."""
        k_finger, k_noise, k_initial = jax.random.split(key, 3)
        finger = jax.random.randint(k_finger, (), 0, THUMB)
        meeting = self.palm_xpos + jnp.asarray(MEETING_OFFSET) + MEETING_NOISE * jax.random.normal(k_noise, (3,))
        tips = self.initial_goal.reshape(5, 3)
        direction = meeting - tips
        direction = direction / jnp.linalg.norm(direction, axis=-1, keepdims=True)
        moved = (jnp.arange(5) == finger) | (jnp.arange(5) == THUMB)
        goal = jnp.where(moved[:, None], meeting - TIP_BACKOFF * direction, tips).reshape(-1)
        return jnp.where(jax.random.uniform(k_initial) < P_INITIAL_GOAL, self.initial_goal, goal)

    def sample_start(self, key: jax.Array) -> core.EpisodeStart:
        """A fresh episode start: the fixed initial state and a sampled goal."""
        return core.EpisodeStart(qpos=self.initial_qpos, qvel=self.initial_qvel, goal=self.sample_goal(key))

    # -- step -----------------------------------------------------------------------

    def ctrl(self, qpos: jax.Array, action: jax.Array) -> jax.Array:
        """Actuator targets of an action (absolute or relative, clipped to the range)."""
        if self.config.relative_control:
            centre = self.actuators.centre(qpos)
        else:
            centre = self.ctrl_centre
        return jnp.clip(centre + action * self.ctrl_half_range, self.ctrl_low, self.ctrl_high)

    def advance(self, data, action: jax.Array):
        """Actuator targets held for one control step."""
        return physics.step(self.physics, data, self.ctrl(data.qpos, action))


core.register("HandReach", HandReachEnv, HandReachConfig)
