"""Goal-conditioned tasks: the family base of ``Fetch*`` and ``HandReach``.

A goal task (gymnasium-robotics' ``GoalEnv`` semantics) is a physical start, a sampled
goal, and an achieved goal read from the physics; its reward and success are functions
of (achieved, desired) alone, so they can be recomputed for relabelled goals
(:meth:`GoalEnv.compute_reward`). :class:`GoalEnv` owns what every such task shares: the
start state captured once on the host (:func:`capture_start`), the observation dict
(``state`` = observation and goal, ``observation``, ``achieved_goal``, ``desired_goal``,
plus a task's extra views), the sparse or dense reward (:data:`RewardType`), the
``success`` metric, exact resets to a recorded start (``reset_to``) and the step
template. A task subclass supplies its model, :meth:`GoalEnv.observation`,
:meth:`GoalEnv.achieved_goal`, :meth:`GoalEnv.sample_start` and
:meth:`GoalEnv.advance` (the physics of one control step).
"""

from __future__ import annotations

import abc
import dataclasses
import typing
from typing import Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mjxrl import core, physics

RewardType = Literal["sparse", "dense"]
REWARD_TYPES: tuple[str, ...] = typing.get_args(RewardType)


@dataclasses.dataclass(frozen=True)
class GoalEnvConfig(core.EnvConfig):
    """Settings every goal task shares (task constants live in the task's spec)."""

    episode_length: int = 50
    reward_type: RewardType = "sparse"

    def validate(self) -> None:
        """Raise ``ValueError`` on a value that cannot work."""
        super().validate()
        if self.reward_type not in REWARD_TYPES:
            raise ValueError(f"bad value {self.reward_type!r} for reward_type; "
                             f"valid: {', '.join(map(repr, REWARD_TYPES))}")
        if self.solver_iterations < 1 or self.ls_iterations < 1:
            raise ValueError("solver_iterations and ls_iterations must be >= 1")


@struct.dataclass
class GoalTask:
    """Per-episode task fields: the goal and the start the episode was reset to."""

    goal: jax.Array
    start: core.EpisodeStart


@dataclasses.dataclass(frozen=True)
class StartState:
    """A physical start computed on the host (float64 MuJoCo values, before the cast)."""

    time: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray


def capture_start(data: mujoco.MjData) -> StartState:
    """Copy the time, ``qpos`` and ``qvel`` of host ``data`` (e.g. after a settling run)."""
    return StartState(time=np.array(data.time), qpos=data.qpos.copy(), qvel=data.qvel.copy())


class GoalEnv(core.Env):
    """A goal-conditioned task (module docstring); subclasses call :meth:`set_start` in
    their constructor, after building ``physics``.

    Attributes:
      distance_threshold: success when the goal distance is below this.
      trivial_distance: demonstrations whose goal starts within this of the achieved goal
        are trivial (``mjxrl.demos`` filters them); ``None``: no episode is trivial.
      exploration_warmup: random-action samples an exploration collector takes before its
        learned policy acts (``mjxrl.algos.exploration``).
      initial_time, initial_qpos, initial_qvel: the start state, float32.
    """

    distance_threshold: float
    trivial_distance: float | None = None
    exploration_warmup: int = 0
    config: GoalEnvConfig

    def set_start(self, start: StartState) -> None:
        """Keep the host-computed start as the float32 arrays every reset begins from."""
        self.initial_time = jnp.asarray(start.time, jnp.float32)
        self.initial_qpos = jnp.asarray(start.qpos, jnp.float32)
        self.initial_qvel = jnp.asarray(start.qvel, jnp.float32)

    @property
    def controlled_action_size(self) -> int:
        """Leading action dims that move anything (the rest have no effect in this task)."""
        return self.action_size

    # -- the task's parts -------------------------------------------------------------

    @abc.abstractmethod
    def observation(self, data) -> jax.Array:
        """The task's ``observation`` vector (without the goal)."""

    @abc.abstractmethod
    def achieved_goal(self, data) -> jax.Array:
        """What the goal is compared with, read from the physics."""

    @abc.abstractmethod
    def sample_start(self, key: jax.Array) -> core.EpisodeStart:
        """A fresh episode start (physical state and goal), as the reference's reset."""

    @abc.abstractmethod
    def advance(self, data, action: jax.Array):
        """Physics data after one control step of ``action`` (in [-1, 1])."""

    def extra_obs(self, data, achieved: jax.Array, goal: jax.Array) -> core.Obs:
        """Further named observation arrays of the task (none by default)."""
        return {}

    # -- goal semantics ---------------------------------------------------------------

    def goal_obs(self, data, goal: jax.Array) -> core.Obs:
        """The observation dict at ``data`` for ``goal``."""
        observation = self.observation(data)
        achieved = self.achieved_goal(data)
        return {
            "state": jnp.concatenate([observation, goal]),  # what a goal-conditioned policy sees
            "observation": observation,
            "achieved_goal": achieved,
            "desired_goal": goal,
            **self.extra_obs(data, achieved, goal),
        }

    def distance(self, achieved: jax.Array, goal: jax.Array) -> jax.Array:
        """Euclidean distance over the last axis (the whole goal vector at once)."""
        return jnp.linalg.norm(achieved - goal, axis=-1)

    def compute_reward(self, achieved: jax.Array, goal: jax.Array) -> jax.Array:
        """Sparse ``-(d > threshold)`` or dense ``-d`` (``config.reward_type``), as the
        reference's ``compute_reward``; batches over leading axes."""
        d = self.distance(achieved, goal)
        if self.config.reward_type == "sparse":
            return -(d > self.distance_threshold).astype(jnp.float32)
        return -d

    def is_success(self, achieved: jax.Array, goal: jax.Array) -> jax.Array:
        """``d < threshold`` as float32."""
        return (self.distance(achieved, goal) < self.distance_threshold).astype(jnp.float32)

    # -- reset and step ---------------------------------------------------------------

    def reset_to(self, start: core.EpisodeStart, key: jax.Array) -> core.EnvState:
        """Begin an episode at a recorded start (exact on every backend)."""
        data = physics.reset_data(self.physics, start.qpos, start.qvel, time=self.initial_time)
        return core.EnvState.initial(
            data, self.goal_obs(data, start.goal), key, task=GoalTask(goal=start.goal, start=start),
            metrics={"success": self.is_success(self.achieved_goal(data), start.goal)},
        )

    def _reset(self, key: jax.Array) -> core.EnvState:
        key, sub = jax.random.split(key)
        return self.reset_to(self.sample_start(sub), key)

    def _step(self, state: core.EnvState, action: jax.Array) -> core.EnvState:
        data = self.advance(state.data, action)
        goal = state.task.goal
        achieved = self.achieved_goal(data)
        return state.replace(
            data=data,
            obs=self.goal_obs(data, goal),
            reward=self.compute_reward(achieved, goal),
            metrics={"success": self.is_success(achieved, goal)},
        )
