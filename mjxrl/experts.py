"""Scripted experts: the registry of jittable policies ``policy(obs, key) -> action``.

Each family's expert lives beside its env (``mjxrl.envs.fetch_expert``,
``shadow_hand_expert``, ``jaco_expert``, ``peg_insertion_expert``) as ``expert(env) ->
Policy``, built from the env it will drive: it reads the env's named observation slices
and public layout records. The experts are stateless: the phase (approach, descend,
grasp, carry, ...) is decided from the geometry every step, so an expert recovers when a
phase goes wrong. The HandReach expert holds actuator targets calibrated once per model on
the host (cached under ``$MJXRL_CACHE``, ``~/.cache/mjxrl``).

Their success rates are measured, not promised: ``python -m benchmarks.expert_success`` (every
expert; ``--env-ids JacoLift,JacoStack,JacoClear --episodes 100 --variant jaco`` for the arm's
block tasks) writes ``benchmarks/results/<device>/expert_success*.json``, and
``benchmarks/notes/expert_success.md`` reads them (per goal case, per stage reached). The tests
assert floors under them (``tests/test_fetch.py``, ``tests/test_shadow_hand.py``,
``tests/test_jaco_expert.py``), so a change that costs an expert its competence fails there.

Failure modes and the expert's design: the module docstring beside each env's expert.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import sys
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjxrl import core, files

Policy = core.Policy
# part of every expert-data key (HandReach calibrations, demonstrations): bump when an expert's calibration changes
DATA_VERSION = 4
CACHE = files.CACHE
# env id -> the module beside its env whose ``expert(env)`` builds the env's expert
EXPERT_MODULES: dict[str, str] = {
    "FetchReach": "mjxrl.envs.fetch_expert",
    "FetchPush": "mjxrl.envs.fetch_expert",
    "FetchPickAndPlace": "mjxrl.envs.fetch_expert",
    "FetchSlide": "mjxrl.envs.fetch_expert",
    "HandReach": "mjxrl.envs.shadow_hand_expert",
    "JacoLift": "mjxrl.envs.jaco_expert",
    "JacoStack": "mjxrl.envs.jaco_expert",
    "JacoClear": "mjxrl.envs.jaco_expert",
    "PegInsertion": "mjxrl.envs.peg_insertion_expert",
}


def model_digest(env: core.Env) -> str:
    """A digest of ``env``'s compiled model, start state, episode length and MuJoCo version
    (and :data:`DATA_VERSION`): the key of data calibrated on the model."""
    m = env.physics.mj_model
    buf = np.empty(mujoco.mj_sizeModel(m), np.uint8)
    mujoco.mj_saveModel(m, None, buf)
    h = hashlib.sha256(buf.tobytes())
    start = getattr(env, "initial_qpos", None)  # Fetch, HandReach
    start = getattr(env, "start_qpos", None) if start is None else start  # Jaco
    if start is None:
        raise ValueError(f"{type(env).__name__} has no initial_qpos or start_qpos to key its expert data by")
    h.update(f"{DATA_VERSION}:{env.episode_length}:{np.asarray(start).tobytes().hex()}:{mujoco.__version__}".encode())
    return h.hexdigest()[:16]


def version(env: core.Env) -> str:
    """The scripted expert's version for ``env``: a digest of this module's code, of the code
    of the env's expert module and of the env's model, start and episode length; caches of
    expert data are keyed by it."""
    code = inspect.getsource(sys.modules[__name__]).encode()
    module = EXPERT_MODULES.get(getattr(env, "env_id", ""))
    if module is not None:
        code += inspect.getsource(importlib.import_module(module)).encode()
    return hashlib.sha256(code + model_digest(env).encode()).hexdigest()[:12]


def with_noise(policy: Policy, sigma: float) -> Policy:
    """``policy`` with Gaussian action noise of std ``sigma`` (clipped to [-1, 1]): the demo
    mixes of papers that record imperfect experts."""
    if sigma <= 0:
        return policy

    def noisy(obs: core.Obs, key: jax.Array) -> jax.Array:
        k_pol, k_noise = jax.random.split(key)
        action = policy(obs, k_pol)
        return jnp.clip(action + sigma * jax.random.normal(k_noise, action.shape), -1.0, 1.0)

    return noisy


def expert_module(env: core.Env | str) -> Any:
    """The module beside ``env``'s family that holds its expert (and its demo preset); ``None`` for an
    env without a scripted expert."""
    name = EXPERT_MODULES.get(env if isinstance(env, str) else getattr(env, "env_id", ""))
    return None if name is None else importlib.import_module(name)


def available() -> list[str]:
    """Env ids with a scripted expert."""
    return sorted(EXPERT_MODULES)


def get(env: core.Env | str) -> Policy:
    """The scripted expert of ``env``, built for it (experts calibrated on the model, e.g.
    HandReach's, are calibrated on this env's). An env id builds the default env
    (``mjxrl.make(env_id)``): pass the env you run when its config differs.

    Raises:
      ValueError: the env has no scripted expert (the message lists those that do).
    """
    env_id = env if isinstance(env, str) else env.env_id
    if env_id not in EXPERT_MODULES:
        raise ValueError(f"no scripted expert for {env_id!r}; experts exist for: {', '.join(available())}")
    if isinstance(env, str):
        env = core.make(env_id)
    return importlib.import_module(EXPERT_MODULES[env_id]).expert(env)


def evaluate(env: core.Env, policy: Policy, key: jax.Array, num_episodes: int) -> float:
    """Fraction of episodes that end in success (the last step's ``success`` metric)."""
    from mjxrl import rollout

    *_, metrics = jax.jit(lambda k: rollout.expert_episodes(env, policy, k, num_episodes))(key)
    return float(jnp.mean(metrics["success"][:, -1]))
