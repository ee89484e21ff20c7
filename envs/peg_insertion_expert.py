"""Scripted expert of ``PegInsertion``: damped least squares on the Jaco arm's kinematics.

Registered in :mod:`mjxrl.experts`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjxrl import core
from mjxrl.demos import CollectPreset
from mjxrl.envs import jaco_kinematics
from mjxrl.envs import peg_insertion as peg

Policy = core.Policy

PEG_HOVER = 0.02  # the peg tip's clearance over the rim while aligning
PEG_ALIGN = 0.006  # tip within this of the opening's axis (8 mm clearance round the peg): descend
PEG_STEP = 0.03  # metres of pinch-site travel per agent step at most
PEG_BOTTOM = 0.004  # the tip's target height over the tube's floor
# Luck et al. trained the autoencoder and the dynamics on 50 insertion demonstrations, fewer than half
# of them successful: the expert with this much action noise fails about as often
# (tests/test_peg_insertion.py bounds its rate); every episode is kept.
DEMO_PRESET = CollectPreset(episodes=50, expert_noise=0.4, keep_failures=True)


def expert(env: peg.PegInsertion) -> Policy:
    """Scripted insertion for ``PegInsertion`` (Luck et al.'s task; the env's geometry).

    Reads ``state`` (the arm angles) and ``object`` (the peg tip relative to the tube's
    top, the peg's axis). Each agent step: the pinch site's wanted displacement (at most
    ``PEG_STEP``) is mapped to joint deltas by damped least squares on the positional
    rows of the Jacobian of :func:`mjxrl.envs.jaco_kinematics.jaco_forward` (the string hangs from
    the pinch site: the hand's orientation does not matter), scaled as a whole into the env's
    ``max_delta`` so the direction survives the bound. Phases from the geometry: move the
    pinch site over the tube with the tip ``PEG_HOVER`` over the rim; hold there while the
    tip swings more than ``PEG_ALIGN`` off the opening's axis (the peg's damping calms it);
    descend once it is within, and keep descending once the tip is inside, correcting the
    tip's offset, until it is ``PEG_BOTTOM`` over the floor.
    """
    kin = jaco_kinematics.jaco_kinematics(env.physics.mj_model)
    cfg = env.config
    tube = jnp.asarray([*cfg.tube_pos, peg.TUBE_HEIGHT], jnp.float32)
    hang = cfg.string_length + 2 * peg.PEG_REACH  # pinch site above the tip when plumb

    def policy(obs: core.Obs, key: jax.Array) -> jax.Array:
        del key
        q = obs["state"][:6]
        grip, _, jac = jaco_kinematics.jaco_forward(kin, q)
        tip = tube + obs["object"][peg.OBJECT_OBS["tip"]]
        off = tip[:2] - tube[:2]  # the tip's miss of the opening's axis
        over = jnp.linalg.norm(grip[:2] - tube[:2]) < 2 * PEG_ALIGN
        inside = (tip[2] < tube[2]) & jnp.all(jnp.abs(off) < peg.TUBE_HALF)
        descend = inside | (over & (jnp.linalg.norm(off) < PEG_ALIGN))
        hover_z = tube[2] + PEG_HOVER + hang
        want_xy = jnp.where(descend, grip[:2] - off, tube[:2])
        want_z = jnp.where(descend, PEG_BOTTOM + hang, hover_z)
        move = jnp.concatenate([want_xy, want_z[None]]) - grip
        move = move * jnp.minimum(1.0, PEG_STEP / (jnp.linalg.norm(move) + 1e-9))
        jp = jac[:3]
        dq = jp.T @ jnp.linalg.solve(jp @ jp.T + 1e-4 * jnp.eye(3), move)
        return dq / jnp.maximum(cfg.max_delta, jnp.max(jnp.abs(dq)))

    return policy
