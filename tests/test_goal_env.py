"""The goal-env family base (``mjxrl.envs.goal``) on a tiny task, the start-state
constructor, and the task facts that envs carry instead of callers branching on their ids."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import mjxrl
from mjxrl import config as config_lib
from mjxrl import core, demos, experts, physics
from mjxrl.algos.exploration import config as exploration_config
from mjxrl.envs import fetch, goal, shadow_hand

# a point on two slide joints, moved by two motors; the goal is a point in the plane
POINT_XML = """
<mujoco>
  <option timestep="0.01"/>
  <worldbody>
    <body name="point">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <geom type="sphere" size="0.01" mass="1" contype="0" conaffinity="0"/>
      <site name="tip"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="x" gear="1"/>
    <motor joint="y" gear="1"/>
  </actuator>
</mujoco>
"""


@dataclasses.dataclass(frozen=True)
class PointGoalConfig(goal.GoalEnvConfig):
    episode_length: int = 5


class PointGoal(goal.GoalEnv):
    """Reach a goal 0.1 m from the origin with a point mass."""

    env_id = "PointGoalTest"
    distance_threshold = 0.05

    def __init__(self, config: PointGoalConfig):
        self.config = config
        mj_model = mujoco.MjModel.from_xml_string(POINT_XML)
        self.physics = physics.load(mj_model, n_substeps=2, **config.physics_options())
        data = mujoco.MjData(mj_model)
        data.qpos[:] = [0.01, -0.02]
        mujoco.mj_forward(mj_model, data)
        self.set_start(goal.capture_start(data))

    @property
    def action_size(self) -> int:
        return 2

    def observation(self, data) -> jax.Array:
        return jnp.concatenate([data.qpos, data.qvel])

    def achieved_goal(self, data) -> jax.Array:
        return data.site_xpos[0, :2]

    def sample_start(self, key: jax.Array) -> core.EpisodeStart:
        angle = jax.random.uniform(key, (), minval=-jnp.pi, maxval=jnp.pi)
        target = 0.1 * jnp.stack([jnp.cos(angle), jnp.sin(angle)])
        return core.EpisodeStart(qpos=self.initial_qpos, qvel=self.initial_qvel, goal=target)

    def advance(self, data, action: jax.Array):
        return physics.step(self.physics, data, action)


def _point(**overrides) -> PointGoal:
    cfg = config_lib.replace(PointGoalConfig(impl="native"), overrides)
    cfg.validate()
    return PointGoal(cfg)


def test_initial_state_constructor():
    state = core.EnvState.initial({"qpos": jnp.zeros(2)}, {"state": jnp.ones(3)}, jax.random.key(0),
                                  task=(1,), metrics={"success": jnp.zeros(())})
    assert state.reward.shape == () and state.reward.dtype == jnp.float32 and float(state.reward) == 0.0
    assert state.terminated.dtype == jnp.bool_ and state.truncated.dtype == jnp.bool_ and not state.done
    assert state.t.dtype == jnp.int32 and int(state.t) == 0
    assert state.task == (1,) and set(state.metrics) == {"success"}
    assert core.EnvState.initial(None, {}, jax.random.key(0)).metrics == {}


def test_compute_reward_sparse_and_dense():
    sparse, dense = _point(), _point(reward_type="dense")
    achieved = jnp.array([[0.0, 0.0], [0.0, 0.0], [3.0, 4.0]])
    desired = jnp.array([[0.0, 0.04], [0.0, 0.06], [0.0, 0.0]])  # within, beyond the 0.05 threshold; d = 5
    np.testing.assert_array_equal(np.asarray(sparse.compute_reward(achieved, desired)), [0.0, -1.0, -1.0])
    np.testing.assert_allclose(np.asarray(dense.compute_reward(achieved, desired)), [-0.04, -0.06, -5.0], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(sparse.is_success(achieved, desired)), [1.0, 0.0, 0.0])


def test_reward_type_is_a_typed_literal():
    with pytest.raises(ValueError, match="'sparse', 'dense'"):
        config_lib.replace(PointGoalConfig(), {"reward_type": "shaped"})
    with pytest.raises(ValueError, match="valid: 'sparse', 'dense'"):
        PointGoalConfig(reward_type="shaped").validate()
    assert goal.REWARD_TYPES == ("sparse", "dense")
    assert fetch.REWARD_TYPES == shadow_hand.REWARD_TYPES == goal.REWARD_TYPES


def test_goal_env_reset_step_and_reset_to():
    env = _point(reward_type="dense")
    state = env.reset(jax.random.key(1))
    assert set(state.obs) == {"state", "observation", "achieved_goal", "desired_goal"}
    np.testing.assert_allclose(np.asarray(state.obs["achieved_goal"]), [0.01, -0.02], atol=1e-7)
    np.testing.assert_array_equal(np.asarray(state.obs["desired_goal"]), np.asarray(state.task.goal))
    assert isinstance(state.task, goal.GoalTask) and float(state.reward) == 0.0 and int(state.t) == 0
    nxt = env.step(state, jnp.array([1.0, -1.0]))
    want = env.compute_reward(nxt.obs["achieved_goal"], nxt.obs["desired_goal"])
    assert float(nxt.reward) == float(want) and int(nxt.t) == 1
    assert float(nxt.metrics["success"]) == float(env.is_success(nxt.obs["achieved_goal"], nxt.task.goal))
    again = env.reset_to(state.task.start, state.key)  # exact replay of the recorded start
    for k in state.obs:
        np.testing.assert_array_equal(np.asarray(again.obs[k]), np.asarray(state.obs[k]))
    assert env.initial_qpos.dtype == jnp.float32 and env.controlled_action_size == 2


def test_fetch_and_hand_reach_are_goal_envs_with_task_facts():
    assert issubclass(fetch.FetchEnv, goal.GoalEnv) and issubclass(shadow_hand.HandReachEnv, goal.GoalEnv)
    assert issubclass(fetch.FetchConfig, goal.GoalEnvConfig)
    assert issubclass(shadow_hand.HandReachConfig, goal.GoalEnvConfig)
    assert shadow_hand.HandReachEnv.exploration_warmup > 0 and shadow_hand.HandReachEnv.trivial_distance is None
    reach, pick = mjxrl.make("FetchReach", impl="native"), mjxrl.make("FetchPickAndPlace", impl="native")
    assert (reach.env_id, pick.env_id) == ("FetchReach", "FetchPickAndPlace")
    assert reach.controlled_action_size == 3 and pick.controlled_action_size == 4  # the grip moves only in PickAndPlace
    assert reach.trivial_distance == 0.2 and reach.exploration_warmup == 0
    # the named slices tile the observation
    for env in (reach, pick):
        size = env.observation_shapes()["observation"][0]
        covered = sorted(i for s in env.observation_slices.values() for i in range(size)[s])
        assert covered == list(range(size))
    state = pick.reset(jax.random.key(0))
    o = state.obs["observation"]
    obj = o[pick.observation_slices["object"]]
    np.testing.assert_array_equal(np.asarray(obj), np.asarray(state.obs["achieved_goal"]))


def test_envs_know_their_id():
    env = mjxrl.make("PointMassEasy")
    assert env.env_id == "PointMassEasy"


def test_exploration_defaults_read_the_env():
    cfg = exploration_config.ExplorationConfig()
    reach = mjxrl.make("FetchReach", impl="native")
    assert cfg.model_action_size(reach) == 3 and cfg.warmup(reach) == 0
    assert dataclasses.replace(cfg, model_actions=4).model_action_size(reach) == 4
    assert dataclasses.replace(cfg, warmup_samples=7).warmup(reach) == 7
    point = mjxrl.make("PointMassEasy")
    assert cfg.model_action_size(point) == point.action_size and cfg.warmup(point) == 0


def test_trivial_episodes_use_the_env_threshold():
    reach = mjxrl.make("FetchReach", impl="native")
    obs = {"achieved_goal": np.zeros((2, 3)), "desired_goal": np.array([[0.1, 0, 0], [0.3, 0, 0]])}
    np.testing.assert_array_equal(demos.trivial(reach, obs), [True, False])
    np.testing.assert_array_equal(demos.trivial(_point(), obs), [False, False])  # no threshold: none trivial


def test_experts_registry_takes_the_env():
    reach = mjxrl.make("FetchReach", impl="native")
    state = reach.reset(jax.random.key(0))
    a_env = experts.get(reach)(state.obs, jax.random.key(1))
    a_id = experts.get("FetchReach")(state.obs, jax.random.key(1))
    np.testing.assert_array_equal(np.asarray(a_env), np.asarray(a_id))
    with pytest.raises(ValueError, match="FetchReach"):
        experts.get(mjxrl.make("PointMassEasy"))
    assert experts.available() == sorted(experts.EXPERT_MODULES)
