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
    bash benchmarks/device.sh gpu-gail   # GPU machine: --mode gpu (MJX-JAX, 1024 envs)

Target: the pixel learner >= 10K env steps/s including rendering on one H100.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

import jax

from benchmarks.common import add_output_arguments, device_name, output_path, source_commit, versions, write_rows
from benchmarks.train_throughput import ours_ppo_rate, raw_step_runner
from mjxrl.algos.gail import GAILConfig

ENV_ID = "JacoLift"


def learner_overrides(variant: str, num_envs: int, unroll: int) -> tuple[str, dict[str, Any], dict[str, Any]]:
    """(algo, learner overrides, env overrides) of a row; every row has ``num_envs`` sequences of ``unroll`` steps
    per update, in 4 minibatches."""
    minibatches = 4 if num_envs % 4 == 0 else 1
    batch = {"unroll_length": unroll, "batch_size": num_envs // minibatches, "num_minibatches": minibatches}
    if variant == "ppo_state":  # GAIL's PPO defaults (its initial action std; a noisier arm costs more physics)
        return "ppo", {**batch, "policy_obs_key": "state", "value_obs_key": "state",
                       "init_std": GAILConfig().ppo.init_std}, {"pixels": False}
    gail = {f"ppo.{k}": v for k, v in batch.items()} | {"num_demos": 20}
    if variant == "gail_state":
        return "gail", gail, {"pixels": False}
    if variant == "gail_pixels":
        return "gail", gail | {"ppo.policy_pixels_key": "pixels", "ppo.policy_obs_key": "proprio",
                               "ppo.recurrent": True, "ppo.value_obs_key": "state",
                               "ppo.aux_obs_key": "aux_target"}, {"pixels": True}
    raise ValueError(f"unknown variant {variant!r}; valid: ppo_state, gail_state, gail_pixels")


def train_row(variant: str, num_envs: int, unroll: int, impl: str, chunks: int) -> dict[str, Any]:
    """One learner's steady-state training rate."""
    algo, learner, env = learner_overrides(variant, num_envs, unroll)
    res = ours_ppo_rate(num_envs, learner, chunks=chunks, impl=impl, env_over=env,
                        train_over={"algo": algo, "eval_envs": 1}, env_id=ENV_ID)
    return {"kind": "train", "variant": variant, "algo": algo, "num_envs": num_envs, "unroll": unroll, "impl": impl,
            "learner_overrides": learner, "env_overrides": env, **res}


def rollout_row(num_envs: int, steps: int, impl: str) -> dict[str, Any]:
    """Pixel env steps/s with random actions (best of two timed runs after the warm-up)."""
    run, compile_s = raw_step_runner(num_envs, steps, impl, env_id=ENV_ID, env_over={"pixels": True})
    return {"kind": "rollout", "variant": "ppo_pixels_rollout", "num_envs": num_envs, "steps": steps, "impl": impl,
            "steps_per_s": num_envs * steps / min(run(), run()), "compile_s": compile_s}


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure, print a table, write JSON (rewritten after every row)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_output_arguments(p)
    p.add_argument("--mode", choices=("cpu", "gpu"), default="cpu")
    p.add_argument("--envs", type=int, default=0, help="envs of every row (cpu 8, gpu 1024)")
    p.add_argument("--unroll", type=int, default=0, help="steps per sequence (cpu 10, gpu 50: the paper's K)")
    p.add_argument("--chunks", type=int, default=2, help="timed training chunks per row")
    p.add_argument("--variants", default="ppo_state,gail_state,gail_pixels,ppo_pixels_rollout")
    args = p.parse_args(argv)
    args.out = output_path(args, "gail_throughput")
    gpu = args.mode == "gpu"
    impl = "jax" if gpu else "native"
    n = args.envs or (1024 if gpu else 8)
    unroll = args.unroll or (50 if gpu else 10)
    base = {"device": device_name(), "jax_backend": jax.default_backend(), "versions": versions(),
            "commit": source_commit(), "cores": os.cpu_count(),
            "command": " ".join(["python -m benchmarks.gail_throughput"] + (sys.argv[1:] if argv is None else argv))}
    print(f"device: {base['device']}", flush=True)
    rows: list[dict[str, Any]] = []
    reference = None
    for variant in [v for v in args.variants.split(",") if v]:
        row = rollout_row(n, unroll, impl) if variant == "ppo_pixels_rollout" else train_row(variant, n, unroll, impl,
                                                                                                  args.chunks)
        if variant == "ppo_state":
            reference = row["steps_per_s"]
        if reference:
            row["vs_ppo_state"] = row["steps_per_s"] / reference
        rows.append(dict(base, **row))
        write_rows(args.out, rows)
        rel = f"  {row['vs_ppo_state']:.3f}x ppo_state" if "vs_ppo_state" in row else ""
        print(f"{variant:>20} {n:>5} envs  {row['steps_per_s']:>10,.0f} env steps/s{rel}  "
              f"compile {row['compile_s']:.0f}s", flush=True)


if __name__ == "__main__":
    main()
