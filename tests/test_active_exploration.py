"""Adversarial active exploration (mjxrl.algos.active_exploration) and its pieces: the
reward transform, the inverse model's LSTM state across episodes, the buffer, the
follow-expert evaluation, per-method sample counts, and a quick learning comparison."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjxrl
from mjxrl import buffers, core, demos, evaluation
from mjxrl.algos import active_exploration as ae
from mjxrl.algos import inverse_dynamics as idm

SMALL_MODEL = idm.InverseDynamicsConfig(hidden=(32, 32, 32), lstm_size=32)


@pytest.fixture(scope="module")
def reach():
    env = mjxrl.make("FetchReach", impl="native")
    data, _ = demos.collect(env, "FetchReach", 60, filter_trivial=True, seed=0, batch=128, verbose=False)
    train, held_out = demos.split(data, 0.5, seed=0)
    return env, train, held_out


def test_stabilisation_transform():
    r = jnp.array([0.0, 1.0, 1.5, 2.0, 101.5])
    np.testing.assert_allclose(np.asarray(ae.stabilise(r, 1.5)), [-1.5, -0.5, 0.0, -0.5, -100.0])
    # the optimum is at delta: a loss of exactly delta earns the most
    assert int(jnp.argmax(ae.stabilise(r, 1.5))) == 2


def test_lstm_state_is_per_episode():
    """Losses of one episode depend on its own earlier states (the carry works) and never
    on another episode's (the carry restarts at every episode start)."""
    cfg = SMALL_MODEL
    state = idm.init(jax.random.PRNGKey(0), 5, 2, cfg)
    states = jax.random.normal(jax.random.PRNGKey(1), (2, 11, 5))
    actions = jax.random.uniform(jax.random.PRNGKey(2), (2, 10, 2))
    base = idm.episode_losses(state, cfg, states, actions)
    other = idm.episode_losses(state, cfg, states.at[0].set(states[0] + 1.0), actions)
    np.testing.assert_array_equal(np.asarray(other[1]), np.asarray(base[1]))  # episode 1 untouched
    early = idm.episode_losses(state, cfg, states.at[1, 0].add(1.0), actions)
    assert not np.allclose(np.asarray(early[1, 5:]), np.asarray(base[1, 5:]))  # x_0 reaches step 5 through h
    # a single episode alone gives the same losses as inside a batch
    np.testing.assert_allclose(np.asarray(idm.episode_losses(state, cfg, states[1], actions[1])), np.asarray(base[1]),
                               rtol=1e-5, atol=1e-6)


def test_buffer_ring_and_uniform_sampling():
    buf = buffers.episode_buffer(3, 4, 2, 1)
    for i in range(4):  # the fourth overwrites the first
        buf = buffers.insert(buf, jnp.full((1, 5, 2), float(i)), jnp.full((1, 4, 1), float(i)))
    assert int(buf.size) == 3 and int(buf.cursor) == 1
    assert sorted(np.asarray(buf.states[:, 0, 0]).tolist()) == [1.0, 2.0, 3.0]
    ep, t = buffers.sample_transitions(buf, jax.random.PRNGKey(0), 30000)
    counts = np.bincount(np.asarray(ep) * 4 + np.asarray(t), minlength=12) / 30000
    np.testing.assert_allclose(counts, 1 / 12, atol=0.01)


def test_model_learns_a_linear_inverse():
    """The update lowers L_I on a learnable problem: x_{t+1} = x_t + a_t."""
    cfg = SMALL_MODEL
    key = jax.random.PRNGKey(3)
    actions = jax.random.uniform(key, (64, 10, 2), minval=-1, maxval=1)
    states = jnp.concatenate([jnp.zeros((64, 1, 2)), jnp.cumsum(actions, axis=1)], axis=1)
    buf = buffers.insert(buffers.episode_buffer(64, 10, 2, 2), states, actions)
    st = idm.observe(idm.init(jax.random.PRNGKey(4), 2, 2, cfg), cfg, states)
    before = float(idm.episode_losses(st, cfg, states, actions).mean())
    st, _ = jax.jit(lambda s: idm.update(s, cfg, buf, jax.random.PRNGKey(5), 300))(st)
    after = float(idm.episode_losses(st, cfg, states, actions).mean())
    assert after < 0.1 * before, (before, after)


def test_evaluation_with_the_experts_actions_reaches_expert_success(reach):
    """An oracle controller that replays each episode's recorded expert actions succeeds
    wherever the expert did (every kept demonstration is a success): the protocol resets to
    the exact start and executes the controller's actions."""
    env, _, held_out = reach
    starts = core.EpisodeStart(**{k: jnp.asarray(v) for k, v in held_out.start.items()})
    expert_states = jnp.asarray(held_out.obs["observation"])
    carry0 = (jnp.zeros(len(held_out), jnp.int32), jnp.asarray(held_out.actions))

    def oracle(carry, x, target):
        t, acts = carry
        return (t + 1, acts), acts[t]

    out = jax.jit(lambda: evaluation.follow_expert(env, oracle, carry0, starts, expert_states, batched_carry=True))()
    assert float(out["success"].mean()) == pytest.approx(float(held_out.success.mean())) == 1.0
    np.testing.assert_array_equal(np.asarray(out["states"]), held_out.obs["observation"])
    # a controller that does nothing fails the non-trivial episodes
    idle = jax.jit(lambda: evaluation.success_rate(env, lambda c, x, g: (c, jnp.zeros(4)), 0, starts, expert_states))()
    assert float(idle) < 0.2


def _tiny(method: str, **kw) -> ae.ExplorationConfig:
    return ae.ExplorationConfig(
        method=method, num_envs=4, total_samples=400, eval_every=200, model_batches_per_episode=2, model=SMALL_MODEL,
        agent=dataclasses.replace(ae.default_ppo(), num_minibatches=4, num_updates_per_batch=1), **kw)


@pytest.mark.parametrize("method", ae.METHODS)
def test_each_method_collects_the_configured_samples(reach, method):
    env, train, held_out = reach
    cfg = _tiny(method)
    problem = ae.make_problem(env, "FetchReach", cfg, train, held_out)
    st = ae.init(problem, jax.random.PRNGKey(0))
    st, metrics = jax.jit(ae.chunk_fn(problem))(st)
    rounds = cfg.rounds_per_eval
    assert int(st.samples) == rounds * cfg.num_envs * cfg.horizon == 200
    assert int(st.buffer.size) == rounds * cfg.num_envs
    assert int(st.model.updates) == rounds * cfg.model_batches_per_episode * cfg.num_envs
    assert metrics["batch_losses"].shape == (rounds, cfg.model_batches_per_episode * cfg.num_envs, cfg.model.batch_size)
    assert 0.0 <= float(metrics["success"]) <= 1.0
    acts = np.asarray(st.buffer.actions[: int(st.buffer.size)])
    assert acts.shape[-1] == 3 == problem.model_action_size  # Reach's blocked gripper command is not modelled
    assert np.abs(acts).max() <= 1.0
    if method == "demo":  # the buffer holds demonstration episodes, not collected ones
        stored = {np.asarray(a, np.float32).tobytes() for a in acts}
        assert stored <= {np.ascontiguousarray(a[..., :3], np.float32).tobytes() for a in train.actions}
    if method == "random":
        assert abs(acts.mean()) < 0.05 and abs(acts.std() - 1 / np.sqrt(3)) < 0.03
    if method == "noise":
        assert float(metrics["noise_sigma"][-1]) != pytest.approx(cfg.noise_init)  # sigma adapts


def test_bad_config_is_a_clear_error(reach):
    env, train, held_out = reach
    with pytest.raises(ValueError, match="valid: ours, random, demo, curiosity, noise"):
        ae.make_problem(env, "FetchReach", _tiny("adversarial"), train, held_out)
    with pytest.raises(ValueError, match="one round"):
        ae.make_problem(env, "FetchReach", dataclasses.replace(_tiny("ours"), num_envs=5), train, held_out)


def test_quick_run_demo_beats_random_and_ours_learns(reach):
    """The paper's claims at CI size on FetchReach (2 seeds, 10 envs x 50 steps per round,
    4K samples, 64-unit model, 30 held-out episodes). Demo > random holds by a wide
    margin (measured: mean success over the two evaluations 0.21 vs 0.04; ours 0.14). Ours > random
    does *not* reproduce reliably at this size: quick fig2 runs measured ours 0.45 vs
    random 0.35 final (6K samples, 3 seeds, overlapping 95% intervals), and a 64-unit run
    of this test had random ahead (0.26 vs 0.17), so the test asserts only that ours
    learns; the comparison is reported, not asserted."""
    env, train, held_out = reach
    cfg = ae.ExplorationConfig(
        num_envs=10, total_samples=4000, eval_every=2000, model_batches_per_episode=3,
        model=idm.InverseDynamicsConfig(hidden=(32, 32, 32), lstm_size=32),
        agent=dataclasses.replace(ae.default_ppo(), num_minibatches=10, num_updates_per_batch=4))
    curves = {}
    for method in ("ours", "random", "demo"):
        problem = ae.make_problem(env, "FetchReach", dataclasses.replace(cfg, method=method), train, held_out)
        curves[method] = np.asarray(ae.train(problem, 2, verbose=False).success)
    auc = {m: float(c[:, 1:].mean()) for m, c in curves.items()}
    msg = "mean success over the evaluations: " + ", ".join(f"{m} {v:.3f}" for m, v in auc.items())
    print("\n" + msg)
    assert auc["demo"] > auc["random"] + 0.1, msg
    assert curves["ours"][:, -1].mean() > curves["ours"][:, 0].mean() + 0.1, msg  # ours learns
