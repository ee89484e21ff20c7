"""mjxrl: accelerator-native robot learning on MuJoCo MJX."""

from mjxrl.core import Env, EnvState, env_config, make, registered_envs

__all__ = ["Env", "EnvState", "env_config", "make", "registered_envs", "train"]


def train(*args, **kwargs):
    """Train a learner on an env; see :func:`mjxrl.loops.train`."""
    from mjxrl import loops

    return loops.train(*args, **kwargs)
