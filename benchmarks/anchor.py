"""Anchor half of the mjxrl throughput benchmark.

Measures reference ("anchor") numbers with MuJoCo Playground's ``CheetahRun``
environment (MJX, ``impl='jax'``) and Brax's PPO trainer using Playground's
own tuned hyper-parameters, so that mjxrl's numbers can be compared against
them on the same machine.

Requires the ``bench`` extra (``pip install playground==0.2.0``; it does not
change the jax / mujoco / mujoco-mjx / brax / flax / optax versions).

Usage::

    python -m benchmarks.anchor --num-envs 64 --steps 200
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

ENV_NAME = "CheetahRun"

# ``overrides`` keys routed to ``ppo_networks.make_ppo_networks`` rather than
# to ``ppo.train`` (Playground itself nests them under ``network_factory``).
_NETWORK_KEYS = (
    "policy_hidden_layer_sizes",
    "value_hidden_layer_sizes",
    "activation",
    "policy_obs_key",
    "value_obs_key",
)


# --------------------------------------------------------------------------
# Compatibility shims
# --------------------------------------------------------------------------
def patch_brax_for_new_jax() -> list[str]:
    """Makes Brax 0.14.2 training code run on this jax.

    Brax's PPO / SAC / APG trainers and ``brax.training.pmap`` call
    ``jax.device_put_replicated``, which newer jax releases removed. This adds a
    compatible implementation (:func:`mjxrl.brax.patch_jax_for_brax_training`) only when jax
    lacks it. It is idempotent.

    Returns:
      The names of the patches that were applied by this call (empty if none
      were needed or they were already applied).
    """
    from mjxrl import brax as mjxrl_brax

    return mjxrl_brax.patch_jax_for_brax_training()


# --------------------------------------------------------------------------
# Environment helpers
# --------------------------------------------------------------------------
def load_env(
    env_name: str = ENV_NAME, env_overrides: dict[str, Any] | None = None
) -> Any:
    """Loads a Playground env with ``impl='jax'`` (MJX-JAX, not MJX-Warp).

    Playground 0.2.0 defaults DM-Control-suite envs to ``impl='warp'``; the
    anchor forces the pure-JAX MJX backend, everything else is Playground's
    default config unless ``env_overrides`` says otherwise.
    """
    from mujoco_playground import registry  # pylint: disable=import-outside-toplevel

    overrides = {"impl": "jax"}
    overrides.update(env_overrides or {})
    return registry.load(env_name, config_overrides=overrides)


def _strip_weak_types(tree: Any) -> Any:
    """Same as Brax's ``ppo.train._strip_weak_type``: drops weak-type flags."""
    return jax.tree_util.tree_map(
        lambda x: jnp.astype(jnp.asarray(x), jnp.asarray(x).dtype), tree
    )


def _strong_reset_env(env: Any) -> Any:
    """Wraps a Playground env so ``reset`` returns no weak-typed leaves.

    Playground's ``reset`` does ``data.replace(time=0.0)`` (a weak-typed
    Python float). Brax's ``Evaluator`` jits ``generate_eval_unroll`` with the
    previous eval state donated, so the first eval sees a weak ``time`` leaf
    and the second a strong one: the whole eval unroll compiles twice (on the
    2-core CPU: ~40 s). Values and dtypes are unchanged; only the flag goes.
    Brax already strips weak types from the *training* env state itself.
    """
    from mujoco_playground import wrapper  # pylint: disable=import-outside-toplevel

    class _StrongReset(wrapper.Wrapper):

        def reset(self, rng: jax.Array) -> Any:
            return _strip_weak_types(self.env.reset(rng))

    return _StrongReset(env)


def _block(tree: Any) -> Any:
    return jax.tree_util.tree_map(
        lambda x: x.block_until_ready() if hasattr(x, "block_until_ready") else x,
        tree,
    )


# --------------------------------------------------------------------------
# Raw step rate
# --------------------------------------------------------------------------
def anchor_raw_step_rate(
    num_envs: int, steps: int = 1000, seed: int = 0
) -> dict[str, float]:
    """Raw batched physics+env step rate of Playground ``CheetahRun``.

    Loads ``CheetahRun`` (``impl='jax'``, otherwise Playground's default
    config), resets ``num_envs`` envs, then times one call of a jitted
    ``lax.scan`` over ``steps`` iterations of ``jax.vmap(env.step)`` driven by
    uniform random actions in [-1, 1] (drawn inside the scan). No auto-reset,
    no policy. Compilation is timed separately (``lower().compile()``), then
    one warm-up call is made before the timed call.

    Args:
      num_envs: Number of parallel environments.
      steps: Number of scan iterations (env steps per env) per timed call.
      seed: PRNG seed.

    Returns:
      ``{"steps_per_s": num_envs*steps/run_s, "compile_s": ..., "run_s": ...,
      "reset_s": ..., "num_envs": ..., "steps": ...}``. ``reset_s`` is the
      first (compile-including) batched reset, which in Playground contains 200
      settling physics steps.
    """
    env = load_env(ENV_NAME)
    key = jax.random.PRNGKey(seed)
    key, key_reset = jax.random.split(key)

    t = time.perf_counter()
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(key_reset, num_envs))
    _block(state)
    reset_s = time.perf_counter() - t

    step_fn = jax.vmap(env.step)
    action_size = env.action_size

    def rollout(state: Any, key: jax.Array) -> tuple[Any, jax.Array]:
        def body(carry, _):
            s, k = carry
            k, k_act = jax.random.split(k)
            action = jax.random.uniform(
                k_act, (num_envs, action_size), minval=-1.0, maxval=1.0
            )
            return (step_fn(s, action), k), None

        (state, key), _ = jax.lax.scan(body, (state, key), None, length=steps)
        return state, key

    t = time.perf_counter()
    compiled = jax.jit(rollout).lower(state, key).compile()
    compile_s = time.perf_counter() - t

    state, key = _block(compiled(state, key))  # warm-up
    t = time.perf_counter()
    state, key = _block(compiled(state, key))
    run_s = time.perf_counter() - t

    return {
        "steps_per_s": num_envs * steps / run_s,
        "compile_s": compile_s,
        "run_s": run_s,
        "reset_s": reset_s,
        "num_envs": num_envs,
        "steps": steps,
    }


# --------------------------------------------------------------------------
# PPO
# --------------------------------------------------------------------------
def playground_ppo_config(env_name: str = ENV_NAME) -> dict[str, Any]:
    """Playground's own tuned Brax PPO params for ``env_name`` as a plain dict.

    Taken from ``mujoco_playground.config.dm_control_suite_params.
    brax_ppo_config``. Nested ConfigDicts (e.g. ``network_factory``, absent
    for CheetahRun, meaning Brax's default networks) become plain dicts.
    """
    from mujoco_playground.config import dm_control_suite_params  # pylint: disable=import-outside-toplevel

    return dm_control_suite_params.brax_ppo_config(env_name).to_dict()


def _network_factory(net_kwargs: dict[str, Any]) -> Callable[..., Any]:
    from brax.training.agents.ppo import networks as ppo_networks  # pylint: disable=import-outside-toplevel

    kwargs = dict(net_kwargs)
    for k in ("policy_hidden_layer_sizes", "value_hidden_layer_sizes"):
        if k in kwargs:
            kwargs[k] = tuple(kwargs[k])
    if isinstance(kwargs.get("activation"), str):
        import flax.linen as nn  # pylint: disable=import-outside-toplevel

        kwargs["activation"] = getattr(nn, kwargs["activation"])
    return functools.partial(ppo_networks.make_ppo_networks, **kwargs)


def anchor_ppo_rate(
    num_envs: int | None = None,
    num_timesteps: int = 20_000_000,
    overrides: dict[str, Any] | None = None,
    seed: int = 0,
    *,
    fix_eval_recompile: bool = False,
) -> dict[str, Any]:
    """Trains Playground ``CheetahRun`` with Brax PPO and measures throughput.

    Uses :func:`playground_ppo_config` (Playground's tuned params) with the
    Playground training wrapper (``wrapper.wrap_for_brax_training``), exactly
    as Playground's DM-Control notebook does, except for the anchor defaults
    below, all overridable via ``overrides``:

    * ``num_evals=4`` (Playground: 10) and ``num_eval_envs=32`` (Brax default
      128) to keep eval cost small and constant; ``num_evals`` must be >= 3.
    * ``num_timesteps`` defaults to 20M. Note Brax rounds the run *up* to
      ``(num_evals-1) * max(num_resets_per_eval,1) * ceil(...)`` training
      steps of ``batch_size*num_minibatches*unroll_length`` env steps each;
      with Playground's batch geometry (983,040 env steps per training step,
      ``num_resets_per_eval=10``) the minimum is ~29.5M steps at num_evals=4.

    Accepted ``overrides`` keys: any ``brax.training.agents.ppo.train`` kwarg
    (``batch_size``, ``num_minibatches``, ``num_updates_per_batch``,
    ``unroll_length``, ``num_evals``, ``num_eval_envs``, ``episode_length``,
    ``learning_rate``, ...), network kwargs (``policy_hidden_layer_sizes``,
    ``value_hidden_layer_sizes``, ``activation`` -- or a nested
    ``network_factory`` dict of them), and ``env_config`` (a dict of
    Playground env config overrides, e.g. ``{"episode_length": 200}``).

    Timing: ``progress_fn`` is called by Brax at step 0 (after the untrained
    eval, before training is compiled) and after each of the ``num_evals-1``
    training blocks (each followed by an eval). ``steps_per_s`` is the wall
    rate between the first and last *post-step-0* callbacks, so compile time
    is excluded but the evals in between (``num_evals-2`` of them) and the
    host-side resets are included. ``train_steps_per_s`` is the same window
    using Brax's ``training/walltime`` (training epochs only, eval excluded).

    Args:
      num_envs: Parallel training envs (default: Playground's 2048).
      num_timesteps: Requested env steps (Brax may round up, see above).
      overrides: Config overrides, see above.
      seed: Brax PPO seed.
      fix_eval_recompile: If True, pass Brax an ``eval_env`` whose reset output
        has no weak-typed leaves (see :func:`_strong_reset_env`), so the eval
        unroll compiles once instead of twice. Off by default: upstream
        Playground+Brax pays that second compile inside the first update, so
        ``time_to_first_update_s`` is only faithful with False. The steady
        window is unaffected either way (both compiles precede it).

    Returns:
      dict with ``steps_per_s``, ``train_steps_per_s``,
      ``time_to_first_update_s`` (call start -> first callback after step 0,
      including env construction, compile, first training block and its eval),
      ``final_eval_reward``, ``eval_s_mean`` (mean time of the evals inside
      the steady-state window),
      ``total_s``, ``num_steps`` (actual), ``config`` (effective train kwargs)
      and ``curve``: ``[(t_since_start_s, env_steps, eval_reward), ...]``.
    """
    t_start = time.perf_counter()
    patch_brax_for_new_jax()
    from brax.training.agents.ppo import train as ppo  # pylint: disable=import-outside-toplevel
    from mujoco_playground import wrapper  # pylint: disable=import-outside-toplevel

    overrides = dict(overrides or {})
    env_overrides = overrides.pop("env_config", None)
    net_kwargs = dict(overrides.pop("network_factory", None) or {})
    for k in _NETWORK_KEYS:
        if k in overrides:
            net_kwargs[k] = overrides.pop(k)

    cfg = playground_ppo_config(ENV_NAME)
    net_kwargs = {**(cfg.pop("network_factory", None) or {}), **net_kwargs}
    cfg.update(num_timesteps=num_timesteps, num_evals=4, num_eval_envs=32)
    if num_envs is not None:
        cfg["num_envs"] = num_envs
    cfg.update(overrides)
    if cfg["num_evals"] < 3:
        raise ValueError("num_evals must be >= 3 to measure a steady rate.")

    env = load_env(ENV_NAME, env_overrides)

    curve: list[tuple[float, int, float]] = []
    train_walltime: list[float] = []
    eval_times: list[float] = []

    def progress_fn(num_steps: int, metrics: dict[str, Any]) -> None:
        curve.append((
            time.perf_counter() - t_start,
            int(num_steps),
            float(metrics.get("eval/episode_reward", float("nan"))),
        ))
        train_walltime.append(float(metrics.get("training/walltime", 0.0)))
        eval_times.append(float(metrics.get("eval/epoch_eval_time", 0.0)))

    if fix_eval_recompile and "eval_env" not in cfg:
        cfg["eval_env"] = _strong_reset_env(env)

    ppo.train(
        environment=env,
        wrap_env_fn=wrapper.wrap_for_brax_training,
        network_factory=_network_factory(net_kwargs),
        progress_fn=progress_fn,
        seed=seed,
        **cfg,
    )
    total_s = time.perf_counter() - t_start

    post = [i for i, c in enumerate(curve) if c[1] > 0]
    first, last = post[0], post[-1]
    d_steps = curve[last][1] - curve[first][1]
    d_wall = curve[last][0] - curve[first][0]
    d_train = train_walltime[last] - train_walltime[first]
    # Evals that ran inside the steady-state window (after callback `first`).
    window_evals = [eval_times[i] for i in post[1:] if i < len(eval_times)]
    return {
        "steps_per_s": d_steps / d_wall if d_wall > 0 else float("nan"),
        "train_steps_per_s": d_steps / d_train if d_train > 0 else float("nan"),
        "time_to_first_update_s": curve[first][0],
        "final_eval_reward": curve[-1][2],
        "eval_s_mean": float(np.mean(window_evals)) if window_evals else 0.0,
        "total_s": total_s,
        "num_steps": curve[-1][1],
        "config": {
            **{k: v for k, v in cfg.items() if k != "eval_env"},
            "network": net_kwargs,
            "fix_eval_recompile": fix_eval_recompile,
        },
        "curve": curve,
    }


# --------------------------------------------------------------------------
# Smoke
# --------------------------------------------------------------------------
def main(argv: Sequence[str] | None = None) -> None:
    """CLI smoke test: raw step rate plus a tiny PPO run."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--ppo-timesteps", type=int, default=60_000)
    p.add_argument("--no-ppo", action="store_true")
    p.add_argument(
        "--faithful-eval", action="store_true",
        help="Keep upstream's double eval compile (slower smoke; see "
        "anchor_ppo_rate(fix_eval_recompile=...)).",
    )
    p.add_argument(
        "--keep-cpu-fusion-emitters", action="store_true",
        help="Do not add --xla_cpu_use_fusion_emitters=false to XLA_FLAGS.",
    )
    args = p.parse_args(argv)
    if not args.keep_cpu_fusion_emitters:
        # CPU-only XLA flag (no effect on GPU): on the 2-core dev box it cuts
        # MJX compile time by ~30-40% at equal run speed, which keeps the smoke
        # under 3 minutes. Must be set before the first jax call.
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_cpu_use_fusion_emitters" not in flags:
            os.environ["XLA_FLAGS"] = (
                flags + " --xla_cpu_use_fusion_emitters=false"
            ).strip()

    print("jax", jax.__version__, jax.devices(), "XLA_FLAGS:",
          repr(os.environ.get("XLA_FLAGS", "")), "patched:",
          patch_brax_for_new_jax())
    raw = anchor_raw_step_rate(args.num_envs, args.steps)
    print("raw:", json.dumps(raw))
    if args.no_ppo:
        return
    # Tiny geometry: 64 envs * 10 unroll * (64*4/64) = 2560 env steps per
    # training step; short eval episodes keep the CPU smoke within minutes.
    smoke = dict(
        batch_size=64,
        num_minibatches=4,
        num_updates_per_batch=2,
        unroll_length=10,
        num_evals=4,
        num_eval_envs=8,
        num_resets_per_eval=0,
        episode_length=200,
        env_config={"episode_length": 200},
    )
    res = anchor_ppo_rate(
        num_envs=args.num_envs, num_timesteps=args.ppo_timesteps,
        overrides=smoke, fix_eval_recompile=not args.faithful_eval,
    )
    res.pop("config")
    res["fix_eval_recompile"] = not args.faithful_eval
    print("ppo:", json.dumps(res))


if __name__ == "__main__":
    main()
