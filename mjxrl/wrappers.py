"""Wrappers: action repeat, camera pixels and sim-to-real corruption on one env; vmap + auto-reset + episode
statistics on a batch.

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

import dataclasses
import functools
import json
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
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

    @property
    def dt(self) -> float:  # the wrapped env's agent step (ActionRepeat lengthens it), not the physics'
        return self.env.dt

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
        return self._begin(self.env.reset(key), key)

    def reset_to(self, start: Any, key: jax.Array) -> core.EnvState:
        """The wrapped env's ``reset_to``, with this wrapper's episode start (frames, appearance)."""
        return self._begin(self.env.reset_to(start, key), key)

    def _begin(self, state: core.EnvState, key: jax.Array) -> core.EnvState:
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


@struct.dataclass
class EmbedTask:
    """An episode's task fields plus the observation :class:`Embed` took out of ``obs``."""

    inner: Any
    hidden: jax.Array

    def __getattr__(self, name):  # ``state.task.goal`` keeps working under the wrapper
        if name in ("inner", "hidden"):
            raise AttributeError(name)
        return getattr(self.inner, name)


class Embed(Wrapper):
    """``obs[out_key] = embed(obs[in_key])`` at every reset and step: a frozen encoder's view
    of an observation (e.g. the latent of a pixel stack, :mod:`mjxrl.algos.latent`), so an
    off-policy learner stores and learns from the small embedding. With ``drop_input`` the
    observation loses ``in_key`` (a replay buffer then never holds the frames); the env state
    keeps it in ``state.task.hidden`` for the wrapped env's next step (a frame stack needs it).

    ``embed`` is a pure function of one observation array (parameters closed over); the
    env's dynamics and other observations are unchanged.
    """

    def __init__(self, env: core.Env, embed: Callable[[jax.Array], jax.Array], in_key: str = "pixels",
                 out_key: str = "latent", drop_input: bool = True):
        super().__init__(env)
        self.embed, self.in_key, self.out_key, self.drop_input = embed, in_key, out_key, drop_input

    def _view(self, state: core.EnvState) -> core.EnvState:
        obs = dict(state.obs)
        if self.in_key not in obs:
            raise ValueError(f"Embed: the env has no observation {self.in_key!r}; it has: {', '.join(sorted(obs))}")
        obs[self.out_key] = self.embed(obs[self.in_key])
        if not self.drop_input:
            return state.replace(obs=obs)
        hidden = obs.pop(self.in_key)
        return state.replace(obs=obs, task=EmbedTask(state.task, hidden))

    def reset(self, key: jax.Array) -> core.EnvState:
        return self._view(self.env.reset(key))

    def reset_to(self, start: Any, key: jax.Array) -> core.EnvState:
        """The wrapped env's ``reset_to``, embedded."""
        return self._view(self.env.reset_to(start, key))

    def step(self, state: core.EnvState, action: jax.Array) -> core.EnvState:
        obs = {k: v for k, v in state.obs.items() if k != self.out_key}
        task = state.task
        if self.drop_input:
            obs[self.in_key], task = task.hidden, task.inner
        return self._view(self.env.step(state.replace(obs=obs, task=task), action))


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


@dataclasses.dataclass(frozen=True)
class SimToRealConfig:
    """Sensor rates, observation noise and action dropping (Zhu et al. 2018, appendix B); all off by default.

    Attributes:
      rates: observation key -> sensor rate in Hz. The key is refreshed every
        ``round(1 / (rate * dt))`` agent steps (``dt``: the wrapped env's agent step) and
        holds its last value in between; a key that is not listed is fresh every step.
        The paper: ``{"pixels": 5.0, "state": 10.0}`` at a 20 Hz controller.
      noise_std: observation key -> std of Gaussian noise added to that (float) key on
        every refresh (the paper: 0.01 on proprioception). Unlisted keys stay clean.
      pixel_noise: n > 0 adds independent integers uniform in ``[-n, n]`` to every value of
        the ``pixel_keys`` (uint8 images), clipped to ``[0, 255]`` (the paper: 5).
      pixel_keys: the uint8 keys ``pixel_noise`` applies to.
      action_drop: probability that an agent action is dropped and the last executed
        action is executed again (the paper: 0.5 while fine-tuning).

    ``rates`` and ``noise_std`` also take a string (``"pixels:5,state:10"`` or JSON), so
    ``--set train.sim_to_real.rates=pixels:5,state:10`` works from the command line.
    """

    rates: dict[str, float] = dataclasses.field(default_factory=dict)
    noise_std: dict[str, float] = dataclasses.field(default_factory=dict)
    pixel_noise: int = 0
    pixel_keys: tuple[str, ...] = ("pixels",)
    action_drop: float = 0.0

    def __post_init__(self):
        for name in ("rates", "noise_std"):
            object.__setattr__(self, name, _key_floats(getattr(self, name), f"sim_to_real.{name}"))
        keys = self.pixel_keys
        object.__setattr__(self, "pixel_keys", (keys,) if isinstance(keys, str) else tuple(keys))

    def __hash__(self):  # the dict fields are unhashable; configs hash by value
        return hash((tuple(sorted(self.rates.items())), tuple(sorted(self.noise_std.items())), self.pixel_noise,
                     self.pixel_keys, self.action_drop))

    @property
    def enabled(self) -> bool:
        """Whether any corruption is on (an all-off config leaves the env untouched)."""
        return bool(self.rates or any(self.noise_std.values()) or self.pixel_noise or self.action_drop)

    def validate(self) -> None:
        """Raise ``ValueError`` on a value that cannot work (:class:`SimToReal` checks the key names)."""
        for key, rate in self.rates.items():
            if not rate > 0:
                raise ValueError(f"sim_to_real.rates[{key!r}] must be > 0 Hz, got {rate} "
                                 "(leave the key out to read it every step)")
        for key, std in self.noise_std.items():
            if not std >= 0:
                raise ValueError(f"sim_to_real.noise_std[{key!r}] must be >= 0, got {std}")
        if not 0 <= self.pixel_noise <= 255:
            raise ValueError(f"sim_to_real.pixel_noise must be in [0, 255], got {self.pixel_noise}")
        if not 0.0 <= self.action_drop < 1.0:
            raise ValueError(f"sim_to_real.action_drop must be in [0, 1), got {self.action_drop}")


def _key_floats(value: Any, name: str) -> dict[str, float]:
    """A ``{key: float}`` dict from a dict, JSON, or ``"a:1,b:2"``."""
    if isinstance(value, str):
        text = value.strip()
        try:
            value = json.loads(text) if text.startswith("{") else dict(
                (k.strip(), v) for k, _, v in (p.partition(":") for p in text.split(",") if p.strip()))
        except json.JSONDecodeError:
            value = None
    if not isinstance(value, dict):
        raise ValueError(f"bad value for {name}: expected key:value pairs like pixels:5,state:10, got {value!r}")
    try:
        return {str(k): float(v) for k, v in value.items()}
    except (TypeError, ValueError):
        raise ValueError(f"bad value for {name}: every value must be a number, got {value!r}") from None


@struct.dataclass
class SimToRealTask:
    """An episode's task fields plus what :class:`SimToReal` carries between steps.

    Attributes:
      inner: the wrapped env's task fields.
      clean_obs: the wrapped env's own (uncorrupted) values of the corrupted keys, handed
        back to it on the next step (e.g. :class:`Pixels` builds its frame stack from them).
      last_action: the action executed on the previous step (float[action_size]).
      steps: agent steps taken in this episode (int32), the phase of every sensor rate.
    """

    inner: Any
    clean_obs: dict[str, jax.Array]
    last_action: jax.Array
    steps: jax.Array

    def __getattr__(self, name):  # ``state.task.goal`` keeps working under the wrapper
        if name in ("inner", "clean_obs", "last_action", "steps"):
            raise AttributeError(name)
        return getattr(self.inner, name)


_SIM_TO_REAL_SALT = 0x73326F72  # + step: folds the noise stream out of the env's key, leaving the env's own draws alone


class SimToReal(Wrapper):
    """Sample-and-hold sensor rates, Gaussian and pixel noise, action dropping: one wrapper for every env.

    One wrapper rather than three, because the pieces share their state (the step counter
    is the phase of the rates and indexes the noise stream; the held value of a key is its
    last noisy reading) and their order matters: a reading is corrupted once, when its
    sensor samples it, and then held, as a real sensor does.

    Per agent step, with ``cfg`` a :class:`SimToRealConfig`:
      * action: with probability ``cfg.action_drop`` the last executed action is executed
        instead of the new one; the first action of an episode is always executed (there is
        no earlier one, and no action is neutral for every actuator).
      * observations: a key in ``cfg.rates`` is read when ``steps % period == 0`` (``steps``
        counts agent steps since the episode started, so the reset's observation and every
        ``period``-th one after it are fresh) and otherwise keeps the value the policy saw
        last. A reading gets ``N(0, noise_std[key]^2)`` (float keys) or integers uniform in
        ``[-pixel_noise, pixel_noise]`` clipped to ``[0, 255]`` (``pixel_keys``, dtype kept).

    Only the observation is corrupted: physics, ``reward``, ``metrics``, ``terminated`` and
    every key not configured (e.g. ``state`` read by a value function, ``privileged``) are
    the wrapped env's own. :class:`VecEnv`'s ``final_obs`` is the corrupted observation of the
    last step, the same kind of input the value function sees on every other step.

    State: the held values are the incoming ``state.obs`` itself (no copy); the wrapped
    env's clean values of the corrupted keys, the last executed action and the step counter
    live in ``state.task`` (:class:`SimToRealTask`, the way :class:`Pixels` keeps its
    appearance), so they are arrays that ``jit``, ``vmap``, checkpoints and VecEnv's
    auto-reset (a reset goes through :meth:`reset`, which restarts them) handle like any
    other state. Randomness: per step, a key folded from ``state.key`` and the step counter;
    ``state.key`` itself is never advanced, so the env's trajectory and resets are those of
    the unwrapped env, and the same seed gives the same noise.

    Place it outermost (directly inside :class:`VecEnv`, outside :class:`ActionRepeat` and
    :class:`Pixels`): rates count and actions drop per agent step, and the held values must
    be the observations it returned. With ``Pixels(frame_stack > 1)`` a rate holds and the
    noise redraws the whole stack. An all-off config returns the wrapped env's states
    unchanged (bit for bit, same structure).

    Args:
      env: the env to corrupt.
      config: what to corrupt; key names are checked against ``env``'s observations.
    """

    def __init__(self, env: core.Env, config: SimToRealConfig = SimToRealConfig()):
        super().__init__(env)
        config.validate()
        self.sim_config = config
        spec = jax.eval_shape(env.reset, jax.random.key(0)).obs
        valid = ", ".join(sorted(spec))
        for what, keys in (("rates", config.rates), ("noise_std", config.noise_std),
                           ("pixel_keys", config.pixel_keys if config.pixel_noise else ())):
            for key in keys:
                if key not in spec:
                    raise ValueError(f"sim_to_real.{what}: the env has no observation {key!r}; valid: {valid}")
        for key, std in config.noise_std.items():
            if std and not jnp.issubdtype(spec[key].dtype, jnp.floating):
                raise ValueError(f"sim_to_real.noise_std[{key!r}]: {key!r} is {spec[key].dtype}, not float "
                                 "(integer images take pixel_noise)")
        if config.pixel_noise:
            for key in config.pixel_keys:
                if spec[key].dtype != jnp.uint8:
                    raise ValueError(f"sim_to_real.pixel_keys: {key!r} is {spec[key].dtype}, not uint8")
        control_hz = 1.0 / self.dt
        self.periods: dict[str, int] = {}
        for key, rate in config.rates.items():
            if rate > control_hz * (1 + 1e-6):
                raise ValueError(f"sim_to_real.rates[{key!r}] = {rate} Hz is faster than the control rate "
                                 f"{control_hz:g} Hz; use at most {control_hz:g}")
            self.periods[key] = max(1, round(control_hz / rate))
        self.noise_std = {k: v for k, v in config.noise_std.items() if v}
        self.pixel_keys = config.pixel_keys if config.pixel_noise else ()
        self.keys = tuple(sorted(set(self.periods) | set(self.noise_std) | set(self.pixel_keys)))
        self._sizes = {k: math.prod(spec[k].shape) for k in self.keys if k in self.noise_std or k in self.pixel_keys}
        # uniforms per step (the drop draw, then one per noisy value), rounded up to a multiple
        # of 32 when there is noise: XLA:CPU compiles threefry draws of a few values slowly
        used = 1 + sum(self._sizes.values())
        self._num_uniforms = used if used == 1 else -(-used // 32) * 32

    def _uniforms(self, state_key: jax.Array, steps: jax.Array) -> jax.Array:
        """Step ``steps``'s uniform [0, 1) numbers: the drop draw, then one per noisy value.

        One draw from one fold of the env's key per step: each threefry call is compiled
        code of its own, and XLA:CPU compiles them slowly.
        """
        key = jax.random.fold_in(state_key, _SIM_TO_REAL_SALT + steps)
        return jax.random.uniform(key, (self._num_uniforms,))

    def _read(self, obs: core.Obs, u: jax.Array) -> core.Obs:
        """Noisy readings of the corrupted keys of ``obs`` from ``u`` (uniforms, ``u[0]`` unused)."""
        out, at = {}, 1
        for name in self.keys:
            x = obs[name]
            if name in self._sizes:
                ux = u[at:at + self._sizes[name]].reshape((-1,) + x.shape)
                at += self._sizes[name]
            if name in self.noise_std:
                # as jax.random.normal: the inverse error function of a uniform on (-1, 1)
                v = jnp.maximum(2.0 * ux[0] - 1.0, np.nextafter(np.float32(-1.0), np.float32(0.0)))
                x = x + (self.noise_std[name] * np.sqrt(2.0) * jax.lax.erf_inv(v)).astype(x.dtype)
            elif name in self.pixel_keys:
                n = self.sim_config.pixel_noise
                noise = jnp.minimum(jnp.floor(ux[0] * (2 * n + 1)), 2 * n).astype(jnp.int32) - n  # each of [-n, n]
                x = jnp.clip(x.astype(jnp.int32) + noise, 0, 255).astype(x.dtype)
            out[name] = x
        return out

    def reset(self, key: jax.Array) -> core.EnvState:
        return self._begin(self.env.reset(key))

    def reset_to(self, start: Any, key: jax.Array) -> core.EnvState:
        """The wrapped env's ``reset_to``, with this wrapper's episode start (held readings)."""
        return self._begin(self.env.reset_to(start, key))

    def _begin(self, state: core.EnvState) -> core.EnvState:
        if not self.sim_config.enabled:
            return state
        steps = jnp.zeros((), jnp.int32)
        read = self._read(state.obs, self._uniforms(state.key, steps))
        task = SimToRealTask(state.task, {k: state.obs[k] for k in self.keys},
                             jnp.zeros((self.action_size,), jnp.float32), steps)
        return state.replace(obs=dict(state.obs, **read), task=task)

    def step(self, state: core.EnvState, action: jax.Array) -> core.EnvState:
        if not self.sim_config.enabled:
            return self.env.step(state, action)
        task = state.task
        steps = task.steps + 1
        u = self._uniforms(state.key, steps)
        action = jnp.asarray(action, jnp.float32)
        if self.sim_config.action_drop:
            drop = (u[0] < self.sim_config.action_drop) & (task.steps > 0)
            action = jnp.where(drop, task.last_action, action)
        inner = state.replace(obs=dict(state.obs, **task.clean_obs), task=task.inner)
        new = self.env.step(inner, action)
        read = self._read(new.obs, u)
        obs = dict(new.obs)
        for name in self.keys:
            if name in self.periods:
                fresh = steps % self.periods[name] == 0
                obs[name] = jnp.where(fresh, read[name], state.obs[name])
            else:
                obs[name] = read[name]
        clean = {k: new.obs[k] for k in self.keys}
        return new.replace(obs=obs, task=SimToRealTask(new.task, clean, action, steps))


class DemoCurriculum(Wrapper):
    """Demonstrations as a reset curriculum (Zhu et al. 2018, sec. 3.2.2).

    Each reset, with probability ``eps`` the episode starts from the env's own reset;
    otherwise a cluster (stage) of the :class:`mjxrl.demos.CurriculumPool` is chosen
    uniformly and the episode starts from a state drawn uniformly from that cluster,
    through the env's exact ``reset_to`` (its demo episode's start with the recorded
    ``qpos``/``qvel``). ``eps = 1`` is the env's own reset distribution. Steps are the
    env's; an episode from a demo state runs the env's full episode length.

    Args:
      env: an env with ``reset_to`` whose starts have ``qpos`` and ``qvel`` fields.
      starts: the demo episodes' starts, batched (``Demos.starts(env)``).
      pool: the states to start from (``demos.curriculum_pool``).
      eps: probability of the env's own reset.
    """

    def __init__(self, env: core.Env, starts: Any, pool: Any, eps: float):
        super().__init__(env)
        if not 0.0 <= eps <= 1.0:
            raise ValueError(f"the curriculum's eps (probability of the env's own reset) must be in [0, 1], got {eps}")
        if not hasattr(env, "reset_to"):
            raise ValueError(f"{type(env).__name__} has no reset_to: "
                             "it cannot start episodes from demonstration states")
        for field in ("qpos", "qvel"):
            if not hasattr(starts, field):
                raise ValueError(f"the env's episode starts ({type(starts).__name__}) have no {field!r} field to set")
        self.eps = float(eps)
        self._starts = starts
        self._episode = jnp.asarray(pool.episode, jnp.int32)
        self._qpos = jnp.asarray(pool.qpos, jnp.float32)
        self._qvel = jnp.asarray(pool.qvel, jnp.float32)
        # uniform over clusters, then uniform within the chosen one
        _, inverse, counts = np.unique(np.asarray(pool.cluster), return_inverse=True, return_counts=True)
        self._log_weight = jnp.asarray(-np.log(len(counts) * counts[inverse]), jnp.float32)
        self.cluster = jnp.asarray(pool.cluster, jnp.int32)

    def demo_state(self, key: jax.Array) -> tuple[Any, jax.Array]:
        """A start drawn as the curriculum draws it, and its index in the pool."""
        j = jax.random.categorical(key, self._log_weight)
        start = jax.tree.map(lambda x: x[self._episode[j]], self._starts)
        return start.replace(qpos=self._qpos[j], qvel=self._qvel[j]), j

    def reset(self, key: jax.Array) -> core.EnvState:
        k_choice, k_pick, k_env = jax.random.split(key, 3)
        if self.eps == 1.0:
            return self.env.reset(k_env)
        demo = self.env.reset_to(self.demo_state(k_pick)[0], k_env)
        if self.eps == 0.0:
            return demo
        fresh = self.env.reset(k_env)
        own = jax.random.uniform(k_choice) < self.eps
        return jax.tree.map(lambda a, b: jnp.where(own, a, b), fresh, demo)
