"""Raw env-step rate of the native backend against bare ``mujoco.batch.Batch`` and MJX-JAX.

All three sides step the same model (default: DM Control's cheetah, our CheetahRun, solver 4/8; `--env-ids` for
others) on the same CPU, in one process, from the same reset states, with random actions:

* ``native``: mjxrl's ``CheetahRun`` on ``impl="native"``, ``jit(scan(vmap(env.step)))``
  (observation, reward and the clock computed in JAX every step, as in training);
* ``bare``: the reference, a Python loop over ``Batch.step()`` on the same model with
  the same thread count, writing controls each step and computing nothing else; a
  second reference column steps a persistent batch with ``stage=mjSTAGE_VEL``
  (derived fields at the new state, which the env needs for its reward), and a third a
  persistent batch with no stage (what keeping one ``MjData`` per simulation costs alone);
* ``jax``: mjxrl's ``CheetahRun`` on ``impl="jax"`` (MJX-JAX), stepped like native.

Usage::

    python -m benchmarks.native_throughput
    python -m benchmarks.native_throughput --envs 256,1024,4096 --threads 16 --out gpu_host.json
    python -m benchmarks.native_throughput --env-ids FetchReach,FetchPush,FetchPickAndPlace,FetchSlide --no-jax \
        --envs 256,1024 --steps 20 --variant fetch
"""

from __future__ import annotations

import time
from typing import Any

import mujoco
import numpy as np
from mujoco import batch as mj_batch

import mjxrl
from benchmarks.common import (Results, add_env_set_argument, device_name, output_path, parse_env_sets, parser,
                               start_states, versions)
from benchmarks.train_throughput import raw_step_runner
from mjxrl import native, physics


def bare_batch_runner(num_envs: int, steps: int, threads: int, stage: int, persistent: bool, seed: int = 0,
                      env_id: str = "CheetahRun", env_over: dict[str, Any] | None = None, scale_ctrl: bool = False):
    """A timed runner of a bare ``Batch.step`` loop on the same model and start states
    (``n_substeps`` physics steps per control step, controls written when the model has any).
    ``env_over``: env config overrides (``pixels=False``, ...), as :func:`raw_step_runner`'s;
    ``scale_ctrl``: write ``action * ctrlrange_high`` as the env does when its actions are
    in [-1, 1] but its ctrlrange is not (Jaco), so both sides drive the same motion."""
    env = mjxrl.make(env_id, impl="native", threads=threads, **(env_over or {}))
    start = start_states(env, num_envs, seed).data
    b = mj_batch.Batch(env.physics.mj_model, num_envs, env.physics.sim.threads, persistent=persistent)
    b.state[:] = physics.mj_state(env.physics, start)
    for f in env.physics.sim.carried:  # the same outputs copied out as native
        b.bind(f)
    ctrl = b.bind("ctrl")
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, num_envs, env.action_size))

    nstep = env.physics.n_substeps
    has_ctrl = env.physics.mj_model.nu > 0
    actions = actions[..., : env.physics.mj_model.nu]
    if scale_ctrl:
        actions = actions * env.physics.mj_model.actuator_ctrlrange[:, 1]

    def run() -> float:
        t = time.perf_counter()
        for a in actions:
            if has_ctrl:
                ctrl[:] = a
            b.step(nstep=nstep, stage=stage)
        return time.perf_counter() - t

    run()  # warm-up: thread pool, caches
    return run


def rollout_runner(num_envs: int, steps: int, threads: int, seed: int = 0, env_id: str = "CheetahRun",
                   env_over: dict[str, Any] | None = None):
    """A timed runner of ``mujoco.rollout`` on the same model and start states: the whole
    ``steps * n_substeps`` physics steps of every simulation in one C++ call over ``threads``
    ``MjData`` (each control held for ``n_substeps``, as the env does), into preallocated
    outputs; no Python between steps. Each call continues from the last one's final states."""
    from mujoco import rollout as mj_rollout

    env = mjxrl.make(env_id, impl="native", threads=threads, **(env_over or {}))
    m = env.physics.mj_model
    nstep = steps * env.physics.n_substeps
    full = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    d = mujoco.MjData(m)
    state0 = np.empty((num_envs, mujoco.mj_stateSize(m, full)))
    for i, row in enumerate(physics.mj_state(env.physics, start_states(env, num_envs, seed).data)):
        mujoco.mj_setState(m, d, row, int(mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_getState(m, d, state0[i], full)  # rollout's initial states are mjSTATE_FULLPHYSICS
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, num_envs, env.action_size))[..., : m.nu]
    scaled = (actions * m.actuator_ctrlrange[:, 1]).transpose(1, 0, 2)
    ctrl = np.ascontiguousarray(np.repeat(scaled, env.physics.n_substeps, axis=1))
    nthread = env.physics.sim.threads
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    out_state = np.empty((num_envs, nstep, state0.shape[-1]))
    out_sensor = np.empty((num_envs, nstep, m.nsensordata))
    cur = [np.ascontiguousarray(state0)]
    pool = mj_rollout.Rollout(nthread=nthread)

    def run() -> float:
        t = time.perf_counter()
        pool.rollout(m, datas, cur[0], ctrl, state=out_state, sensordata=out_sensor)
        elapsed = time.perf_counter() - t
        cur[0] = np.ascontiguousarray(out_state[:, -1])
        return elapsed

    run()  # warm-up: thread pool, caches
    return run


def measure(num_envs: int, steps: int, jax_steps: int, threads: int, with_jax: bool, rounds: int,
            env_id: str = "CheetahRun", env_over: dict[str, Any] | None = None, with_rollout: bool = False,
            scale_ctrl: bool = False, with_persistent: bool = True) -> dict[str, Any]:
    """One row at ``num_envs``: native, bare references, optionally ``mujoco.rollout``
    (:func:`rollout_runner`) and MJX-JAX; ``env_over``: env config overrides for every side,
    ``scale_ctrl`` as :func:`bare_batch_runner`'s; ``with_persistent=False`` skips the two
    persistent-batch columns (each runner builds its env and start states: minutes on big models).

    The runners alternate for ``rounds`` rounds (this CPU's speed drifts by tens of
    percent between minutes); rates are medians, ratios the medians of per-round ratios.
    """
    threads = threads or native.default_threads()
    ours, compile_s = raw_step_runner(num_envs, steps, "native", threads, env_id=env_id, env_over=env_over)

    def bare(stage, persistent):
        return bare_batch_runner(num_envs, steps, threads, int(stage), persistent, env_id=env_id, env_over=env_over,
                                 scale_ctrl=scale_ctrl)

    runners = {"native": (ours, steps), "bare": (bare(mujoco.mjtStage.mjSTAGE_NONE, False), steps)}
    if with_persistent:
        runners["bare_persistent"] = (bare(mujoco.mjtStage.mjSTAGE_NONE, True), steps)
        runners["bare_vel"] = (bare(mujoco.mjtStage.mjSTAGE_VEL, True), steps)
    if with_rollout:
        runners["rollout"] = (rollout_runner(num_envs, steps, threads, env_id=env_id, env_over=env_over), steps)
    jax_compile = None
    if with_jax:
        jax_run, jax_compile = raw_step_runner(num_envs, jax_steps, "jax", threads, env_id=env_id, env_over=env_over)
        runners["jax"] = (jax_run, jax_steps)
    rates: dict[str, list[float]] = {k: [] for k in runners}
    for _ in range(rounds):
        for k, (run, n_steps) in runners.items():
            rates[k].append(num_envs * n_steps / run())
    median = lambda k: float(np.median(rates[k]))  # noqa: E731
    ratio = lambda ref: float(np.median(np.asarray(rates["native"]) / np.asarray(rates[ref])))  # noqa: E731
    row: dict[str, Any] = {
        "kind": "raw_step", "env_id": env_id, "impl": "native", "num_envs": num_envs, "threads": threads,
        "rounds": rounds,
        "ours_steps_per_s": median("native"),
        "reference_steps_per_s": median("bare"),
        "ratio": ratio("bare"),
        "reference": "mujoco.batch.Batch(nthread=threads).step() loop, same model and start states",
        "native_compile_s": compile_s,
        "rates_per_round": rates,
    }
    if with_persistent:
        row.update({
            "reference_persistent_steps_per_s": median("bare_persistent"),
            "reference_persistent": "persistent Batch.step(): one MjData per simulation kept between calls, no stage",
            "persistent_vs_reference": float(np.median(np.asarray(rates["bare_persistent"])
                                                       / np.asarray(rates["bare"]))),
            "reference_vel_steps_per_s": median("bare_vel"),
            "reference_vel_vs_reference": float(np.median(np.asarray(rates["bare_vel"]) / np.asarray(rates["bare"]))),
            "ratio_vs_reference_vel": ratio("bare_vel"),
            "reference_vel": "persistent Batch.step(stage=mjSTAGE_VEL): derived fields at the new state, as native",
        })
    if env_over:
        row["env_over"] = dict(env_over)
    if scale_ctrl:
        row["reference_ctrl"] = "action * actuator_ctrlrange[:, 1], as the env"
    if with_rollout:
        row.update(reference_rollout_steps_per_s=median("rollout"), ratio_vs_rollout=ratio("rollout"),
                   reference_rollout="mujoco.rollout.Rollout(nthread=threads): all physics steps in one call, "
                                     "full state and sensordata written per physics step")
    if with_jax:
        row.update(jax_steps_per_s=median("jax"), jax_compile_s=jax_compile, ratio_vs_jax=ratio("jax"))
    return row


def _print_row(r: dict[str, Any]) -> None:
    jax_cols = (f"{r['jax_steps_per_s']:>10,.0f} {r['ratio_vs_jax']:>7.1f}x" if "jax_steps_per_s" in r
                else f"{'-':>10} {'-':>8}")
    print(f"{r['env_id']:>18} {r['num_envs']:>6} {r['threads']:>4} {r['ours_steps_per_s']:>11,.0f} "
          f"{r['reference_steps_per_s']:>11,.0f} {r['ratio']:>6.2f}x {r['persistent_vs_reference']:>8.2f}x "
          f"{r['reference_vel_vs_reference']:>8.2f}x {r['reference_vel_steps_per_s']:>11,.0f} "
          f"{r['ratio_vs_reference_vel']:>6.2f}x {jax_cols}", flush=True)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure, print a table, write JSON."""
    p = parser(__doc__)
    p.add_argument("--envs", default="256,1024,4096")
    p.add_argument("--env-ids", default="CheetahRun",
                   help="comma-separated env ids (e.g. FetchReach,FetchPush,FetchPickAndPlace,FetchSlide)")
    p.add_argument("--threads", type=int, default=0, help="0: every available core")
    p.add_argument("--steps", type=int, default=300, help="timed steps per native/bare measurement")
    p.add_argument("--jax-steps", type=int, default=50, help="timed steps per MJX-JAX measurement")
    p.add_argument("--no-jax", action="store_true", help="skip the MJX-JAX column")
    p.add_argument("--rounds", type=int, default=4, help="alternating timing rounds per row")
    add_env_set_argument(p)
    args = p.parse_args(argv)
    args.out = output_path(args, "native_throughput")
    env_over = parse_env_sets(args.set)
    results = Results(args.out, _print_row, {"device": device_name(), "versions": versions()}, env_overrides=env_over)
    print(f"device: {results.base['device']}")
    print(f"{'env':>18} {'envs':>6} {'thr':>4} {'native':>11} {'bare':>11} {'ratio':>7} {'pers/bare':>9} "
          f"{'vel/bare':>9} {'bare+vel':>11} {'ratio':>7} {'mjx-jax':>10} {'native/jax':>8}")
    for env_id in [e for e in args.env_ids.split(",") if e]:
        for n in [int(x) for x in args.envs.split(",") if x]:
            results.add(measure(n, args.steps, args.jax_steps, args.threads, not args.no_jax, args.rounds, env_id,
                                env_over=env_over))
    results.close()


if __name__ == "__main__":
    main()
