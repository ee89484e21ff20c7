"""The algorithm registry: ``--algo`` names -> (config class, program factory).

Adding an algorithm is one module exposing a frozen config dataclass and
``program(config, env, train, constrain) -> mjxrl.program.Program``, plus one line
here. Entries are imported on first use, so importing the engine imports no algorithm.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable

# name -> (module, config class attribute, program factory attribute)
_ALGOS: dict[str, tuple[str, str, str]] = {
    "ppo": ("mjxrl.algos.ppo", "PPOConfig", "program"),
    "exploration": ("mjxrl.algos.exploration", "ExplorationConfig", "program"),
    "gail": ("mjxrl.algos.gail", "GAILConfig", "program"),
    "ddpg": ("mjxrl.algos.ddpg", "DDPGConfig", "program"),
}


@dataclasses.dataclass(frozen=True)
class Algo:
    """A registered algorithm: its config class and its program factory."""

    name: str
    config_cls: type
    program: Callable[..., Any]


def algos() -> list[str]:
    """Registered algorithm names."""
    return list(_ALGOS)


def get(name: str) -> Algo:
    """The registered algorithm ``name`` (``ValueError`` lists the valid ones)."""
    if name not in _ALGOS:
        raise ValueError(f"unknown algo {name!r}; valid: {', '.join(_ALGOS)}")
    module, cfg, prog = _ALGOS[name]
    mod = importlib.import_module(module)
    return Algo(name, getattr(mod, cfg), getattr(mod, prog))
