"""Reinforcement + imitation's config (``--set gail.<field>=...``; Zhu et al. 2018)."""

from __future__ import annotations

import dataclasses
import math

from mjxrl.algos.gail.discriminator import DiscriminatorConfig
from mjxrl.algos.ppo import PPOConfig


@dataclasses.dataclass(frozen=True)
class GAILConfig:
    """PPO on the hybrid reward ``lam * r_gail + (1 - lam) * r_task`` with a GAIL
    discriminator and demonstrations as a reset curriculum (:mod:`mjxrl.algos.gail`).

    ``lam`` 0.5 is the paper's full model; 0 is its RL baseline, 1 its GAIL baseline;
    ``curriculum_eps`` 1 is its "no demonstration curriculum" baseline. The paper gives no
    value for eps: 0.5 keeps half the episodes on the env's own start distribution (the one
    evaluation uses) while the other half trains every stage.
    """

    lam: float = 0.5
    curriculum_eps: float = 0.5
    stage_metric: str = "stage"  # per-step metric whose values cluster the demo states (one cluster if absent)
    demos_file: str = ""  # a file of `mjxrl demos collect`; empty: the scripted expert's, collected once and cached
    num_demos: int = 100
    demo_seed: int = 0
    discriminator: DiscriminatorConfig = DiscriminatorConfig()
    # the paper's initial policy std exp(-1) (exp(-3) for clearing: set gail.ppo.init_std)
    ppo: PPOConfig = dataclasses.field(default_factory=lambda: PPOConfig(init_std=math.exp(-1)))

    def validate(self) -> None:
        """Raise ``ValueError`` on values that cannot work."""
        if not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"gail.lam (the weight of r_gail in the hybrid reward) must be in [0, 1], got {self.lam}")
        if not 0.0 <= self.curriculum_eps <= 1.0:
            raise ValueError(f"gail.curriculum_eps must be in [0, 1] (1: no curriculum), got {self.curriculum_eps}")
        if self.num_demos < 1:
            raise ValueError(f"gail.num_demos must be >= 1, got {self.num_demos}")
        self.discriminator.validate()
        self.ppo.validate()
