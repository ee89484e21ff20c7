"""Scripted experts of the Fetch tasks: jittable ``policy(obs, key) -> action``.

They read only the observation dict (named fields of ``observation`` by
:func:`mjxrl.envs.fetch.observation_slices`, and ``desired_goal``), so the same function
drives our envs and the gymnasium-robotics reference (parity tests). Each is stateless:
the phase (approach, descend, grasp, carry, ...) is decided from the geometry every step,
so an expert recovers when a phase goes wrong. Registered in :mod:`mjxrl.experts`
(measured success rates there).

Failure modes: Push loses the object when a push starts off-centre and the object
turns away (the expert re-approaches, which can run out of steps); Slide strikes once
at the speed Coulomb friction needs, and goals more than ~0.6 m away need more than
the arm's 1.25 m/s.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjxrl import core
from mjxrl.envs import fetch

Policy = core.Policy

STEP = fetch.MAX_POS_DELTA  # metres of mocap motion per unit action
CONTROL_DT = 0.04  # seconds per control step (velocities in the observation are x this)
TABLE_CLEARANCE = 0.05  # approach height above the object before descending to grasp
HOVER = 0.1  # travel height above the object while getting behind it (fingers reach 4 cm below the grip)
_REACH_SLICES = fetch.observation_slices(has_object=False)
_OBJECT_SLICES = fetch.observation_slices(has_object=True)


def _move(delta: jax.Array, gain: float = 1.0, max_action: float = 1.0) -> jax.Array:
    """Action that moves the grip by ``delta`` (saturating at ``max_action`` steps)."""
    return jnp.clip(gain * delta / STEP, -max_action, max_action)


def _unpack(obs: core.Obs):
    """Grip, object, fingers, object velocity (relative to the grip's, x dt), goal."""
    o, s = obs["observation"], _OBJECT_SLICES
    return o[s["grip"]], o[s["object"]], o[s["fingers"]], o[s["object_velp"]], obs["desired_goal"]


def reach(obs: core.Obs, key: jax.Array) -> jax.Array:
    """Move the grip straight to the goal."""
    grip, goal = obs["observation"][_REACH_SLICES["grip"]], obs["desired_goal"]
    return jnp.concatenate([_move(goal - grip), jnp.zeros(1)])


def _approach_behind(grip, obj, u, standoff: float) -> tuple[jax.Array, jax.Array]:
    """Target for reaching the point ``standoff`` behind the object along ``u`` without
    sweeping it: climb, travel at hover height, descend. Returns (target, aligned)."""
    behind = obj - standoff * u
    rel = grip - obj
    along = jnp.dot(rel[:2], u[:2])
    lateral = jnp.abs(rel[0] * u[1] - rel[1] * u[0])
    low = grip[2] < obj[2] + 0.02
    aligned = (along < -0.5 * standoff) & (lateral < 0.02) & low
    over = jnp.linalg.norm((grip - behind)[:2]) < 0.012
    hover_z = obj[2] + HOVER
    climb = grip.at[2].set(hover_z)
    travel = behind.at[2].set(hover_z)
    clear = low & (along < -0.045)  # behind the object: slide sideways at table height
    target = jnp.where(over | clear, behind, jnp.where(grip[2] < hover_z - 0.03, climb, travel))
    return target, aligned


def _direction(obj, goal) -> jax.Array:
    d = (goal - obj).at[2].set(0.0)
    return d / (jnp.linalg.norm(d) + 1e-6)


def push(obs: core.Obs, key: jax.Array) -> jax.Array:
    """Get behind the object (relative to the goal) and push it there."""
    grip, obj, _, _, goal = _unpack(obs)
    u = _direction(obj, goal)
    target, aligned = _approach_behind(grip, obj, u, standoff=0.06)
    # pushing: move the grip by the object's remaining displacement, steering back
    # onto the line through the object towards the goal
    line = obj - 0.045 * u
    push = (goal - obj).at[2].set(0.0) + 0.5 * (line - grip).at[2].set(obj[2] - grip[2])
    arrived = jnp.linalg.norm((goal - obj)[:2]) < 0.02
    action = jnp.where(aligned, _move(push, max_action=0.4), _move(target - grip))
    return jnp.concatenate([jnp.where(arrived, 0.0, action), jnp.zeros(1)])


def pick_and_place(obs: core.Obs, key: jax.Array) -> jax.Array:
    """Open, go above the object, descend, grasp, carry it to the goal."""
    grip, obj, fingers, _, goal = _unpack(obs)
    rel = obj - grip
    near = jnp.linalg.norm(rel) < 0.012
    holding = near & (jnp.sum(fingers) < 0.06)
    above = jnp.linalg.norm(rel[:2]) < 0.01
    hover = obj.at[2].set(obj[2] + TABLE_CLEARANCE)
    approach = jnp.where(above, obj, jnp.where(grip[2] < obj[2] + 0.03, grip.at[2].set(hover[2]), hover))
    delta = jnp.where(holding, goal - obj, jnp.where(near, jnp.zeros(3), approach - grip))
    grasp = jnp.where(near, -1.0, 1.0)
    return jnp.concatenate([_move(delta), grasp[None]])


SLIDE_FRICTION_DECEL = 0.1 * 9.81  # puck on table, Coulomb friction 0.1
SLIDE_MARGIN = 0.85  # strike speed / the speed friction would stop at the goal


def slide(obs: core.Obs, key: jax.Array) -> jax.Array:
    """Get behind the puck, strike it towards the goal at the speed that makes friction
    stop it there, then hold still."""
    grip, obj, _, vel_rel, goal = _unpack(obs)
    grip_vel = obs["observation"][_OBJECT_SLICES["grip_velp"]]  # x dt
    puck_speed = jnp.linalg.norm((vel_rel + grip_vel)[:2]) / CONTROL_DT
    u = _direction(obj, goal)
    target, aligned = _approach_behind(grip, obj, u, standoff=0.08)
    dist = jnp.linalg.norm((goal - obj)[:2])
    speed = jnp.sqrt(2.0 * SLIDE_FRICTION_DECEL * dist)  # m/s the puck needs
    # keep accelerating the puck until it is as fast as the remaining distance needs
    fast_enough = puck_speed >= SLIDE_MARGIN * speed
    line = obj - 0.05 * u
    steer = 0.5 * (line - grip).at[2].set(obj[2] - grip[2])
    strike = u * (SLIDE_MARGIN * speed + 0.2) * CONTROL_DT + steer
    delta = jnp.where(fast_enough | (dist < 0.02), jnp.zeros(3), jnp.where(aligned, strike, target - grip))
    return jnp.concatenate([_move(delta), jnp.zeros(1)])


POLICIES: dict[str, Policy] = {"reach": reach, "push": push, "pick_and_place": pick_and_place, "slide": slide}


def expert(env: fetch.FetchEnv) -> Policy:
    """The scripted expert of ``env``'s task (by the task's model, ``FetchTaskSpec.kind``)."""
    return POLICIES[env.task.kind]
