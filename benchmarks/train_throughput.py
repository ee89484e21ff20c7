"""Throughput of mjxrl on CheetahRun against the anchor (Playground CheetahRun + Brax PPO).

Two measurements, both sides in the same process and with the same settings:

* raw env-step rate: random actions, ``jit(scan(vmap(step)))``, timed after a warm-up
  call, compile time reported separately;
* PPO training rate: env steps/s of the whole training loop in steady state (compile
  excluded), plus the time from the call's start to the end of the first update.

PPO settings: on an accelerator both sides use Playground's own CheetahRun config
(2048 envs, unroll 30, batch 1024 x 32 minibatches, 16 epochs, policy 4x32, value
5x256, discount 0.995, reward scaling 10). On a CPU that config needs ~1M env steps
per update (minutes per update on 2 cores), so both sides use mjxrl's CPU-sized
defaults (``--cpu-config``, see :data:`benchmarks.presets.CPU_PPO`) at each env count.

Usage (the result goes to ``benchmarks/results/<device>/train_throughput[-<variant>].json``)::

    python -m benchmarks.train_throughput
    python -m benchmarks.train_throughput --raw-envs 256,1024,4096,16384 --ppo-envs 2048 --variant wide
    # another env (no anchor exists): its training rate against its own raw-step rate
    python -m benchmarks.train_throughput --env-id FetchPush --no-anchor --ppo-envs 2048 --raw-envs 2048 \
        --variant FetchPush
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any, Callable

import jax

from benchmarks.common import (add_output_arguments, add_set_arguments, block, device_name, output_path, parse_sets,
                               start_states, versions, write_rows)
from benchmarks.presets import as_dict, fit_batch, preset, to_brax
from mjxrl import loops
from mjxrl.algos.ppo import PPOConfig

def raw_step_runner(num_envs: int, steps: int, impl: str = "jax", threads: int = 0, seed: int = 0,
                    env_id: str = "CheetahRun", env_over: dict[str, Any] | None = None):
    """A timed runner of ``jit(scan(vmap(env.step)))`` with random actions, and its compile time.

    Each call of the runner continues from where the last one stopped and returns its wall time.
    ``env_over``: env config overrides (``solver_loop``, ``ls_iterations``, ...).
    """
    import mjxrl

    env = mjxrl.make(env_id, impl=impl, threads=threads, **(env_over or {}))
    key = jax.random.split(jax.random.PRNGKey(seed))[0]
    state = start_states(env, num_envs, seed)
    step = jax.vmap(env.step)

    def rollout(state, key):
        def body(carry, _):
            s, k = carry
            k, k_act = jax.random.split(k)
            a = jax.random.uniform(k_act, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            return (step(s, a), k), None

        return jax.lax.scan(body, (state, key), None, length=steps)[0]

    t = time.perf_counter()
    compiled = jax.jit(rollout).lower(state, key).compile()
    compile_s = time.perf_counter() - t
    carry = [block(compiled(state, key))]  # warm-up

    def run() -> float:
        t = time.perf_counter()
        carry[0] = block(compiled(*carry[0]))
        return time.perf_counter() - t

    return run, compile_s


def ours_raw_step_rate(num_envs: int, steps: int = 1000, seed: int = 0, impl: str = "jax",
                       env_over: dict[str, Any] | None = None, env_id: str = "CheetahRun") -> dict[str, float]:
    """mjxrl's env stepped exactly like :func:`benchmarks.anchor.anchor_raw_step_rate`."""
    run, compile_s = raw_step_runner(num_envs, steps, impl, seed=seed, env_id=env_id, env_over=env_over)
    run_s = run()
    return {"steps_per_s": num_envs * steps / run_s, "compile_s": compile_s, "run_s": run_s}


def compiled_chunk(num_envs: int, ppo_cfg: PPOConfig | dict[str, Any], iterations_per_chunk: int = 1, impl: str = "jax",
                   env_over: dict[str, Any] | None = None, train_over: dict[str, Any] | None = None,
                   env_id: str = "CheetahRun"):
    """mjxrl's training chunk on ``env_id``, built and compiled: ``(setup, state, chunk, compile_s)``.

    ``ppo_cfg``: a PPO config, or the learner overrides of ``train_over["algo"]`` (GAIL's, ...).
    """
    cfg = loops.make_config(
        {"env_id": env_id, "num_envs": num_envs, "iterations_per_chunk": iterations_per_chunk, "impl": impl,
         "total_steps": 10**12, **(train_over or {})},
        as_dict(ppo_cfg),
        env_over,
    )
    setup = loops.build(cfg)
    state = block(loops.init_states(setup))
    t = time.perf_counter()
    chunk = jax.jit(loops.make_chunk_fn(setup), donate_argnums=0).lower(state).compile()
    return setup, state, chunk, time.perf_counter() - t


def ours_ppo_rate(num_envs: int, ppo_cfg: PPOConfig | dict[str, Any], chunks: int = 3, iterations_per_chunk: int = 1,
                  impl: str = "jax", env_over: dict[str, Any] | None = None,
                  train_over: dict[str, Any] | None = None, env_id: str = "CheetahRun",
                  log: Callable[[str], None] | None = None) -> dict[str, float]:
    """Steady-state env steps/s of mjxrl's training loop and time to the first update
    (``log``: called with each phase's time, e.g. ``print`` where a run may be cut short)."""
    log = log or (lambda _: None)
    t_start = time.perf_counter()
    setup, state, chunk, compile_s = compiled_chunk(num_envs, ppo_cfg, iterations_per_chunk, impl, env_over, train_over,
                                                    env_id)
    log(f"  built and compiled in {time.perf_counter() - t_start:.0f} s (compile {compile_s:.0f} s)")
    state, m = block(chunk(state))
    first_update_s = time.perf_counter() - t_start
    log(f"  first chunk done {first_update_s:.0f} s after the start")
    t = time.perf_counter()
    for _ in range(chunks):
        state, m = block(chunk(state))
    run_s = time.perf_counter() - t
    steps = chunks * setup.iterations_per_chunk * setup.steps_per_iteration
    # where the time goes: the rollout alone (policy + env), the rest is the update
    rollout = jax.jit(lambda ts: loops.collect(setup, ts)[0].reward).lower(state).compile()
    block(rollout(state))
    t = time.perf_counter()
    block(rollout(state))
    rollout_s = time.perf_counter() - t
    iteration_s = run_s / (chunks * setup.iterations_per_chunk)
    return {
        "profile": {"iteration_s": iteration_s, "rollout_s": rollout_s, "update_s": iteration_s - rollout_s,
                    "rollout_fraction": rollout_s / iteration_s},
        "steps_per_s": steps / run_s,
        "compile_s": compile_s,
        "time_to_first_update_s": first_update_s,
        "steps_per_iteration": setup.steps_per_iteration,
        "measured_steps": steps,
        "episode_return": float(m["episode_return"]),
    }


def run(raw_envs: list[int], ppo_envs: list[int], ppo_cfg: PPOConfig, anchor: bool, ppo_chunks: int,
        anchor_evals: int, raw_steps: int, out: str | None = None, impl: str = "jax",
        anchor_precision: str = "default", env_over: dict[str, Any] | None = None,
        train_over: dict[str, Any] | None = None, env_id: str = "CheetahRun") -> list[dict[str, Any]]:
    """Measure every row (PPO rows first); anchor and ours side by side per env count.

    ``env_id`` other than CheetahRun (FetchPush, HandReach, ...): ours only (no anchor exists);
    the table is then training rate against the same env's raw-step rate.

    With ``out``, the JSON is rewritten after every row so a run cut short keeps what it measured.
    """
    if anchor and env_id != "CheetahRun":
        raise SystemExit(f"the anchor (Playground + Brax PPO) exists for CheetahRun only, not {env_id}; "
                         "pass --no-anchor")
    if anchor:
        from benchmarks import anchor as anchor_mod

        anchor_mod.patch_brax_for_new_jax()
    from mjxrl import physics

    impl = physics.resolve_impl(impl)
    base = {"device": device_name(), "versions": versions(), "impl": impl, "env_id": env_id,
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "env_overrides": dict(env_over or {}), "train_overrides": dict(train_over or {})}
    if impl == "native":
        from mjxrl import native

        base["threads"] = native.default_threads()
    rows: list[dict[str, Any]] = []

    def emit(row):
        rows.append(row)
        _print_row(row)
        if out:
            write_rows(out, rows)

    for n in ppo_envs:
        ppo_cfg = fit_batch(ppo_cfg, n)
        ours = ours_ppo_rate(n, ppo_cfg, ppo_chunks, impl=impl, env_over=env_over, train_over=train_over, env_id=env_id)
        print(f"  ours at {n} envs: {ours['steps_per_s']:,.0f} steps/s ({ours['measured_steps']:,} timed steps)",
              flush=True)
        ref = None
        if anchor:
            per_update = ppo_cfg.batch_size * ppo_cfg.num_minibatches * ppo_cfg.unroll_length
            steps = per_update * (anchor_evals - 1) * 2
            # the anchor runs at JAX's default matmul precision, as Brax users get it (importing
            # mjxrl sets "highest" process-wide); --anchor-precision highest matches ours instead
            with jax.default_matmul_precision(anchor_precision):
                ref = anchor_mod.anchor_ppo_rate(
                    n, steps, dict(to_brax(ppo_cfg, n), num_evals=anchor_evals, num_eval_envs=32, num_resets_per_eval=0)
                )
            ref["matmul_precision"] = anchor_precision
            ref = {k: v for k, v in ref.items() if k != "curve"} | {"curve": ref.get("curve")}
        emit(_row(base, "ppo_train", n, ours, ref, ppo_cfg))
    for n in raw_envs:
        ours = ours_raw_step_rate(n, raw_steps, impl=impl, env_over=env_over, env_id=env_id)
        ref = anchor_mod.anchor_raw_step_rate(n, raw_steps) if anchor else None
        emit(_row(base, "raw_step", n, ours, ref))
    return rows


def _row(base, kind, n, ours, ref, ppo_cfg=None) -> dict[str, Any]:
    row = dict(base, kind=kind, num_envs=n, ours_steps_per_s=ours["steps_per_s"], compile_s=ours["compile_s"],
               ours=ours)
    if ref is not None:
        row.update(anchor_steps_per_s=ref["steps_per_s"], ratio=ours["steps_per_s"] / ref["steps_per_s"],
                   anchor_compile_s=ref.get("compile_s"), anchor=ref)
    if ppo_cfg is not None:
        row["ppo_config"] = as_dict(ppo_cfg)
    return row


def _print_row(r: dict[str, Any]) -> None:
    anchor = f"{r['anchor_steps_per_s']:>12,.0f}  {r['ratio']:6.2f}x" if "ratio" in r else f"{'-':>12}  {'-':>7}"
    print(f"{r['kind']:10s} {r['num_envs']:>7}  {r['ours_steps_per_s']:>12,.0f}  {anchor}  "
          f"compile {r['compile_s']:6.1f}s", flush=True)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure, print a table, write JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_output_arguments(p)
    on_cpu = jax.devices()[0].platform == "cpu"
    p.add_argument("--raw-envs", default="64,256,1024" if on_cpu else "2048,256,1024,4096,16384,32768")
    p.add_argument("--ppo-envs", default="64,256,1024" if on_cpu else "2048")
    p.add_argument("--raw-steps", type=int, default=200 if on_cpu else 1000)
    p.add_argument("--ppo-chunks", type=int, default=3, help="timed training iterations (after the first)")
    p.add_argument("--anchor-evals", type=int, default=4, help="Brax num_evals (>= 3) for the anchor's rate")
    p.add_argument("--cpu-config", action="store_true", default=None, help="CPU-sized PPO config on both sides")
    p.add_argument("--playground-config", dest="cpu_config", action="store_false",
                   help="Playground's own (GPU-sized) PPO config on both sides, also on a CPU")
    p.add_argument("--no-anchor", action="store_true", help="skip the Playground/Brax side")
    p.add_argument("--env-id", default="CheetahRun",
                   help="mjxrl env (the anchor exists for CheetahRun only: other envs need --no-anchor)")
    p.add_argument("--anchor-precision", default="default", choices=["default", "high", "highest"],
                   help="matmul precision of the anchor's process-wide default (Brax's own: default)")
    p.add_argument("--impl", default="jax", help="mjxrl physics backend for our side: jax | native | auto")
    # ppo.* applies to both sides; env.* (solver_loop, ls_iterations, ...) and train.* (reset_pool, ...) to ours only
    add_set_arguments(p)
    args = p.parse_args(argv)
    args.out = output_path(args, "train_throughput")
    cpu_config = on_cpu if args.cpu_config is None else args.cpu_config
    sets = parse_sets(args)
    ppo_cfg = preset(cpu_config, sets["learner"])
    ints = lambda s: [int(x) for x in s.split(",") if x]  # noqa: E731
    print(f"device: {device_name()} | ppo config: {'cpu-sized' if cpu_config else 'playground'}")
    print(f"{'kind':10s} {'envs':>7}  {'ours steps/s':>12}  {'anchor':>12}  {'ratio':>7}")
    rows = run(ints(args.raw_envs), ints(args.ppo_envs), ppo_cfg, not args.no_anchor, args.ppo_chunks,
               args.anchor_evals, args.raw_steps, args.out, args.impl, args.anchor_precision, sets["env"],
               sets["train"], args.env_id)
    write_rows(args.out, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
