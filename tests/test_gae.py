"""GAE against a hand-computed case, including truncation bootstrapping."""

import jax.flatten_util  # noqa: F401
import jax.numpy as jnp
import numpy as np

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
    return ppo.Transition(
        obs={"state": states[:, :-1]},
        raw_action=jax.random.normal(k[1], (seqs, steps, action_size)),
        log_prob=-jnp.ones((seqs, steps)),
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
            state = ppo.init(jax.random.key(0), {"state": (3,)}, 2, cfg)
            new, _ = ppo.update(state, batch, cfg, 2)
            results[epochs, timing] = jax.flatten_util.ravel_pytree(new.params)[0]
    np.testing.assert_allclose(results[1, "minibatch"], results[1, "batch"], rtol=1e-5, atol=1e-6)
    assert not np.allclose(results[3, "minibatch"], results[3, "batch"], atol=1e-6)
