"""Evaluation protocols.

:func:`follow_expert` is the inverse-dynamics protocol of Hong et al. (2019, sec.
5.1.2): for each held-out expert episode, reset to the episode's exact start; at every
step the controller gets the current state and the expert's *next* state and returns
an action, which is executed; a recurrent controller's state is carried along the
executed trajectory. Success is the task's ``success`` metric at the episode's end.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

from mjxrl import core

# controller(carry, x_t, x_target) -> (carry, action)
Controller = Callable[[Any, jax.Array, jax.Array], tuple[Any, jax.Array]]


def follow_expert(env: core.Env, controller: Controller, carry0: Any, starts: core.EpisodeStart,
                  expert_states: jax.Array, state_key: str = "observation",
                  batched_carry: bool = False) -> dict[str, jax.Array]:
    """Run ``controller`` along expert episodes (batched; jittable).

    Args:
      env: the task (single-instance API; vmapped here).
      controller: ``(carry, x_t, x_target) -> (carry, action)`` for one episode.
      carry0: the controller's initial carry for one episode (every episode starts from
        it), or per episode (leading axis N) with ``batched_carry``.
      starts: the episodes' recorded starts (batched ``EpisodeStart``).
      expert_states: (N, T + 1, dx) the expert's observed states (``obs[state_key]``).

    Returns ``success`` (N,) at the last step and the executed ``states`` (N, T + 1, dx).
    """
    horizon = expert_states.shape[1] - 1

    def one(start, targets, carry0):
        s0 = env.reset_to(start, jax.random.key(0))

        def body(carry, target):
            s, c = carry
            c, action = controller(c, s.obs[state_key], target)
            s = env.step(s, jnp.clip(action, -1.0, 1.0))
            return (s, c), s.obs[state_key]

        (last, _), states = jax.lax.scan(body, (s0, carry0), targets[1:])
        states = jnp.concatenate([s0.obs[state_key][None], states])
        return last.metrics["success"], states

    if horizon < 1:
        raise ValueError("expert episodes need at least two states")
    success, states = jax.vmap(one, in_axes=(0, 0, 0 if batched_carry else None))(starts, expert_states, carry0)
    return {"success": success, "states": states}


def success_rate(env: core.Env, controller: Controller, carry0: Any, starts: core.EpisodeStart,
                 expert_states: jax.Array, state_key: str = "observation") -> jax.Array:
    """Mean final success of :func:`follow_expert` (a scalar array)."""
    return jnp.mean(follow_expert(env, controller, carry0, starts, expert_states, state_key)["success"])
