"""Env-step rates of the Kinova Jaco tasks (envs/jaco.py), each beside its reference in the same run.

Rows (``kind``):

* ``raw_step`` (``--mode cpu``): native JacoLift / JacoStack (``pixels=False``) against bare
  MuJoCo on the same CPU in the same process, from the same start states, alternating rounds
  (:func:`benchmarks.native_throughput.measure`): a ``Batch.step`` loop (``ratio``) and
  ``mujoco.rollout`` (all physics steps in one C++ call, ``ratio_vs_rollout``). The bare
  sides write ``action * ctrlrange`` as the env does (saturated controls drive the arm
  into more contacts and cost more).
* ``pixels`` (both modes): JacoLift with ``pixels=True`` (physics and the JAX ray caster's
  64x64 ``front_close`` frame every control step), the same env with ``pixels=False``
  (physics only) and physics every step with a frame every ``--render-every`` steps (5 Hz of
  the 20 Hz control: the env renders every step and has no rate of its own, and
  ``SimToReal``'s rates hold a key with ``jnp.where`` but still render it, so the lower rate is
  a scan here: ``render_every`` env steps, then one ``render.render_data`` of the env's scene).
* ``mjx`` (``--mode gpu``): MJX-JAX state only on the default device against native MuJoCo
  on the same machine's CPU cores (a subprocess with ``JAX_PLATFORMS=cpu``); compile times.

Usage::

    python -m benchmarks.jaco_throughput --mode cpu
    python -m benchmarks.jaco_throughput --set fingertip_spheres=0 --variant capsules  # every side's env config
    bash benchmarks/device.sh gpu-jaco  # GPU machine: --mode gpu
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import (Results, add_env_set_argument, block, device_name, output_path, parse_env_sets, parser,
                               source_commit, start_states, versions)
from benchmarks.native_throughput import measure
from benchmarks.train_throughput import raw_step_runner
from mjxrl import native, render

STATE_ONLY = {"pixels": False}


def _with(env_over: dict[str, Any] | None, **fixed: Any) -> dict[str, Any]:
    """The user's env overrides (``--set``) with what a side fixes (``pixels``) on top."""
    return {**(env_over or {}), **fixed}


def sparse_render_runner(num_envs: int, steps: int, render_every: int, impl: str, threads: int = 0, seed: int = 0,
                         env_id: str = "JacoLift", env_over: dict[str, Any] | None = None):
    """A timed runner of state-only env steps with one frame of the env's camera every
    ``render_every`` steps (``steps`` a multiple of it), and its compile time; like
    :func:`raw_step_runner` (same start states and action stream), the last frame carried."""
    import mjxrl

    env = mjxrl.make(env_id, impl=impl, threads=threads, **_with(env_over, pixels=False))
    pix = mjxrl.make(env_id, impl=impl, threads=threads, **_with(env_over, pixels=True))  # the scene it renders
    scene = pix.scene
    key = jax.random.split(jax.random.PRNGKey(seed))[0]
    state = start_states(env, num_envs, seed)
    frame = jnp.zeros((num_envs, scene.height, scene.width, 3), jnp.uint8)
    step = jax.vmap(env.step)
    draw = jax.vmap(lambda d: render.render_data(scene, d).rgb)

    def rollout(state, key, frame):
        def physics_step(carry, _):
            s, k = carry
            k, k_act = jax.random.split(k)
            a = jax.random.uniform(k_act, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            return (step(s, a), k), None

        def frame_step(carry, _):
            s, k, _ = carry
            s, k = jax.lax.scan(physics_step, (s, k), None, length=render_every)[0]
            return (s, k, draw(s.data)), None

        return jax.lax.scan(frame_step, (state, key, frame), None, length=steps // render_every)[0]

    t = time.perf_counter()
    compiled = jax.jit(rollout).lower(state, key, frame).compile()
    compile_s = time.perf_counter() - t
    carry = [block(compiled(state, key, frame))]  # warm-up

    def run() -> float:
        t = time.perf_counter()
        carry[0] = block(compiled(*carry[0]))
        return time.perf_counter() - t

    return run, compile_s


def pixel_row(num_envs: int, steps: int, render_every: int, impl: str, rounds: int, threads: int = 0,
              env_over: dict[str, Any] | None = None) -> dict[str, Any]:
    """JacoLift pixels every step, pixels every ``render_every`` steps and physics only,
    alternating ``rounds`` rounds; rates are medians, ratios medians of per-round ratios."""
    steps = max(render_every, steps - steps % render_every)
    sides = {
        "pixels": raw_step_runner(num_envs, steps, impl, threads, env_id="JacoLift",
                                  env_over=_with(env_over, pixels=True)),
        "pixels_sparse": sparse_render_runner(num_envs, steps, render_every, impl, threads, env_over=env_over),
        "physics": raw_step_runner(num_envs, steps, impl, threads, env_id="JacoLift",
                                   env_over=_with(env_over, pixels=False)),
    }
    rates: dict[str, list[float]] = {k: [] for k in sides}
    for _ in range(rounds):
        for k, (run, _) in sides.items():
            rates[k].append(num_envs * steps / run())
    med = {k: float(np.median(v)) for k, v in rates.items()}
    rel = lambda k: float(np.median(np.asarray(rates[k]) / np.asarray(rates["physics"])))  # noqa: E731
    return {
        "kind": "pixels", "env_id": "JacoLift", "impl": impl, "num_envs": num_envs, "steps": steps, "rounds": rounds,
        "threads": threads or native.default_threads(), "image": "64x64x3 uint8, front_close",
        "render_every": render_every,
        "pixels_steps_per_s": med["pixels"], "pixels_sparse_steps_per_s": med["pixels_sparse"],
        "physics_steps_per_s": med["physics"], "pixels_vs_physics": rel("pixels"),
        "pixels_sparse_vs_physics": rel("pixels_sparse"),
        "pixels_compile_s": sides["pixels"][1], "pixels_sparse_compile_s": sides["pixels_sparse"][1],
        "physics_compile_s": sides["physics"][1], "rates_per_round": rates,
    }


def native_rate(env_id: str, num_envs: int, steps: int, env_over: dict[str, Any] | None = None) -> dict[str, Any]:
    """Native state-only rate on every CPU core (best of two runs after the warm-up)."""
    run, compile_s = raw_step_runner(num_envs, steps, "native", env_id=env_id, env_over=_with(env_over, pixels=False))
    return {"rate": num_envs * steps / min(run(), run()), "compile_s": compile_s, "threads": native.default_threads()}


def native_reference(env_id: str, num_envs: int, steps: int, env_over: dict[str, Any] | None = None) -> dict[str, Any]:
    """:func:`native_rate` in a subprocess with JAX on the CPU (this process holds the GPU)."""
    code = ("import json; from benchmarks.jaco_throughput import native_rate; "
            f"print(json.dumps(native_rate({env_id!r}, {num_envs}, {steps}, {dict(env_over or {})!r})))")
    out = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, JAX_PLATFORMS="cpu"), capture_output=True,
                         text=True, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    return {"reference_steps_per_s": res["rate"], "reference_compile_s": res["compile_s"], "threads": res["threads"],
            "reference": "native MuJoCo (mujoco.batch, pixels=False) on this machine's CPU cores, same start states"}


def mjx_row(env_id: str, num_envs: int, steps: int, reference: bool,
            env_over: dict[str, Any] | None = None) -> dict[str, Any]:
    """MJX-JAX state-only rate on the default device (best of two runs), with the native reference."""
    run, compile_s = raw_step_runner(num_envs, steps, "jax", env_id=env_id, env_over=_with(env_over, pixels=False))
    row = {"kind": "mjx", "env_id": env_id, "impl": "jax", "num_envs": num_envs, "steps": steps,
           "ours_steps_per_s": num_envs * steps / min(run(), run()), "ours_compile_s": compile_s}
    if reference:
        row.update(native_reference(env_id, num_envs, steps, env_over))
        row["ratio"] = row["ours_steps_per_s"] / row["reference_steps_per_s"]
    return row


def _print(r: dict[str, Any]) -> None:
    if r["kind"] == "raw_step":
        print(f"raw_step {r['env_id']:>10} {r['num_envs']:>5} envs  native {r['ours_steps_per_s']:>8,.0f}  "
              f"Batch.step {r['reference_steps_per_s']:>8,.0f} ({r['ratio']:.2f}x)  "
              f"rollout {r['reference_rollout_steps_per_s']:>8,.0f} ({r['ratio_vs_rollout']:.2f}x)  steps/s",
              flush=True)
    elif r["kind"] == "pixels":
        print(f"pixels   {r['env_id']:>10} {r['num_envs']:>5} envs  {r['impl']:>6}  "
              f"pixels {r['pixels_steps_per_s']:>8,.0f}  every {r['render_every']} "
              f"{r['pixels_sparse_steps_per_s']:>8,.0f}  physics {r['physics_steps_per_s']:>8,.0f}  "
              f"({r['pixels_vs_physics']:.2f}x, {r['pixels_sparse_vs_physics']:.2f}x of physics)  compile "
              f"{r['pixels_compile_s']:.0f}/{r['pixels_sparse_compile_s']:.0f}/{r['physics_compile_s']:.0f}s",
              flush=True)
    else:
        ref = (f"native {r['reference_steps_per_s']:>8,.0f} on {r['threads']} cores ({r['ratio']:.2f}x)"
               if "ratio" in r else "")
        print(f"mjx      {r['env_id']:>10} {r['num_envs']:>5} envs  mjx-jax {r['ours_steps_per_s']:>9,.0f}  {ref}  "
              f"compile {r['ours_compile_s']:.0f}s", flush=True)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure, print a table, write JSON (rewritten after every row)."""
    p = parser(__doc__)
    p.add_argument("--mode", choices=("cpu", "gpu"), default="cpu")
    p.add_argument("--env-ids", default="JacoLift,JacoStack")
    p.add_argument("--envs", default="", help="state-only env counts (cpu: 64,256; gpu: 4096)")
    p.add_argument("--step-budget", type=int, default=0,
                   help="timed env steps per run (steps = budget / envs; cpu: 1536, gpu: 81920)")
    p.add_argument("--rounds", type=int, default=3, help="alternating timing rounds (cpu rows)")
    p.add_argument("--pixel-envs", default="", help="pixel env counts (cpu: 8; gpu: 4096)")
    p.add_argument("--pixel-steps", type=int, default=0, help="timed steps per pixel run (cpu: 8; gpu: 20)")
    p.add_argument("--render-every", type=int, default=4, help="control steps per frame of the sparse pixel side")
    p.add_argument("--no-reference", action="store_true", help="gpu: skip the native CPU reference")
    add_env_set_argument(p)
    args = p.parse_args(argv)
    args.out = output_path(args, "jaco_throughput")
    env_over = parse_env_sets(args.set)
    gpu = args.mode == "gpu"
    envs = [int(x) for x in (args.envs or ("4096" if gpu else "64,256")).split(",") if x]
    pixel_envs = [int(x) for x in (args.pixel_envs or ("4096" if gpu else "8")).split(",") if x]
    pixel_steps = args.pixel_steps or (20 if gpu else 8)
    budget = args.step_budget or (81920 if gpu else 1536)
    steps = lambda n: max(args.render_every, budget // n)  # noqa: E731
    base = {"device": device_name(), "jax_backend": jax.default_backend(), "versions": versions(),
            "commit": source_commit(), "env_overrides": env_over}
    print(f"device: {base['device']}  cores: {os.cpu_count()}", flush=True)
    results = Results(args.out, _print, base)
    add = results.add

    for env_id in [e for e in args.env_ids.split(",") if e]:
        for n in envs:
            if gpu:
                add(mjx_row(env_id, n, steps(n), not args.no_reference, env_over))
            else:
                add(measure(n, steps(n), 0, 0, False, args.rounds, env_id, env_over=_with(env_over, pixels=False),
                            with_rollout=True, scale_ctrl=True, with_persistent=False))
    for n in pixel_envs:
        add(pixel_row(n, pixel_steps, args.render_every, "jax" if gpu else "native", 2 if gpu else args.rounds,
                      env_over=env_over))
    results.close()


if __name__ == "__main__":
    main()
