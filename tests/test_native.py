"""The native backend: MuJoCo's C engine behind the jitted env API.

Agreement tolerance native vs MJX-JAX on CheetahRun (default solver 4/8, contact
limits), 4 envs from the same reset keys, 50 random-action steps: measured max 1.3e-4
absolute on observations (magnitude up to 12) and 1.1e-6 on rewards; we allow 1e-3
and 1e-5.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import mjxrl
from mjxrl import native, physics, wrappers

from conftest import SMALL_ENV


def _loop_reference(phys, rows, ctrls):
    """A plain ``mj_step`` loop over one MjData per env: the ground truth."""
    m = phys.mj_model
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    out = np.empty((ctrls.shape[0],) + rows.shape)
    sensors = np.empty((ctrls.shape[0], rows.shape[0], m.nsensordata), np.float32)
    for i, row in enumerate(rows):
        d = mujoco.MjData(m)
        mujoco.mj_setState(m, d, row, spec)
        for t in range(ctrls.shape[0]):
            d.ctrl[:] = ctrls[t, i]
            for _ in range(phys.n_substeps):
                mujoco.mj_step(m, d)
            mujoco.mj_getState(m, d, out[t, i], spec)
            check = mujoco.MjData(m)
            mujoco.mj_setState(m, check, out[t, i], spec)
            mujoco.mj_forward(m, check)
            sensors[t, i] = check.sensordata
    return out, sensors


def _native_steps(env, data, ctrls):
    def run(data, ctrls):
        def body(d, u):
            d = jax.vmap(lambda d, u: physics.step(env.physics, d, u))(d, u)
            return d, d

        return jax.lax.scan(body, data, ctrls)

    return jax.jit(run)(data, ctrls)


def _native_rollout(env, keys, ctrls):
    data = jax.jit(jax.vmap(env.reset))(keys).data
    return data, _native_steps(env, data, ctrls)[1]


def _check_against_loop(env, start, ctrls):
    end, datas = _native_steps(env, start, ctrls)
    ref_rows, ref_sensors = _loop_reference(env.physics, physics.mj_state(env.physics, start), ctrls.astype(np.float64))
    ours = physics.mj_state(env.physics, datas)
    assert np.array_equal(ours, ref_rows), f"max diff {np.abs(ours - ref_rows).max()}"
    assert np.array_equal(np.asarray(datas.sensordata), ref_sensors)
    assert np.ptp(ref_rows[:, :, 1]) > 1e-2, "the rollout must move"
    return end


def test_native_is_bit_identical_to_an_mj_step_loop():
    env = mjxrl.make("CheetahRun", impl="native", settle_steps=20)
    n, steps = 5, 30
    keys = jax.random.split(jax.random.key(0), n)
    ctrls = np.asarray(jax.random.uniform(jax.random.key(1), (2, steps, n, env.action_size), minval=-1, maxval=1))
    data = jax.jit(jax.vmap(env.reset))(keys).data
    data = _check_against_loop(env, data, ctrls[0])
    # a write between steps (as a reset or a pinned joint does) must be seen by the next step
    kick = jax.random.normal(jax.random.key(2), (n, env.physics.mj_model.nv))
    data = jax.vmap(lambda d, v: physics.set_state(env.physics, d, qvel=d.qvel + v))(data, kick)
    _check_against_loop(env, data, ctrls[1])


def test_native_thread_count_does_not_change_results():
    keys = jax.random.split(jax.random.key(3), 6)
    ctrls = np.asarray(jax.random.uniform(jax.random.key(4), (10, 6, 6), minval=-1, maxval=1))
    results = []
    for threads in (1, 2):
        env = mjxrl.make("CheetahRun", impl="native", threads=threads, settle_steps=5)
        assert env.physics.sim.threads == threads
        results.append(np.asarray(_native_rollout(env, keys, ctrls)[1].state))
    assert np.array_equal(results[0], results[1])


def test_native_agrees_with_mjx_jax_on_cheetah():
    """Native at CheetahRun's defaults (Playground's 4/8 limits) against MJX-JAX with 4
    line-search iterations, the GPU speed setting: MJX's line search ends within 4, so it is
    the same physics (measured max obs error 1.3e-4, as MJX-JAX at 4/8; native at 4/4 would
    not be: MuJoCo's C line search sometimes needs more, up to 0.029 here)."""
    out = {}
    for impl, solver in (("native", {}), ("jax", {"ls_iterations": 4})):
        vec = wrappers.VecEnv(mjxrl.make("CheetahRun", impl=impl, **solver), 4)
        actions = jax.random.uniform(jax.random.key(1), (50, 4, 6), minval=-1, maxval=1)

        def run(key, actions):
            def body(s, a):
                s = vec.step(s, a)
                return s, (s.obs["state"], s.reward)

            return jax.lax.scan(body, vec.reset(key), actions)[1]

        out[impl] = [np.asarray(x) for x in jax.jit(run)(jax.random.key(0), actions)]
    (obs_n, rew_n), (obs_j, rew_j) = out["native"], out["jax"]
    assert np.abs(obs_n - obs_j).max() < 1e-3
    assert np.abs(rew_n - rew_j).max() < 1e-5
    assert np.ptp(obs_n[:, :, 0]) > 1e-2 and np.ptp(rew_n) > 1e-3, "the rollout must move and earn"


def test_gradient_through_native_physics_names_the_jax_backend():
    env = mjxrl.make("PointMassEasy", impl="native", **SMALL_ENV)
    state = env.reset(jax.random.key(0))

    def loss(action):
        return env.step(state, action).reward

    with pytest.raises(native.GradientError, match="impl='jax'"):
        jax.grad(loss)(jnp.zeros(2))
    jax_env = mjxrl.make("PointMassEasy", impl="jax", **SMALL_ENV)
    jax_state = jax.jit(jax_env.reset)(jax.random.key(0))  # eager MJX ops: tens of seconds
    grad = jax.jit(jax.grad(lambda a: jax_env.step(jax_state, a).data.qvel.sum()))(jnp.ones(2))  # eager grad: 60 s
    assert np.all(np.isfinite(grad)) and np.any(grad != 0)


def test_impl_selection():
    assert physics.resolve_impl("auto", device="cpu") == "native"
    assert physics.resolve_impl("auto", device="gpu") == "jax"
    assert mjxrl.make("PointMassEasy").physics.impl == "native"
    with pytest.raises(ValueError, match="impl='jax'"):
        physics.resolve_impl("native", device="gpu")
    with pytest.raises(ValueError, match="valid: auto, jax, native, warp"):
        physics.resolve_impl("mjx")
    with pytest.raises(ValueError, match="threads"):
        mjxrl.make("PointMassEasy", threads=-1)


def test_missing_field_error_says_how_to_carry_it():
    env = mjxrl.make("PointMassEasy", impl="native", **SMALL_ENV)
    data = env.reset(jax.random.key(0)).data
    with pytest.raises(AttributeError, match=r"fields=\('efc_force',\)"):
        data.efc_force
    extra = physics.load(env.physics.mj_model, impl="native", fields=("qfrc_bias",))
    assert physics.reset_data(extra, jnp.zeros(2)).qfrc_bias.shape == (2,)
    with pytest.raises(ValueError, match="unknown derived fields"):
        physics.load(env.physics.mj_model, impl="native", fields=("qpso",))


@pytest.mark.parametrize("impl", ["native", "jax"])
def test_exact_reset_to_a_recorded_state(impl):
    env = mjxrl.make("CheetahRun", impl=impl, settle_steps=10)
    step = jax.jit(env.step)
    state = jax.jit(env.reset)(jax.random.key(0))
    actions = jax.random.uniform(jax.random.key(2), (12, 6), minval=-1, maxval=1)
    for a in actions[:4]:
        state = step(state, a)
    recorded = jax.device_get(state)
    replays = []
    for _ in range(2):
        s = jax.tree.map(jnp.asarray, recorded)
        obs = []
        for a in actions[4:]:
            s = step(s, a)
            obs.append(np.asarray(s.obs["state"]))
        replays.append(np.stack(obs))
    assert np.array_equal(replays[0], replays[1])


def _randomised_point_mass_velocity(impl, masses):
    env = mjxrl.make("PointMassEasy", impl=impl, **SMALL_ENV)
    body_mass = np.tile(env.physics.mj_model.body_mass, (len(masses), 1))
    body_mass[:, env.physics.mj_model.body("pointmass").id] = masses

    def run(mass):
        params = {"body_mass": mass}
        data = physics.reset_data(env.physics, jnp.zeros(2), params=params)
        for _ in range(3):
            data = physics.step(env.physics, data, jnp.ones(2), params=params)
        return data.qvel

    return np.asarray(jax.jit(jax.vmap(run))(jnp.asarray(body_mass, jnp.float32)))


def test_domain_randomised_model_fields_on_every_backend():
    masses = np.array([0.3, 1.0, 3.0])
    native_v = _randomised_point_mass_velocity("native", masses)
    jax_v = _randomised_point_mass_velocity("jax", masses)
    # a heavier mass moves slower under the same force, and the backends agree
    assert native_v[0, 0] > native_v[1, 0] > native_v[2, 0] > 0
    np.testing.assert_allclose(native_v, jax_v, rtol=1e-4, atol=1e-6)
    # params do not leak into later calls without them
    default = _randomised_point_mass_velocity("native",
                                              np.array([mjxrl.make("PointMassEasy").physics.mj_model.body_mass[1]]))
    env = mjxrl.make("PointMassEasy", impl="native", **SMALL_ENV)
    data = physics.reset_data(env.physics, jnp.zeros(2))
    for _ in range(3):
        data = physics.step(env.physics, data, jnp.ones(2))
    np.testing.assert_array_equal(np.asarray(data.qvel), default[0])


def test_native_divergence_is_reported_as_nan():
    env = mjxrl.make("PointMassEasy", impl="native", **SMALL_ENV)
    data = env.reset(jax.random.key(0)).data
    data = physics.set_state(env.physics, data, qvel=jnp.array([1e12, 0.0]))
    assert not bool(physics.is_finite(data)), "MuJoCo resets a huge velocity; we must report it"
    fresh = env.reset(jax.random.key(0)).data
    assert bool(physics.is_finite(physics.step(env.physics, fresh, jnp.zeros(2)))), "and only that simulation"
    data = physics.step(env.physics, data, jnp.zeros(2))
    assert not bool(physics.is_finite(data))


def test_set_state_updates_derived_fields():
    # jitted: MJX's reset and forward dispatched op by op take about a minute on a CPU (the
    # eager native set_state runs in test_native_divergence_is_reported_as_nan)
    for impl in ("native", "jax"):
        env = mjxrl.make("PointMassEasy", impl=impl, **SMALL_ENV)
        data = jax.jit(env.reset)(jax.random.key(0)).data
        data = jax.jit(lambda d, env=env: physics.set_state(env.physics, d, qpos=jnp.array([0.1, -0.2]),
                                                            time=jnp.zeros(())))(data)
        mass = env.physics.mj_model.geom("pointmass").id
        np.testing.assert_allclose(np.asarray(data.geom_xpos[mass, :2]), [0.1, -0.2], atol=1e-6)
        assert float(data.time) == 0.0


def test_applied_forces_act_for_one_step_on_every_backend():
    out = {}
    for impl in ("native", "jax"):
        env = mjxrl.make("PointMassEasy", impl=impl, **SMALL_ENV)
        data = physics.reset_data(env.physics, jnp.zeros(2))
        pushed = physics.step(env.physics, data, jnp.zeros(2), qfrc_applied=jnp.array([1.0, 0.0]))
        coast = physics.step(env.physics, pushed, jnp.zeros(2))
        out[impl] = np.stack([np.asarray(pushed.qvel), np.asarray(coast.qvel)])
    assert out["native"][0, 0] > 0 and out["native"][0, 1] == 0
    assert out["native"][1, 0] <= out["native"][0, 0], "no force on the step after"
    np.testing.assert_allclose(out["native"], out["jax"], rtol=1e-4, atol=1e-7)
    with pytest.raises(ValueError, match="unknown step inputs"):
        physics.step(env.physics, data, jnp.zeros(2), qfrc=jnp.zeros(2))


def test_warp_without_warp_lang_is_a_clear_error(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "warp" else real(name, *a))
    with pytest.raises(ValueError, match="pip install warp-lang"):
        physics.resolve_impl("warp", device="cpu")


@pytest.mark.skipif(
    __import__("importlib.util").util.find_spec("warp") is None,
    reason="MJX-Warp needs warp-lang (pip install warp-lang)",
)
def test_warp_agrees_with_native_on_point_mass():
    out = {}
    for impl in ("native", "warp"):
        env = mjxrl.make("PointMassEasy", impl=impl, **SMALL_ENV)
        vec = wrappers.VecEnv(env, 4)
        actions = jax.random.uniform(jax.random.key(1), (20, 4, 2), minval=-1, maxval=1)

        def run(key, actions):
            def body(s, a):
                s = vec.step(s, a)
                return s, s.obs["state"]

            return jax.lax.scan(body, vec.reset(key), actions)[1]

        out[impl] = np.asarray(jax.jit(run)(jax.random.key(0), actions))
    np.testing.assert_allclose(out["warp"], out["native"], atol=1e-4)


_MOCAP_XML = """
<mujoco>
  <option timestep="0.002"/>
  <worldbody>
    <body name="target" mocap="true"/>
    <body name="box" pos="0 0 0.5">
      <freejoint/>
      <geom type="box" size="0.05 0.05 0.05" mass="1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <equality><weld body1="target" body2="box" solref="0.02 1"/></equality>
</mujoco>
"""


@pytest.mark.parametrize("pin", [False, True])
def test_mocap_moves_and_pinned_joints_agree_on_every_backend(pin):
    """A mocap pose written for a step acts from that step's first substep on MJX too
    (its position stage is recomputed), and pinned joints match on both backends."""
    model = mujoco.MjModel.from_xml_string(_MOCAP_XML)
    out = {}
    kw = {"pin_qpos": (jnp.array([2]), jnp.array([0.45]))} if pin else {}
    for impl in ("native", "jax"):
        phys = physics.load(model, n_substeps=10, impl=impl, fields=("xpos",))

        def run(targets, phys=phys):
            data = physics.reset_data(phys, jnp.asarray(model.qpos0), mocap_pos=jnp.array([[0.0, 0.0, 0.5]]))
            step = lambda d, t: (physics.step(phys, d, jnp.zeros(0), mocap_pos=t[None], **kw),) * 2  # noqa: E731
            return jax.lax.scan(step, data, targets)[1].xpos[:, 2]

        out[impl] = np.asarray(jax.jit(run)(jnp.array([[0.05, 0.0, 0.5], [0.05, 0.05, 0.45]])))
    assert out["native"][0, 0] > 0.01, "the weld pulls the box towards the new mocap pose"
    if pin:
        np.testing.assert_allclose(out["native"][:, 2], 0.45, atol=1e-6)
    np.testing.assert_allclose(out["jax"], out["native"], atol=1e-4)
