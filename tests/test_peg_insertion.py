"""PegInsertion: the string, the reward and termination, the camera, the scripted expert, demos.

Native physics throughout (the CPU path); MJX-JAX agreement is the test at the end (its MJX side in a subprocess).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flagged_process
from mjxrl import core, demos, experts, render
from mjxrl.envs import jaco, peg_insertion as peg

STRING_TOLERANCE = 1e-3  # metres a limited string may stretch under the swinging peg


def _env(string: str = "tendon", **kw):
    return core.make("PegInsertion", impl="native", pixels=False, string=string, **kw)


def _placed(env, tip, grip_offset=None):
    """A state with the peg upright, its tip at ``tip`` (world), the arm at its start pose or
    with the pinch site ``grip_offset`` from the tube (inverse kinematics)."""
    m = env.physics.mj_model
    arm = env.start_arm
    if grip_offset is not None:
        target = np.array([*env.config.tube_pos, 0.0]) + np.asarray(grip_offset)
        arm = jnp.asarray(jaco.solve_start_pose(m, target=tuple(target)), jnp.float32)
    qpos = env.hanging_qpos(arm)
    centre = jnp.asarray(tip, jnp.float32) + jnp.array([0.0, 0.0, peg.PEG_REACH])
    qpos = qpos.at[-7:].set(jnp.concatenate([centre, jnp.array([1.0, 0.0, 0.0, 0.0])]))
    return env.reset_to(peg.PegStart(qpos=qpos, qvel=jnp.zeros(m.nv)), jax.random.PRNGKey(0))


def test_config_errors_name_the_problem():
    with pytest.raises(ValueError, match="unknown string 'rope'; valid: tendon, chain"):
        core.make("PegInsertion", string="rope")
    with pytest.raises(ValueError, match="start_noise needs 6 sigmas"):
        core.make("PegInsertion", start_noise=(0.1,))
    with pytest.raises(ValueError, match="workspace_low must be below"):
        core.make("PegInsertion", workspace_low=(0.3, -0.2, 0.1))


@pytest.mark.parametrize("string", ["tendon", "chain"])
def test_string_holds_the_peg_within_its_length(string):
    """Random full-scale actions swing the peg hard; it never gets further from the anchor
    than the string allows, and a reset hangs it at rest, plumb, the string taut."""
    env = _env(string)
    key = jax.random.PRNGKey(1)

    @jax.jit
    def run(k):
        def one(kk):
            s = env.reset(kk)
            acts = jax.random.uniform(kk, (env.episode_length, 6), minval=-1.0, maxval=1.0)

            def body(s, a):
                s = env.step(s, a)
                return s, s.metrics["string_length"]

            return s.metrics["string_length"], jax.lax.scan(body, s, acts)[1], env.peg_tip(s.data) - env.grip(s.data)

        return jax.vmap(one)(jax.random.split(k, 16))

    first, lengths, hang = jax.device_get(run(key))
    L = env.config.string_length
    np.testing.assert_allclose(first, L, atol=1e-5)
    np.testing.assert_allclose(hang[:, :2], 0.0, atol=1e-5)  # plumb
    np.testing.assert_allclose(hang[:, 2], -(L + 2 * peg.PEG_REACH), atol=1e-5)
    assert lengths.max() <= L + STRING_TOLERANCE, lengths.max()


def test_reward_and_termination_on_placed_states():
    env = _env()
    tx, ty = env.config.tube_pos
    cases = {  # name: (tip, grip offset) -> (reward, terminated, success)
        "deep inside": (((tx + 0.003, ty, 0.004)), None, (0.95, True, True)),
        "half inside": (((tx, ty - 0.005, 0.04)), None, (0.5, False, False)),
        "over the opening": (((tx, ty, 0.1)), None, (0.0, False, False)),
        "beside the tube": (((tx + 0.05, ty, 0.04)), None, (0.0, False, False)),
        "hand out of the workspace": (((tx, ty, 0.004)), (0.25, 0.0, 0.36), (-1.0, True, False)),
    }
    for name, (tip, grip, (reward, terminated, success)) in cases.items():
        s = _placed(env, tip, grip)
        r, done, ok = jax.device_get(env.outcome(s.data))
        assert (r == pytest.approx(reward, abs=1e-4) and bool(done) == terminated
                and bool(ok) == success), (name, r, done, ok)
    # the same through a step: the hand moved out of the box ends the episode with -1
    s = _placed(env, (tx, ty, 0.3), (0.19, 0.0, 0.36))
    out = jax.jit(env.step)(s, jnp.array([-1.0, 0, 0, 0, 0, 0]))
    assert float(out.reward) == -1.0 and bool(out.terminated) and float(out.metrics["success"]) == 0.0


def test_actions_move_each_joint_by_at_most_max_delta():
    env = _env()
    s = env.reset(jax.random.PRNGKey(2))
    a = jnp.array([1.0, -1.0, 0.5, -0.5, 0.2, 0.0])
    out = jax.jit(env.step)(s, a)
    dq = np.asarray(out.data.qpos[:6] - s.data.qpos[:6])
    np.testing.assert_allclose(dq, 0.05 * np.asarray(a), atol=0.006)  # the servos settle within the step
    assert env.episode_length == 20 and env.dt == pytest.approx(0.2)


def test_wrist_camera_sees_the_peg_and_the_tube_at_the_start():
    env = core.make("PegInsertion", impl="native")
    assert env.observation_shapes()["pixels"] == (64, 64, 3)
    starts = jax.vmap(_env().reset)(jax.random.split(jax.random.PRNGKey(3), 3))  # the same model, no frames
    seg = jax.jit(jax.vmap(lambda d: render.render_data(env.scene, d).segmentation))(starts.data)
    m = env.physics.mj_model
    walls = {m.geom(f"tube_wall_{w}").id for w in ("px", "nx", "py", "ny")}
    for frame in np.asarray(seg):
        ids = set(np.unique(frame).tolist())
        assert m.geom("peg").id in ids and ids & walls


def test_expert_inserts_and_the_demo_noise_gives_the_papers_mix():
    env = _env()
    clean = experts.evaluate(env, experts.get(env), jax.random.PRNGKey(0), 100)
    assert clean >= 0.9, clean
    noise = demos.preset("PegInsertion").expert_noise
    noisy = experts.evaluate(env, experts.with_noise(experts.get(env), noise), jax.random.PRNGKey(1), 100)
    assert 0.3 <= noisy <= 0.5, noisy  # the paper: 19 of 50 demonstrations succeed


def test_expert_inserts_on_the_chain_string():
    env = _env("chain")
    assert experts.evaluate(env, experts.get(env), jax.random.PRNGKey(0), 64) >= 0.9


def test_demos_keep_failures_and_replay_exactly(tmp_path):
    env = _env()
    data, counts = demos.collect(env, 8, seed=0, expert_noise=0.4, keep_failures=True, verbose=False)
    assert len(data) == 8 and counts["kept"] == 8
    assert 0 < data.success.sum() < 8  # a mix (seed 0)
    path = demos.save(data, tmp_path / "peg.npz")
    back = demos.load(path, env=env)
    np.testing.assert_array_equal(back.actions, data.actions)
    # an episode replayed from its recorded start and actions retraces its recorded states
    i = int(np.argmax(back.success))
    start = back.episode_start(i, env)

    @jax.jit
    def replay(acts):
        s = env.reset_to(start, jax.random.PRNGKey(0))
        return jax.lax.scan(lambda s, a: (env.step(s, a),) * 2, s, acts)[1]

    states = replay(jnp.asarray(back.actions[i]))
    done = int(np.argmax(back.metrics["success"][i] > 0.5))  # the recorded episode holds after it ends
    np.testing.assert_allclose(np.asarray(states.data.qpos[: done + 1]), back.physics["qpos"][i, 1 : done + 2],
                               atol=1e-6)
    assert float(states.metrics["success"][done]) == 1.0


def _tip_track(impl: str, string: str, steps: int = 5):
    """Peg tip after each agent step (100 physics steps) of a swinging, fixed action sequence."""
    env = core.make("PegInsertion", impl=impl, pixels=False, string=string)
    acts = jnp.asarray(np.sin(np.arange(steps)[:, None] * 1.3 + np.arange(6)[None]), jnp.float32)

    def body(s, a):
        s = env.step(s, a)
        return s, env.peg_tip(s.data)

    @jax.jit
    def run(key):
        return jax.lax.scan(body, env.reset(key), acts)[1]

    return np.asarray(run(jax.random.PRNGKey(1)))


def _tip_track_list(impl: str, string: str) -> list:
    return _tip_track(impl, string).tolist()


@pytest.mark.parametrize("string", ["tendon", "chain"])
def test_native_and_mjx_jax_agree_on_the_swinging_peg(string):
    """500 physics steps (5 agent steps) of a swinging peg: MJX-JAX follows native MuJoCo's
    peg tip within 1 mm (measured: 0.005 mm tendon, 0.010 mm chain). The MJX side runs in a
    process with XLA's CPU fusion emitters off (:data:`mjxrl.physics.CPU_XLA_FLAG`): with them
    the chain's MJX forward pass alone takes ~17 s and this would not finish in CI time."""
    native = _tip_track("native", string)
    mjx = np.asarray(flagged_process.call("test_peg_insertion", "_tip_track_list", "jax", string))
    assert np.abs(native - mjx).max() < 1e-3, np.abs(native - mjx).max()
