"""PPO learns PointMassEasy (MLP and LSTM policies; advantages per batch or per minibatch) within a CPU-minute budget, fixed seeds."""

from __future__ import annotations

import numpy as np
import pytest

from mjxrl import loops

ENV = {"episode_length": 500, "solver_iterations": 1, "ls_iterations": 1}
PPO = {
    "unroll_length": 20,
    "batch_size": 32,
    "num_minibatches": 4,
    "num_updates_per_batch": 4,
    "learning_rate": 1e-3,
    "policy_hidden": (32, 32),
    "value_hidden": (64, 64),
    "entropy_cost": 1e-2,
    "discounting": 0.99,
}


def _learn(ppo_over, steps):
    cfg = loops.make_config(
        {"env_id": "PointMassEasy", "num_envs": 32, "total_steps": steps, "seed": 0, "eval_at_end": False}, {**PPO, **ppo_over}, ENV
    )
    result = loops.train(cfg, verbose=False)
    rets = [r["episode_return"] for r in result.metrics if not np.isnan(r["episode_return"])]
    return rets


@pytest.mark.parametrize(
    "ppo_over,steps",
    # default (minibatch) advantages, seed 0: past 150 after ~400K steps, ~320 at 700K
    [({}, 700_000), ({"recurrent": True, "lstm_size": 32}, 1_200_000),
     # slow: the pre-session-8 GAE timing, no longer the default; CI covers its update through
     # tests/test_gae.py (equal to the minibatch timing on the first step, different after)
     pytest.param({"advantages": "batch"}, 1_200_000, marks=pytest.mark.slow),
     # slow: bfloat16 matmuls are emulated on a CPU; CI covers the dtype through
     # tests/test_gae.py (one update tracks the float32 one within 5 % of the step)
     pytest.param({"compute_dtype": "bfloat16"}, 700_000, marks=pytest.mark.slow)],
    ids=["mlp", "lstm", "mlp-batch-advantages", "mlp-bfloat16"],
)
def test_ppo_learns_point_mass(ppo_over, steps):
    rets = _learn(ppo_over, steps)
    first, last = np.mean(rets[:2]), np.mean(rets[-3:])
    # random policy: ~1 per 500-step episode (the target is 1.5 cm wide); reaching it and
    # holding it earns up to ~450 (seed 0, MLP: ~370 after 1M steps)
    assert first < 10, f"task too easy at start: {first}"
    assert last > 150, f"no learning: first {first:.2f}, last {last:.2f}, curve {np.round(rets, 1)}"
