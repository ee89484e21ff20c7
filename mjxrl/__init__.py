"""mjxrl: accelerator-native robot learning on MuJoCo MJX."""

import jax as _jax

# Explicit matmul precision: float32 everywhere (TPU/GPU defaults would use bf16/TF32 passes).
_jax.config.update("jax_default_matmul_precision", "highest")

from mjxrl.core import Env, EnvState, env_config, make, registered_envs  # noqa: E402

__all__ = ["Env", "EnvState", "env_config", "make", "registered_envs", "train"]


def train(*args, **kwargs):
    """Train a learner on an env; see :func:`mjxrl.loops.train`."""
    from mjxrl import loops

    return loops.train(*args, **kwargs)
