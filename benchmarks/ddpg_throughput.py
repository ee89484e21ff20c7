"""DDPG update rate and trajectory-optimisation action latency, each beside its reference.

Rows (``kind``):

* ``update``: gradient steps/s of the DDPG learner (``mjxrl.algos.ddpg``: critic step, actor
  step, polyak targets per minibatch, ``grad_steps`` of them in one jitted update) on random
  replay minibatches, against the same arithmetic written directly in the benchmark (flax
  MLPs, ``optax.adam``, one ``lax.scan``; no learner, no normaliser): ``ratio`` = ours / bare.
  Observation sizes 17 (CheetahRun's state) and 60 (a 3-frame stack of 20-d latents).
* ``explore``: wall time of one exploration action for a batch of envs: Alg. 1 (actor plan
  through the latent dynamics, 20 L-BFGS iterations on f_Q, first action;
  ``mjxrl.algos.latent.trajopt.explore`` vmapped) against the actor plus Ornstein-Uhlenbeck
  noise on the same batch (DDPG's default exploration): ``ratio`` = trajopt / OU latency; at
  two line-search bounds, two plan batchings (one vmap over all envs, or one env at a time
  through ``lax.map``) and the plan's H steps as a loop or written out (``plan_unroll``), with
  the mean f_Q gain over the actor's plan (random networks of the paper's sizes: the cost, not
  the benefit, is what this row measures).

    python -m benchmarks.ddpg_throughput
    python -m benchmarks.ddpg_throughput --set ddpg.batch_size=512 --variant batch512  # update rows' config
"""

from __future__ import annotations

import functools
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from benchmarks.common import (Results, add_set_arguments, device_name, median_time as _median_time, output_path,
                               parse_sets, parser, source_commit, versions)
from mjxrl import config as config_lib
from mjxrl import nets, program
from mjxrl.algos import ddpg
from mjxrl.algos.ddpg import noise
from mjxrl.algos.latent import models, trajopt

ACTION_SIZE = 6


def _print(r: dict[str, Any]) -> None:
    if r["kind"] == "update":
        print(f"update  obs {r['obs_size']:>3}  batch {r['batch']}  "
              f"ours {r['ours_grad_steps_per_s']:>8,.0f} grad steps/s  "
              f"bare {r['reference_grad_steps_per_s']:>8,.0f}  ({r['ratio']:.2f}x)", flush=True)
    else:
        print(f"explore {r['num_envs']:>4} envs  H {r['horizon']:>2}  trajopt {r['trajopt_ms']:>8.1f} ms  "
              f"actor+OU {r['reference_ou_ms']:>6.2f} ms  ({r['ratio']:,.0f}x)  "
              f"{r['trajopt_actions_per_s']:,.0f} actions/s  line search <= {r['linesearch_steps']}  "
              f"plan batch {r['plan_batch']}  {'unrolled' if r.get('plan_unroll') else 'loop'}  "
              f"f_Q gain {r['mean_objective_gain']:.3f}", flush=True)


def _time(fn, *args) -> float:
    """Median wall time of ``fn(*args)`` over 5 calls after a warm-up."""
    return _median_time(fn, *args, repeats=5)


def _samples(obs_size: int, grad_steps: int, batch: int) -> dict[str, Any]:
    k = jax.random.PRNGKey(0)
    obs = {"state": jax.random.normal(k, (grad_steps, batch, obs_size))}
    return {"obs": obs, "action": jax.random.uniform(k, (grad_steps, batch, ACTION_SIZE), minval=-1, maxval=1),
            "reward": jnp.ones((grad_steps, batch)), "discount": jnp.ones((grad_steps, batch)), "next_obs": obs}


def bare_update(obs_size: int, cfg: ddpg.DDPGConfig):
    """The reference: DDPG's per-minibatch arithmetic written out, as a jitted function of
    (params, opt states, samples)."""
    actor, critic = nets.MLP(cfg.actor_hidden, ACTION_SIZE, "relu"), nets.MLP(cfg.critic_hidden, 1, "relu")
    opt_a, opt_c = optax.adam(cfg.actor_learning_rate), optax.adam(cfg.critic_learning_rate)
    k1, k2 = jax.random.split(jax.random.PRNGKey(1))
    pa, pc = actor.init(k1, jnp.zeros((1, obs_size))), critic.init(k2, jnp.zeros((1, obs_size + ACTION_SIZE)))
    mu = lambda p, x: jnp.tanh(actor.apply(p, x))  # noqa: E731
    q = lambda p, x, a: critic.apply(p, jnp.concatenate([x, a], -1))[..., 0]  # noqa: E731

    def step(carry, mb):
        pa, pc, ta, tc, oa, oc = carry
        x, a, r, d, xn = mb["obs"]["state"], mb["action"], mb["reward"], mb["discount"], mb["next_obs"]["state"]
        y = r + cfg.discounting * d * q(tc, xn, mu(ta, xn))
        gc = jax.grad(lambda p: jnp.mean((q(p, x, a) - y) ** 2))(pc)
        uc, oc = opt_c.update(gc, oc, pc)
        pc = optax.apply_updates(pc, uc)
        ga = jax.grad(lambda p: -jnp.mean(q(pc, x, mu(p, x))))(pa)
        ua, oa = opt_a.update(ga, oa, pa)
        pa = optax.apply_updates(pa, ua)
        soft = lambda t, o: jax.tree.map(lambda u, v: (1 - cfg.tau) * u + cfg.tau * v, t, o)  # noqa: E731
        return (pa, pc, soft(ta, pa), soft(tc, pc), oa, oc), None

    carry = (pa, pc, pa, pc, opt_a.init(pa), opt_c.init(pc))
    run = jax.jit(lambda c, s: jax.lax.scan(step, c, s)[0])
    return run, carry


def update_row(obs_size: int, grad_steps: int, batch: int, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Gradient steps/s of the learner's update and of :func:`bare_update` on the same minibatches
    (``overrides``: :class:`~mjxrl.algos.ddpg.DDPGConfig` fields, applied to both sides)."""
    cfg = config_lib.replace(ddpg.DDPGConfig(batch_size=batch, normalize_observations=False), overrides, what="ddpg")
    learner = ddpg.make(cfg, {"state": jax.ShapeDtypeStruct((obs_size,), jnp.float32)}, ACTION_SIZE)
    state = learner.init(jax.random.PRNGKey(0))
    samples = _samples(obs_size, grad_steps, batch)
    rb = program.ReplayBatch(samples=samples, fresh_obs={"state": samples["obs"]["state"][0]}, ready=jnp.asarray(True),
                             buffer_size=jnp.asarray(batch))
    ours_fn = jax.jit(lambda s: learner.update(s, rb, jax.random.PRNGKey(0))[0])
    bare_fn, carry = bare_update(obs_size, cfg)
    rounds = {"ours": [], "bare": []}
    for _ in range(3):  # alternating
        rounds["ours"].append(grad_steps / _time(ours_fn, state))
        rounds["bare"].append(grad_steps / _time(bare_fn, carry, samples))
    ours, bare = float(np.median(rounds["ours"])), float(np.median(rounds["bare"]))
    return {"kind": "update", "obs_size": obs_size, "grad_steps": grad_steps, "batch": cfg.batch_size,
            "hidden": "-".join(map(str, cfg.critic_hidden)), "ddpg_overrides": dict(overrides or {}),
            "ours_grad_steps_per_s": ours, "reference_grad_steps_per_s": bare,
            "ratio": float(np.median(np.asarray(rounds["ours"]) / np.asarray(rounds["bare"]))),
            "reference": "the same DDPG step written directly (flax MLPs, optax.adam, lax.scan)",
            "rates_per_round": rounds}


def explore_row(num_envs: int, horizon: int, iterations: int = 20, linesearch_steps: int = 8,
                plan_batch: int = 0, unrolled: bool = False) -> dict[str, Any]:
    k = jax.random.split(jax.random.PRNGKey(0), 4)
    latent = 3 * models.LATENT_SIZE
    actor_net, critic_net = nets.MLP((400, 300), ACTION_SIZE, "relu"), nets.MLP((400, 300), 1, "relu")
    dyn = models.Dynamics()
    pa, pc = actor_net.init(k[0], jnp.zeros((1, latent))), critic_net.init(k[1], jnp.zeros((1, latent + ACTION_SIZE)))
    pd = dyn.init(k[2], jnp.zeros((1, latent)), jnp.zeros((1, ACTION_SIZE)))
    actor = lambda z: jnp.tanh(actor_net.apply(pa, z))  # noqa: E731
    zs = jax.random.normal(k[3], (num_envs, latent))

    def plan(params, z):
        pa, pc, pd = params
        return trajopt.explore(lambda s: jnp.tanh(actor_net.apply(pa, s)),
                               lambda s, a: critic_net.apply(pc, jnp.concatenate([s, a]))[0],
                               lambda s, a: models.predict(dyn, pd, s, a), z, horizon, "q", iterations=iterations,
                               linesearch_steps=linesearch_steps, unrolled=unrolled)

    # the networks are arguments, as the learner's state is (closed-over constants run slower on XLA:CPU)
    explore_fn = jax.jit(lambda p, zs: jax.lax.map(lambda z: plan(p, z), zs, batch_size=plan_batch or num_envs))
    explore = functools.partial(explore_fn, (pa, pc, pd))
    decay, scale = noise.ou_coefficients(0.15, 0.5, 1e-2)
    ou = jax.jit(lambda z, x, key: jnp.clip(jax.vmap(actor)(z) + decay * x + scale * jax.random.normal(key, x.shape),
                                            -1, 1))
    x0 = jnp.zeros((num_envs, ACTION_SIZE))
    rounds = {"trajopt": [], "ou": []}
    for _ in range(3):
        rounds["trajopt"].append(_time(explore, zs))
        rounds["ou"].append(_time(ou, zs, x0, jax.random.PRNGKey(1)))
    t_opt, t_ou = float(np.median(rounds["trajopt"])), float(np.median(rounds["ou"]))
    info = explore(zs)[1]
    gain = float(jnp.mean(info["objective_end"] - info["objective_start"]))
    return {"kind": "explore", "num_envs": num_envs, "horizon": horizon, "lbfgs_iterations": iterations,
            "linesearch_steps": linesearch_steps, "plan_batch": plan_batch or num_envs, "plan_unroll": unrolled,
            "latent_size": latent, "trajopt_ms": 1e3 * t_opt, "reference_ou_ms": 1e3 * t_ou,
            "ratio": float(np.median(np.asarray(rounds["trajopt"]) / np.asarray(rounds["ou"]))),
            "trajopt_actions_per_s": num_envs / t_opt, "mean_objective_gain": gain,
            "reference": "actor + Ornstein-Uhlenbeck noise on the same batch", "times_per_round_s": rounds}


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: measure, print a table, write JSON (rewritten after every row)."""
    p = parser(__doc__)
    p.add_argument("--grad-steps", type=int, default=64, help="gradient steps per timed update")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--envs", default="8,64,256", help="env batches of the exploration rows")
    p.add_argument("--horizons", default="1,5,10", help="planning horizons of the exploration rows")
    p.add_argument("--linesearch-steps", default="8,20", help="line-search bounds of the exploration rows (optax: 20)")
    p.add_argument("--plan-batches", default="0,1", help="envs planned per vmap (0: all) in the exploration rows")
    p.add_argument("--plan-unroll", default="0",
                   help="the plan's steps as a loop (0) or written out (1) in the exploration rows; 0,1: both")
    add_set_arguments(p, "ddpg", sections=("learner",))
    args = p.parse_args(argv)
    args.out = output_path(args, "ddpg_throughput")
    overrides = parse_sets(args, "ddpg", sections=("learner",))["learner"]
    base = {"device": device_name(), "jax_backend": jax.default_backend(), "versions": versions(),
            "commit": source_commit()}
    print(f"device: {base['device']}  cores: {os.cpu_count()}", flush=True)
    results = Results(args.out, _print, base)
    add = results.add
    for obs_size in (17, 60):
        add(update_row(obs_size, args.grad_steps, args.batch, overrides))
    for n in [int(x) for x in args.envs.split(",") if x]:
        for h in [int(x) for x in args.horizons.split(",") if x]:
            for ls in [int(x) for x in args.linesearch_steps.split(",") if x]:
                for b in [int(x) for x in args.plan_batches.split(",") if x]:
                    for u in [bool(int(x)) for x in args.plan_unroll.split(",") if x]:
                        add(explore_row(n, h, linesearch_steps=ls, plan_batch=b, unrolled=u))
    results.close()


if __name__ == "__main__":
    main()
