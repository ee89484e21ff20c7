"""Contacts of the same states on native MuJoCo and MJX-JAX, along a scripted expert's episode.

For each recorded step of one native closed-loop expert episode (seed 0) the state (qpos,
qvel, ctrl) is run through ``mj_forward`` natively and ``mjx.forward`` on MJX-JAX (B = 1,
one compile), and the active contacts (``dist < 0``) of every geom pair that involves
``--geom`` are compared: per step the native and MJX counts, the pairs one side has and the
other lacks, with native's penetration depth (``mj_geomDistance`` for a pair MJX lacks).
Then the expert's native actions are replayed open loop on MJX-JAX and the ``--geom``
body's height is compared per step (the grasp-parity check of ``tests/test_jaco_expert.py``).
This separates a collision difference (a contact one backend does not generate for the
same state) from a dynamics one.

    python -m benchmarks.contact_parity --env-id JacoLift --geom block_0 --variant jaco_lift
    python -m benchmarks.contact_parity --env-id JacoLift --set fingertip_spheres=0 \
        --variant jaco_lift_capsules
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from benchmarks.common import (add_output_arguments, parse_env_sets, device_name, output_path, source_commit, versions,
                               write_rows)
import mjxrl
from mjxrl import experts, physics


def _expert_episode(env, env_id: str, key: jax.Array):
    policy = experts.get(env)

    @jax.jit
    def run(k):
        def body(s, kk):
            a = policy(s.obs, kk)
            n = env.step(s, a)
            return n, (a, n.data.qpos, n.data.qvel, n.data.ctrl)

        return jax.lax.scan(body, env.reset(k), jax.random.split(k, env.episode_length))[1]

    return [np.asarray(x) for x in jax.device_get(run(key))]


def _pairs(m, geoms, dists, target: int) -> dict[tuple[str, str], float]:
    """Deepest active penetration (mm) per named geom pair that involves ``target``."""
    out: dict[tuple[str, str], float] = {}
    for (g1, g2), d in zip(geoms, dists):
        if d < 0 and target in (g1, g2):
            key = tuple(sorted((m.geom(int(g1)).name, m.geom(int(g2)).name)))
            out[key] = min(out.get(key, 0.0), float(d) * 1e3)
    return out


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure, print a table, write JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_output_arguments(p)
    p.add_argument("--env-id", default="JacoLift")
    p.add_argument("--geom", default="block_0", help="contacts involving this geom are compared")
    p.add_argument("--set", action="append", default=[], metavar="[env.]KEY=VALUE",
                   help="env config override on both backends, e.g. fingertip_spheres=0 (repeatable)")
    args = p.parse_args(argv)
    args.out = output_path(args, "contact_parity")
    overrides = parse_env_sets(args.set)
    physics.use_cpu_xla_flags()  # MJX-JAX of the arm on XLA:CPU (before JAX starts its backends)
    jax.config.update("jax_default_matmul_precision", "float32")
    command = " ".join(["python -m benchmarks.contact_parity"] + (sys.argv[1:] if argv is None else argv))
    native = mjxrl.make(args.env_id, impl="native", pixels=False, **overrides)
    m = native.physics.mj_model
    target = m.geom(args.geom).id
    actions, qpos, qvel, ctrl = _expert_episode(native, args.env_id, jax.random.PRNGKey(0))
    mx = mjx.put_model(m, impl="jax")
    forward = jax.jit(mjx.forward)
    d = mujoco.MjData(m)
    steps, differing = [], 0
    for t in range(len(qpos)):
        d.qpos[:], d.qvel[:], d.ctrl[:] = qpos[t], qvel[t], ctrl[t]
        mujoco.mj_forward(m, d)
        nat = _pairs(m, [(c.geom1, c.geom2) for c in d.contact[: d.ncon]], [c.dist for c in d.contact[: d.ncon]],
                     target)
        dx = forward(mx, mjx.make_data(m, impl="jax").replace(
            qpos=jnp.asarray(qpos[t]), qvel=jnp.asarray(qvel[t]), ctrl=jnp.asarray(ctrl[t])))
        con = jax.device_get(dx._impl.contact)  # noqa: SLF001 - MJX-JAX's contact arrays
        mj = _pairs(m, np.asarray(con.geom), np.asarray(con.dist), target)
        only_native = {f"{a}/{b}": round(v, 4) for (a, b), v in nat.items() if (a, b) not in mj}
        only_mjx = {f"{a}/{b}": round(v, 4) for (a, b), v in mj.items() if (a, b) not in nat}
        differing += bool(only_native or only_mjx)
        steps.append({"step": t, "native_pairs": len(nat), "mjx_pairs": len(mj), "only_native_mm": only_native,
                      "only_mjx_mm": only_mjx})
    env = mjxrl.make(args.env_id, impl="jax", pixels=False, **overrides)
    body_z = lambda s: s.data.xpos[m.geom_bodyid[target], 2]  # noqa: E731

    @jax.jit
    def replay(k, acts):
        return jax.lax.scan(lambda s, a: (lambda n: (n, body_z(n)))(env.step(s, a)), env.reset(k), acts)[1]

    z_mjx = np.asarray(replay(jax.random.PRNGKey(0), jnp.asarray(actions)))
    z_native = np.asarray([_body_height(m, d, q, m.geom_bodyid[target]) for q in qpos])
    gap = np.abs(z_mjx - z_native) * 1e3
    first = int(np.argmax(gap > 1.0)) if (gap > 1.0).any() else None
    row = {"device": device_name(), "versions": versions(), "commit": source_commit(), "command": command,
           "env_id": args.env_id, "overrides": overrides, "geom": args.geom, "steps": len(qpos),
           "steps_with_differing_contacts": differing,
           "height_gap_max_mm": float(gap.max()), "height_gap_first_step_over_1mm": first,
           "height_gap_mm": [round(float(g), 3) for g in gap], "per_step": steps}
    write_rows(args.out, [row])
    print(f"device: {row['device']}")
    print(f"{args.env_id}, contacts with {args.geom}: {differing} of {len(qpos)} steps differ between backends")
    for s in steps:
        if s["only_native_mm"] or s["only_mjx_mm"]:
            print(f"  step {s['step']:3d}: native {s['native_pairs']} pairs, MJX {s['mjx_pairs']}; only native "
                  f"{s['only_native_mm']} only MJX {s['only_mjx_mm']}")
    print(f"open-loop replay: {args.geom}'s body height gap max {gap.max():.2f} mm, first > 1 mm at step {first}")
    print(f"wrote {args.out}")


def _body_height(m, d, qpos, body: int) -> float:
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    return float(d.xpos[body, 2])


if __name__ == "__main__":
    main()
