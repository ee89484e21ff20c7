"""Deep deterministic policy gradient (Lillicrap et al. 2016) on a device replay buffer.

``ddpg.make(config, obs_spec, action_size)`` builds the :class:`~mjxrl.learner.Learner`;
``ddpg.program`` is the training program the engine runs for ``--algo ddpg``.
"""

from mjxrl.algos.ddpg.config import DDPGConfig
from mjxrl.algos.ddpg.learner import DDPGState, make, polyak
from mjxrl.algos.ddpg.noise import ou_coefficients, ou_step, stationary_std
from mjxrl.algos.ddpg.training import demo_transitions, load_demos, program

__all__ = ["DDPGConfig", "DDPGState", "demo_transitions", "load_demos", "make", "ou_coefficients", "ou_step", "polyak",
           "program", "stationary_std"]
