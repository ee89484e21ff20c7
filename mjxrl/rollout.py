"""The one unroll: a policy stepping an env in a ``lax.scan``, and everything built on it.

:func:`scan_steps` is the single loop; the rest are its uses: :func:`unroll` and
:func:`collect` (the training rollout over a :class:`~mjxrl.wrappers.VecEnv`, with a
learner acting), :func:`evaluate_returns` (deterministic evaluation episodes),
:func:`expert_episodes` (scripted-expert demonstrations) and :func:`follow_expert` (a
controller tracking recorded expert states, the inverse-dynamics evaluation protocol of
Hong et al. 2019, sec. 5.1.2).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from mjxrl import core, learner as learner_lib, wrappers


@struct.dataclass
class Transition:
    """Rollout data; leading axes ``[S, T]`` once collected (``carry0`` is ``[S, ...]``).

    ``action`` is what the env received, ``extras`` what the learner's ``act`` returned
    with it (e.g. PPO's pre-squash action and log-probability); ``final_obs`` is the
    observation the step reached (before an auto-reset), ``reset`` marks steps that
    start an episode, ``carry0`` is the policy's recurrent state at each sequence start.
    """

    obs: core.Obs
    action: jax.Array
    extras: Any
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_obs: core.Obs
    reset: jax.Array
    carry0: Any = None


@struct.dataclass
class EpisodeSummary:
    """Per step and env: whether an episode ended there, and that episode's return,
    length, final task metrics, and whether the env was reset for non-finite values."""

    done: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    nan_reset: jax.Array
    metrics: dict[str, jax.Array]

    @classmethod
    def of(cls, state: core.EnvState) -> "EpisodeSummary":
        """The summary a :class:`~mjxrl.wrappers.VecEnv` step leaves in ``state.stats``."""
        s = state.stats
        return cls(state.done, s.done_return, s.done_length, s.nan_reset, s.done_metrics)

    def means(self) -> dict[str, jax.Array]:
        """Episodes that ended, their mean return, length and final metrics (NaN if none), NaN resets."""
        n = self.done.sum()
        safe = jnp.maximum(n, 1)
        mean = lambda v: jnp.where(n > 0, (v * self.done).sum() / safe, jnp.nan)  # noqa: E731
        out = {"episodes": n, "episode_return": mean(self.episode_return),
               "episode_length": mean(self.episode_length), "nan_resets": self.nan_reset.sum()}
        out.update({f"final_{k}": mean(v) for k, v in self.metrics.items()})
        return out


# policy(state, carry, x) -> (action, extras, carry); record(state, action, extras, next) -> what to keep
StepPolicy = Callable[[Any, Any, Any], tuple[jax.Array, Any, Any]]


def scan_steps(step: Callable[[Any, jax.Array], Any], policy: StepPolicy, record: Callable[..., Any], state: Any,
               carry: Any, xs: Any = None, length: int | None = None):
    """The loop every rollout is: ``policy`` picks an action from the state (with its
    carry and the step's input ``x``), ``step`` applies it, ``record`` says what to keep.
    Returns ``((last state, carry), records stacked over steps)``."""

    def body(c, x):
        s, pc = c
        action, extras, pc = policy(s, pc, x)
        nxt = step(s, action)
        return (nxt, pc), record(s, action, extras, nxt)

    return jax.lax.scan(body, (state, carry), xs, length=length)


def _learner_policy(learner: learner_lib.Learner, learner_state: Any, deterministic: bool = False) -> StepPolicy:
    """A step policy acting with ``learner`` (its carry reset where an episode starts); carry = (policy carry, key)."""

    def policy(s, c, _):
        pcarry, key = c
        key, k_act = jax.random.split(key)
        reset = s.terminated | s.truncated
        pcarry = learner_lib.reset_carry(learner, pcarry, reset)
        action, extras, pcarry = learner.act(learner_state, s.obs, pcarry, k_act, deterministic)
        return action, extras, (pcarry, key)

    return policy


def _record_transition(s, action, extras, nxt):
    step = Transition(obs=s.obs, action=action, extras=extras, reward=nxt.reward, terminated=nxt.terminated,
                      truncated=nxt.truncated, final_obs=nxt.final_obs, reset=s.terminated | s.truncated)
    return step, EpisodeSummary.of(nxt)


def unroll(vec: wrappers.VecEnv, learner: learner_lib.Learner, learner_state: Any, env_state: core.EnvState,
           carry: Any, key: jax.Array, length: int, axis_names: tuple[str, ...] = ()):
    """``length`` steps of every env of ``vec`` acting with ``learner``.

    Returns ``(transitions [T, N], env_state, carry, key, summary [T, N])``.
    """
    step = lambda s, a: vec.step(s, a, axis_names)  # noqa: E731
    (env_state, (carry, key)), (steps, summary) = scan_steps(
        step, _learner_policy(learner, learner_state), _record_transition, env_state, (carry, key), length=length)
    return steps, env_state, carry, key, summary


def collect(vec: wrappers.VecEnv, learner: learner_lib.Learner, learner_state: Any, env_state: core.EnvState,
            carry: Any, key: jax.Array, num_unrolls: int, unroll_length: int, axis_names: tuple[str, ...] = ()):
    """``num_unrolls`` unrolls of ``unroll_length`` steps as a batch of ``num_unrolls * num_envs``
    sequences: ``(Transition [S, T], env_state, carry, key, summary)`` (``carry0`` set)."""

    def one(c, _):
        env_state, carry, key = c
        steps, env_state, carry_next, key, summary = unroll(vec, learner, learner_state, env_state, carry, key,
                                                            unroll_length, axis_names)
        return (env_state, carry_next, key), (steps.replace(carry0=_start_carry(learner, carry, steps)), summary)

    (env_state, carry, key), (steps, summary) = jax.lax.scan(one, (env_state, carry, key), None, length=num_unrolls)
    # [U, T, N, ...] -> [U*N, T, ...]; carry0 [U, N, ...] -> [U*N, ...]
    to_seq = lambda x: jnp.swapaxes(x, 1, 2).reshape((-1, x.shape[1]) + x.shape[3:])  # noqa: E731
    carry0 = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), steps.carry0)
    batch = jax.tree.map(to_seq, steps.replace(carry0=None)).replace(carry0=carry0)
    return batch, env_state, carry, key, summary


def _start_carry(learner, carry, steps):
    # the carry each sequence starts from, as the policy saw it (after any reset at step 0)
    return learner_lib.reset_carry(learner, carry, steps.reset[0])


def evaluate_returns(env: core.Env, learner: learner_lib.Learner, learner_state: Any, key: jax.Array, num_envs: int,
                     deterministic: bool = True) -> jax.Array:
    """Return of one episode per env (``num_envs`` episodes from fresh resets), acting with ``learner``."""
    return evaluate_episodes(env, learner, learner_state, key, num_envs, deterministic, metrics=False)["return"]


def evaluate_episodes(env: core.Env, learner: learner_lib.Learner, learner_state: Any, key: jax.Array, num_envs: int,
                      deterministic: bool = True, metrics: bool = True) -> dict[str, jax.Array]:
    """One episode per env (``num_envs`` episodes from fresh resets), acting with ``learner``:
    ``{"return": (num_envs,)}`` and, with ``metrics``, each of the env's metrics at the
    episode's last step (e.g. ``success``, ``max_stage``)."""
    vec = wrappers.VecEnv(env, num_envs)
    key, k_env = jax.random.split(key)
    state = vec.reset(k_env)

    def record(s, action, extras, nxt):
        return nxt.reward, nxt.done, (nxt.stats.done_metrics if metrics else {})

    carry = (learner.initial_carry((num_envs,)), key)
    _, (reward, done, final) = scan_steps(vec.step, _learner_policy(learner, learner_state, deterministic), record,
                                          state, carry, length=env.episode_length)
    # each env's first episode only: steps up to and including its first end, summed in step order
    finished_before = jnp.cumsum(done, axis=0) - done > 0
    total, _ = jax.lax.scan(lambda acc, r: (acc + r, None), jnp.zeros(num_envs),
                            jnp.where(finished_before, 0.0, reward))
    out = {"return": total}
    first_end = jnp.argmax(done, axis=0)  # every episode ends within episode_length steps
    for name, values in final.items():
        out[name] = jnp.take_along_axis(values, first_end[None], axis=0)[0]
    return out


def expert_episodes(env: core.Env, policy: Callable[[core.Obs, jax.Array], jax.Array], key: jax.Array,
                    num_episodes: int):
    """``num_episodes`` full episodes of a scripted ``policy(obs, key)`` from fresh resets, in parallel.

    Returns ``(start_states, obs, actions, rewards, physics, metrics)`` with axes (episode,
    step, ...): ``obs`` and ``physics`` (the physical state ``qpos``, ``qvel``, from which
    ``env.reset_to`` can start an episode mid-demonstration) have ``episode_length + 1``
    entries (the reset first), ``metrics`` is each step's metrics dict (``success``, and
    e.g. ``stage`` on the Jaco tasks). After a step that terminates the episode, the
    remaining steps hold its final state (zero reward, the same metrics).
    """

    def step(s, a):  # a terminated episode is over: it holds its final state, rewarding nothing
        nxt = env.step(s, a)
        held = s.replace(reward=jnp.zeros_like(s.reward), t=nxt.t)
        return jax.tree.map(lambda x, y: jnp.where(s.terminated, x, y), held, nxt)

    def one(k):
        k_reset, k_pol = jax.random.split(k)
        start = env.reset(k_reset)
        physical = lambda s: {"qpos": s.data.qpos, "qvel": s.data.qvel}  # noqa: E731
        act = lambda s, c, kk: (policy(s.obs, kk), None, c)  # noqa: E731
        record = lambda s, a, e, nxt: (nxt.obs, a, nxt.reward, physical(nxt), nxt.metrics)  # noqa: E731
        _, (obs, acts, rews, phys, metrics) = scan_steps(step, act, record, start, None,
                                                         jax.random.split(k_pol, env.episode_length))
        prepend = lambda first, rest: jnp.concatenate([first[None], rest])  # noqa: E731
        obs = jax.tree.map(prepend, start.obs, obs)
        phys = jax.tree.map(prepend, physical(start), phys)
        return start, obs, acts, rews, phys, metrics

    return jax.vmap(one)(jax.random.split(key, num_episodes))


# controller(carry, x_t, x_target) -> (carry, action)
Controller = Callable[[Any, jax.Array, jax.Array], tuple[Any, jax.Array]]


def follow_expert(env: core.Env, controller: Controller, carry0: Any, starts: core.EpisodeStart,
                  expert_states: jax.Array, state_key: str = "observation",
                  batched_carry: bool = False) -> dict[str, jax.Array]:
    """Run ``controller`` along expert episodes (batched; jittable).

    For each episode: reset to its recorded start; at every step the controller gets the
    current state and the expert's *next* state and returns an action, which is
    executed; its carry runs along the executed trajectory.

    Args:
      env: the task (single-instance API; vmapped here).
      controller: ``(carry, x_t, x_target) -> (carry, action)`` for one episode.
      carry0: the controller's initial carry for one episode, or per episode (leading
        axis N) with ``batched_carry``.
      starts: the episodes' recorded starts (batched ``EpisodeStart``).
      expert_states: (N, T + 1, dx) the expert's observed states (``obs[state_key]``).

    Returns ``success`` (N,) at the last step and the executed ``states`` (N, T + 1, dx).
    """
    if expert_states.shape[1] < 2:
        raise ValueError("expert episodes need at least two states")

    def one(start, targets, c0):
        s0 = env.reset_to(start, jax.random.key(0))

        def act(s, c, target):
            c, action = controller(c, s.obs[state_key], target)
            return jnp.clip(action, -1.0, 1.0), None, c

        (last, _), states = scan_steps(env.step, act, lambda s, a, e, nxt: nxt.obs[state_key], s0, c0, targets[1:])
        return last.metrics["success"], jnp.concatenate([s0.obs[state_key][None], states])

    success, states = jax.vmap(one, in_axes=(0, 0, 0 if batched_carry else None))(starts, expert_states, carry0)
    return {"success": success, "states": states}
