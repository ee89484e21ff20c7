"""Training rate of reinforcement + imitation (``--algo gail``) on JacoLift, each learner beside
its references in the same process, the same env count and batch shape.

Rows (``variant``), all measured as steady-state env steps/s of the whole training chunk
(rollout, discriminator, PPO update; compile excluded; :func:`benchmarks.train_throughput.ours_ppo_rate`):

* ``ppo_state``: plain PPO (``--algo ppo``) on the physical state, the reference for the rest;
* ``gail_state``: PPO + discriminator + demonstration curriculum on the state (the cost of GAIL);
* ``gail_pixels``: the paper's visuomotor learner: 64x64 pixels + proprioception through the CNN
  + LSTM, the auxiliary head, the value on the state, the discriminator on ``object``, every
  step rendered by the JAX ray caster (the cost of seeing);
* ``ppo_pixels_rollout``: the pixel env stepped with random actions and no learner (the
  rendering floor the pixel learner cannot beat), as :mod:`benchmarks.jaco_throughput` measures.

Usage::

    python -m benchmarks.gail_throughput        # native, CPU
    python -m benchmarks.gail_throughput --set gail.discriminator.gradient_penalty=10 --variant gp  # every row
    bash benchmarks/device.sh gpu-gail   # GPU machine: --mode gpu (MJX-JAX, 1024 envs)

Target: the pixel learner >= 10K env steps/s including rendering on one H100.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax

from benchmarks.common import (Results, add_set_arguments, device_name, output_path, parse_sets, parser, source_commit,
                               versions)
from benchmarks.train_throughput import ours_ppo_rate, raw_step_runner
from benchmarks.presets import as_dict
from mjxrl import config as config_lib
from mjxrl.algos.gail import GAILConfig
from mjxrl.algos.ppo import PPOConfig

ENV_ID = "JacoLift"


def row_config(variant: str, num_envs: int, unroll: int, gail_over: dict[str, str] | None = None
               ) -> tuple[str, PPOConfig | GAILConfig, dict[str, Any]]:
    """(algo, learner config, env overrides) of a row; every row has ``num_envs`` sequences of ``unroll``
    steps per update, in 4 minibatches.

    ``gail_over``: ``--set gail.*`` overrides; the reference's PPO takes the ``gail.ppo.*`` ones, so
    both sides run the same PPO.
    """
    minibatches = 4 if num_envs % 4 == 0 else 1
    batch = {"unroll_length": unroll, "batch_size": num_envs // minibatches, "num_minibatches": minibatches}
    gail_over = dict(gail_over or {})
    if variant == "ppo_state":  # GAIL's PPO defaults (its initial action std; a noisier arm costs more physics)
        ppo = PPOConfig(**batch, policy_obs_key="state", value_obs_key="state", init_std=GAILConfig().ppo.init_std)
        ppo_over = {k.split(".", 1)[1]: v for k, v in gail_over.items() if k.startswith("ppo.")}
        return "ppo", config_lib.replace(ppo, ppo_over, what="gail.ppo"), {"pixels": False}
    gail = GAILConfig(num_demos=20, ppo=dataclasses.replace(GAILConfig().ppo, **batch))
    if variant == "gail_pixels":
        gail = dataclasses.replace(gail, ppo=dataclasses.replace(
            gail.ppo, policy_pixels_key="pixels", policy_obs_key="proprio", recurrent=True, value_obs_key="state",
            aux_obs_key="aux_target"))
    elif variant != "gail_state":
        raise ValueError(f"unknown variant {variant!r}; valid: ppo_state, gail_state, gail_pixels")
    return "gail", config_lib.replace(gail, gail_over, what="gail"), {"pixels": variant == "gail_pixels"}


def train_row(variant: str, num_envs: int, unroll: int, impl: str, chunks: int,
              sets: dict[str, dict[str, str]] | None = None) -> dict[str, Any]:
    """One learner's steady-state training rate (``sets``: :func:`benchmarks.common.parse_sets` of ``--set``)."""
    sets = sets or {"train": {}, "learner": {}, "env": {}}
    algo, learner, env = row_config(variant, num_envs, unroll, sets["learner"])
    env = {**sets["env"], **env}
    # a device call that runs out of time shows which row and which phase held it
    print(f"{variant}: building, compiling and timing {chunks + 1} chunks of {num_envs} x {unroll} steps ...",
          flush=True)
    res = ours_ppo_rate(num_envs, learner, chunks=chunks, impl=impl, env_over=env,
                        train_over={"eval_envs": 1, **sets["train"], "algo": algo}, env_id=ENV_ID,
                        log=lambda line: print(line, flush=True))
    return {"kind": "train", "variant": variant, "algo": algo, "num_envs": num_envs, "unroll": unroll, "impl": impl,
            "learner_config": as_dict(learner), "set": {k: v for k, v in sets.items() if v}, "env_overrides": env,
            **res}


def rollout_row(num_envs: int, steps: int, impl: str, env_over: dict[str, Any] | None = None) -> dict[str, Any]:
    """Pixel env steps/s with random actions (best of two timed runs after the warm-up)."""
    print(f"ppo_pixels_rollout: compiling and timing {num_envs} x {steps} steps ...", flush=True)
    run, compile_s = raw_step_runner(num_envs, steps, impl, env_id=ENV_ID,
                                     env_over={**(env_over or {}), "pixels": True})
    return {"kind": "rollout", "variant": "ppo_pixels_rollout", "num_envs": num_envs, "steps": steps, "impl": impl,
            "steps_per_s": num_envs * steps / min(run(), run()), "compile_s": compile_s}


def _print(r: dict[str, Any]) -> None:
    rel = f"  {r['vs_ppo_state']:.3f}x ppo_state" if "vs_ppo_state" in r else ""
    print(f"{r['variant']:>20} {r['num_envs']:>5} envs  {r['steps_per_s']:>10,.0f} env steps/s{rel}  "
          f"compile {r['compile_s']:.0f}s", flush=True)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure, print a table, write JSON (rewritten after every row)."""
    p = parser(__doc__)
    p.add_argument("--mode", choices=("cpu", "gpu"), default="cpu")
    p.add_argument("--envs", type=int, default=0, help="envs of every row (cpu 8, gpu 1024)")
    p.add_argument("--unroll", type=int, default=0, help="steps per sequence (cpu 10, gpu 50: the paper's K)")
    p.add_argument("--chunks", type=int, default=2, help="timed training chunks per row")
    p.add_argument("--variants", default="ppo_state,gail_state,gail_pixels,ppo_pixels_rollout")
    add_set_arguments(p, "gail")
    args = p.parse_args(argv)
    args.out = output_path(args, "gail_throughput")
    sets = parse_sets(args, "gail")
    gpu = args.mode == "gpu"
    impl = "jax" if gpu else "native"
    n = args.envs or (1024 if gpu else 8)
    unroll = args.unroll or (50 if gpu else 10)
    base = {"device": device_name(), "jax_backend": jax.default_backend(), "versions": versions(),
            "commit": source_commit(), "cores": os.cpu_count()}
    print(f"device: {base['device']}", flush=True)
    results = Results(args.out, _print, base)
    reference = None
    for variant in [v for v in args.variants.split(",") if v]:
        if variant == "ppo_pixels_rollout":
            row = rollout_row(n, unroll, impl, sets["env"])
        else:
            row = train_row(variant, n, unroll, impl, args.chunks, sets)
        if variant == "ppo_state":
            reference = row["steps_per_s"]
        if reference:
            row["vs_ppo_state"] = row["steps_per_s"] / reference
        results.add(row)
    results.close()


if __name__ == "__main__":
    main()
