"""Env-step rates of the latent-DDPG paper's pixel envs, beside bare MuJoCo with its own renderer.

Envs: ``CheetahRunPixels`` (64x64 ``side`` camera every agent step, action repeat 2) and
``PegInsertion`` (64x64 ``ee_cam`` every agent step of 100 physics steps). Sides, in the same
run, alternating rounds (rates: medians; ratios: medians of per-round ratios):

* ``pixels``: the env as a user runs it, ``jit(scan(vmap(env.step)))`` with random actions
  (physics on ``--impl``, frames from mjxrl's JAX ray caster);
* ``physics``: the same env with ``pixels=False`` (what the frames cost is the gap);
* ``reference``: bare MuJoCo doing the same work without mjxrl: ``mujoco.rollout`` of the
  very controls our physics side applied (recorded from it, repeated over each agent step's
  physics steps; all steps in one C++ call on ``threads`` threads), plus one frame per agent
  step from ``mujoco.Renderer`` (OpenGL through EGL, one context, 64x64 RGB read back; a
  subprocess measures its frames/s on the env's own states). The reference rate is
  1 / (1 / physics rate + 1 / frame rate): stepping and rendering one after the other, as a
  CPU loop over envs does.

Rows of kind ``returns``: uniform-random-action returns of CheetahRunPixels in both
protocols (``paper``: 420 agent steps; ``benchmark``: 1000 physics steps, dm_control's
0-1000 scale), the floor every learning curve starts from.

Usage::

    python -m benchmarks.pixel_env_throughput
    (GPU, MJX-JAX physics + ray caster at 4096 envs: bash benchmarks/device.sh gpu-pixel-envs)
"""

from __future__ import annotations

import os
import time
from typing import Any

import jax
import mujoco
import numpy as np

from benchmarks.common import (Results, add_env_set_argument, device_name, output_path, parse_env_sets, parser,
                               source_commit, start_states, oracle_module, versions)
from benchmarks.train_throughput import raw_step_runner
from mjxrl import core, native, physics

reference_frames = oracle_module("render_oracle").reference_frames  # MuJoCo's renderer, the tests' oracle
CAMERAS = {"CheetahRunPixels": "side", "PegInsertion": "ee_cam"}


def recorded_controls(env_id: str, num_envs: int, steps: int, seed: int = 0,
                      env_over: dict[str, Any] | None = None) -> dict[str, Any]:
    """Our physics side's start states (MuJoCo full physics state) and the controls it wrote
    at each agent step, with the physics steps per agent step and a few states' qpos."""
    env = core.make(env_id, impl="native", **{**(env_over or {}), "pixels": False})
    state = start_states(env, num_envs, seed)
    step = jax.vmap(env.step)

    @jax.jit
    def run(state, key):
        def body(carry, _):
            s, k = carry
            k, k_act = jax.random.split(k)
            a = jax.random.uniform(k_act, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            s = step(s, a)
            return (s, k), (s.data.ctrl, s.data.qpos)

        return jax.lax.scan(body, (state, key), None, length=steps)[1]

    ctrl, qpos = jax.device_get(run(state, jax.random.PRNGKey(seed + 1)))
    m = env.physics.mj_model
    per_step = int(round(env.dt / m.opt.timestep))
    full, d = int(mujoco.mjtState.mjSTATE_FULLPHYSICS), mujoco.MjData(m)
    state0 = np.empty((num_envs, mujoco.mj_stateSize(m, full)))
    for i, row in enumerate(physics.mj_state(env.physics, state.data)):
        mujoco.mj_setState(m, d, row, int(mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_getState(m, d, state0[i], full)  # rollout's initial states are mjSTATE_FULLPHYSICS
    return {"model": m, "state0": state0, "ctrl": np.transpose(ctrl, (1, 0, 2)), "per_step": per_step,
            "qpos": qpos[-1, : min(8, num_envs)]}


def rollout_runner(rec: dict[str, Any], threads: int):
    """A timed runner of ``mujoco.rollout`` over the recorded controls (full physics state out)."""
    from mujoco import rollout as mj_rollout

    m, n = rec["model"], rec["state0"].shape[0]
    control = np.repeat(rec["ctrl"], rec["per_step"], axis=1).astype(np.float64)
    datas = [mujoco.MjData(m) for _ in range(threads)]
    out = np.zeros((n, control.shape[1], rec["state0"].shape[1]))
    pool = mj_rollout.Rollout(nthread=threads)

    def run() -> float:
        t = time.perf_counter()
        pool.rollout(m, datas, rec["state0"], control, state=out)
        return time.perf_counter() - t

    run()  # warm-up
    return run


def env_row(env_id: str, num_envs: int, steps: int, impl: str, rounds: int, threads: int = 0,
            reference: bool = True, env_over: dict[str, Any] | None = None) -> dict[str, Any]:
    """The three sides of one env at ``num_envs`` (module docstring); ``env_over``: env config
    overrides of every side (the reference records the controls of the overridden env)."""
    threads = threads or native.default_threads()
    over = dict(env_over or {})
    sides = {
        "pixels": raw_step_runner(num_envs, steps, impl, threads, env_id=env_id, env_over={**over, "pixels": True}),
        "physics": raw_step_runner(num_envs, steps, impl, threads, env_id=env_id, env_over={**over, "pixels": False}),
    }
    runners = {k: v[0] for k, v in sides.items()}
    row: dict[str, Any] = {"kind": "pixel_env", "env_id": env_id, "impl": impl, "num_envs": num_envs, "steps": steps,
                           "rounds": rounds, "threads": threads, "image": f"64x64x3 uint8, {CAMERAS[env_id]}",
                           "pixels_compile_s": sides["pixels"][1], "physics_compile_s": sides["physics"][1]}
    if reference:
        rec = recorded_controls(env_id, num_envs, steps, env_over=over)
        runners["bare_physics"] = rollout_runner(rec, threads)
        frames = reference_frames(rec["model"], CAMERAS[env_id], 64, 64, rec["qpos"])
        row["reference_frames_per_s"] = frames["rgb_frames_per_s"]
        row["reference"] = ("mujoco.rollout of the controls our physics side applied (threads as ours) + one "
                            "mujoco.Renderer 64x64 RGB frame per agent step (EGL, one context)")
    rates: dict[str, list[float]] = {k: [] for k in runners}
    for _ in range(rounds):
        for k, run in runners.items():
            rates[k].append(num_envs * steps / run())
    med = {k: float(np.median(v)) for k, v in rates.items()}
    row.update({f"{k}_steps_per_s": v for k, v in med.items()}, rates_per_round=rates)
    row["pixels_vs_physics"] = float(np.median(np.asarray(rates["pixels"]) / np.asarray(rates["physics"])))
    if reference:
        ref = 1.0 / (1.0 / np.asarray(rates["bare_physics"]) + 1.0 / row["reference_frames_per_s"])
        row["reference_steps_per_s"] = float(np.median(ref))
        row["ratio"] = float(np.median(np.asarray(rates["pixels"]) / ref))
        physics, bare = np.asarray(rates["physics"]), np.asarray(rates["bare_physics"])
        row["physics_vs_bare_physics"] = float(np.median(physics / bare))
    return row


def random_returns(protocol: str, episodes: int = 16, seed: int = 0,
                   env_over: dict[str, Any] | None = None) -> dict[str, Any]:
    """Undiscounted returns of uniform random actions over whole CheetahRunPixels episodes
    (``pixels=False``: the reward does not depend on the frames), the floor of each protocol."""
    env = core.make("CheetahRunPixels", impl="native", **{**(env_over or {}), "pixels": False, "protocol": protocol})

    @jax.jit
    def run(key):
        def one(k):
            k0, k1 = jax.random.split(k)
            acts = jax.random.uniform(k1, (env.episode_length, env.action_size), minval=-1.0, maxval=1.0)
            def body(s, a):
                s = env.step(s, a)
                return s, s.reward

            return jax.lax.scan(body, env.reset(k0), acts)[1].sum()

        return jax.vmap(one)(jax.random.split(key, episodes))

    ret = np.asarray(run(jax.random.PRNGKey(seed)))
    return {"kind": "returns", "env_id": "CheetahRunPixels", "protocol": protocol, "policy": "uniform random actions",
            "agent_steps": env.episode_length, "physics_steps": env.episode_length * 2, "episodes": episodes,
            "return_mean": float(ret.mean()), "return_std": float(ret.std())}


def _print(r: dict[str, Any]) -> None:
    if r["kind"] == "returns":
        print(f"{r['env_id']:>16} protocol {r['protocol']:>9}: {r['agent_steps']} agent steps, random-action return "
              f"{r['return_mean']:.1f} +- {r['return_std']:.1f} over {r['episodes']} episodes", flush=True)
        return
    ref = ""
    if "ratio" in r:
        ref = (f"reference {r['reference_steps_per_s']:>8,.0f} ({r['ratio']:.2f}x; bare physics "
               f"{r['bare_physics_steps_per_s']:>8,.0f}, ours {r['physics_vs_bare_physics']:.2f}x of it; GL "
               f"{r['reference_frames_per_s']:,.0f} frames/s)")
    print(f"{r['env_id']:>16} {r['impl']:>6} {r['num_envs']:>5} envs  pixels {r['pixels_steps_per_s']:>9,.0f}  physics "
          f"{r['physics_steps_per_s']:>9,.0f} ({r['pixels_vs_physics']:.2f}x)  {ref}  compile "
          f"{r['pixels_compile_s']:.0f}/{r['physics_compile_s']:.0f}s", flush=True)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure, print a table, write JSON (rewritten after every row)."""
    p = parser(__doc__)
    p.add_argument("--env-ids", default=",".join(CAMERAS))
    p.add_argument("--impl", default="native", choices=("native", "jax"), help="physics of our sides")
    p.add_argument("--envs", default="8,32", help="env counts")
    p.add_argument("--step-budget", type=int, default=256, help="timed env steps per run (steps = budget / envs, >= 2)")
    p.add_argument("--rounds", type=int, default=3, help="alternating timing rounds")
    p.add_argument("--no-reference", action="store_true", help="skip bare MuJoCo (e.g. on a GPU machine without EGL)")
    p.add_argument("--no-returns", action="store_true", help="skip the random-action returns of both cheetah protocols")
    add_env_set_argument(p)
    args = p.parse_args(argv)
    args.out = output_path(args, "pixel_env_throughput")
    env_over = parse_env_sets(args.set)
    for env_id in args.env_ids.split(","):
        if env_id not in CAMERAS:
            raise SystemExit(f"unknown env {env_id!r}; valid: {', '.join(CAMERAS)}")
    base = {"device": device_name(), "jax_backend": jax.default_backend(), "versions": versions(),
            "commit": source_commit(), "env_overrides": env_over}
    print(f"device: {base['device']}  cores: {os.cpu_count()}", flush=True)
    results = Results(args.out, _print, base)
    if "CheetahRunPixels" in args.env_ids.split(",") and not args.no_returns:
        for protocol in ("paper", "benchmark"):
            results.add(random_returns(protocol, env_over=env_over))
    for env_id in args.env_ids.split(","):
        for n in [int(x) for x in args.envs.split(",") if x]:
            results.add(env_row(env_id, n, max(2, args.step_budget // n), args.impl, args.rounds,
                                reference=not args.no_reference, env_over=env_over))
    results.close()


if __name__ == "__main__":
    main()
