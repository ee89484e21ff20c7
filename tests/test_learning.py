"""PPO learns PointMassEasy (MLP and LSTM policies; advantages per batch or per minibatch) within a CPU-minute budget,
fixed seeds."""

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


def _learn(ppo_over, steps, seeds):
    """Per seed (0..seeds-1, vmapped in one program): the episode-return curve."""
    cfg = loops.make_config(
        {"env_id": "PointMassEasy", "num_envs": 32, "total_steps": steps, "seed": 0, "num_seeds": seeds,
         "eval_at_end": False}, {**PPO, **ppo_over}, ENV
    )
    result = loops.train(cfg, verbose=False)
    return [[r["episode_return"] for r in result.metrics if r["seed"] == s and not np.isnan(r["episode_return"])]
            for s in range(seeds)]


@pytest.mark.parametrize(
    "ppo_over,steps,seeds",
    # default (minibatch) advantages: the seed spread at 700K steps is wide (some seeds only
    # start to learn there), so the MLP case runs three seeds vmapped and asserts on them
    # together (measured returns: benchmarks/notes/main_job.md); the LSTM case on seed 0
    [({}, 700_000, 3), ({"recurrent": True, "lstm_size": 32}, 1_200_000, 1),
     # slow: the once-per-update GAE timing, no longer the default; CI covers its update through
     # tests/test_gae.py (equal to the minibatch timing on the first step, different after)
     pytest.param({"advantages": "batch"}, 1_200_000, 1, marks=pytest.mark.slow),
     # slow: bfloat16 matmuls are emulated on a CPU; CI covers the dtype through
     # tests/test_gae.py (one update tracks the float32 one within 5 % of the step)
     pytest.param({"compute_dtype": "bfloat16"}, 700_000, 3, marks=pytest.mark.slow)],
    ids=["mlp", "lstm", "mlp-batch-advantages", "mlp-bfloat16"],
)
def test_ppo_learns_point_mass(ppo_over, steps, seeds):
    curves = _learn(ppo_over, steps, seeds)
    first = [np.mean(c[:2]) for c in curves]
    last = [np.mean(c[-3:]) for c in curves]
    # random policy: ~1 per 500-step episode (the target is 1.5 cm wide); reaching it and
    # holding it earns up to ~450
    assert max(first) < 10, f"task too easy at start: {first}"
    msg = (f"no learning: first {np.round(first, 2)}, last {np.round(last, 1)}, "
           f"curves {[np.round(c, 0) for c in curves]}")
    if seeds == 1:
        assert last[0] > 150, msg
    else:  # most seeds learn, and the seeds learn on average
        assert np.mean(last) > 100 and sum(v > 100 for v in last) >= seeds - 1, msg
