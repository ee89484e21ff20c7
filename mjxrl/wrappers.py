"""Wrappers: action repeat and camera pixels on one env; vmap + auto-reset + episode statistics on a batch.

Auto-reset keeps the pre-reset observation in ``final_obs`` so that truncated steps
bootstrap from the true next state. Resets are real resets (fresh keys), computed only
when some env in the batch finished (a ``lax.cond`` outside the vmap), so a batch whose
episodes all end together (fixed-length tasks) pays for a reset once per episode. With a
reset pool (``VecEnv(reset_pool=k)``) a restart is a per-env select from pooled starts,
with no branch at all.
An env whose physics produced NaN/inf is reset, reported as terminated with zero
reward, and counted in ``stats.nan_reset`` instead of poisoning the batch.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from mjxrl import core, physics, render


class Wrapper(core.Env):
    """Delegates everything to the wrapped env."""

    def __init__(self, env: core.Env):
        self.env = env
        self.config = env.config
        self.physics = env.physics

    def __getattr__(self, name):
        return getattr(self.env, name)

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def episode_length(self) -> int:
        return self.env.episode_length

    def reset(self, key: jax.Array) -> core.EnvState:
        return self.env.reset(key)

    def step(self, state: core.EnvState, action: jax.Array) -> core.EnvState:
        return self.env.step(state, action)

    def _reset(self, key):  # pragma: no cover - the public methods are overridden
        return self.env.reset(key)

    def _step(self, state, action):  # pragma: no cover
        return self.env.step(state, action)


class ActionRepeat(Wrapper):
    """Repeat each action ``repeat`` times, summing rewards; stops at episode end."""

    def __init__(self, env: core.Env, repeat: int):
        super().__init__(env)
        if repeat < 1:
            raise ValueError(f"action repeat must be >= 1, got {repeat}")
        self.repeat = repeat

    @property
    def episode_length(self) -> int:
        return -(-self.env.episode_length // self.repeat)

    @property
    def dt(self) -> float:
        return self.env.dt * self.repeat

    def step(self, state: core.EnvState, action: jax.Array) -> core.EnvState:
        def body(carry, _):
            s, total = carry
            nxt = self.env.step(s, action)
            # after the episode ends, further inner steps are discarded
            nxt = jax.tree.map(lambda a, b: jnp.where(s.done, a, b), s, nxt)
            return (nxt, total + jnp.where(s.done, 0.0, nxt.reward)), None

        start = state.replace(terminated=jnp.zeros_like(state.terminated), truncated=jnp.zeros_like(state.truncated))
        (out, total), _ = jax.lax.scan(body, (start, jnp.zeros(())), None, length=self.repeat)
        return out.replace(reward=total)


@struct.dataclass
class PixelTask:
    """An episode's task fields plus the appearance its frames are rendered with."""

    inner: Any
    appearance: render.Appearance

    def __getattr__(self, name):  # ``state.task.goal`` keeps working under the wrapper
        if name in ("inner", "appearance"):
            raise AttributeError(name)
        return getattr(self.inner, name)


class Pixels(Wrapper):
    """Camera images as ``obs["pixels"]``: uint8[H, W, 3 * frame_stack], oldest frame first.

    Frames come from :mod:`mjxrl.render` (pure JAX, every physics backend) after every
    control step; the env's own observations stay in the dict (a policy that should see
    only pixels and proprioception picks its keys). With ``randomise`` (or a custom
    ``randomiser(scene, key) -> Appearance``) each episode draws its colours, lights and
    camera pose at reset, kept in ``state.task.appearance``; the env's own randomness is
    unchanged (the appearance key is folded from the reset key).

    Args:
      env: the env to observe (wrap outside :class:`ActionRepeat`: one frame per agent step).
      camera: camera name or index in the env's model.
      height, width: image size.
      frame_stack: frames per observation (>= 1); a reset fills the stack with its first frame.
      randomise: per-episode appearance ranges (:class:`mjxrl.render.RandomiseConfig`).
      randomiser: replaces the default draw from ``randomise``.
      **scene_options: forwarded to :func:`mjxrl.render.make_scene` (``hidden_geoms``, ``shadows``, ...).
    """

    def __init__(self, env: core.Env, camera: str | int, height: int = 64, width: int = 64, frame_stack: int = 1,
                 randomise: render.RandomiseConfig | None = None,
                 randomiser: Callable[[render.Scene, jax.Array], render.Appearance] | None = None, **scene_options):
        super().__init__(env)
        if frame_stack < 1:
            raise ValueError(f"frame_stack must be >= 1, got {frame_stack}")
        self.scene = render.make_scene(env.physics.mj_model, camera, height, width, **scene_options)
        self.frame_stack = frame_stack
        if randomiser is None and randomise is not None:
            randomiser = functools.partial(_default_randomiser, config=randomise)
        self.randomiser = randomiser

    def _frame(self, state: core.EnvState, appearance) -> jax.Array:
        return render.render_data(self.scene, state.data, appearance).rgb

    def reset(self, key: jax.Array) -> core.EnvState:
        state = self.env.reset(key)
        appearance = None
        if self.randomiser is not None:
            appearance = self.randomiser(self.scene, jax.random.fold_in(key, 0x70697865))
            state = state.replace(task=PixelTask(state.task, appearance))
        frame = self._frame(state, appearance)
        return state.replace(obs=dict(state.obs, pixels=jnp.tile(frame, (1, 1, self.frame_stack))))

    def step(self, state: core.EnvState, action: jax.Array) -> core.EnvState:
        inner_obs = {k: v for k, v in state.obs.items() if k != "pixels"}
        appearance = state.task.appearance if self.randomiser is not None else None
        inner = state.replace(obs=inner_obs, task=state.task.inner if self.randomiser is not None else state.task)
        new = self.env.step(inner, action)
        if self.randomiser is not None:
            new = new.replace(task=PixelTask(new.task, appearance))
        stack = jnp.concatenate([state.obs["pixels"][..., 3:], self._frame(new, appearance)], axis=-1)
        return new.replace(obs=dict(new.obs, pixels=stack))


def _default_randomiser(scene: render.Scene, key: jax.Array, config: render.RandomiseConfig) -> render.Appearance:
    return render.randomise(scene, key, config)


def _where(mask: jax.Array, a, b):
    """Per-env select over pytrees with a leading batch axis."""

    def sel(x, y):
        if x.shape[: mask.ndim] != mask.shape:  # not per env (MJX-Warp keeps some shared, empty leaves)
            return x
        m = mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))
        return jnp.where(m, x, y)

    return jax.tree.map(sel, a, b)


def _finite(state: core.EnvState) -> jax.Array:
    ok = physics.is_finite(state.data)
    for v in jax.tree.leaves(state.obs):
        if jnp.issubdtype(v.dtype, jnp.floating):
            ok &= jnp.all(jnp.isfinite(v))
    return ok & jnp.isfinite(state.reward)


class VecEnv:
    """A batch of ``num_envs`` copies of ``env`` with auto-reset and episode stats.

    ``reset(key)`` and ``step(state, action)`` take and return batched ``EnvState``s
    (leading axis ``num_envs``) whose ``final_obs`` and ``stats`` are set.

    ``reset_pool=k`` (> 0): :meth:`reset` draws k start states per env (real resets,
    fresh keys) and a finished episode restarts from one of its env's k, picked with the
    env's key, which is then refreshed; no reset is computed after the start. For tasks
    whose reset is expensive and whose start carries no task randomness that must be new
    each episode (CheetahRun settles 200 physics steps per reset: a 1000-step episode costs
    1200 steps with real resets). Brax's training wrapper is the k = 1 case.
    """

    def __init__(self, env: core.Env, num_envs: int, reset_pool: int = 0):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if reset_pool < 0:
            raise ValueError(f"reset_pool must be >= 0 (0: a real reset per episode), got {reset_pool}")
        self.env = env
        self.num_envs = num_envs
        self.reset_pool = reset_pool

    @property
    def action_size(self) -> int:
        return self.env.action_size

    def _fresh_stats(self, state: core.EnvState) -> core.EpisodeStats:
        zeros = jnp.zeros((self.num_envs,))
        izeros = jnp.zeros((self.num_envs,), jnp.int32)
        return core.EpisodeStats(
            episode_return=zeros,
            episode_length=izeros,
            done_return=zeros,
            done_length=izeros,
            done_metrics=jax.tree.map(jnp.zeros_like, state.metrics),
            nan_reset=jnp.zeros((self.num_envs,), bool),
        )

    def reset(self, key: jax.Array) -> core.EnvState:
        """Reset every env with its own key."""
        keys = jax.random.split(key, self.num_envs)
        if not self.reset_pool:
            state = jax.vmap(self.env.reset)(keys)
            return state.replace(final_obs=state.obs, stats=self._fresh_stats(state))
        pool_keys = jax.vmap(lambda k: jax.random.split(k, self.reset_pool))(keys)
        starts = jax.vmap(jax.vmap(self.env.reset))(pool_keys)  # [num_envs, k, ...]
        state = jax.tree.map(lambda x: x[:, 0], starts)
        return state.replace(final_obs=state.obs, stats=self._fresh_stats(state), starts=starts)

    def step(self, state: core.EnvState, action: jax.Array, axis_names: tuple[str, ...] = ()) -> core.EnvState:
        """Step every env; envs that finished (or went NaN) start a new episode.

        ``axis_names``: vmap axes this batch is mapped over (e.g. seeds); the reset
        branch is taken when any env of any of them finished, which keeps it a real
        branch (a batched predicate would make vmap compute the reset every step).
        """
        inner = state.replace(final_obs=None, stats=None, starts=None)
        stepped = jax.vmap(self.env.step)(inner, action)
        bad = ~jax.vmap(_finite)(stepped)
        # NaN envs: zero reward, terminated, zeroed obs (never read: the env is reset)
        stepped = stepped.replace(
            reward=jnp.where(bad, 0.0, stepped.reward),
            terminated=stepped.terminated | bad,
            truncated=stepped.truncated & ~bad,
            obs=jax.tree.map(lambda o: jnp.where(bad.reshape(bad.shape + (1,) * (o.ndim - 1)), 0, o), stepped.obs),
        )
        done = stepped.done
        stats = self._update_stats(state.stats, stepped, done, bad)
        final_obs = stepped.obs

        if self.reset_pool:
            # a restart is a gather from the pool: cheap enough to select every step, which
            # keeps the step free of a data-dependent branch (on a GPU a cond's predicate is
            # read back by the host, draining the launch queue once per env step)
            after = _where(done, self._from_pool(state.starts, stepped.key), stepped)
        else:
            any_done = jnp.any(done).astype(jnp.int32)
            for name in axis_names:
                any_done = jax.lax.pmax(any_done, name)

            def do_reset(s):
                keys = jax.vmap(lambda k: jax.random.split(k)[1])(s.key)
                return _where(done, jax.vmap(self.env.reset)(keys), s)

            after = jax.lax.cond(any_done > 0, do_reset, lambda s: s, stepped)
        # the transition's reward/flags belong to the step just taken, not to the reset
        after = after.replace(reward=stepped.reward, terminated=stepped.terminated, truncated=stepped.truncated)
        return after.replace(final_obs=final_obs, stats=stats, starts=state.starts)

    def _from_pool(self, starts: core.EnvState, keys: jax.Array) -> core.EnvState:
        """One of each env's pooled start states, picked with (and then keyed by) a split of its ``keys``."""
        pick, fresh = jax.vmap(jax.random.split, out_axes=1)(keys)
        idx = jax.vmap(lambda k: jax.random.randint(k, (), 0, self.reset_pool))(pick)
        chosen = jax.tree.map(lambda x: x[jnp.arange(self.num_envs), idx], starts.replace(starts=None))
        return chosen.replace(key=fresh)

    def _update_stats(self, stats, stepped, done, bad) -> core.EpisodeStats:
        ret = stats.episode_return + stepped.reward
        length = stats.episode_length + 1
        return core.EpisodeStats(
            episode_return=jnp.where(done, 0.0, ret),
            episode_length=jnp.where(done, 0, length),
            done_return=jnp.where(done, ret, 0.0),
            done_length=jnp.where(done, length, 0),
            done_metrics=jax.tree.map(lambda m: jnp.where(done, m, 0.0), stepped.metrics),
            nan_reset=bad,
        )
