"""Proximal policy optimisation (Schulman et al. 2017): config, networks, losses, learner.

``ppo.make(config, obs_spec, action_size)`` builds the :class:`~mjxrl.learner.Learner`;
``ppo.program`` is the training program the engine runs for ``--algo ppo``.
"""

from mjxrl.algos.ppo.config import PPOConfig
from mjxrl.algos.ppo.learner import ActOutput, PPOState, learning_rate, make, optimizer
from mjxrl.algos.ppo.losses import UpdateData, gae
from mjxrl.algos.ppo.training import program

__all__ = ["ActOutput", "PPOConfig", "PPOState", "UpdateData", "gae", "learning_rate", "make", "optimizer", "program"]
