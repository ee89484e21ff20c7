"""GAE against a hand-computed case, including truncation bootstrapping."""

import jax.flatten_util  # noqa: F401
import jax.numpy as jnp
import numpy as np

from mjxrl import rollout
from mjxrl.algos import ppo


def test_gae_hand_computed():
    # 4 steps of one env: step 1 is truncated (bootstrap from final obs value 10),
    # step 3 is terminated (no bootstrap).
    r = jnp.array([[1.0, 2.0, 3.0, 4.0]])
    v = jnp.array([[0.5, 1.0, 1.5, 2.0]])
    nv = jnp.array([[1.0, 10.0, 2.0, 99.0]])  # value of the state reached by each step
    term = jnp.array([[False, False, False, True]])
    done = jnp.array([[False, True, False, True]])
    g, lam = 0.9, 0.8
    adv, targets = ppo.gae(r, v, nv, term, done, g, lam)
    d0 = 1 + g * 1.0 - 0.5
    d1 = 2 + g * 10.0 - 1.0
    d2 = 3 + g * 2.0 - 1.5
    d3 = 4 + 0.0 - 2.0
    a3 = d3
    a2 = d2 + g * lam * a3
    a1 = d1  # trace cut at the episode end
    a0 = d0 + g * lam * a1
    expect = np.array([[a0, a1, a2, a3]])
    np.testing.assert_allclose(adv, expect, rtol=1e-6)
    np.testing.assert_allclose(targets, expect + np.asarray(v), rtol=1e-6)


def _random_batch(key, seqs=8, steps=6, obs_dim=3, action_size=2):
    import jax

    k = jax.random.split(key, 6)
    done = jax.random.uniform(k[3], (seqs, steps)) < 0.15
    # as in a rollout: the state a step reaches is the next step's observation unless the
    # episode ended there (then the next observation is a reset)
    states = jax.random.normal(k[0], (seqs, steps + 1, obs_dim))
    ends = jax.random.normal(k[5], (seqs, steps, obs_dim))
    final = jnp.where(done[..., None], ends, states[:, 1:])
    raw = jax.random.normal(k[1], (seqs, steps, action_size))
    return rollout.Transition(
        obs={"state": states[:, :-1]},
        action=jnp.tanh(raw),
        extras=ppo.ActOutput(raw_action=raw, log_prob=-jnp.ones((seqs, steps))),
        reward=jax.random.normal(k[2], (seqs, steps)),
        terminated=done & (jax.random.uniform(k[4], (seqs, steps)) < 0.5),
        truncated=done,
        final_obs={"state": final},
        reset=jnp.zeros((seqs, steps), bool),
    )


def test_minibatch_advantages_equal_batch_ones_on_the_first_step():
    """With one epoch of one minibatch the critic has not moved yet, so advantages computed
    at the minibatch step (Brax's timing) give the same update as those of the batch;
    with more steps they differ (the critic is re-read)."""
    import jax

    batch = _random_batch(jax.random.key(1))
    base = dict(batch_size=8, num_minibatches=1, num_updates_per_batch=1, policy_hidden=(8,), value_hidden=(8,),
                max_grad_norm=0.0, normalize_observations=False)
    results = {}
    for epochs in (1, 3):
        for timing in ("batch", "minibatch"):
            cfg = ppo.PPOConfig(**base | {"num_updates_per_batch": epochs, "advantages": timing})
            learner = ppo.make(cfg, {"state": (3,)}, 2)
            state = learner.init(jax.random.key(0))
            new, _ = learner.update(state, batch, jax.random.key(5))
            results[epochs, timing] = jax.flatten_util.ravel_pytree(new.params)[0]
    np.testing.assert_allclose(results[1, "minibatch"], results[1, "batch"], rtol=1e-5, atol=1e-6)
    assert not np.allclose(results[3, "minibatch"], results[3, "batch"], atol=1e-6)


def test_bfloat16_compute_keeps_float32_state_and_tracks_the_float32_update():
    """``ppo.compute_dtype="bfloat16"`` runs the MLPs in bfloat16 but keeps parameters, the
    optimiser and the loss in float32; one update moves the parameters like float32 does
    (bfloat16 has an 8-bit mantissa: the two agree to ~0.5 % of the step here, not exactly)."""
    import jax

    batch = _random_batch(jax.random.key(2), seqs=16, steps=8)
    base = dict(batch_size=8, num_minibatches=2, num_updates_per_batch=2, policy_hidden=(16, 16), value_hidden=(32, 32))
    moved = {}
    for dtype in ("float32", "bfloat16"):
        cfg = ppo.PPOConfig(**base | {"compute_dtype": dtype})
        learner = ppo.make(cfg, {"state": (3,)}, 2)
        state = learner.init(jax.random.key(0))
        new, metrics = learner.update(state, batch, jax.random.key(5))
        program = str(jax.make_jaxpr(lambda s, b: learner.update(s, b, jax.random.key(5)))(state, batch))
        assert ("bf16" in program) == (dtype == "bfloat16")
        flat = jax.flatten_util.ravel_pytree(new.params)[0]
        assert flat.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(flat)))
        assert all(np.isfinite(float(v)) for v in metrics.values())
        moved[dtype] = flat - jax.flatten_util.ravel_pytree(state.params)[0]
        action, _, _ = learner.act(new, {"state": batch.obs["state"][:, 0]}, None, jax.random.key(3))
        assert action.dtype == jnp.float32
    step = float(jnp.linalg.norm(moved["float32"]))
    assert step > 0
    assert float(jnp.linalg.norm(moved["bfloat16"] - moved["float32"])) < 0.05 * step


def test_bfloat16_compute_rejects_recurrent_policies():
    import pytest

    with pytest.raises(ValueError, match="compute_dtype"):
        ppo.PPOConfig(recurrent=True, compute_dtype="bfloat16").validate()
    with pytest.raises(ValueError, match="float32"):
        ppo.PPOConfig(compute_dtype="float16").validate()


def test_value_learning_rate_scales_only_the_value_networks_steps():
    """``ppo.value_learning_rate`` (Zhu et al.'s 1e-3 value / 1e-4 policy): Adam is elementwise,
    so the policy moves exactly as with one shared rate and the value moves by the ratio."""
    import jax

    batch = _random_batch(jax.random.key(3))
    base = dict(batch_size=8, num_minibatches=1, num_updates_per_batch=2, policy_hidden=(8,), value_hidden=(8,),
                learning_rate=1e-4, advantages="batch", max_grad_norm=0.0)  # nothing else couples the two networks
    for flat in (True, False):
        steps = {}
        for value_lr in (0.0, 1e-3):
            learner = ppo.make(ppo.PPOConfig(**base | {"value_learning_rate": value_lr, "flat_optimizer": flat}),
                               {"state": (3,)}, 2)
            state = learner.init(jax.random.key(0))
            new, _ = learner.update(state, batch, jax.random.key(5))
            steps[value_lr] = {k: jax.flatten_util.ravel_pytree(new.params[k])[0]
                               - jax.flatten_util.ravel_pytree(state.params[k])[0] for k in ("policy", "value")}
        np.testing.assert_allclose(steps[1e-3]["policy"], steps[0.0]["policy"], rtol=1e-5, atol=1e-9)
        assert float(jnp.abs(steps[0.0]["value"]).max()) > 0
        # the first Adam step is lr * sign(g); the second differs from 10x only through the new gradients
        ratio = float(jnp.linalg.norm(steps[1e-3]["value"]) / jnp.linalg.norm(steps[0.0]["value"]))
        assert 5.0 < ratio < 12.0, ratio
