"""Brax adapters, both ways: an mjxrl env as a ``brax.envs.Env``, and a Brax (or MuJoCo Playground)
env as an mjxrl env.

mjxrl -> Brax, so that Brax's own trainers run mjxrl's tasks::

    from brax.training.agents.ppo import train as ppo
    env = mjxrl.brax.to_brax(mjxrl.make("PointMassEasy"))
    make_policy, params, metrics = ppo.train(env, num_timesteps=..., episode_length=env.episode_length, ...)

Brax 0.14's trainers call ``jax.device_put_replicated``, which the jax mjxrl pins removed:
call :func:`patch_jax_for_brax_training` once before them (it adds a replacement to ``jax`` only
where it is missing).

``done`` is the mjxrl env's ``terminated`` only: time limits are Brax's ``EpisodeWrapper``'s job
(pass ``episode_length=env.episode_length`` to the trainer), which marks them in
``info["truncation"]`` so that Brax bootstraps them. The whole mjxrl ``EnvState`` is the Brax
state's ``pipeline_state``; observations are the ``obs_key`` array (default ``state``), or the
whole dict with ``obs_key=None``.

Brax / Playground -> mjxrl, so that mjxrl's learners train an env mjxrl does not define::

    core_env = mjxrl.brax.from_brax(brax.envs.get_environment("inverted_pendulum"), episode_length=1000)
    mjxrl.brax.register("BraxInvertedPendulum", lambda: brax.envs.get_environment("inverted_pendulum"))
    # then: mjxrl train BraxInvertedPendulum   (or loops.train with train.env_id="BraxInvertedPendulum")

Any object with ``reset(rng) -> state`` and ``step(state, action) -> state`` whose state has
``obs``, ``reward``, ``done`` and ``metrics`` works (Brax's ``State``, Playground's ``State``); its
``done`` becomes ``terminated`` and mjxrl's clock truncates at ``episode_length``. Actions are
passed through in [-1, 1] (Brax and Playground envs take that range).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs import base as brax_base

from mjxrl import core


_BRAX_PMAP_AXIS = "i"  # the axis name every Brax trainer pmaps over


def _device_put_replicated(x: Any, devices: Sequence[jax.Device]) -> Any:
    """What ``jax.device_put_replicated`` did: each leaf gains a leading axis of ``len(devices)``,
    slice ``i`` on ``devices[i]``, as one global array sharded over a 1-D mesh. The mesh axis is
    named as Brax's pmap axis: this jax's ``pmap`` returns outputs on a mesh named after its
    axis, and a differently named input mesh would compile the first epoch twice."""
    devices = list(devices)
    if not devices:
        raise ValueError("devices must be a non-empty sequence")
    sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), (_BRAX_PMAP_AXIS,)),
                                          jax.sharding.PartitionSpec(_BRAX_PMAP_AXIS))

    def put(leaf: Any) -> jax.Array:
        leaf = jnp.asarray(leaf)
        shards = [jax.device_put(leaf[None], d) for d in devices]
        return jax.make_array_from_single_device_arrays((len(devices),) + leaf.shape, sharding, shards)

    return jax.tree.map(put, x)


def patch_jax_for_brax_training() -> list[str]:
    """Let Brax 0.14's trainers (``ppo.train``, ``sac.train``, ...) run on this jax: adds
    ``jax.device_put_replicated`` where jax lacks it (idempotent). Returns the patches applied."""
    if hasattr(jax, "device_put_replicated"):
        return []
    jax.device_put_replicated = _device_put_replicated  # type: ignore[attr-defined]
    return ["jax.device_put_replicated"]


def _as_float_metrics(metrics: dict[str, jax.Array]) -> dict[str, jax.Array]:
    # Brax's wrappers sum metrics over episodes: keep them float scalars per env
    return {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}


class BraxEnv(brax_base.Env):
    """An mjxrl env seen as a ``brax.envs.Env`` (module docstring)."""

    def __init__(self, env: core.Env, obs_key: str | None = "state"):
        obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
        if obs_key is not None and obs_key not in obs:
            raise ValueError(f"unknown obs_key {obs_key!r}; this env observes: {', '.join(sorted(obs))}")
        self.env = env
        self.obs_key = obs_key
        self._obs_shapes = {k: tuple(v.shape) for k, v in obs.items()}

    def _state(self, s: core.EnvState) -> brax_base.State:
        obs = s.obs[self.obs_key] if self.obs_key is not None else s.obs
        return brax_base.State(pipeline_state=s, obs=obs, reward=jnp.asarray(s.reward, jnp.float32),
                               done=s.terminated.astype(jnp.float32), metrics=_as_float_metrics(s.metrics))

    def reset(self, rng: jax.Array) -> brax_base.State:
        """A fresh episode of the mjxrl env."""
        return self._state(self.env.reset(rng))

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        """One control step; ``info`` and metrics that Brax's wrappers added are carried over."""
        new = self._state(self.env.step(state.pipeline_state, action))
        return new.replace(info=state.info, metrics={**state.metrics, **new.metrics})

    @property
    def observation_size(self) -> brax_base.ObservationSize:
        """Length of the ``obs_key`` array, or the dict of shapes with ``obs_key=None``."""
        if self.obs_key is None:
            return self._obs_shapes
        shape = self._obs_shapes[self.obs_key]
        return shape[0] if len(shape) == 1 else shape

    @property
    def action_size(self) -> int:
        """Length of the action vector (in [-1, 1])."""
        return self.env.action_size

    @property
    def backend(self) -> str:
        """The mjxrl physics backend (``native``, ``jax`` or ``warp``)."""
        return self.env.physics.impl

    @property
    def episode_length(self) -> int:
        """The mjxrl env's control steps per episode (pass it to Brax's trainer)."""
        return self.env.episode_length

    @property
    def dt(self) -> float:
        """Seconds per control step."""
        return self.env.dt


def to_brax(env: core.Env, obs_key: str | None = "state") -> BraxEnv:
    """``env`` as a ``brax.envs.Env`` (module docstring)."""
    return BraxEnv(env, obs_key)


@dataclasses.dataclass(frozen=True, eq=False)
class ForeignPhysics:
    """What mjxrl reads of an env's physics, for an env whose physics mjxrl does not run."""

    impl: str
    control_dt: float
    mj_model: Any = None


@dataclasses.dataclass(frozen=True)
class ForeignEnvConfig(core.EnvConfig):
    """Config of a Brax / Playground env registered with :func:`register` (``episode_length`` only;
    the foreign env's own settings go to its factory)."""

    impl: str = "jax"


class FromBrax(core.Env):
    """A Brax / Playground env as an mjxrl env (module docstring)."""

    def __init__(self, env: Any, config: core.EnvConfig):
        for name in ("reset", "step", "action_size"):
            if not hasattr(env, name):
                raise TypeError(f"{type(env).__name__} is not a Brax/Playground-style env: it has no {name!r}")
        self.foreign = env
        self.config = config
        dt = getattr(env, "dt", 1.0)
        self.physics = ForeignPhysics("jax", float(dt), getattr(getattr(env, "sys", None), "mj_model", None))

    @property
    def action_size(self) -> int:
        return int(self.foreign.action_size)

    def _wrap(self, fs: Any, key: jax.Array, t: jax.Array) -> core.EnvState:
        obs = fs.obs if isinstance(fs.obs, dict) else {"state": fs.obs}
        return core.EnvState(data=fs, obs=dict(obs), reward=jnp.asarray(fs.reward, jnp.float32),
                             terminated=jnp.asarray(fs.done) > 0.5, truncated=jnp.asarray(False), t=t, key=key,
                             metrics=_as_float_metrics(dict(fs.metrics)))

    def _reset(self, key: jax.Array) -> core.EnvState:
        return self._wrap(self.foreign.reset(key), key, jnp.asarray(0, jnp.int32))

    def _step(self, state: core.EnvState, action: jax.Array) -> core.EnvState:
        return self._wrap(self.foreign.step(state.data, action), state.key, state.t)


def from_brax(env: Any, episode_length: int = 1000) -> FromBrax:
    """A Brax / Playground-style ``env`` as an mjxrl env truncated at ``episode_length`` (module docstring)."""
    config = ForeignEnvConfig(episode_length=episode_length)
    config.validate()
    return FromBrax(env, config)


def register(env_id: str, factory: Callable[[], Any], episode_length: int = 1000) -> None:
    """Register ``factory()`` (a Brax / Playground env) under ``env_id``, so that ``mjxrl.make``,
    ``loops.train`` and the CLI's ``train`` accept it; ``env.episode_length`` stays overridable."""
    config_cls = dataclasses.make_dataclass(f"{env_id}Config", [("episode_length", int, episode_length)],
                                            bases=(ForeignEnvConfig,), frozen=True)
    core.register(env_id, lambda config: FromBrax(factory(), config), config_cls)
