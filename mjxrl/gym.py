"""Gymnasium views of mjxrl envs: a batched ``gymnasium.vector.VectorEnv`` and a single ``gymnasium.Env``.

    import mjxrl.gym
    envs = mjxrl.gym.make_vec("CheetahRun", num_envs=64)
    obs, info = envs.reset(seed=0)                       # obs["state"]: float32[64, 17]
    obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())

The batch runs as one jitted ``VecEnv.step`` on the device; each ``step`` copies its results
to the host once (observations, rewards, flags, final observations and metrics together),
not once per env.

Autoreset: **same-step** (``metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP``),
which is how mjxrl's own ``VecEnv`` works. When env ``i`` ends at a step (``terminated[i]`` or
``truncated[i]``), the observation returned for it is already the first one of its next
episode; the last observation of the episode that ended is ``info["final_obs"][i]`` (an object
array, ``None`` for envs that did not end, mask ``info["_final_obs"]``), its metrics are in
``info["final_info"]``, and ``info["episode"]`` holds its return ``r`` and length ``l`` (as
Gymnasium's ``RecordEpisodeStatistics`` names them, mask ``info["_episode"]``). Bootstrap a
truncated episode from ``final_obs``, never from the returned observation. Each step's env
metrics (``success``, reward terms, ...) are ``info[name]`` for every env.

Observations: the env's named arrays as a ``gymnasium.spaces.Dict`` (``state``, ``pixels``,
...); ``obs_key="state"`` gives that one array as a ``Box`` instead. Actions: ``Box(-1, 1)``.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.vector import AutoresetMode

from mjxrl import core, wrappers


def _box(shape: tuple[int, ...], dtype) -> gymnasium.spaces.Box:
    dtype = np.dtype(dtype)
    if dtype == np.uint8:  # frames
        return gymnasium.spaces.Box(0, 255, shape, np.uint8)
    return gymnasium.spaces.Box(-np.inf, np.inf, shape, dtype)


def observation_space(env: core.Env, obs_key: str | None = None) -> gymnasium.spaces.Space:
    """One env's observation space: a ``Dict`` of the env's observation arrays, or the ``Box`` of ``obs_key``."""
    obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    if obs_key is not None:
        if obs_key not in obs:
            raise ValueError(f"unknown obs_key {obs_key!r}; this env observes: {', '.join(sorted(obs))}")
        return _box(tuple(obs[obs_key].shape), obs[obs_key].dtype)
    return gymnasium.spaces.Dict({k: _box(tuple(v.shape), v.dtype) for k, v in obs.items()})


def action_space(env: core.Env) -> gymnasium.spaces.Box:
    """One env's action space: ``Box(-1, 1, (action_size,), float32)``."""
    return gymnasium.spaces.Box(-1.0, 1.0, (env.action_size,), np.float32)


def _seed_key(seed: int | None, rng: np.random.Generator) -> jax.Array:
    # no seed: draw one from the Gymnasium generator (itself seeded from the OS once)
    return jax.random.PRNGKey(int(rng.integers(2**31)) if seed is None else seed)


def _check_options(options: dict | None) -> None:
    if options:
        raise ValueError(f"unsupported reset options {sorted(options)}; mjxrl envs take none (episodes end and "
                         "restart by themselves: same-step autoreset)")


class _JittedView:
    """What both Gymnasium views share: jitted ``reset``/``step`` of an mjxrl env (batched or not),
    the observation view, seeding and the action check. Listed first among the bases, so that
    its ``super().reset`` is Gymnasium's (which seeds ``np_random``)."""

    _what = ("action has", "this env")  # the shape error's words: the argument, the env

    def _jit(self, reset, step, obs_key: str | None) -> None:
        self.obs_key = obs_key
        self._reset = jax.jit(reset)
        self._step = jax.jit(step)
        self._state: core.EnvState | None = None

    def _view(self, obs: dict[str, np.ndarray]) -> Any:
        return obs[self.obs_key] if self.obs_key is not None else obs

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict[str, Any]]:
        """Start the episode(s); ``seed`` makes the starts reproducible."""
        _check_options(options)
        super().reset(seed=seed)
        self._state = self._reset(_seed_key(seed, self.np_random))
        return self._view(jax.device_get(self._state.obs)), {}

    def _advance(self, action: Any) -> core.EnvState:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, np.float32)
        if action.shape != self.action_space.shape:
            raise ValueError(f"{self._what[0]} shape {action.shape}; {self._what[1]} takes {self.action_space.shape}")
        self._state = self._step(self._state, jnp.asarray(action))
        return self._state


class VectorEnv(_JittedView, gymnasium.vector.VectorEnv):
    """``num_envs`` copies of an mjxrl env as a Gymnasium vector env (module docstring).

    Args:
      env: a single mjxrl env (``mjxrl.make(...)``).
      num_envs: batch size.
      obs_key: return only this observation array (a ``Box`` space) instead of the ``Dict``.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}
    _what = ("actions have", "this vector env")

    def __init__(self, env: core.Env, num_envs: int, obs_key: str | None = None):
        self.env = env
        self.num_envs = num_envs
        self._vec = wrappers.VecEnv(env, num_envs)
        self._jit(self._vec.reset, self._vec.step, obs_key)
        self.single_observation_space = observation_space(env, obs_key)
        self.single_action_space = action_space(env)
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, num_envs)

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every env with ``actions`` ``[num_envs, action_size]`` (clipped to [-1, 1])."""
        s = self._advance(actions)
        host = jax.device_get((s.obs, s.reward, s.terminated, s.truncated, s.final_obs, s.metrics,
                               s.stats.done_return, s.stats.done_length, s.stats.done_metrics))  # one transfer
        obs, reward, terminated, truncated, final_obs, metrics, done_return, done_length, done_metrics = host
        terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
        return self._view(obs), np.asarray(reward), terminated, truncated, self._info(
            terminated | truncated, final_obs, metrics, done_return, done_length, done_metrics)

    def _info(self, done, final_obs, metrics, done_return, done_length, done_metrics) -> dict[str, Any]:
        every = np.ones(self.num_envs, bool)
        info: dict[str, Any] = {}
        for name, value in metrics.items():
            info[name], info[f"_{name}"] = np.asarray(value), every
        if done.any():
            final = np.full(self.num_envs, None, dtype=object)
            view = self._view(final_obs)
            for i in np.flatnonzero(done):
                final[i] = jax.tree.map(lambda x: x[i], view)
            info["final_obs"], info["_final_obs"] = final, done
            info["final_info"] = {k: np.where(done, v, 0) for k, v in done_metrics.items()}
            info["final_info"].update({f"_{k}": done for k in done_metrics})
            info["_final_info"] = done
            info["episode"] = {"r": np.where(done, done_return, 0.0), "l": np.where(done, done_length, 0),
                               "_r": done, "_l": done}
            info["_episode"] = done
        return info


class Env(_JittedView, gymnasium.Env):
    """One mjxrl env as a ``gymnasium.Env`` (jitted ``reset``/``step``, host arrays out).

    No autoreset: after ``terminated`` or ``truncated`` call ``reset``. Observations as in
    :class:`VectorEnv` (a ``Dict``, or the ``Box`` of ``obs_key``).
    """

    metadata = {"render_modes": []}
    _what = ("action has", "this env")

    def __init__(self, env: core.Env, obs_key: str | None = None):
        self.env = env
        self.observation_space = observation_space(env, obs_key)
        self.action_space = action_space(env)
        self._jit(env.reset, env.step, obs_key)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """One control step with ``action`` ``[action_size]`` (clipped to [-1, 1])."""
        s = self._advance(action)
        obs, reward, terminated, truncated, metrics = jax.device_get(
            (s.obs, s.reward, s.terminated, s.truncated, s.metrics))
        info = {k: np.asarray(v) for k, v in metrics.items()}
        return self._view(obs), float(reward), bool(terminated), bool(truncated), info


def make_vec(env_id: str, num_envs: int, obs_key: str | None = None, **overrides: Any) -> VectorEnv:
    """``num_envs`` copies of the registered env ``env_id`` (``overrides``: its config fields) as a
    Gymnasium vector env with same-step autoreset (module docstring)."""
    return VectorEnv(core.make(env_id, **overrides), num_envs, obs_key)


def make(env_id: str, obs_key: str | None = None, **overrides: Any) -> Env:
    """The registered env ``env_id`` (``overrides``: its config fields) as a single ``gymnasium.Env``."""
    return Env(core.make(env_id, **overrides), obs_key)
