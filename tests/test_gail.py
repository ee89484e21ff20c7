"""Reinforcement + imitation (--algo gail): the discriminator, its reward, the hybrid
reward's endpoints, the demonstration curriculum and exact resume, on native FetchReach."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjxrl
from mjxrl import checkpoint, demos, experts, loops, rollout, wrappers
from mjxrl import learner as learner_lib
from mjxrl.algos import gail
from mjxrl.algos.gail import discriminator as disc_lib

from conftest import SMALL_PPO


@pytest.fixture(scope="module")
def env():
    return mjxrl.make("FetchReach", impl="native")


@pytest.fixture(scope="module")
def reach_demos(env):
    data, _ = demos.collect(env, 16, filter_trivial=True, seed=0, batch=64, verbose=False)
    return data


def _random_batch(env, num: int, steps: int, seed: int = 0) -> rollout.Transition:
    """``num`` episodes of ``steps`` uniform random actions as a ``[num, steps]`` batch."""

    @jax.jit
    def run(key):
        k_reset, k_act = jax.random.split(key)
        start = jax.vmap(env.reset)(jax.random.split(k_reset, num))
        actions = jax.random.uniform(k_act, (steps, num, env.action_size), minval=-1.0, maxval=1.0)

        def body(s, a):
            nxt = jax.vmap(env.step)(s, a)
            return nxt, rollout.Transition(obs=s.obs, action=a, extras=None, reward=nxt.reward,
                                           terminated=nxt.terminated, truncated=nxt.truncated, final_obs=nxt.obs,
                                           reset=jnp.zeros(num, bool))

        return jax.lax.scan(body, start, actions)[1]

    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), run(jax.random.PRNGKey(seed)))


def test_gail_reward_is_minus_log_one_minus_d_clipped():
    logit = jnp.array([-30.0, -2.0, 0.0, 1.5, 4.0, 50.0])
    d = jax.nn.sigmoid(logit)
    r = gail.gail_reward(logit, 10.0)
    np.testing.assert_allclose(r[1:5], -jnp.log(1.0 - d[1:5]), rtol=1e-5)
    assert r[0] >= 0.0 and r[0] < 1e-6  # agent-like: no reward
    assert r[-1] == 10.0  # clipped at the paper's 10
    assert np.all(np.diff(np.asarray(r)) >= 0)


def test_discriminator_separates_demos_from_random_transitions(env, reach_demos):
    config = disc_lib.DiscriminatorConfig(learning_rate=1e-3, updates_per_batch=50, batch_size=128)
    learner = disc_lib.make(config, gail.demo_features(config, reach_demos))
    batch = _random_batch(env, 16, 50)
    reward = jax.jit(disc_lib.reward(config))
    update = jax.jit(learner.update)
    state = learner.init(jax.random.PRNGKey(0))
    demo_batch = batch.replace(final_obs={"object": jnp.asarray(reach_demos.obs["object"][:, 1:])})
    before = float(reward(state, demo_batch).mean() - reward(state, batch).mean())
    for i in range(6):
        state, metrics = update(state, batch, jax.random.PRNGKey(i + 1))
    assert float(metrics["disc_accuracy"]) > 0.9, metrics
    r_demo, r_random = float(reward(state, demo_batch).mean()), float(reward(state, batch).mean())
    assert r_demo > r_random + 1.0 and r_demo - r_random > before + 1.0, (before, r_demo, r_random)


def test_discriminator_rejects_features_the_env_lacks(reach_demos):
    config = disc_lib.DiscriminatorConfig(obs_keys=("pixels",))
    with pytest.raises(ValueError, match="obs_keys.*not observations.*object"):
        gail.demo_features(config, reach_demos)


def test_hybrid_reward_endpoints_are_pure_rl_and_pure_gail(env, reach_demos):
    dcfg = disc_lib.DiscriminatorConfig()
    learner = disc_lib.make(dcfg, gail.demo_features(dcfg, reach_demos))
    state = learner.init(jax.random.PRNGKey(0))
    batch = _random_batch(env, 4, 20)
    r_gail = disc_lib.reward(dcfg)(state, batch)
    assert float(jnp.std(r_gail)) > 0
    hybrid = lambda lam: gail.hybrid_reward(gail.GAILConfig(lam=lam, discriminator=dcfg))(state, batch)  # noqa: E731
    np.testing.assert_array_equal(hybrid(0.0), batch.reward)
    np.testing.assert_array_equal(hybrid(1.0), r_gail)
    np.testing.assert_allclose(hybrid(0.3), 0.3 * r_gail + 0.7 * batch.reward, rtol=1e-6)


def test_curriculum_draws_clusters_uniformly_and_own_resets_with_eps(env, reach_demos):
    # FetchReach's "success" metric makes two clusters of very different sizes
    pool = demos.curriculum_pool(reach_demos, "success")
    assert pool.clusters == (0, 1) and len(pool.cluster) == 16 * 49
    sizes = np.bincount(pool.cluster)
    assert sizes.max() > 2 * sizes.min()
    eps = 0.3
    cur = wrappers.DemoCurriculum(env, reach_demos.starts(env), pool, eps)
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    picked = np.asarray(jax.jit(jax.vmap(lambda k: cur.demo_state(k)[1]))(keys))
    freq = np.bincount(pool.cluster[picked], minlength=2) / len(picked)
    np.testing.assert_allclose(freq, [0.5, 0.5], atol=0.03)  # uniform over clusters, not over states
    states = jax.jit(jax.vmap(cur.reset))(keys[:600])
    qpos = np.asarray(states.data.qpos)
    from_demo = (qpos[:, None, :] == pool.qpos[None]).all(-1).any(-1)
    assert abs((~from_demo).mean() - eps) < 0.06, (~from_demo).mean()
    # a demo start is the recorded state with the episode's own goal
    i = np.flatnonzero(from_demo)[0]
    j = np.flatnonzero((pool.qpos == qpos[i]).all(-1))[0]
    np.testing.assert_array_equal(np.asarray(states.obs["desired_goal"][i]), reach_demos.start["goal"][pool.episode[j]])
    np.testing.assert_array_equal(np.asarray(states.data.qvel[i]), pool.qvel[j])


def test_curriculum_rejects_bad_eps_and_old_demos(env, reach_demos):
    pool = demos.curriculum_pool(reach_demos)
    with pytest.raises(ValueError, match="eps"):
        wrappers.DemoCurriculum(env, reach_demos.starts(env), pool, 1.5)
    old = demos.Demos(reach_demos.env_id, reach_demos.start, reach_demos.obs, reach_demos.actions,
                      reach_demos.rewards, reach_demos.success, reach_demos.metrics)
    with pytest.raises(ValueError, match="collect them again"):
        demos.curriculum_pool(old)


def _gail_config(tmp_path, **train):
    small = {**SMALL_PPO, "policy_obs_key": "state", "value_obs_key": "state"}
    learner = {"num_demos": 12, "ppo": small, "discriminator": {"batch_size": 32, "updates_per_batch": 2}}
    base = {"env_id": "FetchReach", "algo": "gail", "num_envs": 8, "iterations_per_chunk": 2, "total_steps": 640,
            "eval_at_end": False}
    return loops.make_config({**base, **train}, learner, {})


def test_gail_run_resumes_exactly(tmp_path, monkeypatch):
    monkeypatch.setenv("MJXRL_CACHE", str(tmp_path / "cache"))
    cfg = _gail_config(tmp_path)  # 4 iterations of 160 = 2 chunks
    straight = loops.train(cfg, out_dir=tmp_path / "a", verbose=False)
    loops.train(cfg, out_dir=tmp_path / "b", verbose=False, stop_after_chunks=1)
    assert checkpoint.latest_step(tmp_path / "b" / "checkpoints") == 2
    resumed = loops.train(cfg, out_dir=tmp_path / "b", resume=True, verbose=False)
    leaves = lambda s: jax.tree.leaves((s.learner, s.source))  # noqa: E731  policy, value, discriminator, normalisers, envs
    for x, y in zip(leaves(straight.state), leaves(resumed.state), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert {"disc_loss", "disc_accuracy", "relabelled_reward_mean"} <= set(straight.metrics[-1])


def test_jaco_curriculum_starts_from_each_stage_exactly():
    env = mjxrl.make("JacoLift", impl="native", pixels=False)
    experts.version(env)  # expert data of the Jaco tasks is keyed by their start
    data, _ = demos.collect(env, 4, seed=0, batch=4, verbose=False)
    assert data.physics["qpos"].shape[:2] == (4, 101)
    pool = demos.curriculum_pool(data)
    assert set(pool.clusters) == {0, 1, 2}  # initial, reach, lift: the expert passes every stage
    cur = wrappers.DemoCurriculum(env, data.starts(env), pool, eps=0.0)
    keys = jax.random.split(jax.random.PRNGKey(0), 24)
    states, picked = jax.jit(jax.vmap(lambda k: (cur.reset(k), cur.demo_state(jax.random.split(k, 3)[1])[1])))(keys)
    picked = np.asarray(picked)
    np.testing.assert_array_equal(np.asarray(states.data.qpos), pool.qpos[picked])
    # the reset's stage (computed from the physical state) is the label the demo recorded for it
    np.testing.assert_array_equal(np.asarray(states.metrics["stage"]), pool.cluster[picked])
    assert len(set(pool.cluster[picked])) == 3


def test_policy_initial_std_is_the_papers():
    from mjxrl.algos import ppo
    from mjxrl.algos.ppo import networks

    config = gail.GAILConfig().ppo
    state = ppo.make(config, {"state": (5,)}, 3).init(jax.random.PRNGKey(0))
    _, (_, std) = networks.policy_step(state.params["policy"], state.normalizer, config, 3, None,
                                       {"state": jnp.ones((2, 5))}, None)
    np.testing.assert_allclose(std, np.exp(-1.0), rtol=0.03)  # exp(-1), up to the head's small initial weights
    with pytest.raises(ValueError, match="init_std"):
        ppo.PPOConfig(init_std=1e-4).validate()


def test_visuomotor_policy_shapes_carry_resets_and_update():
    from mjxrl import nets
    from mjxrl.algos import ppo

    config = ppo.PPOConfig(policy_pixels_key="pixels", policy_obs_key="proprio", value_obs_key="state",
                           recurrent=True, lstm_size=100, policy_hidden=(32,), value_hidden=(32,), unroll_length=4,
                           batch_size=2, num_minibatches=1, num_updates_per_batch=1, activation="tanh")
    spec = {"pixels": (64, 64, 3), "proprio": (24,), "state": (30,)}
    learner = ppo.make(config, spec, 9)
    state = learner.init(jax.random.PRNGKey(0))
    encoder = nets.PixelEncoder().init(jax.random.PRNGKey(0), jnp.zeros((64, 64, 3), jnp.uint8))
    assert encoder["params"]["Conv_0"]["kernel"].shape == (8, 8, 3, 16)
    assert encoder["params"]["Conv_1"]["kernel"].shape == (4, 4, 16, 32)
    assert encoder["params"]["Dense_0"]["kernel"].shape == (6 * 6 * 32, 128)

    rng = np.random.default_rng(0)
    obs = lambda n: {"pixels": jnp.asarray(rng.integers(0, 256, (n, 64, 64, 3)), jnp.uint8),  # noqa: E731
                     "proprio": jnp.asarray(rng.normal(size=(n, 24)), jnp.float32),
                     "state": jnp.asarray(rng.normal(size=(n, 30)), jnp.float32)}
    o = obs(2)
    carry0 = learner.initial_carry((2,))
    act = jax.jit(learner.act, static_argnums=4)
    action, extras, carry1 = act(state, o, carry0, jax.random.PRNGKey(1), True)
    assert action.shape == (2, 9) and carry1[0].shape == (2, 100)
    assert float(jnp.abs(carry1[1]).sum()) > 0
    # pixels reach the action: another frame, another action
    other = dict(o, pixels=255 - o["pixels"])
    assert not np.allclose(act(state, other, carry0, jax.random.PRNGKey(1), True)[0], action)
    # resetting the carry where an episode starts gives the fresh episode's action
    reset = learner_lib.reset_carry(learner, carry1, jnp.array([True, False]))
    np.testing.assert_array_equal(reset[1][0], 0.0)
    np.testing.assert_array_equal(reset[1][1], carry1[1][1])

    steps = [obs(2) for _ in range(5)]
    seq = lambda xs: jax.tree.map(lambda *a: jnp.stack(a, 1), *xs)  # noqa: E731  [S, T]
    acts = [act(state, s, carry0, jax.random.PRNGKey(i), False) for i, s in enumerate(steps[:4])]
    batch = rollout.Transition(obs=seq(steps[:4]), action=jnp.stack([a[0] for a in acts], 1),
                               extras=seq([a[1] for a in acts]), reward=jnp.ones((2, 4)),
                               terminated=jnp.zeros((2, 4), bool), truncated=jnp.zeros((2, 4), bool),
                               final_obs=seq(steps[1:]), reset=jnp.zeros((2, 4), bool).at[:, 0].set(True),
                               carry0=carry0)
    new, metrics = jax.jit(learner.update)(state, batch, jax.random.PRNGKey(2))
    assert np.isfinite(float(metrics["policy_loss"]))
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), new.params["policy"], state.params["policy"])
    assert moved["params"]["encoder"]["Conv_0"]["kernel"] > 0  # the CNN is trained through the LSTM


def _square_frames(rng, n):
    """Black 64x64 frames with a white 12-pixel square at a random place; target: its centre in [0, 1]."""
    frames = np.zeros((n, 64, 64, 3), np.uint8)
    corner = rng.integers(0, 52, (n, 2))
    for i, (r, c) in enumerate(corner):
        frames[i, r:r + 12, c:c + 12] = 255
    return frames, ((corner + 6) / 64.0).astype(np.float32)


def test_auxiliary_head_learns_to_locate_an_object_from_pixels(tmp_path):
    """``ppo.aux_obs_key``: the head on the CNN's features regresses ``aux_target`` from each
    update's frames; on fresh frames every update, its error falls (it learned the mapping,
    not the frames); its parameters and optimiser resume exactly from a checkpoint."""
    from mjxrl.algos import ppo

    config = ppo.PPOConfig(policy_pixels_key="pixels", policy_obs_key="proprio", value_obs_key="state",
                           recurrent=True, lstm_size=16, policy_hidden=(16,), value_hidden=(16,), unroll_length=4,
                           batch_size=8, num_minibatches=1, num_updates_per_batch=1, activation="tanh",
                           aux_obs_key="aux_target", aux_updates=40, aux_batch_size=32, aux_learning_rate=1e-3)
    spec = {"pixels": (64, 64, 3), "proprio": (3,), "state": (4,), "aux_target": (2,)}
    learner = ppo.make(config, spec, 2)
    state = learner.init(jax.random.PRNGKey(0))
    assert state.params["policy"]["params"]["aux_head"]["Dense_2"]["kernel"].shape[-1] == 2
    rng = np.random.default_rng(0)
    update = jax.jit(learner.update)
    losses = []
    for i in range(6):
        frames, target = _square_frames(rng, 32)
        obs = {"pixels": jnp.asarray(frames.reshape(8, 4, 64, 64, 3)), "proprio": jnp.zeros((8, 4, 3)),
               "state": jnp.zeros((8, 4, 4)), "aux_target": jnp.asarray(target.reshape(8, 4, 2))}
        batch = rollout.Transition(obs=obs, action=jnp.zeros((8, 4, 2)),
                                   extras=ppo.ActOutput(jnp.zeros((8, 4, 2)), jnp.zeros((8, 4))),
                                   reward=jnp.zeros((8, 4)), terminated=jnp.zeros((8, 4), bool),
                                   truncated=jnp.zeros((8, 4), bool), final_obs=obs,
                                   reset=jnp.zeros((8, 4), bool).at[:, 0].set(True),
                                   carry0=learner.initial_carry((8,)))
        state, metrics = update(state, batch, jax.random.PRNGKey(i))
        losses.append(float(metrics["aux_loss"]))
    # predicting the mean position has error ~ 2 * var(U[6/64, 58/64]) ~ 0.11
    assert losses[-1] < 0.3 * losses[0] and losses[-1] < 0.03, losses
    # the head and its optimiser are part of the learner's state: a checkpoint resumes them exactly
    checkpoint.save(tmp_path / "ckpt", 6, state, {})
    restored, _ = checkpoint.restore(tmp_path / "ckpt", learner.init(jax.random.PRNGKey(9)))
    after = [update(s, batch, jax.random.PRNGKey(7))[0] for s in (state, restored)]
    for x, y in zip(jax.tree.leaves(after[0]), jax.tree.leaves(after[1]), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ValueError, match="needs ppo.policy_pixels_key"):
        ppo.PPOConfig(aux_obs_key="aux_target").validate()
    with pytest.raises(ValueError, match="'aux_target' not produced"):
        ppo.make(dataclasses.replace(config, aux_obs_key="aux_target"), {k: v for k, v in spec.items()
                                                                         if k != "aux_target"}, 2)


def test_demonstrations_of_a_pixel_env_come_from_its_state_twin():
    """GAIL's demos never need frames (D reads ``object``, the curriculum physical states), so a
    pixel env's are collected without rendering, with every other setting the same."""
    from mjxrl import core
    from mjxrl.algos.gail.training import demo_env

    env = core.make("JacoLift", pixels=True, block_mass=0.12)
    twin = demo_env(env)
    assert twin.config == dataclasses.replace(env.config, pixels=False)
    assert "pixels" not in twin.observation_shapes() and "object" in twin.observation_shapes()
    assert demo_env(twin) is twin


def test_visuomotor_replay_encodes_all_frames_at_once_and_matches_stepping():
    """The update replays a visuomotor policy with every frame through the CNN in one batch and
    only the LSTM in the time loop; that is the same function as stepping it (with resets)."""
    from mjxrl.algos import ppo
    from mjxrl.algos.ppo import networks

    config = ppo.PPOConfig(policy_pixels_key="pixels", policy_obs_key="proprio", value_obs_key="state",
                           recurrent=True, lstm_size=8, policy_hidden=(8,), value_hidden=(8,), activation="tanh")
    spec = {"pixels": (64, 64, 3), "proprio": (3,), "state": (4,)}
    state = ppo.make(config, spec, 2).init(jax.random.PRNGKey(0))
    rng = np.random.default_rng(1)
    obs = {"pixels": jnp.asarray(rng.integers(0, 256, (2, 5, 64, 64, 3)), jnp.uint8),
           "proprio": jnp.asarray(rng.normal(size=(2, 5, 3)), jnp.float32), "state": jnp.zeros((2, 5, 4))}
    reset = jnp.zeros((2, 5), bool).at[:, 0].set(True).at[0, 3].set(True)
    carry0 = networks.initial_carry(config, (2,))
    mean, std = networks.replay_policy(state.params["policy"], state.normalizer, config, 2, obs, reset, carry0)
    carry, means = carry0, []
    for t in range(5):
        carry, (m, _) = networks.policy_step(state.params["policy"], state.normalizer, config, 2, carry,
                                             jax.tree.map(lambda x: x[:, t], obs), reset[:, t])
        means.append(m)
    np.testing.assert_allclose(mean, jnp.stack(means, 1), rtol=1e-5, atol=1e-6)
    assert mean.shape == std.shape == (2, 5, 2)


# Pure GAIL (no task reward) on FetchReach as it learnt (experiments/results/cpu-2core/gail_attempts/FetchReach.json:
# seeds 0-3 reach eval success 1.0 by 300K steps, training success >= 0.8 from 115-140K); the paper's
# discriminator training (5 steps at 1e-4, no penalty) did not learn it at any budget tried.
GAIL_ONLY = {"lam": 1.0, "curriculum_eps": 0.5, "num_demos": 100,
             "ppo": {"batch_size": 32, "num_minibatches": 4, "unroll_length": 25, "discounting": 0.95},
             "discriminator": {"gradient_penalty": 10.0, "learning_rate": 1e-3, "updates_per_batch": 50,
                               "reward_form": "logit"}}


def test_gail_only_learns_fetch_reach_from_the_scripted_experts_demonstrations(tmp_path, monkeypatch):
    """Imitation alone: the policy never sees the task reward, and reaches >= 80 % of the
    expert's success (the expert succeeds in every episode, benchmarks.expert_success) from
    the env's own resets within about two CPU minutes (seed 0)."""
    monkeypatch.setenv("MJXRL_CACHE", str(tmp_path / "cache"))
    cfg = loops.make_config({"env_id": "FetchReach", "algo": "gail", "num_envs": 32, "total_steps": 200_000,
                             "seed": 0, "eval_envs": 64, "eval_every_chunks": 0, "eval_at_end": True},
                            GAIL_ONLY, {})
    result = loops.train(cfg, out_dir=tmp_path / "run", verbose=False)
    final = result.metrics[-1]
    first = next(r for r in result.metrics if not np.isnan(r["episode_return"]))
    assert final["eval_success"] >= 0.8, final["eval_success"]
    assert final["episode_return"] > first["episode_return"] + 20  # the sparse task return, from about -42
