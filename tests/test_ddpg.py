"""DDPG on the engine: replay buffer, exploration noise, target networks, warm-up, exact resume, learning."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxrl import buffers, checkpoint, core, loops, program
from mjxrl.algos import ddpg
from mjxrl.algos.ddpg import noise

POINT_MASS = {"episode_length": 500, "solver_iterations": 1, "ls_iterations": 1}
SMALL = {"warmup_steps": 2000, "batch_size": 128, "actor_hidden": (64, 64), "critic_hidden": (64, 64), "grad_steps": 8}


def test_replay_buffer_is_a_ring_and_samples_uniformly():
    buf = buffers.replay_buffer(5, {"x": jnp.zeros(2), "r": jnp.zeros(())})
    buf = buffers.add(buf, {"x": jnp.arange(6.0).reshape(3, 2), "r": jnp.arange(3.0)})
    assert int(buf.size) == 3 and int(buf.cursor) == 3
    draws = buffers.sample(buf, jax.random.PRNGKey(0), (30_000,))["r"]
    counts = np.bincount(np.asarray(draws).astype(int), minlength=5)
    assert counts[3:].sum() == 0  # never an empty row
    np.testing.assert_allclose(counts[:3] / 30_000, 1 / 3, atol=0.015)
    buf = buffers.add(buf, {"x": jnp.full((4, 2), 9.0), "r": jnp.arange(10.0, 14.0)})  # wraps: overwrites rows 0, 1
    assert int(buf.size) == 5 and int(buf.cursor) == 2
    np.testing.assert_array_equal(np.asarray(buf.data["r"]), [12, 13, 2, 10, 11])
    with pytest.raises(ValueError, match="adding 6 items to a buffer of 5"):
        buffers.add(buf, {"x": jnp.zeros((6, 2)), "r": jnp.zeros(6)})


def test_ou_noise_matches_the_closed_form_for_its_dt():
    theta, sigma, dt = 0.15, 0.5, 0.05
    decay, scale = noise.ou_coefficients(theta, sigma, dt)
    assert decay == pytest.approx(math.exp(-theta * dt))

    @jax.jit
    def paths(key):
        def body(x, k):
            x = noise.ou_step(x, k, theta, sigma, dt)
            return x, x

        return jax.lax.scan(body, jnp.zeros(8192), jax.random.split(key, 600))[1]

    x = np.asarray(paths(jax.random.PRNGKey(0)))  # (steps, chains), all from 0
    for k in (20, 600):  # Var x(t) = sigma^2 / (2 theta) (1 - e^(-2 theta t)), exact at every step
        t = k * dt
        want = sigma * sigma / (2 * theta) * (1 - math.exp(-2 * theta * t))
        assert np.var(x[k - 1]) == pytest.approx(want, rel=0.05), k
    lag = 10  # the correlation between x(t) and x(t + lag dt) is e^(-theta lag dt) times their std ratio
    a, b = x[-1 - lag], x[-1]
    want = math.exp(-theta * lag * dt) * np.std(a) / np.std(b)
    assert np.corrcoef(a, b)[0, 1] == pytest.approx(want, abs=0.02)
    assert noise.stationary_std(theta, sigma) == pytest.approx(sigma / math.sqrt(2 * theta))


def _learner(**over):
    cfg = ddpg.DDPGConfig(**{**SMALL, **over})
    env = core.make("PointMassEasy", impl="native", **POINT_MASS)
    spec = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    return cfg, env, ddpg.make(cfg, spec, env.action_size)


def _batch(env, ready: bool, grad_steps: int = 1, batch: int = 16):
    key = jax.random.PRNGKey(1)
    obs = {"state": jax.random.normal(key, (grad_steps, batch, 4))}
    samples = {"obs": obs, "action": jnp.zeros((grad_steps, batch, env.action_size)),
               "reward": jnp.ones((grad_steps, batch)), "discount": jnp.ones((grad_steps, batch)), "next_obs": obs}
    return program.ReplayBatch(samples=samples, fresh_obs={"state": obs["state"][0]}, ready=jnp.asarray(ready),
                               buffer_size=jnp.asarray(batch))


def test_targets_follow_the_online_networks_by_tau_and_warmup_trains_nothing():
    cfg, env, learner = _learner(tau=0.1)
    state = learner.init(jax.random.PRNGKey(0))
    update = jax.jit(learner.update)
    held, metrics = update(state, _batch(env, ready=False), jax.random.PRNGKey(2))
    assert int(held.grad_steps) == 0 and np.isnan(float(metrics["critic_loss"]))
    for a, b in zip(jax.tree.leaves(held.actor), jax.tree.leaves(state.actor)):
        np.testing.assert_array_equal(a, b)
    new, metrics = update(state, _batch(env, ready=True), jax.random.PRNGKey(2))
    assert int(new.grad_steps) == 1 and np.isfinite(float(metrics["critic_loss"]))
    for name in ("actor", "critic"):
        old_t, online, target = (jax.tree.leaves(getattr(s, n)) for s, n in
                                 ((state, f"target_{name}"), (new, name), (new, f"target_{name}")))
        moved = False
        for o, w, t in zip(old_t, online, target):
            np.testing.assert_allclose(t, 0.9 * np.asarray(o) + 0.1 * np.asarray(w), rtol=1e-6, atol=1e-7)
            moved |= bool(np.any(np.asarray(w) != np.asarray(o)))
        assert moved, f"the {name} did not learn"


def test_acting_adds_per_episode_noise_and_deterministic_acting_does_not():
    cfg, env, learner = _learner(noise_sigma=0.3)
    state = learner.init(jax.random.PRNGKey(0))
    obs = {"state": jnp.zeros((4, 4))}
    carry = learner.initial_carry((4,))
    a0, _, c0 = learner.act(state, obs, carry, jax.random.PRNGKey(1), True)
    np.testing.assert_array_equal(np.asarray(c0), 0.0)
    a1, _, c1 = learner.act(state, obs, carry, jax.random.PRNGKey(1))
    assert np.all(np.abs(np.asarray(a1)) <= 1.0) and np.any(np.asarray(a1) != np.asarray(a0))
    np.testing.assert_allclose(np.asarray(a1), np.clip(np.asarray(a0) + np.asarray(c1), -1, 1), atol=1e-6)
    assert len({tuple(np.round(np.asarray(c1[i]), 6)) for i in range(4)}) == 4  # independent per env


def test_value_critic_learns_its_dynamics_model_and_trains_through_it():
    cfg, env, learner = _learner(critic="v", grad_steps=4)
    state = learner.init(jax.random.PRNGKey(0))
    assert state.dynamics is not None
    batch = _batch(env, ready=True, grad_steps=4)
    # a known, learnable next state: the stored next observation is a fixed linear map of this one
    nxt = {"state": 0.5 * batch.samples["obs"]["state"] + 0.1}
    batch = batch.replace(samples={**batch.samples, "next_obs": nxt})
    update = jax.jit(learner.update)
    errors = []
    for i in range(30):
        state, metrics = update(state, batch, jax.random.PRNGKey(i))
        errors.append(float(metrics["dynamics_error"]))
        assert np.isfinite(float(metrics["critic_loss"])) and np.isfinite(float(metrics["actor_q"]))
    assert errors[-1] < 0.5 * errors[0], errors


def test_trajopt_exploration_acts_within_bounds_and_off_the_actor():
    cfg, env, learner = _learner(exploration="trajopt", horizon=3, lbfgs_iterations=5)
    state = learner.init(jax.random.PRNGKey(0))
    obs = {"state": jax.random.normal(jax.random.PRNGKey(1), (4, 4))}
    act = jax.jit(lambda s, o, k: learner.act(s, o, learner.initial_carry((4,)), k))
    planned, _, _ = act(state, obs, jax.random.PRNGKey(2))
    greedy, _, _ = learner.act(state, obs, learner.initial_carry((4,)), jax.random.PRNGKey(2), True)
    assert planned.shape == (4, env.action_size) and np.all(np.abs(np.asarray(planned)) <= 1.0)
    assert np.any(np.abs(np.asarray(planned) - np.asarray(greedy)) > 1e-4)


def test_the_r_plus_q_objective_learns_a_reward_model_and_plans_with_it():
    cfg, env, learner = _learner(exploration="trajopt", objective="r+q", horizon=3, lbfgs_iterations=5, grad_steps=4)
    state = learner.init(jax.random.PRNGKey(0))
    assert (state.reward_model is not None
            and _learner(exploration="trajopt")[2].init(jax.random.PRNGKey(0)).reward_model is None)
    batch = _batch(env, ready=True, grad_steps=4)
    x_next = batch.samples["next_obs"]["state"]
    batch = batch.replace(samples={**batch.samples, "reward": jnp.tanh(x_next[..., 0] - x_next[..., 1])})  # r(s')
    update = jax.jit(learner.update)
    errors = []
    for i in range(40):
        state, metrics = update(state, batch, jax.random.PRNGKey(i))
        errors.append(float(metrics["reward_error"]))
    assert errors[-1] < 0.3 * errors[0], errors
    act = jax.jit(lambda s, o, k: learner.act(s, o, learner.initial_carry((4,)), k))
    planned, _, _ = act(state, {"state": x_next[0, :4]}, jax.random.PRNGKey(1))
    assert planned.shape == (4, env.action_size) and np.all(np.abs(np.asarray(planned)) <= 1.0)


def test_demonstrations_prefill_the_replay_buffer_with_the_envs_own_transitions(tmp_path):
    """Two FetchReach expert demonstrations, replayed from their starts in the run's env,
    fill the buffer before the first collect with exactly the recorded rewards."""
    from mjxrl import demos as demos_lib

    cfg = loops.make_config({"env_id": "FetchReach", "algo": "ddpg", "num_envs": 2, "total_steps": 100},
                            {**SMALL, "demo_episodes": 2, "buffer_size": 500, "obs_key": "observation"})
    setup = loops.build(cfg)
    buffer = loops.init_state(setup, 0).source[2]
    demos = ddpg.load_demos(cfg.learner, setup.env)
    assert len(demos) == 2 and demos.success.all()
    n = demos.rewards.size  # FetchReach never terminates: every step of both episodes
    assert int(buffer.size) == n
    np.testing.assert_allclose(np.asarray(buffer.data["reward"][:n]), demos.rewards.reshape(-1), atol=1e-5)
    np.testing.assert_allclose(np.asarray(buffer.data["action"][:n]), demos.actions.reshape(n, -1), atol=1e-6)
    path = demos_lib.save(demos, tmp_path / "two.npz")
    with pytest.raises(ValueError, match="demo_episodes 3 needs that many successful demonstrations; .* has 2 of 2"):
        ddpg.load_demos(ddpg.DDPGConfig(demo_episodes=3, demos_file=str(path)), setup.env)


def test_bad_config_names_the_fix():
    with pytest.raises(ValueError, match="ddpg.obs_key 'pixels' is not an observation of this env; it has: state"):
        _learner(obs_key="pixels")
    with pytest.raises(ValueError, match="bad value 'param' for ddpg.exploration; valid: 'ou', 'gaussian'"):
        loops.make_config({"env_id": "PointMassEasy", "algo": "ddpg"}, {"exploration": "param"})
    with pytest.raises(ValueError, match="dynamics_substate 3 does not divide the observation size 4"):
        _learner(critic="v", dynamics_substate=3)
    with pytest.raises(ValueError, match="raise the buffer size"):
        loops.build(loops.make_config({"env_id": "PointMassEasy", "algo": "ddpg", "num_envs": 8},
                                      {**SMALL, "buffer_size": 4}, POINT_MASS))


def _config(total_steps: int, **over):
    return loops.make_config({"env_id": "PointMassEasy", "algo": "ddpg", "num_envs": 8, "total_steps": total_steps,
                              "seed": 0, "eval_at_end": False, "iterations_per_chunk": 50},
                             {**SMALL, "warmup_steps": 400, "buffer_size": 1000, **over}, POINT_MASS)


def test_resume_is_exact_including_the_replay_buffer(tmp_path):
    cfg = _config(1600)  # 200 iterations = 4 chunks; the buffer of 1000 wraps in the third
    straight = loops.train(cfg, out_dir=tmp_path / "a", verbose=False)
    loops.train(cfg, out_dir=tmp_path / "b", verbose=False, stop_after_chunks=2)
    assert checkpoint.latest_step(tmp_path / "b" / "checkpoints") == 100
    resumed = loops.train(cfg, out_dir=tmp_path / "b", resume=True, verbose=False)
    for x, y in zip(jax.tree.leaves(straight.state), jax.tree.leaves(resumed.state)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    buffer = resumed.state.source[2]
    assert int(buffer.size) == 1000 and int(buffer.cursor) == 600 and int(resumed.state.learner.grad_steps) > 0


def test_ddpg_learns_point_mass():
    """State DDPG (1 gradient step per env step, OU noise) reaches the target on seed 0:
    random actions score ~0; the returns of the last episodes and the deterministic
    actor's evaluation pass 200 of 500 within 80K env steps."""
    cfg = loops.make_config({"env_id": "PointMassEasy", "algo": "ddpg", "num_envs": 8, "total_steps": 80_000,
                             "seed": 0, "eval_envs": 8}, SMALL, POINT_MASS)
    result = loops.train(cfg, verbose=False)
    returns = [r["episode_return"] for r in result.metrics if not np.isnan(r.get("episode_return", np.nan))]
    assert np.mean(returns[:2]) < 20
    assert result.metrics[-1]["eval_return"] > 200, result.metrics[-1]["eval_return"]
