"""``--algo gail``: PPO with a GAIL discriminator and a demonstration curriculum, on the engine.

The learner is PPO composed with the discriminator (:func:`mjxrl.learner.with_model`):
each iteration's batch is relabelled with the hybrid reward, computed with the
discriminator as it is before its own update on that batch, and PPO's GAE runs on it
inside the same jitted update. Unrolls start from the :class:`~mjxrl.wrappers.DemoCurriculum`
(unless ``curriculum_eps`` is 1); evaluation runs the deterministic policy from the env's
own resets and reports its return and final-step metrics (``eval_success``, ...).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import numpy as np

from mjxrl import core, demos as demos_lib, learner as learner_lib, wrappers
from mjxrl import program as program_lib
from mjxrl.algos.gail import discriminator as disc_lib
from mjxrl.algos.gail.config import GAILConfig
from mjxrl.algos.ppo.training import composed


def hybrid_reward(config: GAILConfig) -> Callable[[Any, Any], jax.Array]:
    """``reward(discriminator state, batch) = lam * r_gail + (1 - lam) * r_task`` per transition."""
    gail = disc_lib.reward(config.discriminator)

    def reward(state, batch) -> jax.Array:
        if config.lam == 0.0:  # exactly the task reward (the RL baseline)
            return batch.reward
        r = gail(state, batch)
        return r if config.lam == 1.0 else config.lam * r + (1.0 - config.lam) * batch.reward

    return reward


def demo_features(config: disc_lib.DiscriminatorConfig, demos: demos_lib.Demos) -> np.ndarray:
    """The demonstrations' transitions as discriminator features ``(N * T, feature)``: the
    observation each step reached (and its action), as the agent's are taken."""
    obs = {k: v[:, 1:] for k, v in demos.obs.items()}
    x = disc_lib.features(config, obs, demos.actions)
    return np.asarray(x).reshape(-1, x.shape[-1])


def demo_env(env: core.Env) -> core.Env:
    """The env whose demonstrations GAIL uses: ``env``, or, when its config renders pixels
    (``pixels=True``), the same task without rendering. The discriminator reads object
    features and the curriculum physical states, never frames, and rendering every step
    is most of a pixel env's cost (and its frames most of a demo file)."""
    cfg = getattr(env, "config", None)
    if not getattr(cfg, "pixels", False):
        return env
    fields = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    return core.make(env.env_id, **{**fields, "pixels": False})


def load_demos(config: GAILConfig, env: core.Env) -> demos_lib.Demos:
    """``config.demos_file`` (checked against :func:`demo_env`), else the scripted expert's
    demos in it (collected once and cached)."""
    env = demo_env(env)
    if config.demos_file:
        return demos_lib.load(config.demos_file, env=env)
    return demos_lib.cached_split(env, config.num_demos, 0, seed=config.demo_seed)[0]


def program(config: GAILConfig, env: core.Env, train: Any,
            constrain: Callable[[int, int], Any]) -> program_lib.Program:
    """PPO + discriminator on ``train.num_envs`` envs (see the module docstring)."""
    config.validate()
    demos = load_demos(config, env)
    model = disc_lib.make(config.discriminator, demo_features(config.discriminator, demos))
    compose = lambda ppo_learner: learner_lib.with_model(ppo_learner, model, hybrid_reward(config))  # noqa: E731
    train_env = env
    if config.curriculum_eps < 1.0:
        pool = demos_lib.curriculum_pool(demos, config.stage_metric)
        train_env = wrappers.DemoCurriculum(env, demos.starts(env), pool, config.curriculum_eps)
    return composed(config.ppo, env, train, constrain, compose, train_env, config, eval_metrics=True)
