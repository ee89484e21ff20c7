"""Parity of our HandReach with gymnasium-robotics' HandReach v3 (the reference oracle,
``tests/oracle_robotics.py``; client and venv in ``tests/oracle_client.py``;
``MJXRL_SKIP_ORACLE=1`` skips the file).

* Tracking: oracle resets (the reference's fixed start and its goals), the same start in
  our env, the same random actions in both; joint positions and fingertips compared.
  - ``finger_contacts=True`` (the reference's 19 contact pairs kept) over the whole
    run. Measured (16 envs x 20 steps, seed 1000): joints 1e-4 rad median over envs of
    each env's max (ls_iterations 10 vs the reference's 50, float32), max 1e-2 where
    contacts amplify it; fingertips 1.2 mm median: the reference reads its observation
    after ``mj_step``, one 2 ms substep before the new state, ours describes the new
    state (1.5 mm at step 1 from identical states; the unmodified XML stepped the
    reference's way in MuJoCo 4.0.1 matches 3.3.7 to 1e-15, so there is no version
    effect).
  - The default (no contacts): the reference's fingers push each other apart, ours
    pass through; the bound is the measured cost (0.16 rad median, see the test).
* Goal sampling: 1000 goals from each side: fraction of "initial tips" goals, which
  finger meets the thumb, the meeting point's mean and spread (within sampling error).
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjxrl
from mjxrl import core
from mjxrl.envs import shadow_hand

if os.environ.get("MJXRL_SKIP_ORACLE") == "1":
    pytest.skip("MJXRL_SKIP_ORACLE=1: HandReach reference-oracle parity skipped", allow_module_level=True)

from oracle_client import mean_tol, oracle, oracle_python  # noqa: E402,F401  (fixtures)

REF_ID = "HandReach-v3"
TRACK_ENVS, TRACK_STEPS, TRACK_SEED = 16, 20, 1000


def matched_starts(env, ref: dict) -> core.EpisodeStart:
    m = env.physics.mj_model
    assert [str(n) for n in ref["joint_names"]] == [m.joint(j).name for j in range(m.njnt)]
    return core.EpisodeStart(qpos=jnp.asarray(ref["qpos"], jnp.float32), qvel=jnp.asarray(ref["qvel"], jnp.float32),
                             goal=jnp.asarray(ref["goal"], jnp.float32))


def replay(env, starts: core.EpisodeStart, actions: np.ndarray) -> dict:
    def one(start, acts):
        s0 = env.reset_to(start, jax.random.key(0))
        return jax.lax.scan(lambda s, a: (env.step(s, a),) * 2, s0, acts)[1]

    traj = jax.jit(jax.vmap(one))(starts, jnp.asarray(actions, jnp.float32))
    return {"qpos": np.asarray(traj.data.qpos, np.float64), "tips": np.asarray(traj.obs["achieved_goal"], np.float64),
            "obs0": np.asarray(jax.vmap(lambda s: env.reset_to(s, jax.random.key(0)).obs["observation"])(starts))}


def tracking(oracle, env):
    ref0 = oracle.reset(REF_ID, TRACK_ENVS, TRACK_SEED)
    actions = np.random.default_rng(TRACK_SEED).uniform(-1.0, 1.0, (TRACK_ENVS, TRACK_STEPS, 20))
    ref = oracle.replay(actions)
    ours = replay(env, matched_starts(env, ref0), actions)
    np.testing.assert_allclose(ours["obs0"], ref0["observation"], atol=1e-5)  # the reset observation
    dq = np.abs(ours["qpos"] - ref["qpos"]).max(axis=-1)  # (K, T)
    dtip = np.abs(ours["tips"] - ref["achieved_goal"]).max(axis=-1)
    return dq, dtip, ref


def test_tracking_with_finger_contacts(oracle):
    env = mjxrl.make("HandReach", impl="native", finger_contacts=True)
    dq, dtip, ref = tracking(oracle, env)
    med_q, med_tip = float(np.median(dq.max(axis=1))), float(np.median(dtip.max(axis=1)))
    print(f"\nHandReach (finger contacts): reference contacts/step {ref['ncon'].mean():.2f}; joints median {med_q:.2e} "
          f"max {dq.max():.2e}; tips step1 {dtip[:, 0].max():.2e} median {med_tip:.2e} max {dtip.max():.2e}")
    assert ref["ncon"].sum() > 0  # the comparison exercises contacts
    assert med_q < 1e-3 and dq.max() < 0.05
    assert dtip[:, 0].max() < 3e-3 and med_tip < 3e-3 and dtip.max() < 6e-3


def test_tracking_without_contacts(oracle):
    """The default model has no contacts: the reference's fingers push each other apart
    (1.1 contacts per step under these random actions, from the first step on), ours
    pass through, so the bound is what that costs, measured: joints 1.5e-2 rad at step 1,
    0.16 rad median over the run; tips 1.6 cm median. (The precise check of the shared
    physics is the finger-contacts test above.)"""
    env = mjxrl.make("HandReach", impl="native")
    dq, dtip, ref = tracking(oracle, env)
    med_q, med_tip = float(np.median(dq.max(axis=1))), float(np.median(dtip.max(axis=1)))
    print(f"\nHandReach (no contacts): joints step1 {dq[:, 0].max():.2e} median {med_q:.2e} max {dq.max():.2e}; "
          f"tips step1 {dtip[:, 0].max():.2e} median {med_tip:.2e} max {dtip.max():.2e}")
    assert dq[:, 0].max() < 0.03 and med_q < 0.3 and med_tip < 0.03 and dtip.max() < 0.06


def test_goal_sampling_matches(oracle):
    env = mjxrl.make("HandReach", impl="native")
    n, seed = 1000, 5000
    ref = oracle.sample(REF_ID, n, seed)
    init = np.asarray(env.initial_goal, np.float64)
    np.testing.assert_allclose(ref["initial_goal"][0], init, atol=1e-6)
    np.testing.assert_allclose(ref["palm_xpos"][0], np.asarray(env.palm_xpos), atol=1e-6)
    ours = np.asarray(jax.jit(jax.vmap(env.sample_goal))(jax.random.split(jax.random.key(seed), n)), np.float64)
    failures: list[str] = []

    def summary(goals):
        moved = np.linalg.norm((goals - init).reshape(-1, 5, 3), axis=-1) > 1e-6
        initial = ~moved.any(axis=1)
        which = moved[~initial, :4].argmax(axis=1)
        thumb = goals[~initial].reshape(-1, 5, 3)[:, shadow_hand.THUMB]
        tinit = init.reshape(5, 3)[shadow_hand.THUMB]
        meeting = (thumb + shadow_hand.TIP_BACKOFF * (thumb - tinit)
                   / np.linalg.norm(thumb - tinit, axis=1, keepdims=True))
        return initial, which, meeting - np.asarray(env.palm_xpos)

    (ini, which, off), (rini, rwhich, roff) = summary(ours), summary(ref["goal"])
    p = 0.5 * (ini.mean() + rini.mean())
    tol = 5 * np.sqrt(p * (1 - p) * 2 / n)
    print(f"\nHandReach goals: initial-tips fraction ours {ini.mean():.3f} ref {rini.mean():.3f} (tol {tol:.3f})")
    if abs(ini.mean() - rini.mean()) > tol:
        failures.append(f"initial fraction {ini.mean()} vs {rini.mean()}")
    f_ours, f_ref = np.bincount(which, minlength=4) / len(which), np.bincount(rwhich, minlength=4) / len(rwhich)
    ftol = 5 * np.sqrt(0.25 * 0.75 * (1 / len(which) + 1 / len(rwhich)))
    print(f"  finger frequency ours {f_ours.round(3)} ref {f_ref.round(3)} (tol {ftol:.3f})")
    if np.abs(f_ours - f_ref).max() > ftol:
        failures.append(f"finger frequencies {f_ours} vs {f_ref}")
    mt = mean_tol(off, roff)
    print(f"  meeting - palm mean ours {off.mean(0).round(4)} ref {roff.mean(0).round(4)} (tol {mt.round(4)}); "
          f"std ours {off.std(0).round(4)} ref {roff.std(0).round(4)}")
    if np.abs(off.mean(0) - roff.mean(0)).max() > mt.max():
        failures.append("meeting point mean")
    if np.abs(off.std(0) / roff.std(0) - 1).max() > 0.15:  # 5 sigma of a std ratio at n ~ 900
        failures.append(f"meeting point std {off.std(0)} vs {roff.std(0)}")
    # the farthest a goal tip moves from its initial position: same range
    np.testing.assert_allclose(np.sort(np.linalg.norm(ours.reshape(-1, 5, 3) - init.reshape(5, 3),
                                                      axis=-1).max(1))[[0, -1]],
                               np.sort(np.linalg.norm(ref["goal"].reshape(-1, 5, 3) - init.reshape(5, 3),
                                                      axis=-1).max(1))[[0, -1]],
                               atol=0.02)
    assert not failures, "; ".join(failures)
