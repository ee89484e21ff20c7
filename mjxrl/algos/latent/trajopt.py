"""Exploration by trajectory optimisation in a latent space (Luck et al. 2019, Sec. III-D, Alg. 1).

From the current latent state ``z_t`` the actor unrolls an ``H``-step plan through the
dynamics model (``a_k = pi(z_k)``, ``z_{k+1} = Psi(z_k, a_k)``); L-BFGS (``optax.lbfgs``,
a fixed number of iterations inside ``lax.scan``) then maximises an objective of the
action sequence, and the first action is executed. Actions stay in [-1, 1] through the
parametrisation ``a = tanh(u)`` (the optimiser works on ``u``, unbounded).

Objectives (Eqs. 11-12), over the planned states ``z_t .. z_{t+H}`` and actions
``a_t .. a_{t+H}`` (H + 1 of each; weights 1/H as the paper):

* ``"q"``: f_Q = sum_j w_j Q(z_{t+j}, a_{t+j});
* ``"r+q"``: f_{r+Q} = sum_{j=1}^{H-1} w_j r(z_{t+j}) + w_H Q(z_{t+H}, a_{t+H});
* ``"final_q"``: Q(z_{t+H}, a_{t+H}) alone.

Everything is a pure function of a single env's latent state: ``vmap`` over envs.
``unrolled=True`` writes the plan's H steps (and so their gradient) out as straight-line code
instead of a loop: on a GPU every loop step is a round trip to the host, and an action's L-BFGS
search runs the plan hundreds of times (``benchmarks/notes/ddpg_throughput.md``).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import optax

OBJECTIVES = ("q", "r+q", "final_q")
_EDGE = 1.0 - 1e-4  # atanh of an action exactly at the bound is infinite

Dynamics = Callable[[jax.Array, jax.Array], jax.Array]  # (z, a) -> next z
Critic = Callable[[jax.Array, jax.Array], jax.Array]  # (z, a) -> Q
Actor = Callable[[jax.Array], jax.Array]  # z -> a in [-1, 1]
Reward = Callable[[jax.Array], jax.Array]  # z -> r


def unroll(dynamics: Dynamics, z0: jax.Array, actions: jax.Array, unrolled: bool = False) -> jax.Array:
    """The states ``z_t .. z_{t+H}`` reached by ``actions`` (H + 1, da) from ``z0``: (H + 1, dz)."""

    def step(z, a):
        return dynamics(z, a), z

    return jax.lax.scan(step, z0, actions, unroll=unrolled)[1]


def actor_plan(actor: Actor, dynamics: Dynamics, z0: jax.Array, horizon: int, unrolled: bool = False) -> jax.Array:
    """The actor's own H + 1 actions along its own predicted trajectory (Alg. 1's initialisation)."""

    def step(z, _):
        a = actor(z)
        return dynamics(z, a), a

    return jax.lax.scan(step, z0, None, length=horizon + 1, unroll=unrolled)[1]


def objective(name: str, critic: Critic, reward: Reward | None, dynamics: Dynamics, z0: jax.Array,
              actions: jax.Array, unrolled: bool = False) -> jax.Array:
    """The objective ``name`` (module docstring) of an action sequence (H + 1, da) from ``z0``."""
    if name not in OBJECTIVES:
        raise ValueError(f"unknown objective {name!r}; valid: {', '.join(OBJECTIVES)}")
    zs = unroll(dynamics, z0, actions, unrolled)
    h = actions.shape[0] - 1
    w = 1.0 / max(h, 1)
    if name == "q":
        return w * jnp.sum(jax.vmap(critic)(zs, actions))
    if name == "final_q":
        return critic(zs[-1], actions[-1])
    if reward is None:
        raise ValueError("the r+q objective needs a reward function of the latent state")
    r = jax.vmap(reward)(zs[1:h]) if h > 1 else jnp.zeros((0,))
    return w * jnp.sum(r) + w * critic(zs[-1], actions[-1])


def optimise(f: Callable[[jax.Array], jax.Array], actions0: jax.Array, iterations: int = 20,
             memory_size: int = 10, linesearch_steps: int = 8) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Maximise ``f(actions)`` over actions in [-1, 1] from ``actions0`` with ``iterations``
    L-BFGS steps on ``u = atanh(actions)``, each with a zoom line search of at most
    ``linesearch_steps`` evaluations (under ``vmap`` every env pays the longest search, so
    this bounds an action's cost; optax's default is 20). Returns (best actions, f at them,
    f at ``actions0``); the best is the start's when no step improved on it."""
    solver = optax.lbfgs(memory_size=memory_size,
                         linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=linesearch_steps))
    neg = lambda u: -f(jnp.tanh(u))  # noqa: E731
    u0 = jnp.arctanh(jnp.clip(actions0, -_EDGE, _EDGE))
    value_and_grad = optax.value_and_grad_from_state(neg)

    def step(carry, _):
        u, state = carry
        value, grad = value_and_grad(u, state=state)
        updates, state = solver.update(grad, state, u, value=value, grad=grad, value_fn=neg)
        return (optax.apply_updates(u, updates), state), None

    (u, _), _ = jax.lax.scan(step, (u0, solver.init(u0)), None, length=iterations)
    start, end = f(jnp.tanh(u0)), f(jnp.tanh(u))
    better = end >= start
    return jnp.where(better, jnp.tanh(u), jnp.tanh(u0)), jnp.maximum(end, start), start


def explore(actor: Actor, critic: Critic, dynamics: Dynamics, z0: jax.Array, horizon: int, name: str = "q",
            reward: Reward | None = None, iterations: int = 20, linesearch_steps: int = 8,
            unrolled: bool = False) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Alg. 1 for one latent state: the first action of the optimised H-step plan, and
    ``{"objective_start", "objective_end"}`` (the plan's value before and after)."""
    plan = actor_plan(actor, dynamics, z0, horizon, unrolled)
    f = lambda acts: objective(name, critic, reward, dynamics, z0, acts, unrolled)  # noqa: E731
    best, end, start = optimise(f, plan, iterations, linesearch_steps=linesearch_steps)
    return best[0], {"objective_start": start, "objective_end": end}
