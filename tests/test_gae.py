"""GAE against a hand-computed case, including truncation bootstrapping."""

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
