"""mjxrl: accelerator-native robot learning on MuJoCo MJX."""

import os as _os

# Running from a source checkout (``python -m ...`` in the repo root puts the folder
# ``mjxrl/`` ahead of the installed package): the top-level ``envs/`` folder is what an
# install maps to ``mjxrl.envs``, so let the package find it there too.
_root = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
if not _os.path.isdir(_os.path.join(__path__[0], "envs")) and _os.path.isfile(_os.path.join(_root, "envs", "__init__.py")):
    __path__.append(_root)

from mjxrl.core import Env, EnvState, env_config, make, registered_envs  # noqa: E402

__all__ = ["Env", "EnvState", "env_config", "make", "registered_envs", "train"]


def train(*args, **kwargs):
    """Train a learner on an env; see :func:`mjxrl.loops.train`."""
    from mjxrl import loops

    return loops.train(*args, **kwargs)
