"""The PPO configurations the benchmarks compare, as typed values (as Playground's
``dm_control_suite_params`` names its presets), and the two adjustments every comparison needs:
a batch that holds whole env batches, and the same hyperparameters in Brax's terms."""

from __future__ import annotations

import dataclasses
from typing import Any

from mjxrl import config as config_lib
from mjxrl.algos.ppo import PPOConfig

# Playground's CheetahRun Brax PPO config, in mjxrl's terms: both sides use it on an accelerator.
PLAYGROUND_PPO = PPOConfig(
    unroll_length=30,
    batch_size=1024,
    num_minibatches=32,
    num_updates_per_batch=16,
    learning_rate=1e-3,
    entropy_cost=1e-2,
    discounting=0.995,
    gae_lambda=0.95,
    reward_scaling=10.0,
    clipping_epsilon=0.3,
    max_grad_norm=0.0,
    policy_hidden=(32, 32, 32, 32),
    value_hidden=(256, 256, 256, 256, 256),
    activation="swish",
)
# mjxrl's CPU-sized defaults: on a CPU, Playground's config needs ~1M env steps per update, so both
# sides use these instead.
CPU_PPO = PPOConfig()


def preset(cpu_sized: bool, overrides: dict[str, Any] | None = None) -> PPOConfig:
    """:data:`CPU_PPO` or :data:`PLAYGROUND_PPO` with ``overrides`` (strings are coerced, unknown keys refused)."""
    return config_lib.replace(CPU_PPO if cpu_sized else PLAYGROUND_PPO, overrides or {}, what="ppo")


def fit_batch(cfg: PPOConfig, num_envs: int) -> PPOConfig:
    """Grow ``batch_size`` so that each update holds a whole number of env batches.

    Both PPO implementations need ``batch_size * num_minibatches`` to be a multiple of
    ``num_envs``; the CPU config (512 sequences) is widened for 1024+ envs.
    """
    if (cfg.batch_size * cfg.num_minibatches) % num_envs == 0:
        return cfg
    per_mb = -(-num_envs // cfg.num_minibatches)
    return dataclasses.replace(cfg, batch_size=max(cfg.batch_size, per_mb))


def as_dict(cfg: PPOConfig | dict[str, Any]) -> dict[str, Any]:
    """``cfg`` as the learner overrides of :func:`mjxrl.loops.make_config` and as a JSON row (lists for tuples).

    A dict is taken as learner overrides already (another algorithm's, such as GAIL's) and copied.
    """
    items = cfg.items() if isinstance(cfg, dict) else config_lib.to_dict(cfg).items()
    return {k: list(v) if isinstance(v, tuple) else v for k, v in items}


def to_brax(cfg: PPOConfig, num_envs: int) -> dict[str, Any]:
    """The same PPO hyperparameters as Brax ``ppo.train`` overrides."""
    return dict(
        num_envs=num_envs,
        unroll_length=cfg.unroll_length,
        batch_size=cfg.batch_size,
        num_minibatches=cfg.num_minibatches,
        num_updates_per_batch=cfg.num_updates_per_batch,
        learning_rate=cfg.learning_rate,
        entropy_cost=cfg.entropy_cost,
        discounting=cfg.discounting,
        gae_lambda=cfg.gae_lambda,
        reward_scaling=cfg.reward_scaling,
        clipping_epsilon=cfg.clipping_epsilon,
        max_grad_norm=cfg.max_grad_norm or None,
        normalize_observations=True,
        policy_hidden_layer_sizes=tuple(cfg.policy_hidden),
        value_hidden_layer_sizes=tuple(cfg.value_hidden),
    )
