"""HandReach v3 on native physics: spec, observation and goal layout, the 15-d threshold,
control mapping, coupled joints, exact replay, expert floor, demonstrations, and
native vs MJX-JAX agreement. (Reference parity: tests/test_hand_oracle.py.)"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import mjxrl
from mjxrl import cli, demos, experts, wrappers
from mjxrl.envs import shadow_hand


@pytest.fixture(scope="module")
def env():
    return mjxrl.make("HandReach", impl="native")


def _random_rollout(env, steps: int, seed: int = 0, num: int = 4):
    keys = jax.random.split(jax.random.PRNGKey(seed), num)
    actions = jax.random.uniform(jax.random.PRNGKey(seed + 1), (steps, num, 20), minval=-1.0, maxval=1.0)

    @jax.jit
    def run(keys, actions):
        start = jax.vmap(env.reset)(keys)
        return start, jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a),) * 2, start, actions)[1]

    start, traj = run(keys, actions)
    return start, traj, actions


def test_spec_and_model_edits(env):
    m = env.physics.mj_model
    assert (m.nq, m.nv, m.nu, m.ntendon, int(m.tendon_limited.sum())) == (24, 24, 20, 44, 44)
    assert all(m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
    assert env.action_size == 20 and env.dt == pytest.approx(0.04) and env.physics.n_substeps == 20
    assert env.episode_length == 50
    assert not m.geom_contype.any() and not m.geom_conaffinity.any() and not m.geom_margin.any()
    assert m.npair == 0 and m.nsensor == 0
    assert mjxrl.make("HandReach", impl="native", finger_contacts=True).physics.mj_model.npair == 19
    assert env.observation_shapes() == {"observation": (63,), "achieved_goal": (15,), "desired_goal": (15,),
                                        "state": (78,)}
    # the start is the reference's DEFAULT_INITIAL_QPOS, at rest
    for name, value in shadow_hand.DEFAULT_INITIAL_QPOS.items():
        assert float(env.initial_qpos[m.jnt_qposadr[m.joint(name).id]]) == pytest.approx(value, abs=1e-6)
    assert not np.asarray(env.initial_qvel).any()


def test_observation_layout(env):
    _, traj, _ = _random_rollout(env, steps=3)
    data, obs = traj.data, traj.obs
    o = np.asarray(obs["observation"])
    np.testing.assert_array_equal(o[..., :24], np.asarray(data.qpos))
    np.testing.assert_array_equal(o[..., 24:48], np.asarray(data.qvel))  # as-is, not x dt
    m = env.physics.mj_model
    tips = np.stack([np.asarray(data.site_xpos)[..., m.site(s).id, :] for s in shadow_hand.FINGERTIPS], axis=-2)
    np.testing.assert_array_equal(o[..., 48:], tips.reshape(*tips.shape[:-2], 15))
    np.testing.assert_array_equal(np.asarray(obs["achieved_goal"]), o[..., 48:])
    np.testing.assert_array_equal(np.asarray(obs["state"]), np.concatenate([o, np.asarray(obs["desired_goal"])], -1))
    # qpos order is the model's joint order, which the reference reads by name in the same order
    assert [m.joint(j).name for j in range(m.njnt)] == list(shadow_hand.DEFAULT_INITIAL_QPOS)


def test_threshold_on_the_whole_15d_norm(env):
    goal = jnp.zeros(15)
    # each tip within 1 cm, but the 15-d norm above it: a failure
    spread = jnp.zeros(15).at[0].set(0.008).at[3].set(0.008)
    assert float(env.is_success(spread, goal)) == 0.0 and float(env.compute_reward(spread, goal)) == -1.0
    close = jnp.zeros(15).at[0].set(0.006).at[3].set(0.006)  # norm 0.0085
    assert float(env.is_success(close, goal)) == 1.0 and float(env.compute_reward(close, goal)) == 0.0
    dense = mjxrl.make("HandReach", impl="native", reward_type="dense")
    assert float(dense.compute_reward(spread, goal)) == pytest.approx(-0.008 * np.sqrt(2), rel=1e-6)
    with pytest.raises(ValueError, match="valid: 'sparse', 'dense'"):
        mjxrl.make("HandReach", reward_type="shaped")


def test_goal_sampling(env):
    goals = np.asarray(jax.jit(jax.vmap(env.sample_goal))(jax.random.split(jax.random.PRNGKey(3), 4000)))
    init = np.asarray(env.initial_goal)
    moved = np.linalg.norm((goals - init).reshape(-1, 5, 3), axis=-1) > 1e-6
    initial = ~moved.any(axis=1)
    assert abs(initial.mean() - 0.1) < 5 * np.sqrt(0.09 / 4000)
    others = goals[~initial].reshape(-1, 5, 3)
    mv = moved[~initial]
    assert mv[:, shadow_hand.THUMB].all() and (mv[:, :4].sum(axis=1) == 1).all()  # thumb + exactly one finger
    counts = mv[:, :4].mean(axis=0)
    np.testing.assert_allclose(counts, 0.25, atol=5 * np.sqrt(0.25 * 0.75 / len(others)))
    # the meeting point lies 5 mm past the thumb's goal on the line from its initial tip,
    # and the finger's goal is 5 mm short of the same point
    thumb, tinit = others[:, shadow_hand.THUMB], init.reshape(5, 3)[shadow_hand.THUMB]
    u = (thumb - tinit) / np.linalg.norm(thumb - tinit, axis=1, keepdims=True)
    meeting = thumb + shadow_hand.TIP_BACKOFF * u
    finger = others[np.arange(len(others)), mv[:, :4].argmax(axis=1)]
    np.testing.assert_allclose(np.linalg.norm(finger - meeting, axis=1), 0.005, atol=1e-5)
    offset = meeting - np.asarray(env.palm_xpos)
    np.testing.assert_allclose(offset.mean(axis=0), shadow_hand.MEETING_OFFSET, atol=5 * 0.005 / np.sqrt(len(offset)))
    np.testing.assert_allclose(offset.std(axis=0), 0.005, rtol=0.1)


def test_control_mapping(env):
    qpos = env.initial_qpos
    np.testing.assert_allclose(np.asarray(env.ctrl(qpos, jnp.zeros(20))), np.asarray(env.ctrl_centre), atol=1e-7)
    np.testing.assert_allclose(np.asarray(env.ctrl(qpos, jnp.ones(20))), np.asarray(env.ctrl_high), atol=1e-6)
    np.testing.assert_allclose(np.asarray(env.ctrl(qpos, -jnp.ones(20))), np.asarray(env.ctrl_low), atol=1e-6)
    rel = mjxrl.make("HandReach", impl="native", relative_control=True)
    m = rel.physics.mj_model
    a = jnp.zeros(20).at[m.actuator("robot0:A_FFJ2").id].set(0.1)
    ctrl = np.asarray(rel.ctrl(qpos, a))
    q = np.asarray(qpos)
    half = float(rel.ctrl_half_range[m.actuator("robot0:A_FFJ2").id])
    assert ctrl[m.actuator("robot0:A_FFJ2").id] == pytest.approx(q[m.joint("robot0:FFJ2").id] + 0.1 * half, abs=1e-6)
    # the coupled J1 actuator's relative centre adds the distal J0 (reference hand_env.py)
    j1 = m.actuator("robot0:A_FFJ1").id
    centre = q[m.joint("robot0:FFJ1").id] + q[m.joint("robot0:FFJ0").id]
    assert ctrl[j1] == pytest.approx(min(centre, float(rel.ctrl_high[j1])), abs=1e-6)


def test_coupled_distal_joints_follow(env):
    """The distal J0 joints have no actuator: the limited tendon T_xxJ1c keeps
    0.00705 J0 - 0.00805 J1 within +-0.001 (a soft limit: random targets push it to 1.5e-3)."""
    m = env.physics.mj_model
    _, traj, _ = _random_rollout(env, steps=20, seed=4)
    qpos = np.asarray(traj.data.qpos)
    actuated = {m.jnt_qposadr[m.actuator_trnid[i, 0]] for i in range(m.nu)}
    for f in shadow_hand.COUPLED_FINGERS:
        j0, j1 = m.joint(f"robot0:{f}J0").id, m.joint(f"robot0:{f}J1").id
        assert j0 not in actuated and j1 in actuated
        coupling = 0.00705 * qpos[..., j0] - 0.00805 * qpos[..., j1]
        assert np.abs(coupling).max() < 0.002, (f, np.abs(coupling).max())  # measured 1.5e-3
        assert np.ptp(qpos[..., j0]) > 0.3  # and J0 really moves with its J1


def test_episodes_truncate_at_50(env):
    venv = wrappers.VecEnv(env, 2)
    state = venv.reset(jax.random.PRNGKey(0))
    step = jax.jit(venv.step)
    for t in range(50):
        state = step(state, jnp.zeros((2, 20)))
        assert bool(state.truncated.all()) == (t == 49) and not bool(state.terminated.any())


def test_exact_reset_replays_episode(env):
    start, traj, actions = _random_rollout(env, steps=12, seed=5, num=3)
    replay_start = jax.vmap(env.reset_to)(start.task.start, start.key)
    again = jax.jit(lambda s, acts: jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a),) * 2, s,
                                                 acts)[1])(replay_start, actions)
    np.testing.assert_array_equal(np.asarray(again.obs["observation"]), np.asarray(traj.obs["observation"]))
    np.testing.assert_array_equal(np.asarray(again.task.goal), np.asarray(traj.task.goal))


EXPERT_FLOOR = 0.85  # 1000-episode rate 0.91 (experts.py); 200 episodes, fixed seed


def test_expert_success_floor(env):
    rate = experts.evaluate(env, experts.get(env), jax.random.PRNGKey(11), 200)
    assert rate >= EXPERT_FLOOR, f"HandReach expert success {rate:.3f} < {EXPERT_FLOOR}"


def test_expert_targets_match_under_relative_control(env):
    """The expert asks for the same actuator targets in either control mode (from the
    same observation); relative control itself cannot hold a curled distal joint (see
    mjxrl.envs.shadow_hand_expert), which is the reference's semantics, not the expert's."""
    rel = mjxrl.make("HandReach", impl="native", relative_control=True)
    p_abs, p_rel = experts.get(env), experts.get(rel)
    state = env.reset(jax.random.PRNGKey(1))
    a_rel = p_rel(state.obs, None)
    u_abs = np.asarray(env.ctrl(state.data.qpos, p_abs(state.obs, None)))
    u_rel = np.asarray(rel.ctrl(state.data.qpos, a_rel))
    reachable = np.abs(np.asarray(a_rel)) < 1.0  # saturated: more than half the range from the centre
    assert reachable.sum() >= 15
    np.testing.assert_allclose(u_rel[reachable], u_abs[reachable], atol=1e-5)


@pytest.fixture(scope="module")
def hand_demos(env):
    return demos.collect(env, 6, filter_trivial=True, seed=0, batch=16, verbose=False)


def test_demos_round_trip_and_replay(tmp_path, env, hand_demos):
    data, counts = hand_demos
    assert counts["trivial"] == 0  # no trivial-episode filter for HandReach
    assert len(data) == 6 and data.success.all()
    assert data.obs["observation"].shape == (6, 51, 63) and data.actions.shape == (6, 50, 20)
    assert data.start["goal"].shape == (6, 15)
    back = demos.load(demos.save(data, tmp_path / "hand.npz"), env=env)
    for k in data.obs:
        np.testing.assert_array_equal(back.obs[k], data.obs[k])
    np.testing.assert_array_equal(back.actions, data.actions)
    state = env.reset_to(back.episode_start(2), jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for t in range(8):
        state = step(state, jnp.asarray(back.actions[2, t]))
        np.testing.assert_array_equal(np.asarray(state.obs["observation"]), back.obs["observation"][2, t + 1])
    with pytest.raises(ValueError, match="holds HandReach demos, not FetchReach"):
        demos.load(tmp_path / "hand.npz", env_id="FetchReach")


def test_cli_demos_collect_hand(tmp_path, capsys, env):
    experts.get(env)  # calibration cached for the CLI's own env
    out = tmp_path / "hand.npz"
    assert cli.main(["demos", "collect", "HandReach", "--episodes", "3", "--batch", "8", "--out", str(out)]) == 0
    assert "kept 3/" in capsys.readouterr().out
    assert len(demos.load(out, env_id="HandReach")) == 3


def test_native_agrees_with_mjx_jax(env):
    """MJX-JAX vs native, 10 random-action steps from the same starts (no contacts:
    joint and tendon limits only). Measured on this CPU: joints 5.5e-6 rad after one
    step, 2.8e-5 after ten; tips 1.8e-7 m / 7.7e-7 m (float32 MJX vs float64 MuJoCo)."""
    jax_env = mjxrl.make("HandReach", impl="jax")
    keys = jax.random.split(jax.random.PRNGKey(2), 4)
    actions = jax.random.uniform(jax.random.PRNGKey(3), (10, 4, 20), minval=-1.0, maxval=1.0)
    out = {}
    for name, e in (("native", env), ("jax", jax_env)):

        def run(keys, actions, e=e):
            start = jax.vmap(e.reset)(keys)
            return jax.lax.scan(lambda s, a: (jax.vmap(e.step)(s, a),) * 2, start, actions)[1].obs["observation"]

        out[name] = np.asarray(jax.jit(run)(keys, actions))
    dq = np.abs(out["native"][..., :24] - out["jax"][..., :24]).max(axis=(1, 2))
    dtip = np.abs(out["native"][..., 48:] - out["jax"][..., 48:]).max(axis=(1, 2))
    print(f"\nHandReach native vs jax: joints {np.array2string(dq, precision=1)}\n"
          f" tips {np.array2string(dtip, precision=1)}")
    assert dq[0] < 1e-4 and dq.max() < 5e-4, dq
    assert dtip[0] < 1e-5 and dtip.max() < 1e-5, dtip
