"""The ``mjxrl`` command line: ``train``, ``eval``, ``list``, ``demos collect``, ``video``."""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

from mjxrl import config as config_lib
from mjxrl import registry

# Exit codes, one per kind of outcome (README, "Exit codes").
EXIT_OK = 0
EXIT_FAILED = 1  # the run could not go on: disk full, damaged checkpoint, other OS errors
EXIT_USAGE = 2  # bad input: unknown env or key, bad value, refused folder (argparse's code too)
EXIT_SIGINT = 128 + 2  # stopped by Ctrl-C after checkpointing
EXIT_SIGTERM = 128 + 15  # stopped by SIGTERM after checkpointing


class UsageError(ValueError):
    """The command line asks for something that cannot be done; the message says what to change."""


def _train_parser(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train a learner on an env",
        description="Train on ENV_ID and write config.json, metrics.csv, tb/, checkpoints/ and curve.png into --out.",
    )
    p.add_argument("env_id", nargs="?", help="registered env id (see `mjxrl list`); omit with --resume")
    p.add_argument("--algo", default=None, help=f"learner, one of: {', '.join(registry.algos())} (default: ppo)")
    p.add_argument("--num-envs", type=int, default=None, help="parallel envs per seed")
    p.add_argument("--total-steps", type=int, default=None, help="env steps per seed")
    p.add_argument("--seed", type=int, default=None, help="first seed")
    p.add_argument("--seeds", type=int, default=None, help="number of seeds, run in one vmapped program")
    p.add_argument(
        "--impl",
        default=None,
        choices=("auto", "jax", "native", "warp"),
        help="physics backend: auto (native MuJoCo on a CPU, MJX-JAX on an accelerator) | jax | native | warp",
    )
    p.add_argument("--threads", type=int, default=None, help="native physics threads (default 0: every available core)")
    p.add_argument(
        "--devices",
        type=int,
        default=None,
        help="devices the env batch is sharded over (default 0: every device, of every host under jax.distributed); "
        "--num-envs must be divisible by it",
    )
    p.add_argument("--out", default=None, help="run folder (default: runs/ENV_ID-TIMESTAMP)")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR from its last checkpoint")
    p.add_argument("--overwrite", action="store_true",
                   help="--out already holds a run: move it aside (to OUT.old-TIME) and start again")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any config field: train.<field>, <algo>.<field> (e.g. ppo.learning_rate=1e-3, "
        "exploration.agent.learning_rate=3e-4) or env.<field>",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--video-every", type=int, default=None, metavar="K",
                   help="every K chunks write a clip of the policy to OUT/videos/iter_<iteration>.mp4 (one episode, "
                   "160x120) and to TensorBoard (train.video_every_chunks; default 0: off)")
    p.add_argument(
        "--compile-cache",
        default=None,
        metavar="DIR",
        help="JAX persistent compilation cache: a rerun of the same config skips XLA compilation "
        f"(default: $MJXRL_COMPILE_CACHE, else {DEFAULT_COMPILE_CACHE}; 'none' turns it off; "
        "$JAX_COMPILATION_CACHE_DIR, when set, wins; programs that call native physics are not cached by JAX)",
    )


DEFAULT_COMPILE_CACHE = "~/.cache/mjxrl/jax"


def enable_compile_cache(arg: str | None) -> str | None:
    """Point JAX's persistent compilation cache at ``arg`` (see ``--compile-cache``); the folder used, or None."""
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):  # the user's JAX setting already applies
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    path = arg if arg is not None else os.environ.get("MJXRL_COMPILE_CACHE", DEFAULT_COMPILE_CACHE)
    if path.strip().lower() in ("", "none", "off"):
        return None
    path = os.path.expanduser(path)
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    # programs that compile in under a second are not worth a cache entry
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path


def _cmd_train(args) -> int:
    from mjxrl import loops, run_config

    enable_compile_cache(args.compile_cache)

    flags = {
        "algo": args.algo,
        "num_envs": args.num_envs,
        "total_steps": args.total_steps,
        "seed": args.seed,
        "num_seeds": args.seeds,
        "impl": args.impl,
        "threads": args.threads,
        "devices": args.devices,
        "video_every_chunks": args.video_every,
    }
    flags = {k: v for k, v in flags.items() if v is not None}
    if args.algo is not None:
        registry.get(args.algo)  # an unknown --algo lists the valid ones
    if args.resume:
        out = pathlib.Path(args.resume)
        if args.out is not None and pathlib.Path(args.out) != out:
            raise UsageError(f"--resume {out} continues the run in that folder; drop --out {args.out}")
        saved = run_config.read_saved(out)
        if args.env_id and args.env_id != saved["train"]["env_id"]:
            raise UsageError(f"{out} is a {saved['train']['env_id']} run, not {args.env_id}")
        algo = saved["train"].get("algo", "ppo")
        if args.algo is not None and args.algo != algo:
            raise UsageError(f"{out} is an --algo {algo} run, not {args.algo}")
        sets = loops.parse_set(args.set, algo)
        train = {**saved["train"], **flags, **sets["train"]}
        learner = {**saved.get(algo, {}), **sets["learner"]}
        env = {**saved["env"], **sets["env"]}
    else:
        if not args.env_id:
            raise UsageError("give an ENV_ID (see `mjxrl list`) or --resume DIR")
        sets = loops.parse_set(args.set, args.algo or "ppo")
        train = {"env_id": args.env_id, **flags, **sets["train"]}
        learner, env = sets["learner"], sets["env"]
        out = pathlib.Path(args.out or f"runs/{args.env_id}-{time.strftime('%Y%m%d-%H%M%S')}")
    config = loops.make_config(train, learner, env)
    try:
        result = loops.train(config, out_dir=out, resume=bool(args.resume), verbose=not args.quiet,
                             overwrite=args.overwrite)
    except KeyboardInterrupt as exc:
        import signal

        from mjxrl import checkpoint

        step = checkpoint.latest_step(out / "checkpoints") if (out / "checkpoints").exists() else None
        where = f"the last checkpoint is iteration {step}" if step is not None else "no checkpoint was written yet"
        print(f"mjxrl: interrupted; {where}. Continue with: mjxrl train --resume {out}", file=sys.stderr)
        return EXIT_SIGTERM if getattr(exc, "signum", signal.SIGINT) == signal.SIGTERM else EXIT_SIGINT
    _print_summary(result.metrics)
    print(f"run written to {out}")
    return EXIT_OK


def _print_summary(metrics: list[dict]) -> None:
    """The last chunk's line per seed: env steps, the mean return of the episodes that ended
    in it (if any did) and the evaluation scores."""
    import math

    last = [r for r in metrics if r["iteration"] == metrics[-1]["iteration"]] if metrics else []
    for r in last:
        ret = r.get("episode_return", math.nan)
        scores = [f"episode return {ret:.2f}" if not math.isnan(ret) else "no episode ended in the last chunk"]
        scores += [f"{k} {r[k]:.3f}" for k in r if k.startswith("eval_") and not k.endswith("_std")]
        print(f"seed {int(r['seed'])}: env steps {int(r['env_steps']):,}, " + ", ".join(scores))


def _cmd_eval(args) -> int:
    import dataclasses

    import jax
    import numpy as np

    from mjxrl import loops

    setup, state = loops.load_run(args.run_dir)
    tc = setup.config.train
    if args.episodes != tc.eval_envs:
        setup = loops.build(dataclasses.replace(setup.config, train=dataclasses.replace(tc, eval_envs=args.episodes)))
    scores = jax.device_get(jax.jit(lambda learner, k: loops.evaluate(setup, learner, k))(
                                state.learner, jax.random.PRNGKey(args.seed))
                            if tc.num_seeds == 1 else
                            jax.jit(jax.vmap(lambda learner, k: loops.evaluate(setup, learner, k), in_axes=(0, None)))(
                                state.learner, jax.random.PRNGKey(args.seed)))
    for s in range(tc.num_seeds):
        parts = []
        for name, values in scores.items():
            v = np.asarray(values if tc.num_seeds == 1 else values[s])
            parts.append(f"{name} mean {v.mean():.2f} std {v.std():.2f} over {v.size} episodes")
        print(f"seed {tc.seed + s}: " + "; ".join(parts))
    return 0


def _demos_parser(sub) -> None:
    p = sub.add_parser("demos", help="demonstration datasets", description="Collect scripted-expert demonstrations.")
    dsub = p.add_subparsers(dest="demos_command", required=True)
    c = dsub.add_parser(
        "collect",
        help="run the scripted expert and save its successful episodes",
        description="Run ENV_ID's scripted expert vectorised until --episodes successful episodes are kept "
        "(every episode with --keep-failures); each stores its start state, observations, actions, rewards and "
        "success. Envs whose paper records a noisy expert's mix (PegInsertion) default to it.",
    )
    c.add_argument("env_id", help="env with a scripted expert (FetchReach, FetchPush, FetchPickAndPlace, FetchSlide, "
                   "HandReach, JacoLift, JacoStack, JacoClear, PegInsertion)")
    c.add_argument("--episodes", type=int, default=None,
                   help="episodes to keep (default: the env's paper preset, e.g. PegInsertion 50; else 1000)")
    c.add_argument("--expert-noise", type=float, default=None,
                   help="Gaussian action noise std added to the expert (default: the preset's, e.g. PegInsertion 0.4; "
                   "else 0)")
    c.add_argument("--keep-failures", action=argparse.BooleanOptionalAction, default=None,
                   help="keep unsuccessful episodes too (default: the preset's, e.g. on for PegInsertion; else off)")
    c.add_argument("--filter-trivial", action="store_true",
                   help="drop episodes whose goal starts near the achieved goal (paper's filter; Fetch only)")
    c.add_argument("--out", default=None, help="output .npz (default: demos/ENV_ID.npz)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--batch", type=int, default=1000, help="episodes run in parallel per round")
    c.add_argument("--impl", default="auto", choices=("auto", "jax", "native", "warp"), help="physics backend")
    c.add_argument("--threads", type=int, default=0, help="native physics threads (0: every available core)")
    c.add_argument("--pixels", action="store_true",
                   help="keep pixel observations (envs that render, e.g. Jaco; off: state only)")


def _cmd_demos(args) -> int:
    import mjxrl
    from mjxrl import demos

    import dataclasses

    renders = "pixels" in {f.name for f in dataclasses.fields(mjxrl.env_config(args.env_id))}
    env = mjxrl.make(args.env_id, impl=args.impl, threads=args.threads, **({"pixels": args.pixels} if renders else {}))
    out = pathlib.Path(args.out or f"demos/{args.env_id}.npz")
    pre = demos.preset(env)
    episodes = pre.episodes if args.episodes is None else args.episodes
    noise = pre.expert_noise if args.expert_noise is None else args.expert_noise
    keep_failures = pre.keep_failures if args.keep_failures is None else args.keep_failures
    t = time.perf_counter()
    print(f"collecting {episodes:,} {args.env_id} demos (filter trivial: {args.filter_trivial}, expert noise {noise}, "
          f"keep failures: {keep_failures}, impl {env.physics.impl})")
    data, counts = demos.collect(env, episodes, filter_trivial=args.filter_trivial, seed=args.seed,
                                 batch=args.batch, expert_noise=noise, keep_failures=keep_failures)
    demos.save(data, out)
    print(f"kept {counts['kept']:,}/{counts['total']:,} episodes ({int(data.success.sum()):,} successful; "
          f"expert success {counts['success_rate']:.3f}, trivial dropped {counts['trivial']:,}) "
          f"in {time.perf_counter() - t:.0f} s -> {out}")
    return 0


def _video_parser(sub) -> None:
    p = sub.add_parser(
        "video",
        help="render a run's policy to MP4",
        description="Roll out the deterministic policy of RUN_DIR's newest checkpoint for --episodes episodes and "
        "write them to an MP4 (one frame per control step). Renderers: mujoco (MuJoCo's own OpenGL renderer, "
        "headless through EGL), raycast (mjxrl's JAX ray caster, on the run's device, needs a model camera), auto "
        "(mujoco where an OpenGL context can be made, else raycast).",
    )
    p.add_argument("run_dir", help="folder written by `mjxrl train`")
    p.add_argument("--episodes", type=int, default=1, help="episodes, one after another in the video (default 1)")
    p.add_argument("--camera", default=None, metavar="NAME",
                   help="camera name or index (-1: MuJoCo's free camera); default: the env's pixel camera, else the "
                   "model's first camera, else the free camera")
    p.add_argument("--out", default=None, metavar="FILE.mp4", help="output (default: RUN_DIR/videos/latest.mp4)")
    p.add_argument("--width", type=int, default=320, help="frame width, even (default 320)")
    p.add_argument("--height", type=int, default=240, help="frame height, even (default 240)")
    p.add_argument("--renderer", default="auto", choices=("auto", "mujoco", "raycast"),
                   help="auto (default) | mujoco | raycast")
    p.add_argument("--seed", type=int, default=0, help="draws the episodes' starts")
    p.add_argument("--seed-index", type=int, default=0,
                   help="which seed of a multi-seed run, 0-based (0: the run's first seed)")


def _cmd_video(args) -> int:
    from mjxrl import video

    path, used, n = video.write_run_video(args.run_dir, out=args.out, episodes=args.episodes, camera=args.camera,
                                          width=args.width, height=args.height, renderer=args.renderer,
                                          seed=args.seed, seed_index=args.seed_index)
    print(f"wrote {path}: {n} frames, {args.width}x{args.height}, renderer {used}")
    return EXIT_OK


def _env_summary(env_id: str) -> str:
    # the first line of the env class's docstring: what the task is
    from mjxrl import core

    import re

    factory, config_cls = core._REGISTRY[env_id]  # noqa: SLF001 - the registry's own package
    module = sys.modules.get(getattr(factory, "__module__", ""), None)
    for doc in (getattr(factory, "__doc__", None), getattr(module, "__doc__", None)):
        first = (doc or "").strip().splitlines()
        if first and "(module docstring)" not in first[0]:
            return re.sub(r"^``[^`]+``:\s*", "", first[0])  # "``Name``: what" -> "what"
    return config_cls.__name__


def _cmd_list(args) -> int:
    import mjxrl

    if args.json:
        for env_id in mjxrl.registered_envs():
            print(f"{env_id:20s} {json.dumps(config_lib.to_dict(mjxrl.env_config(env_id)))}")
        return 0
    rows = [(env_id, str(mjxrl.env_config(env_id).episode_length or "by protocol"), _env_summary(env_id))
            for env_id in mjxrl.registered_envs()]
    _print_table(("env", "episode steps", "task"), rows)
    print("\ndetails of one env: mjxrl info ENV_ID; every default as JSON: mjxrl list --json")
    return 0


def _print_table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> None:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip()  # noqa: E731
    print(line(header))
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print(line(r))


def _backends() -> list[str]:
    import importlib.util

    import jax

    out = ["native (MuJoCo's C engine, CPU)"] if jax.default_backend() == "cpu" else []
    out.append("jax (MJX-JAX)")
    if importlib.util.find_spec("warp") is not None:
        out.append("warp (MJX-Warp)")
    return out


def _cmd_info(args) -> int:
    import jax

    import mjxrl

    cfg = mjxrl.env_config(args.env_id)
    env = mjxrl.make(args.env_id)
    obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    print(f"{args.env_id}: {_env_summary(args.env_id)}")
    print("  observations: " + ", ".join(f"{k} {v.dtype}{list(v.shape)}" for k, v in obs.items()))
    print(f"  actions: float32[{env.action_size}] in [-1, 1]")
    print(f"  episode: {env.episode_length} control steps of {env.dt:g} s ({env.episode_length * env.dt:g} s)")
    print(f"  physics: impl auto -> {env.physics.impl} here; backends available: {', '.join(_backends())}")
    print(f"  config ({type(cfg).__name__}; change with --set env.<field>=VALUE):")
    for k, v in config_lib.to_dict(cfg).items():
        print(f"    {k} = {json.dumps(v)}")
    return 0


def init_distributed() -> bool:
    """Join a multi-host JAX job when the environment describes one; returns whether it did.

    ``MJXRL_COORDINATOR`` (``host:port`` of process 0) with ``MJXRL_NUM_PROCESSES`` and
    ``MJXRL_PROCESS_ID``, or JAX's own ``JAX_COORDINATOR_ADDRESS`` (the rest detected by
    JAX, e.g. under SLURM or Open MPI). Must run before anything touches a device, so
    ``main`` calls it first; a second call is a no-op.
    """
    import jax

    if jax.distributed.is_initialized():
        return True
    coordinator = os.environ.get("MJXRL_COORDINATOR")
    if coordinator:
        try:
            num, pid = int(os.environ["MJXRL_NUM_PROCESSES"]), int(os.environ["MJXRL_PROCESS_ID"])
        except (KeyError, ValueError) as exc:
            raise ValueError(
                "MJXRL_COORDINATOR is set: also set MJXRL_NUM_PROCESSES (hosts in the job) and "
                "MJXRL_PROCESS_ID (this host's index, 0 on the coordinator) to integers"
            ) from exc
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num, process_id=pid)
        return True
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize()
        return True
    return False


def _asks_for_mjx_jax(argv: list[str]) -> bool:
    """Whether the command line asks for MJX-JAX physics (``--impl jax``, ``env.impl=jax``, ...)."""
    words = " ".join(argv).replace("=", " ").split()
    return any(a in ("--impl", "env.impl", "train.impl") and b == "jax" for a, b in zip(words, words[1:]))


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mjxrl`` command."""
    argv = sys.argv[1:] if argv is None else argv
    if _asks_for_mjx_jax(argv):
        from mjxrl import physics

        physics.use_cpu_xla_flags()  # before JAX starts its backends (physics.CPU_XLA_FLAG says why)
    parser = argparse.ArgumentParser(
        prog="mjxrl",
        description="Accelerator-native robot learning on MuJoCo MJX.",
        epilog="exit codes: 0 done; 1 the run failed (disk full, damaged checkpoint); 2 bad input (unknown env or "
        "key, bad value, a folder in use or holding another run); 130 / 143 stopped by Ctrl-C / SIGTERM after "
        "checkpointing (continue with --resume)",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _train_parser(sub)
    pe = sub.add_parser("eval", help="evaluate a trained run", description="Evaluate the latest checkpoint of a run.")
    pe.add_argument("run_dir", help="folder written by `mjxrl train`")
    pe.add_argument("--episodes", type=int, default=16, help="episodes (parallel envs) per seed")
    pe.add_argument("--seed", type=int, default=0, help="evaluation seed")
    pl = sub.add_parser("list", help="list registered envs", description="List the registered envs as a table.")
    pl.add_argument("--json", action="store_true", help="one line per env with every default config field as JSON")
    pi = sub.add_parser("info", help="describe one env",
                        description="Observation keys, shapes and dtypes, action size and bounds, episode length, "
                        "control timestep, physics backends and every default config field of ENV_ID.")
    pi.add_argument("env_id", help="registered env id (see `mjxrl list`)")
    _demos_parser(sub)
    _video_parser(sub)
    args = parser.parse_args(argv)
    try:
        if args.command in ("train", "eval"):
            init_distributed()
        return {"train": _cmd_train, "eval": _cmd_eval, "list": _cmd_list, "info": _cmd_info, "demos": _cmd_demos,
                "video": _cmd_video}[args.command](args)
    except (ValueError, FileNotFoundError) as exc:  # what was asked for is wrong or missing
        print(f"mjxrl: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (OSError, RuntimeError) as exc:  # a damaged checkpoint, a full disk, a failing expert
        print(f"mjxrl: error: {exc}", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
