"""Latent-DDPG building blocks: time-contrastive autoencoder, latent dynamics, trajectory optimisation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mjxrl import loops, nets, optim
from mjxrl.algos.latent import models, trajopt


def test_encoder_embeds_on_the_unit_sphere_frame_by_frame():
    enc = models.Encoder()
    stack = jax.random.randint(jax.random.PRNGKey(0), (2, 64, 64, 9), 0, 256).astype(jnp.uint8)
    params = enc.init(jax.random.PRNGKey(1), stack[0, ..., :3])
    z = models.embed_stack(enc, params, stack)
    assert z.shape == (2, 60)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(z).reshape(2, 3, 20), axis=-1), 1.0, rtol=1e-5)
    for i in range(3):  # oldest frame first, each embedded alone
        np.testing.assert_allclose(z[:, 20 * i: 20 * (i + 1)], enc.apply(params, stack[..., 3 * i: 3 * i + 3]),
                                   atol=1e-6)


def test_contrastive_term_on_hand_made_embeddings():
    e = jnp.eye(3)
    a, b, c = e[0], e[1], e[2]  # unit vectors sqrt(2) apart
    m = 0.5
    assert float(models.contrastive_loss(a, a, b, m)) == pytest.approx(0.0)  # neighbour equal, random far enough
    assert float(models.contrastive_loss(a, a, a, m)) == pytest.approx(m)  # random image on top: the full margin
    assert float(models.contrastive_loss(a, b, c, m)) == pytest.approx(np.sqrt(2))  # neighbour far: its distance
    assert float(models.contrastive_loss(a, a, b, 2.0)) == pytest.approx(2.0 - np.sqrt(2))  # margin beyond the gap


def _squares(n: int, size: int = 16):
    """Episodes of a 4-pixel square drifting right one pixel per frame: (n, size, size, 3)."""
    x = np.zeros((n, size, size, 3), np.float32)
    for t in range(n):
        col = t % (size - 4)
        row = (t // (size - 4)) * 3 % (size - 4)
        x[t, row: row + 4, col: col + 4] = (1.0, 0.5, 0.2)
    return jnp.asarray(x)


def test_autoencoder_learns_to_reconstruct_and_keeps_neighbours_close():
    enc, dec = models.Encoder(channels=(8, 8, 8)), models.Decoder(image_size=16, channels=(8, 8, 8))
    images = _squares(48)
    params = {"encoder": enc.init(jax.random.PRNGKey(0), images[:1]), "decoder": dec.init(jax.random.PRNGKey(1),
                                                                                         jnp.zeros((1, 20)))}
    opt = optax.adam(3e-3)

    def sample(key):
        t = jax.random.randint(key, (32,), 0, 47)
        r = jax.random.randint(jax.random.fold_in(key, 1), (32,), 0, 48)
        return images[t], images[t + 1], images[r]

    def loss(p, mb):
        return models.autoencoder_loss(enc, dec, p, *mb, margin=0.5)

    before = loss(params, sample(jax.random.PRNGKey(5)))[1]
    params, _, _ = jax.jit(lambda p: optim.sampled(opt, loss, p, opt.init(p), sample,
                                                   jax.random.PRNGKey(2), 600))(params)
    after = loss(params, sample(jax.random.PRNGKey(5)))[1]
    assert float(after["reconstruction"]) < 0.5 * float(before["reconstruction"])
    z = np.asarray(enc.apply(params["encoder"], images))
    near = np.linalg.norm(z[1:] - z[:-1], axis=1).mean()
    far = np.linalg.norm(z[:, None] - z[None], axis=-1).mean()
    assert near < 0.5 * far, (near, far)


def test_dynamics_rotates_the_stack_and_learns_a_linear_system():
    dyn = models.Dynamics()
    key = jax.random.PRNGKey(0)
    A = 0.5 * jax.random.normal(key, (20, 20)) / np.sqrt(20)
    B = 0.5 * jax.random.normal(jax.random.fold_in(key, 1), (6, 20)) / np.sqrt(6)
    params = dyn.init(key, jnp.zeros((1, 60)), jnp.zeros((1, 6)))
    z, a = jnp.ones((2, 60)), jnp.zeros((2, 6))
    nxt = models.predict(dyn, params, z, a)
    np.testing.assert_array_equal(nxt[:, :40], z[:, 20:])  # Eq. 4: the two newer frames move up

    def sample(k):
        z = jax.random.normal(k, (256, 60))
        a = jax.random.uniform(jax.random.fold_in(k, 1), (256, 6), minval=-1, maxval=1)
        return z, a, z[:, 40:] @ A + a @ B

    def loss(p, mb):
        return models.dynamics_loss(dyn, p, *mb)

    opt = optax.adam(1e-3)
    params, _, metrics = jax.jit(lambda p: optim.sampled(opt, loss, p, opt.init(p), sample, key, 1500))(params)
    test = sample(jax.random.PRNGKey(9))
    err = float(loss(params, test)[0])
    scale = float(jnp.mean(jnp.linalg.norm(test[2], axis=-1)))
    assert err < 0.1 * scale, (err, scale)


def test_lbfgs_finds_a_quadratics_optimum_through_the_same_code_path():
    want = jnp.array([[0.4, -0.2], [0.9, 0.0], [-0.7, 0.3]])
    f = lambda acts: -jnp.sum((acts - want) ** 2)  # noqa: E731
    best, end, start = jax.jit(lambda a0: trajopt.optimise(f, a0, iterations=20))(jnp.zeros((3, 2)))
    np.testing.assert_allclose(best, want, atol=1e-4)
    assert float(end) > float(start)
    # an optimum outside the bounds: the plan ends on the bound, inside [-1, 1]
    best, _, _ = trajopt.optimise(lambda acts: -jnp.sum((acts - 3.0) ** 2), jnp.zeros(2))
    assert np.all(np.asarray(best) <= 1.0) and np.all(np.asarray(best) > 0.99)


def _random_planning_models(key, num_states):
    """A random actor, critic and dynamics model (small MLPs, 4-d latent, 2-d action) and
    ``num_states`` random latent states to plan from."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    critic_net, actor_net = nets.MLP((32, 32), 1, "relu"), nets.MLP((32,), 2, "relu")
    dyn = models.Dynamics(latent_size=4, hidden=(32, 32))
    pc, pa = critic_net.init(k1, jnp.zeros((1, 6))), actor_net.init(k2, jnp.zeros((1, 4)))
    pd = dyn.init(k3, jnp.zeros((1, 4)), jnp.zeros((1, 2)))
    actor = lambda z: jnp.tanh(actor_net.apply(pa, z))  # noqa: E731
    critic = lambda z, a: critic_net.apply(pc, jnp.concatenate([z, a]))[0]  # noqa: E731
    dynamics = lambda z, a: models.predict(dyn, pd, z, a)  # noqa: E731
    return actor, critic, dynamics, jax.random.normal(k4, (num_states, 4))


def test_exploration_improves_the_q_objective_over_the_actors_plan():
    """A random critic and dynamics (MLPs) and a random actor: for each of 8 latent states
    (vmapped) the optimised plan scores at least the actor's own plan under f_Q, mostly more."""
    actor, critic, dynamics, zs = _random_planning_models(jax.random.PRNGKey(0), 8)
    for name in ("q", "final_q", "r+q"):
        first, info = jax.jit(jax.vmap(lambda z: trajopt.explore(actor, critic, dynamics, z, 5, name,
                                                                  reward=lambda z: -jnp.sum(z * z))))(zs)
        assert first.shape == (8, 2) and np.all(np.abs(np.asarray(first)) <= 1.0)
        gain = np.asarray(info["objective_end"] - info["objective_start"])
        assert np.all(gain >= 0) and np.mean(gain > 1e-4) >= 0.75, (name, gain)
    with pytest.raises(ValueError, match="unknown objective 'v'; valid: q, r\\+q, final_q"):
        trajopt.objective("v", critic, None, dynamics, zs[0], jnp.zeros((3, 2)))


def test_an_unrolled_plan_searches_as_the_looped_one():
    """``unrolled=True`` (the plan's steps written out, a GPU's speed option) is the same
    computation: the same first actions and objective values from the same states, to float32
    rounding."""
    actor, critic, dynamics, zs = _random_planning_models(jax.random.PRNGKey(3), 4)
    plan = lambda unrolled: jax.jit(jax.vmap(lambda z: trajopt.explore(  # noqa: E731
        actor, critic, dynamics, z, 4, "q", iterations=5, unrolled=unrolled)))(zs)
    (a_loop, i_loop), (a_flat, i_flat) = plan(False), plan(True)
    np.testing.assert_allclose(np.asarray(a_flat), np.asarray(a_loop), atol=1e-4)
    np.testing.assert_allclose(np.asarray(i_flat["objective_end"]), np.asarray(i_loop["objective_end"]), rtol=1e-4,
                               atol=1e-5)
    assert np.all(np.asarray(i_loop["objective_end"] - i_loop["objective_start"]) >= 0)
    # and it is written out: the objective's gradient compiles with no loop left (the looped one has two)
    grad = lambda unrolled: jax.jit(jax.grad(lambda acts: trajopt.objective(  # noqa: E731
        "q", critic, None, dynamics, zs[0], acts, unrolled))).lower(jnp.zeros((5, 2))).compile().as_text()
    assert " while(" in grad(False) and " while(" not in grad(True)


def test_a_frozen_encoder_embeds_the_pixel_cheetah_for_a_learner():
    """Frames of random CheetahRunPixels steps train the autoencoder; ``wrappers.Embed`` then
    gives the env a ``latent`` observation (3 unit vectors) in place of its pixels, and the
    hidden frame stack keeps shifting underneath."""
    from mjxrl import core, wrappers

    env = core.make("CheetahRunPixels", impl="native")

    @jax.jit
    def frames(key):
        def body(s, a):
            s = env.step(s, a)
            return s, s.obs["pixels"][..., -3:]

        return jax.lax.scan(body, env.reset(key), jnp.sin(jnp.arange(12.0)[:, None] + jnp.arange(6.0)))[1]

    enc, params, metrics = models.train_autoencoder(frames(jax.random.PRNGKey(0))[None], jax.random.PRNGKey(1),
                                                    steps=30, batch_size=8, channels=(8, 8, 8))
    assert float(metrics["reconstruction"][-1]) < float(metrics["reconstruction"][0])
    embedded = wrappers.Embed(env, lambda px: models.embed_stack(enc, params, px))

    @jax.jit
    def two(key):
        e0 = embedded.reset(key)
        return e0, embedded.step(e0, jnp.ones(6))

    e0, e1 = two(jax.random.PRNGKey(2))
    assert "pixels" not in e1.obs and e1.obs["latent"].shape == (60,) and "state" in e1.obs
    np.testing.assert_allclose(np.linalg.norm(np.asarray(e1.obs["latent"]).reshape(3, 20), axis=1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(e1.task.hidden[..., :6]), np.asarray(e0.task.hidden[..., 3:]))
    # the stack's embedding shifts too
    np.testing.assert_allclose(e1.obs["latent"][:40], e0.obs["latent"][20:], atol=1e-6)
    with pytest.raises(ValueError, match="the env has no observation 'rgb'; it has: pixels, state"):
        wrappers.Embed(env, lambda x: x, in_key="rgb").reset(jax.random.PRNGKey(0))


def test_saved_encoder_round_trips_and_embeds_a_run_through_train_encoder(tmp_path):
    enc = models.Encoder(channels=(4, 4, 4))
    params = enc.init(jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3), jnp.uint8))
    path = models.save_encoder(tmp_path / "enc.msgpack", enc, params)
    loaded, restored = models.load_encoder(path)
    assert loaded == enc
    for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(restored)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # a run with train.encoder sees the frozen encoder's latent of its frame stack, not the frames
    setup = loops.build(loops.make_config({"env_id": "CheetahRunPixels", "algo": "ddpg", "num_envs": 2,
                                           "encoder": str(path)}, {"obs_key": "latent"}))
    obs = jax.eval_shape(setup.env.reset, jax.random.PRNGKey(0)).obs
    assert "pixels" not in obs and obs["latent"].shape == (60,)
    with pytest.raises(FileNotFoundError, match="no encoder file at .*train one with"):
        models.load_encoder(tmp_path / "missing.msgpack")
    (tmp_path / "bad.msgpack").write_bytes(b"\x81\xa1a\x01")
    with pytest.raises(ValueError, match="is not an encoder file of save_encoder"):
        models.load_encoder(tmp_path / "bad.msgpack")
