"""A run's configuration: train settings, the chosen learner's config, env overrides;
and ``--set section.key=value`` parsing. Every learner config comes from the registry
(:mod:`mjxrl.registry`) by ``train.algo``."""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any

from mjxrl import config as config_lib
from mjxrl import core, registry, wrappers


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """What to train and for how long (learner hyperparameters live in the learner's config)."""

    env_id: str = "CheetahRun"
    algo: str = "ppo"
    num_envs: int = 128
    total_steps: int = 3_000_000
    seed: int = 0
    num_seeds: int = 1
    action_repeat: int = 1
    sim_to_real: wrappers.SimToRealConfig = wrappers.SimToRealConfig()  # sensor rates, noise, action dropping
    iterations_per_chunk: int = 0  # 0: the program's default (PPO: about one episode per chunk)
    reset_pool: int = 0  # > 0: episodes restart from one of this many start states per env (wrappers.VecEnv)
    checkpoint_every_chunks: int = 1
    eval_envs: int = 16
    eval_every_chunks: int = 0
    eval_at_start: bool = False
    eval_at_end: bool = True
    # > 0: every this many chunks a clip of the policy goes to videos/iter_<iteration>.mp4 and TensorBoard
    video_every_chunks: int = 0
    impl: str = "auto"
    threads: int = 0
    devices: int = 0  # devices the env batch is sharded over (all hosts'); 0 = every device (1 for native physics)
    # a file of mjxrl.algos.latent.models.save_encoder: the frozen encoder embeds the env's
    # ``pixels`` frame stack into ``obs["latent"]`` and the frames leave the observation
    # (wrappers.Embed); empty: observations as the env makes them
    encoder: str = ""

    def validate(self) -> None:
        """Raise ``ValueError`` on values that cannot work."""
        registry.get(self.algo)  # lists the valid algos
        for name in ("num_envs", "total_steps", "num_seeds", "action_repeat", "checkpoint_every_chunks", "eval_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("iterations_per_chunk", "eval_every_chunks", "threads", "devices", "reset_pool",
                     "video_every_chunks"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name} must be >= 0, got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Everything a run needs: train settings, the learner's config (of ``train.algo``), env overrides."""

    train: TrainConfig = TrainConfig()
    learner: Any = None
    env: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.learner is None:
            object.__setattr__(self, "learner", registry.get(self.train.algo).config_cls())

    def to_json(self) -> dict[str, Any]:
        """A JSON-able dict (written to ``config.json``); the learner's config under its algo's name."""
        return {"train": config_lib.to_dict(self.train), self.train.algo: config_lib.to_dict(self.learner),
                "env": dict(self.env)}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "ExperimentConfig":
        """Inverse of :meth:`to_json`, validating every key."""
        algo = d.get("train", {}).get("algo", "ppo")
        return make_config(d.get("train", {}), d.get(algo, {}), d.get("env", {}))


def make_config(train: dict | None = None, learner: dict | None = None, env: dict | None = None) -> ExperimentConfig:
    """Build a validated :class:`ExperimentConfig` from override dicts (``learner``: fields
    of the config of ``train["algo"]``, default PPO; nested fields as dicts or dotted keys)."""
    tcfg = config_lib.replace(TrainConfig(), train or {}, what="train")
    tcfg.validate()
    algo = registry.get(tcfg.algo)
    lcfg = config_lib.replace(algo.config_cls(), learner or {}, what=tcfg.algo)
    lcfg.validate()
    env = dict(env or {})
    if tcfg.impl != "auto" and "impl" not in env:
        env["impl"] = tcfg.impl
    if tcfg.threads and "threads" not in env:
        env["threads"] = tcfg.threads
    core.env_config(tcfg.env_id, **env)  # validates the env id and overrides
    return ExperimentConfig(tcfg, lcfg, env)


def parse_set(pairs: list[str], algo: str = "ppo") -> dict[str, dict[str, str]]:
    """Parse ``section.key=value`` strings into ``{"train": ..., "learner": ..., "env": ...}``.

    Sections: ``train``, ``env`` and the run's ``algo`` (e.g. ``ppo.learning_rate``,
    ``exploration.agent.learning_rate`` for a nested field); a bare key is looked up in
    train and the algo's config. Errors list the valid sections and keys.
    """
    learner_cls = registry.get(algo).config_cls
    out: dict[str, dict[str, str]] = {"train": {}, "learner": {}, "env": {}}
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"--set expects key=value, got {pair!r}")
        key, value = pair.split("=", 1)
        section, _, name = key.partition(".")
        if not name:
            section, name = _guess_section(key, algo, learner_cls)
        if section in registry.algos() and section != algo:
            raise ValueError(f"{key!r} configures --algo {section}, but this run's algo is {algo}; "
                             f"use {algo}.<field> (valid: {', '.join(config_lib.field_names(learner_cls))})")
        if section == algo:
            section = "learner"
        if section not in out:
            raise ValueError(f"unknown config section {section!r} in {key!r}; valid: train, {algo}, env")
        out[section][name] = value
    return out


def _guess_section(key: str, algo: str, learner_cls: type) -> tuple[str, str]:
    hits = [s for s, cls in (("train", TrainConfig), (algo, learner_cls)) if key in config_lib.field_names(cls)]
    if len(hits) == 1:
        return hits[0], key
    valid = [f"train.{k}" for k in config_lib.field_names(TrainConfig)] + [
        f"{algo}.{k}" for k in config_lib.field_names(learner_cls)
    ]
    raise ValueError(f"unknown config key {key!r}; valid: {', '.join(valid)}, env.<env field>")


def read_saved(run_dir: str | pathlib.Path) -> dict[str, Any]:
    """A run folder's ``config.json`` as a dict (errors name the file and the fix)."""
    path = pathlib.Path(run_dir) / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: pass a folder written by `mjxrl train --out`")
    try:
        saved = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON ({exc}); restore it or start a new run") from None
    if not isinstance(saved, dict) or not isinstance(saved.get("train"), dict) or "env_id" not in saved["train"]:
        raise ValueError(f"{path} holds no train.env_id: not a config written by `mjxrl train`")
    return saved


def differences(saved: dict[str, Any], requested: dict[str, Any], prefix: str = "") -> list[str]:
    """``section.field: saved -> requested`` for every field two ``to_json`` dicts disagree on."""
    out = []
    for key in sorted(set(saved) | set(requested)):
        a, b = saved.get(key), requested.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a!r} (saved) -> {b!r} (requested)")
    return out
