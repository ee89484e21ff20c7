"""Fetch v4 tasks on native physics: spec, observation meaning, rewards, resets, exact
replay, expert floors, demonstrations. (Reference parity: tests/test_fetch_oracle.py.)"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from gymnasium_robotics.utils import rotations

import mjxrl
from mjxrl import cli, core, demos, experts, physics, wrappers
from mjxrl.envs import fetch

TASKS = tuple(fetch.TASKS)


@pytest.fixture(scope="module")
def envs():
    return {name: mjxrl.make(name, impl="native") for name in TASKS}


def _random_rollout(env, steps: int, seed: int = 0, num: int = 4):
    """``num`` episodes of ``steps`` random actions: the start states and the states per step."""
    keys = jax.random.split(jax.random.PRNGKey(seed), num)
    actions = jax.random.uniform(jax.random.PRNGKey(seed + 1), (steps, num, 4), minval=-1.0, maxval=1.0)

    @jax.jit
    def run(keys, actions):
        start = jax.vmap(env.reset)(keys)

        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, s

        return start, jax.lax.scan(body, start, actions)[1]

    start, traj = run(keys, actions)
    return start, traj, actions


def test_spec_constants(envs):
    for name, env in envs.items():
        m = env.physics.mj_model
        assert env.physics.n_substeps == 20 and m.opt.timestep == pytest.approx(0.002)
        assert env.dt == pytest.approx(0.04) and env.episode_length == 50 and env.action_size == 4
        assert not any(m.joint(i).name.startswith("robot0:slide") for i in range(m.njnt)), "fixed base"
        assert m.nu == (2 if name == "FetchPickAndPlace" else 0)
        size = 10 if name == "FetchReach" else 25
        shapes = env.observation_shapes()
        assert shapes == {"state": (size + 3,), "observation": (size,), "achieved_goal": (3,), "desired_goal": (3,),
                          "object": (3 if name == "FetchReach" else 6,)}
    t = fetch.TASKS
    assert [t[n].block_gripper for n in TASKS] == [True, True, False, True]
    assert t["FetchSlide"].target_offset == (0.4, 0.0, 0.0) and t["FetchSlide"].target_range == 0.3
    assert t["FetchSlide"].obj_range == 0.1 and t["FetchPickAndPlace"].target_in_the_air
    assert all(t[n].distance_threshold == 0.05 for n in TASKS)


def _host_data(env, data) -> mujoco.MjData:
    """A host MjData at the native state, fully forwarded."""
    m = env.physics.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, physics.mj_state(env.physics, data), mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(m, d)
    return d


def _site_velocity(m, d, name: str) -> np.ndarray:
    v = np.zeros(6)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, m.site(name).id, v, 0)
    return v  # (angular, linear), world frame


@pytest.mark.parametrize("name", ["FetchReach", "FetchPush", "FetchPickAndPlace"])
def test_observation_meaning(envs, name):
    """Every slice of the observation is what the reference computes, from MuJoCo itself."""
    env = envs[name]
    _, traj, _ = _random_rollout(env, steps=6)
    state = jax.tree.map(lambda x: x[-1, 0], traj)
    m, d = env.physics.mj_model, _host_data(env, state.data)
    dt = 0.04
    grip = d.site("robot0:grip").xpos
    grip_v = _site_velocity(m, d, "robot0:grip")[3:] * dt
    fingers = [d.joint(f"robot0:{s}_gripper_finger_joint") for s in "rl"]
    parts = [grip]
    if name != "FetchReach":
        obj = d.site("object0").xpos
        obj_v = _site_velocity(m, d, "object0") * dt
        parts += [obj, obj - grip]
    parts += [[f.qpos[0] for f in fingers]]
    if name != "FetchReach":
        parts += [rotations.mat2euler(d.site("object0").xmat.reshape(3, 3)), obj_v[3:] - grip_v, obj_v[:3]]
    parts += [grip_v, [f.qvel[0] * dt for f in fingers]]
    expected = np.concatenate([np.ravel(p) for p in parts])
    np.testing.assert_allclose(np.asarray(state.obs["observation"]), expected, atol=2e-5, rtol=1e-5)
    achieved = d.site("robot0:grip" if name == "FetchReach" else "object0").xpos
    np.testing.assert_allclose(state.obs["achieved_goal"], achieved, atol=1e-5)
    np.testing.assert_array_equal(state.obs["state"],
                                  np.concatenate([state.obs["observation"], state.obs["desired_goal"]]))
    offsets = [achieved - np.asarray(state.obs["desired_goal"])] + ([] if name == "FetchReach" else [achieved - grip])
    np.testing.assert_allclose(state.obs["object"], np.concatenate(offsets), atol=1e-5)
    if name != "FetchPickAndPlace":
        assert np.all(np.asarray(state.obs["observation"])[[3, 4] if name == "FetchReach" else [9, 10]] == 0), (
            "fingers pinned")


def test_reward_and_success_at_threshold(envs):
    env = envs["FetchPush"]
    dense = mjxrl.make("FetchPush", reward_type="dense")
    goal = jnp.zeros(3)
    inside, outside = jnp.array([0.0499, 0.0, 0.0]), jnp.array([0.0501, 0.0, 0.0])
    assert float(env.compute_reward(inside, goal)) == 0.0 and float(env.is_success(inside, goal)) == 1.0
    assert float(env.compute_reward(outside, goal)) == -1.0 and float(env.is_success(outside, goal)) == 0.0
    assert float(dense.compute_reward(outside, goal)) == pytest.approx(-0.0501)
    with pytest.raises(ValueError, match="reward_type.*'sparse', 'dense'"):
        mjxrl.make("FetchPush", reward_type="shaped")


@pytest.mark.parametrize("name", TASKS)
def test_reset_ranges(envs, name):
    env, task = envs[name], fetch.TASKS[name]
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), 512))
    anchor = np.asarray(env.initial_gripper_xpos)
    goal = np.asarray(states.task.goal) - anchor - np.asarray(task.target_offset)
    r = task.target_range
    assert np.all(np.abs(goal[:, :2]) <= r + 1e-6) and np.all(np.abs(goal[:, :2]).max(axis=0) > 0.9 * r)
    if not task.has_object:
        assert np.all(np.abs(goal[:, 2]) <= r + 1e-6)
        return
    lift = np.asarray(states.task.goal)[:, 2] - float(env.height_offset)
    if task.target_in_the_air:
        in_air = lift > 0
        assert 0.4 < in_air.mean() < 0.6 and lift.max() <= 0.45 and lift.max() > 0.4
    else:
        np.testing.assert_allclose(lift, 0.0, atol=1e-6)
    obj = np.asarray(states.obs["achieved_goal"])[:, :2] - anchor[:2]
    assert (np.all(np.abs(obj) <= task.obj_range + 2e-3)
            and np.all(np.linalg.norm(obj, axis=1) >= fetch.OBJECT_MIN_DIST - 2e-3))


def test_episodes_truncate_at_50(envs):
    env = wrappers.VecEnv(envs["FetchReach"], 2)
    state = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for t in range(50):
        state = step(state, jnp.zeros((2, 4)))
        assert bool(state.truncated.all()) == (t == 49) and not bool(state.terminated.any())


@pytest.mark.parametrize("name", ["FetchPush", "FetchPickAndPlace"])
def test_exact_reset_replays_episode(envs, name):
    env = envs[name]
    start, traj, actions = _random_rollout(env, steps=15, seed=5, num=3)
    replay_start = jax.vmap(env.reset_to)(start.task.start, start.key)

    def replay(s, acts):
        return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a),) * 2, s, acts)[1]

    again = jax.jit(replay)(replay_start, actions)
    np.testing.assert_array_equal(np.asarray(again.obs["observation"]), np.asarray(traj.obs["observation"]))
    np.testing.assert_array_equal(np.asarray(again.data.state), np.asarray(traj.data.state))


EXPERT_FLOORS = {"FetchReach": 0.99, "FetchPush": 0.9, "FetchPickAndPlace": 0.9, "FetchSlide": 0.3}


@pytest.mark.parametrize("name", TASKS)
def test_expert_success_floor(envs, name):
    rate = experts.evaluate(envs[name], experts.get(envs[name]), jax.random.PRNGKey(11), 300)
    assert rate >= EXPERT_FLOORS[name], f"{name} expert success {rate:.3f} < {EXPERT_FLOORS[name]}"


def test_unknown_expert_lists_valid():
    with pytest.raises(ValueError, match="FetchPush"):
        experts.get("CheetahRun")


@pytest.fixture(scope="module")
def reach_demos(envs):
    return demos.collect(envs["FetchReach"], 12, filter_trivial=True, seed=0, batch=64, verbose=False)


def test_demos_filter_and_contents(envs, reach_demos):
    data, counts = reach_demos
    assert len(data) == 12 and counts["kept"] == 12 and counts["total"] >= 12 and data.success.all()
    first = {k: v[:, 0] for k, v in data.obs.items()}
    assert not demos.trivial("FetchReach", first).any()
    assert np.all(np.linalg.norm(first["achieved_goal"] - first["desired_goal"], axis=1) >= 0.2)
    assert data.obs["observation"].shape == (12, 51, 10) and data.actions.shape == (12, 50, 4)
    np.testing.assert_array_equal(data.start["goal"], first["desired_goal"])


def test_demo_replays_from_its_start(envs, reach_demos):
    env, (data, _) = envs["FetchReach"], reach_demos
    state = env.reset_to(data.episode_start(0), jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for t in range(10):
        state = step(state, jnp.asarray(data.actions[0, t]))
        np.testing.assert_array_equal(np.asarray(state.obs["observation"]), data.obs["observation"][0, t + 1])


def test_demos_round_trip_and_errors(tmp_path, envs, reach_demos):
    data, _ = reach_demos
    path = demos.save(data, tmp_path / "reach.npz")
    back = demos.load(path, env=envs["FetchReach"])
    assert back.env_id == "FetchReach" and len(back) == len(data)
    for k in data.obs:
        np.testing.assert_array_equal(back.obs[k], data.obs[k])
    np.testing.assert_array_equal(back.actions, data.actions)
    np.testing.assert_array_equal(back.start["qpos"], data.start["qpos"])
    with pytest.raises(ValueError, match="holds FetchReach demos, not FetchPush"):
        demos.load(path, env_id="FetchPush")
    with pytest.raises(ValueError, match="holds FetchReach demos, not FetchPush"):
        demos.load(path, env=envs["FetchPush"])  # the env's own id
    mislabelled = demos.save(dataclasses.replace(data, env_id="FetchPush"), tmp_path / "mislabelled.npz")
    with pytest.raises(ValueError, match="observation '(object|observation|state)' has shape"):
        demos.load(mislabelled, env=envs["FetchPush"])
    with pytest.raises(FileNotFoundError, match="mjxrl demos collect"):
        demos.load(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    np.savez(bad, actions=np.zeros((2, 50, 4)))
    with pytest.raises(ValueError, match="not a readable mjxrl demos file"):
        demos.load(bad)
    train, test = demos.split(data, 0.25, seed=1)
    train2, test2 = demos.split(data, 0.25, seed=1)
    assert len(test) == 3 and len(train) == 9
    np.testing.assert_array_equal(test.actions, test2.actions)
    assert not set(map(bytes, train.actions)) & set(map(bytes, test.actions))


@pytest.mark.parametrize("damage", ["empty", "truncated", "random", "text", "pickle"])
def test_damaged_demos_file_is_one_clear_error(tmp_path, reach_demos, damage):
    import pickle

    path = demos.save(reach_demos[0], tmp_path / "reach.npz")
    good = path.read_bytes()
    path.write_bytes({"empty": b"", "truncated": good[: len(good) // 2], "random": np.random.default_rng(0).bytes(4096),
                      "text": b"not demos", "pickle": pickle.dumps({"actions": [1, 2]})}[damage])
    with pytest.raises(ValueError) as exc:
        demos.load(path, env_id="FetchReach")
    message = str(exc.value)
    assert str(path) in message and "mjxrl demos collect" in message and "allow_pickle" not in message, message


def test_demo_cache_is_keyed_by_expert_version_and_rewritten_when_damaged(tmp_path, monkeypatch, envs, reach_demos,
                                                                         capsys):
    env, data = envs["FetchReach"], reach_demos[0]
    calls = []
    monkeypatch.setattr(demos, "collect", lambda *a, **k: (calls.append(a[1]) or data.select(np.arange(a[1])), {}))
    train, held_out = demos.cached_split(env, 6, 4, cache=tmp_path, verbose=False)
    assert calls == [10] and len(train) == 6 and len(held_out) == 4
    (path,) = tmp_path.glob("*.npz")
    version = experts.version(env)
    assert (path.name.startswith(f"FetchReach_10_seed0_{version}_")
            and demos.read_header(path)["expert_version"] == version)
    demos.cached_split(env, 6, 4, cache=tmp_path, verbose=False)
    assert calls == [10], "the cache is reused"
    path.write_bytes(path.read_bytes()[:100])  # e.g. a killed writer of an older mjxrl
    again, _ = demos.cached_split(env, 6, 4, cache=tmp_path, verbose=False)
    assert calls == [10, 10] and "collecting the demonstrations again" in capsys.readouterr().err
    np.testing.assert_array_equal(again.actions, train.actions)
    assert not [p for p in tmp_path.iterdir() if p != path], "written atomically: no temporary files left"
    # other observations (e.g. pixels on) are another cache file, not a rewrite of this one
    shapes = env.observation_shapes()
    monkeypatch.setattr(env, "observation_shapes", lambda: {**shapes, "pixels": (8, 8, 3)})
    demos.cached_split(env, 6, 4, cache=tmp_path, verbose=False)
    assert calls == [10, 10, 10] and len(list(tmp_path.glob("*.npz"))) == 2 and path.exists()
    # so is another model setting of the same task
    monkeypatch.setattr(env, "config",
                        dataclasses.replace(env.config, solver_iterations=env.config.solver_iterations + 1))
    demos.cached_split(env, 6, 4, cache=tmp_path, verbose=False)
    assert calls == [10, 10, 10, 10] and len(list(tmp_path.glob("*.npz"))) == 3


def test_cli_demos_collect(tmp_path, capsys):
    out = tmp_path / "demos.npz"
    assert cli.main(["demos", "collect", "FetchReach", "--episodes", "4", "--batch", "64", "--out", str(out)]) == 0
    assert "kept 4/" in capsys.readouterr().out
    assert len(demos.load(out, env_id="FetchReach")) == 4
    assert cli.main(["demos", "collect", "CheetahRun", "--episodes", "4", "--out", str(out)]) == 2


def test_episode_start_is_core_type(envs):
    start = envs["FetchPush"].sample_start(jax.random.PRNGKey(0))
    assert isinstance(start, core.EpisodeStart) and start.qpos.shape == (envs["FetchPush"].physics.mj_model.nq,)


def test_native_agrees_with_mjx_jax_on_reach(envs):
    """MJX-JAX vs native on FetchReach (no contacts: the arm, the mocap weld and the torso
    limit), 10 random steps from the same starts. Measured: 5e-4 after one step, 3.8e-3
    after ten (float32 MJX vs float64 MuJoCo on a stiff weld; the torso starts 3.7 cm
    inside its limit, as in the reference). Contact-rich tasks are measured in
    benchmarks/notes/backend_agreement.md (MJX-JAX compiles too slowly on this CPU for CI)."""
    native_env, jax_env = envs["FetchReach"], mjxrl.make("FetchReach", impl="jax")
    keys = jax.random.split(jax.random.PRNGKey(2), 4)
    actions = jax.random.uniform(jax.random.PRNGKey(3), (10, 4, 4), minval=-1.0, maxval=1.0)
    out = {}
    for name, env in (("native", native_env), ("jax", jax_env)):

        def run(keys, actions, env=env):
            start = jax.vmap(env.reset)(keys)
            return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a),) * 2, start, actions)[1].obs["observation"]

        out[name] = np.asarray(jax.jit(run)(keys, actions))
    diff = np.abs(out["native"] - out["jax"]).max(axis=(1, 2))
    assert diff[0] < 2e-3 and diff.max() < 1e-2, diff
