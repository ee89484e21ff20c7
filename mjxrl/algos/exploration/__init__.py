"""Adversarial active exploration for inverse-dynamics learning (Hong et al., CoRL 2019)
and its baselines, as one program on the engine (``--algo exploration``).

Methods (``exploration.method``), all feeding the same inverse dynamics model
(:mod:`mjxrl.algos.inverse_dynamics`) with the same sample budget and model-update
schedule:

* ``adversarial`` (the paper's "ours"; ``ours`` is accepted): a PPO agent rewarded by the
  model's loss on its own transitions, computed with the current model and stabilised as
  ``r := -|r - delta|`` (the raw loss scale, never normalised before the transform).
* ``random``: uniform actions in [-1, 1].
* ``demo``: expert demonstrations instead of collection: each round draws ``num_envs``
  episodes uniformly from the training demonstrations (1000 by default; the paper draws
  200 episodes per iteration from 1000).
* ``curiosity``: PPO rewarded by the error of a forward model on features phi (ICM).
* ``noise``: adaptive parameter-space noise on a policy network that is never trained.

For HandReach, ``adversarial``, ``curiosity`` and ``noise`` start from ``warmup_samples``
(default 30K there, 0 elsewhere) of random actions, which count towards the budget.

Choices where the paper is silent (config fields): beta = 1 (with it, FetchReach's L_I
drops below delta = 1.5 early, where -|L - delta| = L - delta is just a shifted reward:
the transform binds only while losses exceed delta); PPO after Schulman et al. 2017's
MuJoCo settings (policy 64x64 tanh, 10 epochs, gamma 0.99, lambda 0.95) with Table 1's
batch 2050 / minibatch 50 / lr 1e-3; the agent sees the model's state x
(``obs["observation"]``), not the goal; the same model-update schedule for every method
(Table 1 lists 500 batches per update for Curiosity and Noise without their period); during
a warm-up the whole collector (curiosity's ICM too) waits.
"""

from mjxrl.algos.exploration.config import ALIASES, METHODS, STATE_KEY, ExplorationConfig, default_agent
from mjxrl.algos.exploration.training import adversarial_reward, program, stabilise

__all__ = ["ALIASES", "METHODS", "STATE_KEY", "ExplorationConfig", "adversarial_reward", "default_agent", "program",
           "stabilise"]
