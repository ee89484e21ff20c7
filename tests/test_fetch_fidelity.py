"""FetchPush's pushed object against the unmodified reference model on the same MuJoCo.

``benchmarks/fidelity.py`` decomposes mjxrl's gap to gymnasium-robotics into the MuJoCo version
and mjxrl's model edits (``envs.fetch.MODEL_EDITS``); this test keeps the edits' share from
growing, without the reference's own venv: the scripted expert's actions, recorded closed loop
on mjxrl's native physics, are replayed open loop in :class:`mjxrl.envs.fetch_reference.ReferenceFetch`
(the reference MJCF stepped the reference's way) from the same starts.

Tolerances (FetchPush, 32 episodes, seed 0; the object moves in every one):
* With only the fixed base applied to the reference model, the replay follows mjxrl's object
  exactly (measured 0.00 mm at the median and at the 75th percentile of the final distance):
  the collision set, the table-top plane, the margins, fused static bodies and the 10/10
  solver do not move the pushed object. Bound: 0.5 mm, and equal success.
* The reference model as shipped (base on slides, its mesh resting in the floor) ends the
  object a median 5-7 mm from mjxrl's (seeds 0 and 1), and its replays succeed 3-12 points
  less often; the MuJoCo version alone moves it a median 13 mm (the benchmark). Bounds:
  12 mm (about twice the measured, below the version's effect) and 20 points.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjxrl
from mjxrl import experts
from mjxrl.envs import fetch, fetch_reference

EPISODES, SEED = 32, 0


@pytest.fixture(scope="module")
def mjxrl_push():
    """mjxrl's closed-loop expert on native FetchPush: starts, actions, object track, success."""
    env = mjxrl.make("FetchPush", impl="native")
    policy = experts.get(env)
    keys = jax.random.split(jax.random.key(SEED), EPISODES)
    starts = jax.vmap(env.sample_start)(keys)

    def closed(start, key):
        s0 = env.reset_to(start, key)

        def body(s, _):
            a = policy(s.obs, key)
            n = env.step(s, a)
            return n, (a, n.obs["achieved_goal"])

        last, (acts, track) = jax.lax.scan(body, s0, None, length=env.episode_length)
        return acts, jnp.concatenate([s0.obs["achieved_goal"][None], track]), last.metrics["success"]

    acts, track, success = (np.asarray(x, np.float64) for x in jax.jit(jax.vmap(closed))(starts, keys))
    return env, starts, acts, track, success > 0.5


def _replay(env, starts, acts, edits):
    sim = fetch_reference.ReferenceFetch("FetchPush", EPISODES, edits)
    slides = np.broadcast_to(np.asarray(fetch.TASKS["FetchPush"].base_slides), (EPISODES, 3))
    qpos = np.concatenate([slides, np.asarray(starts.qpos, np.float64)], axis=1)
    qvel = np.concatenate([np.zeros((EPISODES, 3)), np.asarray(starts.qvel, np.float64)], axis=1)
    track = [sim.reset(qpos, qvel, np.asarray(starts.goal, np.float64), float(env.initial_time))["achieved_goal"]]
    for t in range(acts.shape[1]):
        track.append(sim.step(acts[:, t])["achieved_goal"])
    return np.stack(track, axis=1), sim.success()


def _final_distance(track, ref_track):
    moved = np.linalg.norm(ref_track - ref_track[:, :1], axis=-1).max(axis=1) > 0.01
    assert moved.sum() >= EPISODES // 2, "the expert should push the object in most episodes"
    return np.linalg.norm(track - ref_track, axis=-1)[moved, -1]


def test_edits_other_than_the_fixed_base_leave_the_pushed_object_as_it_is(mjxrl_push):
    env, starts, acts, track, success = mjxrl_push
    replica, replica_success = _replay(env, starts, acts, ("fixed_base",))
    d = _final_distance(replica, track)
    assert np.median(d) < 5e-4 and np.percentile(d, 75) < 5e-4, d
    assert np.array_equal(replica_success, success)


def test_the_reference_model_pushes_the_object_close_to_mjxrl(mjxrl_push):
    env, starts, acts, track, success = mjxrl_push
    replica, replica_success = _replay(env, starts, acts, ())
    d = _final_distance(replica, track)
    assert np.median(d) < 0.012, np.median(d)
    assert success.mean() - replica_success.mean() <= 0.2, (success.mean(), replica_success.mean())


def test_unknown_model_edit_is_an_error():
    with pytest.raises(ValueError, match="valid: fixed_base"):
        fetch.build_spec(fetch.TASKS["FetchPush"], fetch.FetchConfig(), ("fixed_bsae",))
