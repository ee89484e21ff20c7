"""Core types: the single-instance pure environment API and its state.

An :class:`Env` is static Python (model, task constants); all changing state lives in
an :class:`EnvState` pytree. ``reset(key) -> EnvState`` and ``step(state, action) ->
EnvState`` are pure, single-instance functions; batching is ``jax.vmap``, added by
:mod:`mjxrl.wrappers`.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from mjxrl import config as config_lib
from mjxrl import physics

Obs = dict[str, jax.Array]
Policy = Callable[[Obs, jax.Array], jax.Array]  # (observation, key) -> action: a scripted expert


@struct.dataclass
class EpisodeStats:
    """Per-env episode bookkeeping, accumulated on device by the auto-reset wrapper.

    ``done_*`` fields hold the finished episode's values on the step where it ended
    (``EnvState.done``) and are meaningless elsewhere.
    """

    episode_return: jax.Array
    episode_length: jax.Array
    done_return: jax.Array
    done_length: jax.Array
    done_metrics: dict[str, jax.Array]
    nan_reset: jax.Array


@struct.dataclass
class EnvState:
    """State of one simulation (a leading batch axis once vmapped).

    Attributes:
      data: physics data of the backend in use.
      obs: named observation arrays (``state``, later ``pixels``, ``privileged``).
      reward: reward of the transition that produced this state.
      terminated: the episode ended in a terminal state (no bootstrapping).
      truncated: the episode was cut by the time limit (bootstrap from ``final_obs``).
      t: control steps taken in the current episode.
      key: PRNG key for randomness inside the episode and the next reset.
      task: typed per-task fields (goal, stage, ...), ``None`` for tasks without any.
      metrics: named per-step task metrics (e.g. ``success``, reward terms).
      final_obs: the pre-reset observation of the transition (set by auto-reset).
      stats: episode statistics (set by auto-reset).
      starts: start states this env restarts from (``VecEnv(reset_pool=k)``: a leading
        axis of k), ``None`` when every episode starts from a real reset.
    """

    data: Any
    obs: Obs
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    t: jax.Array
    key: jax.Array
    task: Any = None
    metrics: dict[str, jax.Array] = struct.field(default_factory=dict)
    final_obs: Obs | None = None
    stats: EpisodeStats | None = None
    starts: Any = None

    @property
    def done(self) -> jax.Array:
        """The episode ended at this step (terminated or truncated)."""
        return self.terminated | self.truncated

    @classmethod
    def initial(cls, data: Any, obs: Obs, key: jax.Array, *, task: Any = None,
                metrics: dict[str, jax.Array] | None = None) -> "EnvState":
        """The state an episode starts in: no reward yet, neither terminated nor truncated, the
        clock at 0 (what every env's reset returns, so the start's dtypes agree across envs).

        Args:
          data: physics data at the start.
          obs: the start's observation.
          key: PRNG key for the episode's randomness.
          task: the task's typed per-episode fields.
          metrics: the per-step metrics at the start (the same keys ``step`` reports).
        """
        return cls(data=data, obs=obs, reward=jnp.zeros(()), terminated=jnp.zeros((), bool),
                   truncated=jnp.zeros((), bool), t=jnp.zeros((), jnp.int32), key=key, task=task,
                   metrics={} if metrics is None else metrics)


@struct.dataclass
class EpisodeStart:
    """A recorded episode start of a goal task: reset to it with the env's
    ``reset_to(start, key)`` to replay an episode (exact on every backend: the reset
    path is a function of these float32 values)."""

    qpos: jax.Array
    qvel: jax.Array
    goal: jax.Array


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Fields every env shares; env modules subclass with their own."""

    episode_length: int = 1000
    impl: str = "auto"
    threads: int = 0
    solver_iterations: int = 100
    ls_iterations: int = 50
    solver_loop: str = "scan"  # MJX-JAX constraint-solver loop, see physics.solve

    def validate(self) -> None:
        """Raise ``ValueError`` on a value that cannot work."""
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        physics.resolve_impl(self.impl)
        physics.check_solver_loop(self.solver_loop)
        if self.threads < 0:
            raise ValueError(f"threads must be >= 0 (0: every available core), got {self.threads}")

    def physics_options(self) -> dict[str, Any]:
        """The :func:`mjxrl.physics.load` options every env takes from its config."""
        return {"impl": self.impl, "threads": self.threads, "solver_loop": self.solver_loop}


class Env(abc.ABC):
    """A single-instance pure environment.

    Subclasses implement :meth:`_reset` and :meth:`_step`; the base adds the episode
    clock and truncation so every task truncates the same way.

    Attributes:
      env_id: the registered id the env was made as (set by :func:`make`; families of
        several tasks also set it themselves). Task facts are read from the env, so code
        outside ``envs/`` takes the env alone and never branches on this string.
      config: the env's validated config.
      physics: the physics backend the env steps.
    """

    env_id: str
    config: EnvConfig
    physics: physics.Physics

    @property
    def action_size(self) -> int:
        """Length of the action vector (actions live in [-1, 1]): one per actuator unless an env maps
        its actions onto the model otherwise (mocap targets, coupled actuators, ...)."""
        return self.physics.mj_model.nu

    @property
    def episode_length(self) -> int:
        """Control steps before truncation."""
        return self.config.episode_length

    @property
    def dt(self) -> float:
        """Seconds per control step."""
        return self.physics.control_dt

    def observation_shapes(self) -> dict[str, tuple[int, ...]]:
        """Shapes of the observation arrays, by name."""
        state = jax.eval_shape(self.reset, jax.random.key(0))
        return {k: tuple(v.shape) for k, v in state.obs.items()}

    def reset(self, key: jax.Array) -> EnvState:
        """Start a new episode with fresh randomness drawn from ``key``."""
        return self._reset(key)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """Advance one control step; truncates at ``episode_length``."""
        new = self._step(state, jnp.clip(action, -1.0, 1.0))
        t = state.t + 1
        truncated = (t >= self.episode_length) & ~new.terminated
        return new.replace(t=t, truncated=truncated)

    @abc.abstractmethod
    def _reset(self, key: jax.Array) -> EnvState:
        ...

    @abc.abstractmethod
    def _step(self, state: EnvState, action: jax.Array) -> EnvState:
        ...


_REGISTRY: dict[str, tuple[Callable[..., Env], type[EnvConfig]]] = {}


def register(env_id: str, factory: Callable[[EnvConfig], Env], config_cls: type[EnvConfig]) -> None:
    """Register an env factory taking its config."""
    _REGISTRY[env_id] = (factory, config_cls)


def _ensure_envs_imported() -> None:
    import mjxrl.envs  # noqa: F401  (registers the envs)


def registered_envs() -> list[str]:
    """Ids accepted by :func:`make`, sorted."""
    _ensure_envs_imported()
    return sorted(_REGISTRY)


def env_config(env_id: str, **overrides: Any) -> EnvConfig:
    """The validated config of ``env_id`` with ``overrides`` applied."""
    _ensure_envs_imported()
    if env_id not in _REGISTRY:
        raise ValueError(f"unknown env {env_id!r}; valid: {', '.join(sorted(_REGISTRY))}")
    _, config_cls = _REGISTRY[env_id]
    cfg = config_lib.replace(config_cls(), overrides, what=f"{env_id} config")
    cfg.validate()
    return cfg


def make(env_id: str, **overrides: Any) -> Env:
    """Build a registered env; unknown ids or override keys raise ``ValueError``."""
    cfg = env_config(env_id, **overrides)
    factory, _ = _REGISTRY[env_id]
    env = factory(cfg)
    env.env_id = env_id
    return env
