"""Jaco scripted expert and demonstrations (native physics on the CPU, fixed seeds).

Floors: the JacoLift expert reached the lift stage (and held it to the end) in 100 of
100 episodes (seed 0, ``benchmarks/results/cpu-2core/expert_success-jaco.json``), so 8
episodes with at least 7 lifting leave room for a ~10 % rate drop before failing.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flagged_process
import mjxrl
from mjxrl import demos, experts, rollout
from mjxrl.envs import jaco, jaco_kinematics


@pytest.fixture(scope="module")
def lift():
    return mjxrl.make("JacoLift", impl="native", pixels=False)


def test_forward_kinematics_matches_mujoco(lift):
    kin = jaco_kinematics.jaco_kinematics(lift.physics.mj_model)

    @jax.jit
    def both(key):
        s = lift.reset(key)
        return jaco_kinematics.jaco_forward(kin, s.data.qpos[lift._arm_qpos]), s

    for seed in range(3):
        (site, mat, jac), s = both(jax.random.PRNGKey(seed))
        np.testing.assert_allclose(site, s.data.site_xpos[lift._tcp], atol=1e-5)
        np.testing.assert_allclose(mat.ravel(), s.data.site_xmat[lift._tcp], atol=1e-5)
        assert jac.shape == (6, 6)


def test_registered():
    assert {"JacoLift", "JacoStack", "JacoClear"} <= set(experts.available())


def test_expert_lifts_the_block(lift):
    policy = experts.get(lift)
    *_, metrics = jax.jit(lambda k: rollout.expert_episodes(lift, policy, k, 8))(jax.random.PRNGKey(0))
    max_stage = np.asarray(metrics["max_stage"][:, -1])
    assert (max_stage == 2).sum() >= 7, max_stage
    assert np.asarray(metrics["success"][:, -1]).sum() >= 7


@pytest.fixture(scope="module")
def lift_demos():
    env = mjxrl.make("JacoLift", impl="native", pixels=False, randomise=True)
    data, counts = demos.collect(env, 2, seed=0, batch=4, verbose=False)
    return env, data, counts


def test_demos_hold_full_start_and_stages(lift_demos):
    env, data, counts = lift_demos
    assert len(data) == 2 and data.success.all() and counts["total"] >= 2
    assert {"qpos", "qvel", "block_half", "params.geom_size", "params.actuator_gainprm"} <= set(data.start)
    stage = data.metrics["stage"]
    assert stage.shape == (2, env.episode_length) and stage[:, -1].min() == 2
    np.testing.assert_array_equal(data.metrics["max_stage"], np.maximum.accumulate(stage, axis=1))
    assert "pixels" not in data.obs


def test_demos_round_trip_and_exact_replay(tmp_path, lift_demos):
    env, data, _ = lift_demos
    path = demos.save(data, tmp_path / "lift.npz")
    back = demos.load(path, env=env)
    for name in ("start", "obs", "metrics"):
        a, b = getattr(data, name), getattr(back, name)
        assert set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a)
    assert np.array_equal(back.actions, data.actions)

    @jax.jit
    def replay(start, actions):
        s0 = env.reset_to(start, jax.random.PRNGKey(0))
        _, obs = jax.lax.scan(lambda s, a: (lambda n: (n, n.obs))(env.step(s, a)), s0, actions)
        return jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest]), s0.obs, obs)

    for i in range(len(back)):
        start = back.episode_start(i, env)
        assert isinstance(start, jaco.JacoStart)
        obs = jax.device_get(replay(start, jnp.asarray(back.actions[i])))
        for k, v in obs.items():
            np.testing.assert_array_equal(v, back.obs[k][i], err_msg=k)  # bit-exact on native


def test_start_mismatch_is_one_clear_error(lift_demos):
    _, data, _ = lift_demos
    with pytest.raises(ValueError, match="collect the demos again"):
        data.episode_start(0, mjxrl.make("JacoLift", impl="native", pixels=False))  # not randomised: no params


def test_old_format_fetch_file_still_loads(tmp_path):
    """A file written before starts were generalised (start qpos/qvel/goal, no metrics)."""
    env = mjxrl.make("FetchReach", impl="native")
    n, t = 2, env.episode_length
    starts = jax.vmap(env.sample_start)(jax.random.split(jax.random.PRNGKey(0), n))
    shapes = env.observation_shapes()
    arrays = {f"start/{k}": np.asarray(getattr(starts, k)) for k in ("qpos", "qvel", "goal")}
    arrays.update({f"obs/{k}": np.zeros((n, t + 1, *s), np.float32) for k, s in shapes.items()})
    arrays.update(actions=np.zeros((n, t, env.action_size), np.float32), rewards=np.zeros((n, t), np.float32),
                  success=np.ones(n, bool))
    header = {"format": 1, "env_id": "FetchReach", "episodes": n,
              "shapes": {k: list(v.shape[1:]) for k, v in arrays.items()}}
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    path = tmp_path / "old.npz"
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)
    data = demos.load(path, env=env)
    assert data.metrics == {} and len(data) == n
    for start in (data.episode_start(1), data.episode_start(1, env)):
        assert isinstance(start, mjxrl.core.EpisodeStart)
        np.testing.assert_array_equal(start.goal, arrays["start/goal"][1])
    env.reset_to(data.episode_start(0, env), jax.random.PRNGKey(0))


def _native_grasp() -> tuple[np.ndarray, np.ndarray]:
    """One closed-loop native JacoLift expert episode (seed 0): its actions and the block's height."""
    native = mjxrl.make("JacoLift", impl="native", pixels=False)
    policy = experts.get(native)

    @jax.jit
    def closed_loop(k):
        def body(s, kk):
            a = policy(s.obs, kk)
            s = native.step(s, a)
            return s, (a, s.data.qpos[native._block_qpos[0] + 2])

        return jax.lax.scan(body, native.reset(k), jax.random.split(k, native.episode_length))[1]

    return jax.device_get(closed_loop(jax.random.PRNGKey(0)))


def _mjx_block_heights(actions: list) -> list:
    """The block's height when ``actions`` run open loop on MJX-JAX from the same start (B = 1)."""
    env = mjxrl.make("JacoLift", impl="jax", pixels=False)

    @jax.jit
    def open_loop(k, acts):
        def body(s, a):
            s = env.step(s, a)
            return s, s.data.qpos[env._block_qpos[0] + 2]

        return jax.lax.scan(body, env.reset(k), acts)[1]

    return np.asarray(open_loop(jax.random.PRNGKey(0), jnp.asarray(actions, jnp.float32))).tolist()


def test_native_grasp_replays_in_mjx_jax():
    """The expert's native controls, open loop on MJX-JAX: the block's centre ends >= 0.15 m
    above the table and its height stays within 2 mm of native's (measured 0.15 mm with the
    default 4 sphere fingertips; 4.9 mm with capsule fingertips, whose shallow contacts
    MJX-JAX's capsule-box test drops, ``python -m benchmarks.contact_parity``). The MJX side
    runs in a process with XLA's CPU fusion emitters off (``tests/flagged_process.py``)."""
    actions, z_native = _native_grasp()
    z_mjx = np.asarray(flagged_process.call("test_jaco_expert", "_mjx_block_heights", np.asarray(actions).tolist()))
    assert z_native[-1] >= 0.15 and z_mjx[-1] >= 0.15
    np.testing.assert_allclose(z_mjx, z_native, atol=2e-3)
