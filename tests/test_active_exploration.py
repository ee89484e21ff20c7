"""Adversarial active exploration (``--algo exploration``) and its pieces: the reward
transform, the inverse model's LSTM state across episodes, the buffer, the follow-expert
evaluation, per-method sample counts on the engine, exact resume after SIGKILL, and a
quick learning comparison."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjxrl
from mjxrl import buffers, checkpoint, core, demos, loops, rollout
from mjxrl import config as config_lib
from mjxrl.algos import exploration as ae
from mjxrl.algos import inverse_dynamics as idm

SMALL_MODEL = idm.InverseDynamicsConfig(hidden=(32, 32, 32), lstm_size=32)


@pytest.fixture(scope="module")
def reach():
    env = mjxrl.make("FetchReach", impl="native")
    train, held_out = demos.cached_split(env, 30, 30, verbose=False)  # what the program loads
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


def test_episode_losses_equal_the_network_stepped_along_the_episode():
    """The batched-over-time loss is the flax network applied step by step (same parameters)."""
    cfg = SMALL_MODEL
    state = idm.init(jax.random.PRNGKey(0), 5, 2, cfg)
    state = idm.observe(state, cfg, jax.random.normal(jax.random.PRNGKey(5), (40, 5)))
    states = jax.random.normal(jax.random.PRNGKey(1), (3, 8, 5))
    actions = jax.random.uniform(jax.random.PRNGKey(2), (3, 7, 2))
    net = idm.InverseDynamicsNet(cfg.hidden, cfg.lstm_size, 2)
    norm = lambda x: idm._normalise(state, cfg, x)  # noqa: E731, SLF001
    carry, stepped = idm.initial_carry(cfg, (3,)), []
    for t in range(7):
        with jax.default_matmul_precision("highest"):
            carry, pred = net.apply(state.params, carry, norm(states[:, t]), norm(states[:, t + 1]))
        stepped.append(idm.loss_fn(cfg, actions[:, t], pred))
    np.testing.assert_allclose(np.asarray(idm.episode_losses(state, cfg, states, actions)),
                               np.stack(stepped, axis=1), rtol=1e-5, atol=1e-6)
    carry, preds = idm.initial_carry(cfg, (3,)), []
    for t in range(7):
        carry, pred = idm.predict(state, cfg, 2, carry, states[:, t], states[:, t + 1])
        preds.append(idm.loss_fn(cfg, actions[:, t], pred))
    np.testing.assert_allclose(np.stack(preds, axis=1), np.stack(stepped, axis=1), rtol=1e-5, atol=1e-6)
    unrolled = dataclasses.replace(cfg, scan_unroll=7)
    np.testing.assert_allclose(np.asarray(idm.episode_losses(state, unrolled, states, actions)),
                               np.stack(stepped, axis=1), rtol=1e-5, atol=1e-6)


def test_buffer_ring_and_uniform_sampling():
    buf = buffers.episode_buffer(3, 4, 2, 1)
    for i in range(4):  # the fourth overwrites the first
        buf = buffers.insert(buf, jnp.full((1, 5, 2), float(i)), jnp.full((1, 4, 1), float(i)))
    assert int(buf.size) == 3 and int(buf.cursor) == 1
    assert sorted(np.asarray(buf.states[:, 0, 0]).tolist()) == [1.0, 2.0, 3.0]
    ep, t = buffers.sample_transitions(buf, jax.random.PRNGKey(0), 30000)
    counts = np.bincount(np.asarray(ep) * 4 + np.asarray(t), minlength=12) / 30000
    np.testing.assert_allclose(counts, 1 / 12, atol=0.01)


@pytest.mark.parametrize("sample", ["transitions", "episodes"])
def test_model_learns_a_linear_inverse(sample):
    """The update lowers L_I on a learnable problem: x_{t+1} = x_t + a_t (minibatches of
    uniform transitions, or of whole episodes)."""
    cfg = dataclasses.replace(SMALL_MODEL, sample=sample)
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

    out = jax.jit(lambda: rollout.follow_expert(env, oracle, carry0, starts, expert_states, batched_carry=True))()
    assert float(out["success"].mean()) == pytest.approx(float(held_out.success.mean())) == 1.0
    np.testing.assert_array_equal(np.asarray(out["states"]), held_out.obs["observation"])
    # a controller that does nothing fails the non-trivial episodes
    idle = jax.jit(lambda: rollout.follow_expert(env, lambda c, x, g: (c, jnp.zeros(4)), 0, starts, expert_states))()
    assert float(idle["success"].mean()) < 0.2


def _tiny(method: str, num_envs: int = 4, **train) -> loops.ExperimentConfig:
    cfg = ae.ExplorationConfig(method=method, model_batches_per_episode=2, model=SMALL_MODEL, train_demos=30,
                               eval_demos=30, record_losses=True,
                               agent=dataclasses.replace(ae.default_agent(), num_updates_per_batch=1))
    base = {"env_id": "FetchReach", "algo": "exploration", "num_envs": num_envs, "total_steps": 400,
            "iterations_per_chunk": 2, "eval_at_end": False, "impl": "native"}
    return loops.make_config({**base, **train}, config_lib.to_dict(cfg))


@pytest.mark.parametrize("method", ae.METHODS)
def test_each_method_collects_the_configured_samples(reach, method):
    env, train, held_out = reach
    config = _tiny(method)
    setup = loops.build(config)
    state = loops.init_states(setup)
    state, metrics = loops.compile_chunk(setup, 1, state)(state)
    rounds, episodes = setup.iterations_per_chunk, 4
    assert setup.steps_per_iteration == episodes * 50 and rounds == 2
    model = state.learner.model
    assert int(model.buffer.size) == rounds * episodes
    assert int(model.model.updates) == rounds * 2 * episodes
    assert metrics["batch_losses"].shape == (rounds, 2 * episodes, SMALL_MODEL.batch_size)
    success = loops.evaluate(setup, state.learner, jax.random.PRNGKey(0))["success"]
    assert success.shape == (30,) and 0.0 <= float(success.mean()) <= 1.0
    acts = np.asarray(model.buffer.actions[: int(model.buffer.size)])
    assert acts.shape[-1] == 3  # Reach's blocked gripper command is not modelled
    assert np.abs(acts).max() <= 1.0
    if method == "demo":  # the buffer holds demonstration episodes, not collected ones
        stored = {np.asarray(a, np.float32).tobytes() for a in acts}
        assert stored <= {np.ascontiguousarray(a[..., :3], np.float32).tobytes() for a in train.actions}
    if method == "random":
        assert abs(acts.mean()) < 0.05 and abs(acts.std() - 1 / np.sqrt(3)) < 0.03
    if method == "noise":
        assert float(metrics["noise_sigma"]) != pytest.approx(0.1)  # sigma adapts
    if method in ("adversarial", "curiosity"):
        assert np.isfinite(float(metrics["relabelled_reward_mean"])) and "policy_loss" in metrics


def test_bad_config_is_a_clear_error():
    with pytest.raises(ValueError, match="bad value 'bogus' for exploration.method; valid: 'adversarial', 'ours'"):
        _tiny("bogus")
    with pytest.raises(ValueError, match="multiple of exploration.agent.batch_size"):
        loops.build(loops.make_config({"env_id": "FetchReach", "algo": "exploration", "num_envs": 5, "impl": "native"},
                                      {"agent": {"batch_size": 2}, "train_demos": 30, "eval_demos": 30}))
    with pytest.raises(ValueError, match="goal-task observations"):
        loops.build(loops.make_config({"env_id": "PointMassEasy", "algo": "exploration", "impl": "native"}))


def test_quick_run_demo_beats_random_and_ours_learns(reach):
    """The paper's claims at CI size on FetchReach (2 seeds, 10 envs x 50 steps per round,
    4K samples, 32-unit model, 30 held-out episodes). Demo > random holds by a wide
    margin. Ours > random does *not* reproduce reliably at this size (quick fig2 runs:
    overlapping 95% intervals), so the test asserts only that ours learns; the
    comparison is reported, not asserted."""
    curves = {}
    for method in ("ours", "random", "demo"):
        cfg = ae.ExplorationConfig(method=method, model_batches_per_episode=3, train_demos=30, eval_demos=30,
                                   model=idm.InverseDynamicsConfig(hidden=(32, 32, 32), lstm_size=32),
                                   agent=dataclasses.replace(ae.default_agent(), num_updates_per_batch=4))
        config = loops.make_config({"env_id": "FetchReach", "algo": "exploration", "num_envs": 10, "num_seeds": 2,
                                    "total_steps": 4000, "iterations_per_chunk": 4, "eval_every_chunks": 1,
                                    "eval_at_start": True, "impl": "native"}, config_lib.to_dict(cfg))
        rows = loops.train(config, verbose=False).metrics
        curves[method] = np.array([[r["eval_success"] for r in rows if r["seed"] == s] for s in (0, 1)])
    auc = {m: float(c[:, 1:].mean()) for m, c in curves.items()}
    msg = "mean success over the evaluations: " + ", ".join(f"{m} {v:.3f}" for m, v in auc.items())
    print("\n" + msg)
    assert all(c.shape == (2, 3) for c in curves.values()), curves
    assert auc["demo"] > auc["random"] + 0.1, msg
    assert curves["ours"][:, -1].mean() > curves["ours"][:, 0].mean() + 0.1, msg  # ours learns


def _leaves(state):
    return [np.asarray(x) for x in jax.tree.leaves(state)]


def test_killed_run_resumes_bit_identical(reach, tmp_path):
    """``mjxrl train --algo exploration`` killed with SIGKILL after its first checkpoint,
    then resumed, ends with exactly the state and metrics of an uninterrupted run. The
    uninterrupted run trains alongside the killed and resumed ones (two processes: the two
    CI cores), 6 iterations of one chunk each, a checkpoint and an evaluation per chunk."""
    sets = ["exploration.model_batches_per_episode=2", "exploration.model.hidden=32,32,32",
            "exploration.model.lstm_size=32", "exploration.train_demos=30", "exploration.eval_demos=30",
            "exploration.agent.num_updates_per_batch=1", "train.iterations_per_chunk=1", "train.eval_every_chunks=1"]
    iterations = 6
    args = ["FetchReach", "--algo", "exploration", "--num-envs", "4", "--total-steps", str(200 * iterations),
            "--impl", "native"]
    cli = [sys.executable, "-c", "import sys; from mjxrl.cli import main; sys.exit(main(sys.argv[1:]))", "train", *args]
    for kv in sets:
        cli += ["--set", kv]
    with open(tmp_path / "straight.err", "w+") as straight_err:
        straight = subprocess.Popen(cli + ["--out", str(tmp_path / "a"), "--quiet"], stdout=subprocess.DEVNULL,
                                    stderr=straight_err)
        proc = None
        try:
            proc = subprocess.Popen(cli + ["--out", str(tmp_path / "b"), "--quiet"], stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL)
            deadline = time.time() + 600
            while checkpoint.latest_step(tmp_path / "b" / "checkpoints") is None and proc.poll() is None:
                assert time.time() < deadline, "no checkpoint within 600 s"
                time.sleep(0.2)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            killed_at = checkpoint.latest_step(tmp_path / "b" / "checkpoints")
            assert killed_at is not None and killed_at < iterations, "the run was killed before it finished"
            resumed = subprocess.run(cli[:3] + ["train", "--resume", str(tmp_path / "b"), "--quiet"],
                                     capture_output=True, text=True)
            assert resumed.returncode == 0, resumed.stderr[-2000:]
            straight.wait(timeout=600)
        finally:  # no process outlives a failed assertion
            for p in (straight, proc):
                if p is not None and p.poll() is None:
                    p.kill()
                    p.wait()
        straight_err.seek(0)
        assert straight.returncode == 0, straight_err.read()[-2000:]
    setup_a, state_a = loops.load_run(tmp_path / "a")
    _, state_b = loops.load_run(tmp_path / "b")
    for x, y in zip(_leaves(state_a), _leaves(state_b)):
        np.testing.assert_array_equal(x, y)
    rows_a = (tmp_path / "a" / "metrics.csv").read_text().splitlines()
    rows_b = (tmp_path / "b" / "metrics.csv").read_text().splitlines()
    strip = lambda rows: [",".join(c for i, c in enumerate(r.split(",")) if i not in (3, 4)) for r in rows]  # noqa: E731
    assert strip(rows_a) == strip(rows_b)  # the same rows but for wall_s / steps_per_s
