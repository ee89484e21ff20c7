"""Adversarial active exploration's config (``--set exploration.<field>=...``)."""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

from mjxrl.algos import inverse_dynamics as idm
from mjxrl.algos.ppo import PPOConfig

METHODS = ("adversarial", "random", "demo", "curiosity", "noise")
ALIASES = {"ours": "adversarial"}  # the paper's name for its own method
STATE_KEY = "observation"


def default_agent() -> PPOConfig:
    """Table 1's agent: batch 2050 (41 sequences of 50), minibatch 50, lr 1e-3."""
    return PPOConfig(
        unroll_length=50, batch_size=1, num_minibatches=41, num_updates_per_batch=10, learning_rate=1e-3,
        entropy_cost=0.0, discounting=0.99, gae_lambda=0.95, clipping_epsilon=0.2, policy_hidden=(64, 64),
        value_hidden=(64, 64), activation="tanh", policy_obs_key=STATE_KEY, value_obs_key=STATE_KEY,
    )


@dataclasses.dataclass(frozen=True)
class ExplorationConfig:
    """One method's data collection and inverse-model training (see :mod:`mjxrl.algos.exploration`).

    The agent's batch is always one round: its ``unroll_length`` is set to the episode
    length and its ``num_minibatches`` to ``train.num_envs / agent.batch_size``.
    """

    method: Literal["adversarial", "ours", "random", "demo", "curiosity", "noise"] = "adversarial"
    model_batches_per_episode: int = 25
    buffer_episodes: int = 0  # Z_I capacity; 0: every episode of the run
    stabilise: bool = True
    delta: float = 1.5
    # random-action samples first for adversarial/curiosity/noise; -1: 30K on HandReach, else 0
    warmup_samples: int = -1
    noise_init: float = 0.1
    noise_target: float = 0.2
    noise_adapt: float = 1.01
    noise_hidden: tuple[int, ...] = (64, 64)
    icm_features: int = 64
    icm_hidden: tuple[int, ...] = (64,)
    icm_inverse_weight: float = 0.8  # Pathak et al.: (1 - beta) L_inverse + beta L_forward, beta = 0.2
    icm_batches: int = 50
    icm_batch_size: int = 64
    icm_learning_rate: float = 1e-3
    model_actions: int = -1  # action dims the model predicts; -1: 3 on blocked-gripper Fetch tasks, else all
    train_demos: int = 1000  # expert episodes the demo method draws from (the paper: 1000)
    eval_demos: int = 500  # held-out expert episodes the model follows at each evaluation
    demo_seed: int = 0
    record_losses: bool = False  # report every sampled model loss (batch_losses; the fig3 density)
    model: idm.InverseDynamicsConfig = idm.InverseDynamicsConfig()
    agent: PPOConfig = dataclasses.field(default_factory=default_agent)

    @property
    def collector(self) -> str:
        """The method's canonical name (``ours`` is ``adversarial``)."""
        return ALIASES.get(self.method, self.method)

    def warmup(self, env: Any) -> int:
        """Random-action samples before a learned collector takes over (default: the env's
        ``exploration_warmup``, 0 where it has none)."""
        if self.warmup_samples >= 0:
            return self.warmup_samples
        return int(getattr(env, "exploration_warmup", 0))

    def model_action_size(self, env: Any) -> int:
        """Action dims the model predicts: the paper's model "infers the gripper's action
        in 3-dimensional space" on the arm tasks; the default is the env's
        ``controlled_action_size`` (the gripper command a[3] has no effect where the gripper
        is blocked, Reach, Push, Slide, so it is left out there: it would only add
        irreducible noise to L_I and to the agent's reward; PickAndPlace needs the grasp)."""
        action_size = env.action_size
        if self.model_actions > 0:
            return min(self.model_actions, action_size)
        return int(getattr(env, "controlled_action_size", action_size))

    def validate(self) -> None:
        """Raise ``ValueError`` on values that cannot work."""
        if self.collector not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; valid: {', '.join(METHODS)} (ours = adversarial)")
        for name in ("model_batches_per_episode", "icm_batches", "icm_batch_size", "train_demos", "eval_demos"):
            if getattr(self, name) < 1:
                raise ValueError(f"exploration.{name} must be >= 1, got {getattr(self, name)}")
        self.model.validate()
        self.agent.validate()
