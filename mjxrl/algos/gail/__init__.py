"""Reinforcement + imitation (Zhu et al. 2018): a GAIL discriminator, the hybrid reward
and the demonstration curriculum, composed with PPO (``--algo gail``)."""

from mjxrl.algos.gail.config import GAILConfig
from mjxrl.algos.gail.discriminator import DiscriminatorConfig, DiscriminatorState, bce_loss, gail_reward
from mjxrl.algos.gail.training import demo_features, hybrid_reward, program

__all__ = ["DiscriminatorConfig", "DiscriminatorState", "GAILConfig", "bce_loss", "demo_features", "gail_reward",
           "hybrid_reward", "program"]
