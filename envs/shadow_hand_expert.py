"""Scripted expert of ``HandReach``: calibrated constant actuator targets per goal case.

The calibration runs once per exact model on the host (about a minute on 2 cores) and is
cached under ``$MJXRL_CACHE`` (``~/.cache/mjxrl``), keyed by
:func:`mjxrl.experts.model_digest`; the policy reads the named fields of the env's
observation and its public :class:`~mjxrl.envs.shadow_hand.ActuatorLayout`. Registered in
:mod:`mjxrl.experts` (measured success rates there).
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mjxrl import core, experts, files
from mjxrl.envs import shadow_hand

Policy = core.Policy

HAND_CALIBRATION_ITERS = 12
HAND_FD_STEP = 2e-3  # ctrl perturbation (rad) for the finite-difference sensitivity
HAND_GAIN_DAMPING = 1e-3  # Levenberg-Marquardt damping of the error-to-targets gain
HAND_FEEDBACK = 2.0  # gain on the observed tip error (1000 episodes: 0 -> 0.882, 1 -> 0.904, 2 -> 0.910, 4 -> 0.914)
HAND_MOVED = 1e-3  # a goal tip this far from its initial position marks the chosen finger


@struct.dataclass
class HandReachTables:
    """Per goal case (the four fingers meeting the thumb, then "keep the initial tips"):
    the noise-free goal, the calibrated constant actuator targets that end an episode
    there, and the targets' gain on a goal offset."""

    initial_goal: jax.Array  # (15,)
    goals: jax.Array  # (5, 15)
    ctrl: jax.Array  # (5, 20)
    gain: jax.Array  # (5, 20, 15): damped pseudo-inverse of d final tips / d ctrl
    centre: jax.Array  # (20,)
    half_range: jax.Array  # (20,)


def _final_tips(env, ctrls: np.ndarray) -> np.ndarray:
    """Fingertips after a whole episode of constant actuator targets, for each row of
    ``ctrls`` (host MuJoCo on the env's own model, from the env's start, every core)."""
    from mujoco import rollout

    m = env.physics.mj_model
    datas = [mujoco.MjData(m) for _ in range(max(1, os.cpu_count() or 1))]
    data = datas[0]
    data.qpos[:], data.qvel[:] = np.asarray(env.initial_qpos), np.asarray(env.initial_qvel)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, data, state0, spec)
    nstep = env.episode_length * env.physics.n_substeps
    states, _ = rollout.rollout(m, datas, state0[None], ctrls[:, None, :], nstep=nstep)
    tips = []
    for final in states[:, -1]:
        mujoco.mj_setState(m, data, final, spec)
        mujoco.mj_kinematics(m, data)
        tips.append(np.asarray(env.achieved_goal(data)))
    return np.stack(tips)


def _calibrate_case(env, goal: np.ndarray, ctrl: np.ndarray, low: np.ndarray, high: np.ndarray):
    """Levenberg-Marquardt on the constant actuator targets so that the episode's final
    tips hit ``goal`` (finite-difference Jacobians of whole rollouts; finger contacts
    make the map non-smooth, so steps are accepted only when they lower the residual).
    Returns (targets, final Jacobian)."""
    n = len(ctrl)
    tips = _final_tips(env, ctrl[None])[0]
    res, lam = float(np.linalg.norm(goal - tips)), 1e-3
    for _ in range(HAND_CALIBRATION_ITERS):
        jac = (_final_tips(env, ctrl[None] + HAND_FD_STEP * np.eye(n)) - tips).T / HAND_FD_STEP  # (15, 20)
        for _ in range(6):
            step = np.linalg.solve(jac.T @ jac + lam * np.eye(n), jac.T @ (goal - tips))
            cand = np.clip(ctrl + step, low, high)
            cand_tips = _final_tips(env, cand[None])[0]
            if np.linalg.norm(goal - cand_tips) < res:
                ctrl, tips, res, lam = cand, cand_tips, float(np.linalg.norm(goal - cand_tips)), max(lam / 3, 1e-6)
                break
            lam *= 4
        else:
            break  # no step lowers the residual: a contact-limited optimum
        if res < 1e-4:
            break
    return ctrl, jac



def _hand_tables_cached(env) -> HandReachTables:
    """The calibration (about a minute on 2 cores) is cached on disk per exact model."""
    path = files.CACHE / f"hand_reach_expert_{experts.model_digest(env)}.npz"
    names = {f.name for f in dataclasses.fields(HandReachTables)}
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                if set(z.files) == names:
                    return HandReachTables(**{k: jnp.asarray(z[k]) for k in z.files})
        except Exception:  # a damaged cache file (e.g. from a killed process): calibrate again
            pass
    tables = _hand_tables(env)
    path.parent.mkdir(parents=True, exist_ok=True)
    files.write_atomic(path, lambda f: np.savez(f, **{k: np.asarray(getattr(tables, k)) for k in names}), binary=True)
    return tables


def _case_goal(initial_goal: np.ndarray, meeting: np.ndarray, finger: int | None) -> np.ndarray:
    """The goal of one case (``shadow_hand.HandReachEnv.sample_goal`` without the draw)."""
    goal = initial_goal.reshape(5, 3).copy()
    if finger is not None:
        for i in (finger, shadow_hand.THUMB):
            goal[i] = meeting - shadow_hand.TIP_BACKOFF * (meeting - goal[i]) / np.linalg.norm(meeting - goal[i])
    return goal.reshape(-1)


def _hand_tables(env) -> HandReachTables:
    init = np.asarray(env.initial_goal, np.float64)
    low, high = np.asarray(env.ctrl_low, np.float64), np.asarray(env.ctrl_high, np.float64)
    start_ctrl = np.clip(np.asarray(env.initial_qpos)[env.actuators.act_qpos], low, high)
    meeting = np.asarray(env.palm_xpos, np.float64) + np.asarray(shadow_hand.MEETING_OFFSET)
    goals, ctrls, gains = [], [], []
    for finger in list(range(shadow_hand.THUMB)) + [None]:
        goal = _case_goal(init, meeting, finger)
        ctrl, jac = _calibrate_case(env, goal, start_ctrl.copy(), low, high)
        gain = np.linalg.solve(jac.T @ jac + HAND_GAIN_DAMPING * np.eye(len(ctrl)), jac.T)
        goals.append(goal), ctrls.append(ctrl), gains.append(gain)
    f32 = lambda x: jnp.asarray(np.asarray(x), jnp.float32)  # noqa: E731
    return HandReachTables(initial_goal=f32(init), goals=f32(goals), ctrl=f32(ctrls), gain=f32(gains),
                           centre=f32(env.ctrl_centre), half_range=f32(env.ctrl_half_range))


def expert(env: shadow_hand.HandReachEnv) -> Policy:
    """HandReach expert: hold the actuator targets that end an episode at the goal.

    The goal says which finger meets the thumb (the tips that moved from their initial
    positions; none: keep the initial tips) and where (the meeting point lies 5 mm past
    the thumb's goal, on the line from its initial tip). For each of the five cases the
    constant targets that end an episode at the noise-free goal are calibrated once on
    the host (Levenberg-Marquardt on whole-episode rollouts of the env's own model, so
    gravity, the coupling tendons, joint limits and finger contacts are accounted for),
    with their derivative with respect to the meeting point; a sampled goal's meeting
    point noise is then a linear correction. Under ``relative_control`` it asks for the
    same targets, but the reference's relative mapping (centre = J1 + J0 for the coupled
    actuators, reach +-half the range) cannot hold a distal joint curled past half its
    range, which the meeting poses need, so the expert mostly fails there.

    Limits: the ring finger cannot reach the thumb's meeting point within its joint
    limits (8 mm short at the noise-free goal), so it fails on a share of its goals the
    other fingers do not. With ``finger_contacts=True`` the distal capsules also stop the
    two tips further apart than their goals put them. Rates per case:
    ``benchmarks/notes/expert_success.md``."""
    tables = _hand_tables_cached(env)
    relative = env.config.relative_control
    actuators, qpos_slice = env.actuators, env.observation_slices["qpos"]

    def policy(obs: core.Obs, key: jax.Array) -> jax.Array:
        goal = obs["desired_goal"]
        moved = jnp.linalg.norm((goal - tables.initial_goal).reshape(5, 3), axis=-1) > HAND_MOVED
        case = jnp.where(moved[: shadow_hand.THUMB].any(), jnp.argmax(moved[: shadow_hand.THUMB]), shadow_hand.THUMB)
        # feed-forward for the goal's offset from the case's noise-free goal, plus
        # proportional feedback on the observed tip error (helps where joint limits bend
        # the map: the ring finger's reach to the thumb ends 8 mm short at the nominal goal)
        error = goal - tables.goals[case] + HAND_FEEDBACK * (goal - obs["achieved_goal"])
        ctrl = tables.ctrl[case] + tables.gain[case] @ error
        if relative:
            centre = actuators.centre(obs["observation"][qpos_slice])
        else:
            centre = tables.centre
        return jnp.clip((ctrl - centre) / tables.half_range, -1.0, 1.0)

    return policy
