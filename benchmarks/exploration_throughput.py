"""Where an adversarial-exploration round goes, and samples/s of the whole program.

On FetchReach at the quick budget (3 seeds vmapped, 10 envs x 50 steps per round, 64-unit
model, 5 model batches per episode), times each piece of a round jitted on its own: the
on-policy collect (native or MJX physics + PPO acting), the agent's PPO update, the
inverse model's update (its batches of 50-step LSTM scans), the follow-expert
evaluation, and the whole engine chunk (4 rounds). Each ``--variants`` entry is a set of
``exploration.*`` overrides timed side by side in the same process (the first is the
reference); the variant ``stepped`` is the reference formulation of the inverse model's
loss: the whole flax network stepped inside the time loop (``episode_losses`` before the
FC stack, gate inputs and head were batched over time)::

    python -m benchmarks.exploration_throughput
    python -m benchmarks.exploration_throughput --set exploration.model.lstm_size=128 --set env.reward_type=dense

``--set`` (``exploration.*``, ``train.*``, ``env.*``) applies to every variant.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from typing import Any

import jax

from benchmarks.common import add_output_arguments, add_set_arguments, median_time, output_path, parse_sets, write_rows
from mjxrl import config as config_lib
from mjxrl import loops
from mjxrl.algos import exploration as ae
from mjxrl.algos.exploration.training import inverse_model
from mjxrl.algos import inverse_dynamics as idm

def stepped_episode_losses(state, config, states, actions, params=None):
    """``idm.episode_losses`` as the flax network stepped along the episode (the reference)."""
    import jax.numpy as jnp

    net = idm.InverseDynamicsNet(tuple(config.hidden), config.lstm_size, actions.shape[-1])
    params = state.params if params is None else params
    norm = lambda x: idm._normalise(state, config, x)  # noqa: E731, SLF001
    xs = (jnp.moveaxis(norm(states[..., :-1, :]), -2, 0), jnp.moveaxis(norm(states[..., 1:, :]), -2, 0))

    def step(carry, x):
        with jax.default_matmul_precision("highest"):
            return net.apply(params, carry, x[0], x[1])

    _, preds = jax.lax.scan(step, idm.initial_carry(config, actions.shape[:-2]), xs)
    return idm.loss_fn(config, actions, jnp.moveaxis(preds, 0, -2))


QUICK = ae.ExplorationConfig(model_batches_per_episode=5, train_demos=200, eval_demos=50,
                             model=idm.InverseDynamicsConfig(hidden=(64, 64, 64), lstm_size=64))


PARTS = ("collect", "update", "model_update", "evaluate", "chunk")


def profile(env_id: str, overrides: dict, seeds: int, num_envs: int, repeats: int, impl: str,
            base: ae.ExplorationConfig = QUICK, parts: tuple[str, ...] = PARTS,
            train_over: dict[str, Any] | None = None, env_over: dict[str, Any] | None = None) -> dict:
    """Median seconds of each piece of one round (all seeds), and samples/s of a 4-round chunk.

    ``overrides``: the variant's exploration fields on top of ``base``; ``train_over`` /
    ``env_over``: the run's ``--set train.*`` / ``env.*``.
    """
    cfg = config_lib.replace(base, overrides, what="exploration")
    config = loops.make_config({"env_id": env_id, "algo": "exploration", "num_envs": num_envs, "num_seeds": seeds,
                                "total_steps": 4 * num_envs * 50, "iterations_per_chunk": 4, "impl": impl,
                                **(train_over or {})},
                               config_lib.to_dict(cfg), env_over)
    setup = loops.build(config)
    state = loops.init_states(setup)
    learner = setup.program.learner
    seeds_map = lambda f: jax.jit(jax.vmap(f))  # noqa: E731
    collect = jax.jit(jax.vmap(lambda ts: loops.collect(setup, ts, (loops.SEED_AXIS,))[0], axis_name=loops.SEED_AXIS))
    batch = jax.block_until_ready(collect(state))
    keys = jax.random.split(jax.random.PRNGKey(1), seeds)
    model = inverse_model(setup.config.learner, setup.env, setup.config.train)  # its with_model part
    timers = {
        "collect": lambda: median_time(collect, state, repeats=repeats),
        "update": lambda: median_time(seeds_map(learner.update), state.learner, batch, keys, repeats=repeats),
        "model_update": lambda: median_time(seeds_map(model.update), state.learner.model, batch, keys, repeats=repeats),
        "evaluate": lambda: median_time(jax.jit(jax.vmap(lambda s: loops.evaluate(setup, s, jax.random.PRNGKey(0)))),
                                  state.learner, repeats=repeats),
    }
    out = {f"{name}_s": timers[name]() for name in parts if name in timers}
    if "chunk" in parts:
        chunk = loops.compile_chunk(setup, seeds, state)
        t = time.perf_counter()
        state, _ = chunk(loops.place(setup, state))
        jax.block_until_ready(state)
        out["chunk_compile_and_first_s"] = time.perf_counter() - t
        out["chunk_s"] = median_time(lambda s: chunk(loops.place(setup, s))[0], state, repeats=repeats)
        out["samples_per_s"] = 4 * num_envs * 50 * seeds / out["chunk_s"]
    if "update_s" in out and "model_update_s" in out:
        out["agent_update_s"] = out["update_s"] - out["model_update_s"]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default="FetchReach")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--num-envs", type=int, default=10)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--impl", default="auto")
    p.add_argument("--variants", default="stepped;method=adversarial;model.sample=episodes;model.scan_unroll=5",
                   help="';'-separated variants, each ','-separated exploration.* overrides; the first is the "
                        "reference")
    p.add_argument("--paper", action="store_true",
                   help="the paper's model and schedule (256-unit model, 25 batches per episode; demos: --demos)")
    p.add_argument("--demos", type=int, default=0, help="train and held-out demonstrations each (0: 200 / 50)")
    p.add_argument("--parts", default=",".join(PARTS), help=f"what to time, from {', '.join(PARTS)}")
    add_output_arguments(p)
    add_set_arguments(p, "exploration")
    args = p.parse_args(argv)
    sets = parse_sets(args, "exploration")
    args.out = output_path(args, "exploration_throughput")
    if args.seeds < 2:
        p.error("--seeds must be >= 2 (the pieces are timed vmapped over a seed axis)")
    base = ae.ExplorationConfig() if args.paper else QUICK
    if args.demos:
        base = dataclasses.replace(base, train_demos=args.demos, eval_demos=args.demos)
    base = config_lib.replace(base, sets["learner"], what="exploration")  # every variant's base
    parts = tuple(x for x in args.parts.split(",") if x)
    rows = []
    batched = idm.episode_losses
    for variant in args.variants.split(";"):
        overrides = dict(kv.split("=", 1) for kv in variant.split(",") if kv and kv != "stepped")
        idm.episode_losses = stepped_episode_losses if "stepped" in variant.split(",") else batched
        res = profile(args.env_id, overrides, args.seeds, args.num_envs, args.repeats, args.impl, base, parts,
                      sets["train"], sets["env"])
        rows.append({"variant": variant, **res})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
        _report(args, base, rows, sets)  # after every variant, so a run cut short keeps what it measured
    return 0


def _report(args, base, rows, sets) -> None:
    for key in ("samples_per_s", "model_update_s"):
        if key in rows[0]:
            for r in rows:
                r[f"{key}_vs_reference"] = r[key] / rows[0][key]
    cols = ["collect_s", "agent_update_s", "model_update_s", "evaluate_s", "chunk_s", "samples_per_s",
            "samples_per_s_vs_reference"]
    labels = ["collect s", "agent upd s", "model upd s", "eval s", "chunk s", "samples/s", "vs reference"]
    print(f"\n{'variant':<40}" + "".join(f"{c:>14}" for c in labels))
    for r in rows:
        print(f"{r['variant']:<40}" + "".join(f"{r[c]:14.3f}" if c in r else f"{'-':>14}" for c in cols))
    write_rows(args.out, rows, env_id=args.env_id, seeds=args.seeds, paper=args.paper, config=config_lib.to_dict(base),
               num_envs=args.num_envs, train_overrides=sets["train"], env_overrides=sets["env"])


if __name__ == "__main__":
    raise SystemExit(main())
