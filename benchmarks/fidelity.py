"""Fetch contact fidelity: where mjxrl and gymnasium-robotics part ways when the gripper moves the object.

Rows per task, from the same starts (the reference's resets, seeds ``--seed + i``):

* ``reference``: gymnasium-robotics 1.4.2 on MuJoCo 3.3.7 (the oracle venv of ``tests/oracle_client.py``);
* ``reference_xml``: the unmodified reference MJCF stepped the reference's way on the installed
  MuJoCo (:class:`mjxrl.envs.fetch_reference.ReferenceFetch`): against ``reference`` the MuJoCo
  version alone;
* ``reference_xml-base_floor``: the same without the contact of the robot's base mesh with the
  floor (the base rests in it on three slides damped at 1e11; mjxrl's fixed base removes both);
* ``+<edit>``: the same with mjxrl's model edits (``mjxrl.envs.fetch.MODEL_EDITS``) added one at a
  time in build order: each row's change from the one before is that edit's effect;
* ``mjxrl_native``: mjxrl's edited model on native physics: against ``reference_xml`` mjxrl's edits alone;
* ``mjxrl_jax``: mjxrl's model on MJX-JAX (the first ``--jax-episodes`` starts; the backend effect).

Per row: the scripted expert's closed-loop success (``expert``), the success of the expert's
actions recorded in ``reference`` and in ``mjxrl_native`` replayed open loop (``replay_ref``,
``replay_mjxrl``), and, in the episodes where the reference's object moves (``--touch`` m), the
object's distance from where it went in the reference (``dev_ref``) and in ``reference_xml``
(``dev_xml``) under the reference's actions: median over episodes of the final and of the
largest distance. Success is at the last step.

    python -m benchmarks.fidelity          # -> benchmarks/results/<device>/fidelity.json
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import mjxrl
from benchmarks import common
from mjxrl import core, experts, physics
from mjxrl.envs import fetch, fetch_reference

_oracle = common.oracle_module("oracle_client")  # gymnasium-robotics on MuJoCo 3.3.7, the tests' oracle
Oracle, ensure_oracle_python = _oracle.Oracle, _oracle.ensure_oracle_python

OBS_KEYS = ("observation", "achieved_goal", "desired_goal")


def matched_starts(env, ref: dict) -> core.EpisodeStart:
    """mjxrl starts at the reference's reset states: joints mapped by name (the reference's
    three base slides, the first joints, are dropped)."""
    names = [str(n) for n in ref["joint_names"]]
    if names[:3] != ["robot0:slide0", "robot0:slide1", "robot0:slide2"]:
        raise ValueError(f"unexpected reference joint order: {names[:4]}")
    m = env.physics.mj_model
    if [m.joint(j).name for j in range(m.njnt)] != names[3:]:
        raise ValueError("mjxrl's joints are not the reference's minus the base slides")
    return core.EpisodeStart(qpos=jnp.asarray(ref["qpos"][:, 3:], jnp.float32),
                             qvel=jnp.asarray(ref["qvel"][:, 3:], jnp.float32),
                             goal=jnp.asarray(ref["goal"], jnp.float32))


def _object(obs: dict) -> np.ndarray:
    return np.asarray(obs["achieved_goal"], np.float64)


def _lockstep(reset, step, policy, keys, steps: int):
    """Closed loop with a host-side simulator: actions (K, T, 4), object track (K, T + 1, 3), final obs."""
    obs = reset()
    actions, track = [], [_object(obs)]
    for _ in range(steps):
        a = np.asarray(policy({k: jnp.asarray(obs[k], jnp.float32) for k in OBS_KEYS}, keys), np.float64)
        obs = step(a)
        actions.append(a)
        track.append(_object(obs))
    return np.stack(actions, 1), np.stack(track, 1), obs


def _open_loop(reset, step, actions: np.ndarray):
    obs = reset()
    track = [_object(obs)]
    for t in range(actions.shape[1]):
        obs = step(actions[:, t])
        track.append(_object(obs))
    return np.stack(track, 1), obs


def _mjxrl_runs(env, env_id: str, starts: core.EpisodeStart, keys, steps: int):
    """Jitted closed-loop expert and open-loop replay on an mjxrl env."""
    policy = experts.get(env)

    def track(s):
        return s.obs["achieved_goal"]

    def closed(start, key):
        s0 = env.reset_to(start, key)

        def body(s, _):
            a = policy(s.obs, key)
            n = env.step(s, a)
            return n, (a, track(n))

        last, (acts, tr) = jax.lax.scan(body, s0, None, length=steps)
        return acts, jnp.concatenate([track(s0)[None], tr]), last.metrics["success"]

    def replay(start, acts):
        s0 = env.reset_to(start, jax.random.key(0))

        def body(s, a):
            n = env.step(s, a)
            return n, track(n)

        last, tr = jax.lax.scan(body, s0, acts)
        return jnp.concatenate([track(s0)[None], tr]), last.metrics["success"]

    closed_j, replay_j = jax.jit(jax.vmap(closed)), jax.jit(jax.vmap(replay))
    acts, tr, succ = (np.asarray(x, np.float64) for x in closed_j(starts, keys))
    return {"actions": acts, "track": tr, "success": succ > 0.5,
            "replay": lambda a: tuple(np.asarray(x, np.float64) for x in replay_j(starts, jnp.asarray(a, jnp.float32)))}


def replica_rows(env_id: str) -> list[tuple[str, tuple[str, ...]]]:
    """``reference_xml`` (no edit), then mjxrl's model edits added one at a time in build order
    (``+<edit>``: the change from the row before is that edit's effect; the last row is mjxrl's
    model stepped by the replica, which must agree with ``mjxrl_native``)."""
    names = [e for e in fetch.MODEL_EDITS if not (e == "puck_striker" and fetch.TASKS[env_id].kind != "slide")]
    return ([("reference_xml", ()), ("reference_xml-base_floor", ())]
            + [(f"+{e}", tuple(names[: i + 1])) for i, e in enumerate(names)])


def _deviation(track: np.ndarray, ref_track: np.ndarray, touched: np.ndarray) -> dict:
    d = np.linalg.norm(track - ref_track, axis=-1)[touched]
    if not len(d):
        return {"final_median_m": None, "max_median_m": None}
    return {"final_median_m": float(np.median(d[:, -1])), "max_median_m": float(np.median(d.max(axis=1)))}


def measure_task(env_id: str, oracle: Oracle, n: int, n_jax: int, seed: int, touch: float) -> list[dict]:
    """Every row of one task (module docstring)."""
    steps = mjxrl.make(env_id, impl="native").episode_length
    ref0 = oracle.reset(f"{env_id}-v4", n, seed)
    keys = jax.random.split(jax.random.key(seed), n)
    policy = jax.jit(jax.vmap(experts.get(env_id)))
    rows: dict[str, dict] = {}

    # the reference and its replica: host-side simulators in lockstep with the jitted expert
    ref_reset = lambda: oracle.reset(f"{env_id}-v4", n, seed)  # noqa: E731
    ref_step = oracle.step
    t0 = time.perf_counter()
    ref_actions, ref_track, ref_last = _lockstep(ref_reset, ref_step, policy, keys, steps)
    rows["reference"] = {"success": ref_last["is_success"] > 0.5, "track": ref_track,
                         "seconds": time.perf_counter() - t0}
    replicas = {}
    for name, edits in replica_rows(env_id):
        sim = fetch_reference.ReferenceFetch(env_id, n, edits)
        if name == "reference_xml-base_floor":  # the base mesh's contact with the floor off, nothing else
            base = sim.model.geom("robot0:base_link").id
            sim.model.geom_contype[base] = sim.model.geom_conaffinity[base] = 0
        def reset(sim=sim):
            return sim.reset(ref0["qpos"], ref0["qvel"], ref0["goal"], float(ref0["time"][0]))

        t0 = time.perf_counter()
        _, tr, _ = _lockstep(reset, sim.step, policy, keys, steps)
        rows[name] = {"success": sim.success(), "track": tr, "seconds": time.perf_counter() - t0}
        replicas[name] = (sim, reset)

    # mjxrl's rows
    variants = {"mjxrl_native": dict(impl="native"),
                "mjxrl_jax": dict(impl="jax")}
    runs = {}
    for name, overrides in variants.items():
        k = n_jax if overrides["impl"] == "jax" else n
        if k == 0:
            continue
        env = mjxrl.make(env_id, **overrides)
        t0 = time.perf_counter()
        sub = jax.tree.map(lambda x: x[:k], matched_starts(env, ref0))
        runs[name] = _mjxrl_runs(env, env_id, sub, keys[:k], steps)
        rows[name] = {"success": runs[name]["success"], "track": runs[name]["track"],
                      "seconds": time.perf_counter() - t0, "episodes": k}

    # open-loop replays of the reference's and of mjxrl's closed-loop actions
    mjx_actions = runs["mjxrl_native"]["actions"]
    for source, acts in (("ref", ref_actions), ("mjxrl", mjx_actions)):
        tr, last = _open_loop(ref_reset, ref_step, acts)
        rows["reference"][f"replay_{source}"] = last["is_success"] > 0.5
        rows["reference"][f"replay_{source}_track"] = tr
        for name, (sim, reset) in replicas.items():
            tr, _ = _open_loop(reset, sim.step, acts)
            rows[name][f"replay_{source}"], rows[name][f"replay_{source}_track"] = sim.success(), tr
        for name, run in runs.items():
            k = rows[name]["episodes"]
            tr, succ = run["replay"](acts[:k])
            rows[name][f"replay_{source}"], rows[name][f"replay_{source}_track"] = succ > 0.5, tr

    moved = np.linalg.norm(ref_track - ref_track[:, :1], axis=-1).max(axis=1) > touch
    out = []
    for name, row in rows.items():
        k = row.get("episodes", n)
        touched = moved[:k]
        ref_replay = rows["reference"]["replay_ref_track"][:k]
        xml_replay = rows["reference_xml"]["replay_ref_track"][:k]
        out.append({
            "env_id": env_id, "row": name, "episodes": int(k), "touched_episodes": int(touched.sum()),
            "expert": float(np.mean(row["success"][:k])),
            "replay_ref": float(np.mean(row["replay_ref"][:k])),
            "replay_mjxrl": float(np.mean(row["replay_mjxrl"][:k])),
            "dev_ref": _deviation(row["replay_ref_track"][:k], ref_replay, touched),
            "dev_xml": _deviation(row["replay_ref_track"][:k], xml_replay, touched),
            "discordant_expert_vs_reference": int(np.sum(row["success"][:k] != rows["reference"]["success"][:k])),
            "seconds": round(row["seconds"], 1),
        })
    return out


def _print(rows: list[dict]) -> None:
    print(f"{'task':>18} {'row':>20} {'eps':>4} {'touch':>5} {'expert':>7} {'rep_ref':>7} {'rep_mjx':>7} "
          f"{'dev_ref fin/max mm':>19} {'dev_xml fin/max mm':>19}")

    def mm(d):
        return "-" if d["final_median_m"] is None else f"{1e3 * d['final_median_m']:.1f}/{1e3 * d['max_median_m']:.1f}"

    for r in rows:
        print(f"{r['env_id']:>18} {r['row']:>20} {r['episodes']:>4} {r['touched_episodes']:>5} {r['expert']:>7.3f} "
              f"{r['replay_ref']:>7.3f} {r['replay_mjxrl']:>7.3f} {mm(r['dev_ref']):>19} {mm(r['dev_xml']):>19}")


def main(argv: list[str] | None = None) -> None:
    """Measure every task's rows, print a table, write JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    common.add_output_arguments(p)
    p.add_argument("--env-ids", default="FetchPush,FetchPickAndPlace,FetchSlide")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--jax-episodes", type=int, default=8,
                   help="episodes of the MJX-JAX row (slow on a CPU; 0: no such row)")
    p.add_argument("--seed", type=int, default=7000)
    p.add_argument("--touch", type=float, default=0.01, help="object displacement (m) that marks a touched episode")
    args = p.parse_args(argv)
    physics.use_cpu_xla_flags()  # the MJX-JAX row on XLA:CPU (before JAX starts its backends)
    jax.config.update("jax_default_matmul_precision", "float32")
    out = common.output_path(args, "fidelity")
    oracle_python = ensure_oracle_python()
    oracle = Oracle(oracle_python)
    try:
        rows = []
        for env_id in args.env_ids.split(","):
            rows += measure_task(env_id, oracle, args.episodes, args.jax_episodes, args.seed, args.touch)
            _print([r for r in rows if r["env_id"] == env_id])
    finally:
        oracle.close()
    common.write_rows(out, rows, reference="gymnasium-robotics 1.4.2 on mujoco 3.3.7", seed=args.seed,
                      touch_m=args.touch, jax_episodes=args.jax_episodes)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
