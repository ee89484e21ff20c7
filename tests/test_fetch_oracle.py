"""Parity of our Fetch tasks with gymnasium-robotics' Fetch v4 (the reference oracle).

The reference runs in its own Python (``tests/oracle_robotics.py``, protocol there; client
``tests/oracle_client.py``) with
``mujoco==3.3.7`` and ``gymnasium-robotics==1.4.2``, while we run mujoco 4.x: the
oracle venv is ``$MJXRL_ORACLE_PYTHON`` if set, else ``~/.cache/mjxrl/oracle-venv``,
created on first use (network needed once). ``MJXRL_SKIP_ORACLE=1`` skips the file.

Three kinds of check per task:

* Observation tracking: oracle resets, the same start in our env (the reference's qpos
  and qvel less the three base-slide entries, and its goal), the same random actions
  in both; each observation group (positions, relative position, fingers, rotations,
  velocities) must track within a measured tolerance (TRACK_TOL, see there).
* Start distribution: goal and object placement relative to the initial gripper,
  sampled by the reference's reset and by ours (mean, min and max within sampling
  error).
* Expert success: our scripted expert (``mjxrl.experts``) in lockstep in the reference
  (our process computes the action from the oracle's observation every step) and in
  our env; the success rates must agree within 5 points (Slide: 15, see
  SUCCESS_MARGIN) plus sampling error.

Run ``pytest -s`` to see the measured numbers.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjxrl
from mjxrl import core, experts

TASKS = ("FetchReach", "FetchPush", "FetchPickAndPlace", "FetchSlide")

if os.environ.get("MJXRL_SKIP_ORACLE") == "1":
    pytest.skip("MJXRL_SKIP_ORACLE=1: Fetch reference-oracle parity skipped", allow_module_level=True)

from oracle_client import Oracle, compare_samples, oracle, oracle_python  # noqa: E402,F401  (fixtures)


@pytest.fixture(scope="module")
def fetch_envs():
    return {t: mjxrl.make(t) for t in TASKS}


# -- helpers ------------------------------------------------------------------------------


def matched_starts(env, ref: dict) -> core.EpisodeStart:
    """Our EpisodeStarts (batched) at the oracle's reset states: joints mapped by name,
    which drops the reference's three base slides."""
    m = env.physics.mj_model
    names = [str(n) for n in ref["joint_names"]]
    qpos = np.zeros((ref["qpos"].shape[0], m.nq))
    qvel = np.zeros((ref["qvel"].shape[0], m.nv))
    dof_size = {0: 6, 1: 3, 2: 1, 3: 1}  # free, ball, slide, hinge
    qpos_size = {0: 7, 1: 4, 2: 1, 3: 1}
    for j in range(m.njnt):
        r = names.index(m.joint(j).name)
        t = int(m.jnt_type[j])
        qa, ra = m.jnt_qposadr[j], int(ref["jnt_qposadr"][r])
        da, rd = m.jnt_dofadr[j], int(ref["jnt_dofadr"][r])
        qpos[:, qa : qa + qpos_size[t]] = ref["qpos"][:, ra : ra + qpos_size[t]]
        qvel[:, da : da + dof_size[t]] = ref["qvel"][:, rd : rd + dof_size[t]]
    dropped = [n for n in names if n not in {m.joint(j).name for j in range(m.njnt)}]
    assert dropped == ["robot0:slide0", "robot0:slide1", "robot0:slide2"], dropped
    # the dropped slides are the first 3 entries: the rest is the reference's order
    np.testing.assert_array_equal(qpos, ref["qpos"][:, 3:])
    np.testing.assert_array_equal(qvel, ref["qvel"][:, 3:])
    return core.EpisodeStart(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32),
                             goal=jnp.asarray(ref["goal"], jnp.float32))


def our_replay(env, starts: core.EpisodeStart, actions: np.ndarray) -> dict:
    """Reset observations and per-step observations (K, T + 1, ...) of our env."""

    def one(start, acts):
        s0 = env.reset_to(start, jax.random.key(0))

        def body(s, a):
            s = env.step(s, a)
            return s, (s.obs, s.metrics["success"])

        _, (obs, succ) = jax.lax.scan(body, s0, acts)
        obs = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), s0.obs, obs)
        return obs, succ

    obs, succ = jax.jit(jax.vmap(one))(starts, jnp.asarray(actions, jnp.float32))
    out = {k: np.asarray(v, np.float64) for k, v in obs.items()}
    out["is_success"] = np.asarray(succ)
    return out


def obs_groups(n_obs: int) -> dict[str, list[int]]:
    """Indices of the observation vector, by kind (fetch.py docstring's layout)."""
    if n_obs == 10:  # Reach: grip, fingers, grip velp, finger vel
        return {"position": [0, 1, 2], "fingers": [3, 4], "lin_velocity": [5, 6, 7], "finger_velocity": [8, 9]}
    assert n_obs == 25
    return {
        "position": [0, 1, 2, 3, 4, 5],  # grip, object
        "rel_position": [6, 7, 8],
        "fingers": [9, 10],
        "rotation": [11, 12, 13],
        "lin_velocity": [14, 15, 16, 20, 21, 22],  # object rel. grip, grip (x dt)
        "ang_velocity": [17, 18, 19],  # object (x dt)
        "finger_velocity": [23, 24],
    }


def group_deviations(ours: np.ndarray, ref: np.ndarray) -> dict[str, np.ndarray]:
    """Per group, the max abs difference over its dimensions, (K, T + 1) (rotations
    wrapped to [-pi, pi])."""
    out = {}
    for name, idx in obs_groups(ref.shape[-1]).items():
        d = ours[..., idx] - ref[..., idx]
        if name == "rotation":
            d = (d + np.pi) % (2 * np.pi) - np.pi
        out[name] = np.abs(d).max(axis=-1)
    return out


def summarize(dev: np.ndarray) -> dict[str, float]:
    """``step1``: max over envs after the first step (one step from identical states);
    ``median``: median over envs of each env's max over the run; ``max``: overall."""
    return {"step1": float(dev[:, 1].max()), "median": float(np.median(dev.max(axis=1))), "max": float(dev.max())}


# -- observation tracking -------------------------------------------------------------------

TRACK_ENVS = 16
TRACK_STEPS = 20
TRACK_SEED = 1000

# Why the two sides cannot agree exactly: the reference runs MuJoCo 3.3.7 with the full
# collision set and 1 mm robot margins; we run MuJoCo 4.x with fingers/object/table
# contacts only, no margins, a fixed base and a prism puck on Slide (fetch.py,
# "Deviations"). Measured, from identical states and actions (16 envs, 20 steps):
#
# * The version alone moves the gripper: the unmodified reference XML stepped by hand
#   in MuJoCo 4.0.1 from the oracle's states departs from 3.3.7 by 0.4-1.8 mm after one
#   step and 6-7 mm after 20 (max over envs); ours departs by 1.0-1.9 mm and 7-9 mm, and
#   from that MuJoCo-4 replica by only 1-2 mm (PickAndPlace 4 mm: its observation
#   timing deviation). The mocap is re-anchored on the gripper every step, so the
#   per-step difference (~0.4 mm) accumulates only linearly: ~6 mm median at step 20.
#   (Newton 100/50 instead of our 10/10 changes none of these digits.)
# * Object contacts are chaotic: an env where the gripper grazes the object in one
#   simulator and not in the other (4 of 16 in Push) diverges by centimetres and up to
#   1 rad. So the tight check is on the median over envs of each env's max deviation;
#   the overall max gets a loose bound that still catches a wrong scale or layout.
# * Slide: MuJoCo 3.3.7 sinks the reference's cylinder puck 6.5 mm into the table
#   (4.0.1 settles the same XML at the right height, 0.420) and the puck rocks there
#   (period 3 control steps, ~2.3 rad/s peak about x) while it yaws at ~0.34 rad/s and
#   creeps ~1 mm per 10 steps, untouched. Started from that sunken state our prism
#   pops up 6.5 mm and rests. Slide's position, rotation and angular-velocity
#   tolerances are therefore set by the reference's puck artefact, not by us.
#
# Measured medians (seeds 1000, 2000, 3000; max of the three), tolerance ~2x that:
#   Reach   position 6.2e-3  lin_vel 6.4e-4  finger_vel 2.1e-5 (fingers blocked: 0)
#   Push    position 6.4e-3  rel 6.4e-3  lin_vel 2.1e-3  finger_vel 9.8e-4  rot/ang 0 (untouched)
#   PnP     position 6.8e-3  rel 6.8e-3  fingers 7.3e-5  lin_vel 9.8e-4  finger_vel 1.1e-4
#   Slide   position 6.5e-3  rel 7.4e-3  rotation 0.20  lin_vel 4.0e-3  ang_vel 0.093
# Step 1 grip position (one step from identical states): max 1.0/1.7/2.2/1.8e-3 m.
# Overall max (contact chaos): positions up to 7.3e-2 m (Slide, seed 3000; 1.6e-2 at
# the test seed), lin_vel up to 3.4e-2 (x dt), rotations up to 1.1 rad.
# An action-scale, observation-layout or dt-scaling bug shows up as >= 5 mm per step
# in the gripper or a factor in a velocity, far outside these.
STEP1_GRIP_TOL = 4e-3
MEDIAN_TOL = {
    "FetchReach": dict(position=0.012, fingers=1e-6, lin_velocity=1.5e-3, finger_velocity=1e-4),
    "FetchPush": dict(position=0.012, rel_position=0.012, fingers=1e-6, rotation=1e-3, lin_velocity=5e-3,
                      ang_velocity=1e-3, finger_velocity=2.5e-3),
    "FetchPickAndPlace": dict(position=0.014, rel_position=0.014, fingers=3e-4, rotation=1e-3, lin_velocity=2.5e-3,
                              ang_velocity=1e-3, finger_velocity=3e-4),
    "FetchSlide": dict(position=0.012, rel_position=0.015, fingers=1e-6, rotation=0.4, lin_velocity=8e-3,
                       ang_velocity=0.2, finger_velocity=2.5e-3),
}
# loose bounds on the overall max: two full action steps of position, 2.5 m/s
MAX_TOL = dict(position=0.1, rel_position=0.1, lin_velocity=0.1)


def tracking_run(env, oracle: Oracle, task: str, n: int = TRACK_ENVS, steps: int = TRACK_STEPS, seed: int = TRACK_SEED):
    """Oracle reset + replay and our replay from the matched starts; observation dicts
    with a time axis (K, T + 1, ...), the reset first."""
    ref0 = oracle.reset(f"{task}-v4", n, seed)
    starts = matched_starts(env, ref0)
    actions = np.random.default_rng(seed).uniform(-1.0, 1.0, (n, steps, 4))
    ref = oracle.replay(actions)
    ours = our_replay(env, starts, actions)
    ref_obs = {k: np.concatenate([ref0[k][:, None], ref[k]], axis=1)
               for k in ("observation", "achieved_goal", "desired_goal")}
    return ours, ref_obs, ref0


@pytest.mark.parametrize("task", TASKS)
def test_observation_tracking(task, oracle, fetch_envs):
    env = fetch_envs[task]
    ours, ref, _ = tracking_run(env, oracle, task)
    # the reset observation is a function of the matched state: exact up to float32
    np.testing.assert_allclose(ours["observation"][:, 0], ref["observation"][:, 0], atol=1e-5)
    np.testing.assert_allclose(ours["desired_goal"], ref["desired_goal"], atol=1e-6)
    dev = group_deviations(ours["observation"], ref["observation"])
    dev["achieved_goal"] = np.abs(ours["achieved_goal"] - ref["achieved_goal"]).max(axis=-1)
    tol = dict(MEDIAN_TOL[task], achieved_goal=MEDIAN_TOL[task]["position"])
    step1_grip = float(np.abs(ours["observation"][:, 1, :3] - ref["observation"][:, 1, :3]).max())
    print(f"\n{task}: max abs deviation over {TRACK_ENVS} envs x {TRACK_STEPS} steps; step-1 grip {step1_grip:.2e}")
    failures = []
    for name, d in dev.items():
        s = summarize(d)
        print(f"  {name:16s} step1 {s['step1']:.2e}  median {s['median']:.2e} (tol {tol[name]:.1e})  "
              f"max {s['max']:.2e}")
        if not s["median"] <= tol[name]:
            failures.append(f"{name} median {s['median']:.3g} > {tol[name]}")
        if name in MAX_TOL and not s["max"] <= MAX_TOL[name]:
            failures.append(f"{name} max {s['max']:.3g} > {MAX_TOL[name]}")
    if not step1_grip <= STEP1_GRIP_TOL:
        failures.append(f"step-1 grip {step1_grip:.3g} > {STEP1_GRIP_TOL}")
    assert not failures, f"{task}: " + "; ".join(failures)


# -- start distribution ------------------------------------------------------------------

SAMPLE_N = 1000
SAMPLE_SEED = 5000
@pytest.mark.parametrize("task", TASKS)
def test_start_distribution(task, oracle, fetch_envs):
    env = fetch_envs[task]
    m = env.physics.mj_model
    ref = oracle.sample(f"{task}-v4", SAMPLE_N, SAMPLE_SEED)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(SAMPLE_SEED), SAMPLE_N))
    goal = np.asarray(states.task.goal, np.float64)
    qpos = np.asarray(states.task.start.qpos, np.float64)
    grip = np.asarray(env.initial_gripper_xpos, np.float64)
    ref_grip = ref["initial_gripper_xpos"]
    assert np.ptp(ref_grip, axis=0).max() == 0.0  # one settled start per task
    print(f"\n{task}: {SAMPLE_N} starts each; initial gripper ours {grip.round(4)} ref {ref_grip[0].round(4)}")
    # The anchors differ by the settle (see the tracking notes): the unmodified XML in
    # MuJoCo 4.0.1 settles where we do (Push 1.363 vs 1.346 in 3.3.7, Slide 1.013 vs
    # 0.993 in x; Reach and PickAndPlace, whose fingers stay off the table, agree to
    # 3e-5). Bound: 2.5 cm.
    np.testing.assert_allclose(grip, ref_grip[0], atol=0.025)
    failures: list[str] = []
    compare_samples("goal-grip xy", goal[:, :2] - grip[:2], ref["goal"][:, :2] - ref_grip[:, :2], failures)
    if env.task.has_object:
        ref_h = ref["height_offset"][0]
        print(f"  height_offset ours {float(env.height_offset):.5f} ref {ref_h:.5f}")
        # Push/PickAndPlace 0.42489 vs 0.42470 (also the XML in 4.0.1: version);
        # Slide 0.42000 vs 0.41354: the 3.3.7 cylinder sinks (tracking notes). 1 cm.
        assert abs(float(env.height_offset) - ref_h) < 0.01
        compare_samples("goal z-height", goal[:, 2] - float(env.height_offset), ref["goal"][:, 2] - ref_h, failures)
        names = [str(n) for n in ref["joint_names"]]
        ref_adr = int(ref["jnt_qposadr"][names.index("object0:joint")])
        adr = int(m.jnt_qposadr[m.joint("object0:joint").id])
        obj, ref_obj = qpos[:, adr : adr + 2] - grip[:2], ref["qpos"][:, ref_adr : ref_adr + 2] - ref_grip[:, :2]
        compare_samples("object-grip xy", obj, ref_obj, failures)
        d, ref_d = np.linalg.norm(obj, axis=1), np.linalg.norm(ref_obj, axis=1)
        print(f"  object-grip distance min ours {d.min():.4f} ref {ref_d.min():.4f}")
        if d.min() < 0.1 - 1e-6 or ref_d.min() < 0.1 - 1e-6:
            failures.append(f"object within 0.1 of the gripper: ours {d.min()} ref {ref_d.min()}")
        if env.task.target_in_the_air:  # half the goals lifted by U(0, 0.45)
            lift, ref_lift = goal[:, 2] - float(env.height_offset), ref["goal"][:, 2] - ref_h
            up, ref_up = lift > 1e-6, ref_lift > 1e-9
            p = 0.5 * (up.mean() + ref_up.mean())
            tol = 5.0 * np.sqrt(p * (1 - p) * 2 / SAMPLE_N)
            print(f"  lifted fraction ours {up.mean():.3f} ref {ref_up.mean():.3f} tol {tol:.3f}")
            if abs(up.mean() - ref_up.mean()) > tol:
                failures.append(f"lifted fraction ours {up.mean()} ref {ref_up.mean()}")
            compare_samples("lift (lifted)", lift[up], ref_lift[ref_up], failures)
    else:
        compare_samples("goal-grip z", goal[:, 2] - grip[2], ref["goal"][:, 2] - ref_grip[:, 2], failures)
    assert not failures, f"{task}: " + "; ".join(failures)


# -- expert success -------------------------------------------------------------------------

EXPERT_SEED = 7000
# Allowed true difference of success rates: 5 points, except Slide. Measured (seed 7000,
# 200 episodes from the oracle's starts, our expert in lockstep): the reference 0.255,
# the unmodified reference XML stepped the reference's way in MuJoCo 4.0.1 0.355, ours
# 0.370 (48 episodes discordant between the two MuJoCo versions, 19 between 4.0.1 and
# us). The Slide gap is the 3.3.7 puck (sunk 6.5 mm, rocking; tracking notes), not our
# model edits, so Slide gets 15 points. PickAndPlace 0.990 / 0.975 / 0.965 and Push
# 0.920 / 0.885 / 0.915 agree within 5.
SUCCESS_MARGIN = {"FetchReach": 0.05, "FetchPush": 0.05, "FetchPickAndPlace": 0.05, "FetchSlide": 0.15}


def oracle_expert(oracle: Oracle, task: str, n: int, seed: int, steps: int = 50):
    """Our expert in lockstep in the reference: n episodes of ``steps``; returns the
    final-step success (n,) and the oracle's reset reply (for matched starts)."""
    policy = jax.jit(jax.vmap(experts.get(task)))
    keys = jax.random.split(jax.random.key(seed), n)
    ref0 = obs = oracle.reset(f"{task}-v4", n, seed)
    for _ in range(steps):
        action = policy({k: jnp.asarray(obs[k], jnp.float32)
                         for k in ("observation", "desired_goal", "achieved_goal")}, keys)
        obs = oracle.step(np.asarray(action, np.float64))
    return obs["is_success"], ref0


def our_expert_from(env, task: str, starts: core.EpisodeStart, seed: int) -> np.ndarray:
    """Our expert from given starts (the paired comparison); final-step success (n,)."""
    policy = experts.get(task)
    keys = jax.random.split(jax.random.key(seed), starts.goal.shape[0])

    def one(start, key):
        s0 = env.reset_to(start, key)
        last = jax.lax.fori_loop(0, env.episode_length, lambda _, s: env.step(s, policy(s.obs, key)), s0)
        return last.metrics["success"]

    return np.asarray(jax.jit(jax.vmap(one))(starts, keys))


def expert_check(task, oracle, env, n_oracle: int, n_ours: int) -> None:
    ref_succ, ref0 = oracle_expert(oracle, task, n_oracle, EXPERT_SEED)
    paired = our_expert_from(env, task, matched_starts(env, ref0), EXPERT_SEED)
    ours = experts.evaluate(env, experts.get(task), jax.random.key(EXPERT_SEED), n_ours)
    p_ref, p_paired = float(ref_succ.mean()), float(paired.mean())
    # Unpaired (our sampler vs the reference's): binomial standard error of the
    # difference from the pooled rate, 3 of them (one-sided ~1e-3) on top of the margin.
    pool = (p_ref * n_oracle + ours * n_ours) / (n_oracle + n_ours)
    se = np.sqrt(max(pool * (1 - pool), 0.5 / n_oracle) * (1 / n_oracle + 1 / n_ours))
    tol = SUCCESS_MARGIN[task] + 3 * se
    # Paired (the same starts, so only the physics differ): the difference of rates is
    # the mean of per-episode differences in {-1, 0, 1}; its standard error comes from
    # the discordant episodes.
    diff = paired - ref_succ
    se_paired = max(float(diff.std()), 1.0 / n_oracle) / np.sqrt(n_oracle)
    tol_paired = SUCCESS_MARGIN[task] + 3 * se_paired
    print(f"\n{task}: expert success oracle {p_ref:.3f} (n={n_oracle}), ours on the same starts {p_paired:.3f} "
          f"(discordant {int(np.abs(diff).sum())}; tol {tol_paired:.3f}), "
          f"ours evaluate {ours:.3f} (n={n_ours}; tol {tol:.3f})")
    assert abs(p_paired - p_ref) <= tol_paired, f"{task} paired: ours {p_paired} oracle {p_ref} > {tol_paired:.3f}"
    assert abs(ours - p_ref) <= tol, f"{task}: ours {ours} oracle {p_ref} > {tol:.3f}"


@pytest.mark.parametrize("task", TASKS)
def test_expert_success(task, oracle, fetch_envs):
    expert_check(task, oracle, fetch_envs[task], n_oracle=100, n_ours=200)


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_expert_success_large(task, oracle, fetch_envs):
    expert_check(task, oracle, fetch_envs[task], n_oracle=500, n_ours=1000)
