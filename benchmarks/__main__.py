"""The benchmark runner: ``python -m benchmarks SUITE`` runs one suite's steps, each in its own process.

Each step is a benchmark module (or an experiment: the learning runs) with the arguments that
reproduce its result file; results go to ``<results>/<device-tag>/<benchmark>[-<variant>].json``
(default ``benchmarks/results``; experiments: ``experiments/results/<device-tag>/``).

    python -m benchmarks --list                          # the suites and their steps
    python -m benchmarks cpu --only train_throughput     # one step of a suite
    python -m benchmarks gpu-train --set ppo.compute_dtype=bfloat16 --variant bf16
    python -m benchmarks cpu --dry-run                   # print the commands only

On the GPU machine a suite is one device call (build the carry first, see benchmarks/prepare_gpu_carry.sh):
``bash benchmarks/device.sh gpu-train`` with carry ``[".whl", ".whl_extra"]``; results come back packed in
``$OUT/results.tgz``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import shlex
import subprocess
import sys
import time

from benchmarks import common

EXPERIMENT_RESULTS = common.ROOT / "experiments" / "results"
# the GPU benchmark's settings: TF32 learner matmuls, 4 line-search iterations (on MJX the same
# trajectories as Playground's 8, see envs/cheetah.py), a reset pool of 4 starts per env (wrappers.VecEnv)
GPU_OURS = ("--set", "ppo.matmul_precision=high", "--set", "env.ls_iterations=4", "--set", "train.reset_pool=4")
COMMAND_BUFFERS = "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"


@dataclasses.dataclass(frozen=True)
class Step:
    """One process of a suite: ``python -m <module> <args>`` writing ``<benchmark>[-<variant>].json``.

    ``experiment``: the module is an experiment that takes ``--out FOLDER`` (it writes JSON + PNG there;
    ``out_folder`` under the device's folder for an experiment whose results sit in a folder of its own);
    ``takes_set``: the runner's ``--set`` is passed on; ``env``: extra environment (``XLA_FLAGS``, ...).
    """

    module: str
    args: tuple[str, ...] = ()
    variant: str = ""
    timeout: int = 0
    env: tuple[tuple[str, str], ...] = ()
    experiment: bool = False
    takes_set: bool = True
    out_folder: str = ""

    @property
    def name(self) -> str:
        """The step's result name (``benchmark[-variant]``)."""
        base = self.module.rsplit(".", 1)[-1]
        return f"{base}-{self.variant}" if self.variant else base


@dataclasses.dataclass(frozen=True)
class Suite:
    """A named list of steps and the machine they are meant for."""

    description: str
    machine: str
    steps: tuple[Step, ...]
    device_tag: str | None = None  # the results folder when the device's own name would mislead (host-cpu)


def _b(name: str, *args: str, **kw) -> Step:
    return Step(f"benchmarks.{name}", tuple(args), **kw)


def _x(name: str, *args: str, **kw) -> Step:
    return Step(f"experiments.{name}", tuple(args), experiment=True, **kw)


SUITES: dict[str, Suite] = {
    "cpu": Suite("every CPU benchmark (a 2-core CPU: hours in all; pick steps with --only)", "cpu", (
        _b("train_throughput"),
        _b("train_throughput", "--impl", "native", "--raw-envs", "", "--ppo-envs", "256,1024", variant="native"),
        _b("native_throughput", "--jax-steps", "30"),
        _b("native_throughput", "--env-ids", "FetchReach,FetchPush,FetchPickAndPlace,FetchSlide", "--no-jax",
           "--envs", "256,1024", "--steps", "20", variant="fetch"),
        _b("native_throughput", "--env-ids", "HandReach", "--envs", "256,1024", "--no-jax", variant="hand"),
        _b("native_overhead", takes_set=False),
        _b("backend_agreement", variant="fetch", takes_set=False),
        _b("backend_agreement", "--env-ids", "HandReach", variant="hand", takes_set=False),
        _b("solver_settings", "--env-id", "FetchPush", "--settings", "100/50,10/10,5/5", variant="fetch_push",
           takes_set=False),
        _b("solver_settings", "--env-id", "HandReach", variant="hand", takes_set=False),
        _b("expert_success", "--episodes", "1000"),
        _b("expert_success", "--env-ids", "JacoLift,JacoStack,JacoClear", "--episodes", "100", variant="jaco"),
        _b("contact_parity", "--env-id", "JacoLift", "--geom", "block_0", variant="jaco_lift"),
        _b("render_throughput", "--mesh-configs", "40:2,40:0,26:2", takes_set=False),
        _b("jaco_throughput", "--mode", "cpu", takes_set=False),
        _b("pixel_env_throughput", takes_set=False),
        _b("ddpg_throughput", takes_set=False),
        _b("gail_throughput", takes_set=False),
        _b("gym_adapter", takes_set=False),
        _b("scan_conv", takes_set=False),
        _b("exploration_throughput", takes_set=False),
        _x("time_to_return"),
        _x("main_job", takes_set=False),
    )),
    "fidelity": Suite("Fetch against gymnasium-robotics: MuJoCo version vs mjxrl's model edits (oracle venv)", "cpu", (
        _b("fidelity", "--episodes", "200", "--jax-episodes", "8", takes_set=False),
    )),
    "host-cpu": Suite("the native backend on the GPU machine's CPU cores (JAX on the CPU)", "gpu", (
        _b("native_throughput", timeout=300, env=(("JAX_PLATFORMS", "cpu"),), takes_set=False),
        _b("train_throughput", "--impl", "native", "--raw-envs", "", "--ppo-envs", "1024", variant="native",
           timeout=260, env=(("JAX_PLATFORMS", "cpu"),)),
    ), device_tag="host-cpu"),
    "gpu-train": Suite("PPO at 2048 envs and raw stepping against the anchor (one device call)", "gpu", (
        _b("train_throughput", "--ppo-envs", "2048", "--raw-envs", "2048,8192", "--raw-steps", "200",
           "--ppo-chunks", "3", "--anchor-evals", "3", *GPU_OURS, timeout=590),
    )),
    "gpu-scaling": Suite("raw stepping where the card saturates, then time to the first update (one call)", "gpu", (
        _b("train_throughput", "--no-anchor", "--ppo-envs", "", "--raw-envs", "32768,65536,16384", "--raw-steps", "200",
           *GPU_OURS, variant="raw_scaling", timeout=280),
        _b("first_update", "--variants", "cold,warm", *GPU_OURS, timeout=300),
    )),
    "gpu-fetch-hand": Suite("raw and PPO rates on FetchPush and HandReach (no anchor), MJX-JAX raw rows", "gpu", (
        _b("train_throughput", "--env-id", "FetchPush", "--no-anchor", "--ppo-envs", "2048", "--raw-envs", "2048",
           "--raw-steps", "100", "--ppo-chunks", "2", "--set", "ppo.matmul_precision=high", variant="FetchPush"),
        _b("train_throughput", "--env-id", "HandReach", "--no-anchor", "--ppo-envs", "2048", "--raw-envs", "2048",
           "--raw-steps", "100", "--ppo-chunks", "2", "--set", "ppo.matmul_precision=high", variant="HandReach"),
        _b("mjx_throughput", takes_set=False, variant="fetch"),
    )),
    "gpu-xla-flags": Suite("XLA command buffers and the reset pool on the launch-bound step and update", "gpu", (
        _b("train_throughput", "--no-anchor", "--ppo-envs", "", "--raw-envs", "2048", "--raw-steps", "200",
           "--set", "env.ls_iterations=4", variant="xla_raw_default"),
        _b("train_throughput", "--no-anchor", "--ppo-envs", "", "--raw-envs", "2048", "--raw-steps", "200",
           "--set", "env.ls_iterations=4", variant="xla_raw_cmdbuf", env=(("XLA_FLAGS", COMMAND_BUFFERS),)),
        *(_b("train_throughput", "--no-anchor", "--raw-envs", "", "--ppo-envs", "2048", "--ppo-chunks", "2",
             "--set", "ppo.matmul_precision=high", "--set", "env.ls_iterations=4", *pool, variant=f"xla_{name}",
             env=env)
          for name, pool, env in (
              ("ppo_pool_cmdbuf", ("--set", "train.reset_pool=4"), (("XLA_FLAGS", COMMAND_BUFFERS),)),
              ("ppo_pool", ("--set", "train.reset_pool=4"), ()),
              ("ppo_base", (), ()))),
    )),
    "gpu-physics": Suite("where a step and a PPO iteration go: profiles, then the solver-settings sweep", "gpu", (
        _b("gpu_profile", "--trace-dir", "/tmp/mjxrl-traces", "--cases", "raw:while,raw:scan,raw:unrolled,ppo:scan",
           "--set", "ppo.matmul_precision=high"),
        *(_b("gpu_profile", "--trace-dir", "/tmp/mjxrl-traces", "--cases", "update:scan", *GPU_OURS,
             "--set", f"ppo.advantages={adv}", variant=f"update_{adv}") for adv in ("batch", "minibatch")),
        _b("solver_settings", "--env-id", "CheetahRun", "--envs", "2048", "--steps", "200", "--settings",
           "4/8,4/8:scan,4/4:scan,2/8:scan,1/8", variant="cheetah", takes_set=False),
    )),
    "gpu-render": Suite("the JAX ray caster against MuJoCo's renderer (EGL where the driver has it)", "gpu", (
        _b("render_throughput", takes_set=False),
    )),
    "gpu-jaco": Suite("Jaco tasks: MJX-JAX state at 4096 envs vs native, JacoLift pixels", "gpu", (
        _b("jaco_throughput", "--mode", "gpu", timeout=560, takes_set=False),
    )),
    "gpu-pixel-envs": Suite("CheetahRunPixels and PegInsertion with the ray caster, 1024 and 4096 envs", "gpu", (
        _b("pixel_env_throughput", "--impl", "jax", "--envs", "1024,4096", "--step-budget", "40960", "--rounds", "2",
           "--no-reference", "--no-returns", timeout=560, takes_set=False),
    )),
    "gpu-ddpg": Suite("DDPG update rates and trajectory-optimisation latency, then the state-DDPG run", "gpu", (
        _b("ddpg_throughput", "--envs", "25,256,1024", "--horizons", "1,10", "--linesearch-steps", "8",
           "--plan-batches", "0", "--plan-unroll", "0,1", timeout=300, takes_set=False),
        _x("latent_ddpg", "state", "--seeds", "5", "--runs", "/tmp/latent_ddpg_runs", timeout=380, takes_set=False,
           out_folder="latent_ddpg"),
    )),
    "gpu-gail": Suite("PPO, PPO + GAIL on state, visuomotor GAIL on pixels: JacoLift at 1024 envs", "gpu", (
        _b("gail_throughput", "--mode", "gpu", timeout=560, takes_set=False),
    )),
    "gpu-learning": Suite("mjxrl PPO with Playground's config for 20M env steps over 3 seeds", "gpu", (
        _x("time_to_return", "--playground-config", "--num-envs", "2048", "--target", "1e9", "--max-steps", "20000000",
           "--eval-every", "5", "--seeds", "0,1,2", "--no-anchor", *GPU_OURS, variant="20m", timeout=590,
           env=(("JAX_COMPILATION_CACHE_DIR", "/tmp/mjxrl-jax-cache"),
                ("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0"))),
    )),
    "gpu-experiments": Suite("adversarial-exploration fig2 on FetchReach (run folders stay on the machine)", "gpu", (
        _x("adversarial_exploration", "fig2", "--tasks", "FetchReach", "--runs", "/tmp/aae_runs", timeout=590,
           takes_set=False),
    )),
}


def commands(suite: Suite, args: argparse.Namespace) -> list[tuple[Step, list[str], dict[str, str]]]:
    """The command line and the environment of every selected step of ``suite``."""
    only = [s for s in (args.only or "").split(",") if s]
    known = {s.name for s in suite.steps} | {s.module.rsplit(".", 1)[-1] for s in suite.steps}
    unknown = [s for s in only if s not in known]
    if unknown:
        raise SystemExit(f"unknown step(s) {unknown}; this suite's: {', '.join(s.name for s in suite.steps)}")
    tag = args.device_tag or suite.device_tag
    out = []
    for step in suite.steps:
        if only and step.name not in only and step.module.rsplit(".", 1)[-1] not in only:
            continue
        cmd = [sys.executable, "-m", step.module, *step.args]
        variant = "-".join(v for v in (step.variant, args.variant) if v)
        if step.experiment:
            root = pathlib.Path(args.results) if args.results else EXPERIMENT_RESULTS
            tag = tag or _device_tag()
            cmd += ["--out", str(root / tag / step.out_folder)]
            if step.module.endswith(("time_to_return", "main_job")) and variant:
                cmd += ["--variant", variant]
        elif variant:
            cmd += ["--variant", variant]
        if step.takes_set:
            for kv in args.set:
                cmd += ["--set", kv]
        cmd += args.extra
        env = dict(os.environ, **dict(step.env), PYTHONPATH=os.pathsep.join(
            p for p in (str(common.ROOT), os.environ.get("PYTHONPATH", "")) if p))
        if args.results:
            env[common.RESULTS_ENV] = args.results
        if tag:
            env[common.DEVICE_TAG_ENV] = tag
        out.append((step, cmd, env))
    return out


def _device_tag() -> str:
    # in a child process: the runner itself never starts a JAX backend (it would hold the GPU beside the steps)
    code = "from benchmarks.common import device_tag; print(device_tag())"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=common.ROOT, check=True)
    return res.stdout.strip().splitlines()[-1]


def list_suites() -> None:
    """Print the suite table: name, machine, description, steps."""
    for name, suite in SUITES.items():
        print(f"{name:16s} [{suite.machine}] {suite.description}")
        for step in suite.steps:
            print(f"{'':18s}{step.name:34s} python -m {step.module} {shlex.join(step.args)}")


def main(argv: list[str] | None = None) -> int:
    """CLI: run a suite's steps one after the other; a failed or timed-out step does not stop the others."""
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n")[0])
    p.add_argument("suite", nargs="?", help=f"one of {', '.join(SUITES)}")
    p.add_argument("--list", action="store_true", help="print the suites and their steps")
    p.add_argument("--only", default="", help="comma-separated steps (benchmark or benchmark-variant)")
    p.add_argument("--device-tag", default=None,
                   help="results folder name (default: from the device: cpu-2core, h100, ...)")
    p.add_argument("--results", default=None, help="results root (default benchmarks/results; on the device: $OUT)")
    p.add_argument("--variant", default="", help="appended to every step's result name (a run with other settings)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="config override for every step that takes one, as `mjxrl train --set`")
    p.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    argv = sys.argv[1:] if argv is None else list(argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    p.epilog = "Arguments after -- go to every step (e.g. -- --envs 4 --rounds 1)."
    args = p.parse_args(argv[:len(argv) - len(extra) - (1 if "--" in argv else 0)])
    args.extra = extra
    if args.list or not args.suite:
        list_suites()
        return 0
    if args.suite not in SUITES:
        p.error(f"unknown suite {args.suite!r}; valid: {', '.join(SUITES)}")
    failed = []
    for step, cmd, env in commands(SUITES[args.suite], args):
        extra_env = " ".join(f"{k}={shlex.quote(v)}" for k, v in step.env)
        print(f"== {step.name}: {extra_env + ' ' if extra_env else ''}{shlex.join(cmd[1:])}", flush=True)
        if args.dry_run:
            continue
        t = time.perf_counter()
        try:
            rc = subprocess.run(cmd, env=env, cwd=common.ROOT, timeout=step.timeout or None).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
        print(f"== {step.name}: {'ok' if rc == 0 else f'failed ({rc})'} in {time.perf_counter() - t:.0f} s", flush=True)
        if rc != 0:
            failed.append(step.name)
    if failed:
        print(f"failed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
