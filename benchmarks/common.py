"""What every benchmark shares: where its numbers come from (versions, device, source commit),
where its result file goes and what that file holds, config overrides through the CLI's
``--set`` parser, and the small timing helpers.

A result file is ``benchmarks/results/<device>/<benchmark>[-<variant>].json``::

    {"benchmark": ..., "variant": ..., "commit": ..., "command": ..., "device": ..., "device_tag": ...,
     "versions": {...}, "rows": [...]}

``<device>`` is :func:`device_tag` (``cpu-2core``, ``h100``, ``h200``, ``host-cpu``, ...) unless a
run names it (``--device-tag``).
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import json
import os
import pathlib
import platform
import subprocess
import sys
import time
from typing import Any, Callable

import jax
import numpy as np

RESULTS = pathlib.Path(__file__).resolve().parent / "results"
ROOT = RESULTS.parents[1]
# the runner sets these for the benchmarks it starts, so that every step of a suite writes under one folder
RESULTS_ENV = "MJXRL_BENCH_RESULTS"
DEVICE_TAG_ENV = "MJXRL_BENCH_DEVICE_TAG"


def oracle_module(name: str) -> Any:
    """A module of the repository's ``tests/`` folder (the oracles the tests compare against, which
    benchmarks measure beside mjxrl), imported by path: ``tests`` is not a package."""
    import importlib.util

    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "tests" / f"{name}.py")
    if spec is None or spec.loader is None:
        raise ImportError(f"no tests/{name}.py under {ROOT}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def versions() -> dict[str, str]:
    """Versions of everything that shapes the numbers."""
    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax", "playground", "mjxrl"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = "missing"
    return out


def device_name() -> str:
    """The accelerator (or CPU) the numbers come from, in words."""
    d = jax.devices()[0]
    if d.platform == "cpu":
        return f"cpu ({os.cpu_count()} cores, {platform.processor() or platform.machine()})"
    return f"{d.platform} {getattr(d, 'device_kind', '')}".strip()


def device_tag(name: str | None = None) -> str:
    """The results folder of a device: ``h100`` / ``h200`` / ... for a GPU, ``cpu-<N>core`` for a CPU.

    ``name`` is a :func:`device_name` string (default: this process's device).
    """
    name = name or device_name()
    if name.startswith("cpu"):
        cores = name.split("(", 1)[1].split(" ", 1)[0] if "(" in name else str(os.cpu_count())
        return f"cpu-{cores}core"
    for kind in ("H100", "H200", "A100", "B200", "L4"):
        if kind in name:
            return kind.lower()
    return name.split(" ", 1)[-1].replace(" ", "-").lower()


def source_commit() -> str:
    """The checkout's commit, ``+dirty`` when tracked files differ from it; ``unknown`` outside git."""
    try:
        run = lambda *a: subprocess.run(["git", *a], capture_output=True, text=True, check=True, cwd=ROOT)  # noqa: E731
        head = run("rev-parse", "HEAD").stdout.strip()
        dirty = run("status", "--porcelain", "--untracked-files=no").stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return os.environ.get("MJXRL_SOURCE_COMMIT", "unknown")
    return head + ("+dirty" if dirty else "")


def command() -> str:
    """This process's command line as a user would type it (``python -m benchmarks.<name> ...``)."""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    prog = f"python -m {spec.name}" if spec is not None else sys.argv[0]
    return " ".join([prog, *sys.argv[1:]])


def result_path(benchmark: str, variant: str = "", tag: str | None = None, root: str | os.PathLike | None = None
                ) -> pathlib.Path:
    """``<root>/<device tag>/<benchmark>[-<variant>].json``; ``root`` and ``tag`` default to the
    runner's environment (``MJXRL_BENCH_RESULTS``, ``MJXRL_BENCH_DEVICE_TAG``), then to
    ``benchmarks/results`` and :func:`device_tag`."""
    root = pathlib.Path(root or os.environ.get(RESULTS_ENV) or RESULTS)
    tag = tag or os.environ.get(DEVICE_TAG_ENV) or device_tag()
    return root / tag / (f"{benchmark}-{variant}.json" if variant else f"{benchmark}.json")


def add_output_arguments(p: argparse.ArgumentParser) -> None:
    """``--out`` (an explicit file), or ``--variant`` / ``--device-tag`` / ``--results`` that place it
    at :func:`result_path`."""
    p.add_argument("--out", default=None,
                   help="JSON file to write (default: <results>/<device-tag>/<benchmark>[-<variant>].json)")
    p.add_argument("--variant", default="", help="suffix of the result file's name (what differs from the default run)")
    p.add_argument("--device-tag", default=None,
                   help="results folder name (default: from the device, e.g. cpu-2core, h100)")
    p.add_argument("--results", default=None, help="results root (default benchmarks/results)")


def parser(doc: str | None) -> argparse.ArgumentParser:
    """A benchmark's argument parser: ``doc`` (its module docstring) as the help text, and the
    output arguments every benchmark takes (:func:`add_output_arguments`)."""
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_output_arguments(p)
    return p


class Results:
    """A result file as it fills: each added row (with the run's ``base`` fields) is shown by
    ``show`` and the file rewritten (:func:`write_rows`), so a run cut short keeps what it measured.

    ``fields`` go to the file's header (the run's settings).
    """

    def __init__(self, path: str | os.PathLike, show: Callable[[dict[str, Any]], None],
                 base: dict[str, Any] | None = None, **fields: Any):
        self.path, self.show, self.base, self.fields = str(path), show, dict(base or {}), fields
        self.rows: list[dict[str, Any]] = []

    def add(self, row: dict[str, Any]) -> dict[str, Any]:
        """Record ``row`` (after the base fields), show it, rewrite the file; returns the stored row."""
        self.rows.append({**self.base, **row})
        self.show(self.rows[-1])
        write_rows(self.path, self.rows, **self.fields)
        return self.rows[-1]

    def close(self) -> None:
        """Say where the rows went."""
        print(f"wrote {self.path}", flush=True)


def output_path(args: argparse.Namespace, benchmark: str) -> str:
    """The file the parsed ``args`` (see :func:`add_output_arguments`) write to."""
    if args.out:
        return args.out
    return str(result_path(benchmark, args.variant, args.device_tag, args.results))


def write_rows(path: str | os.PathLike, rows: list[dict[str, Any]], **fields: Any) -> None:
    """Write ``rows`` with the run's provenance (commit, command, device, versions) to ``path``, atomically.

    Benchmarks call it after every row, so a run cut short keeps what it measured. ``fields``
    add keys to the header (a benchmark's settings).
    """
    path = pathlib.Path(path)
    benchmark, variant = _names(path)
    dev = device_name()
    payload = {"benchmark": benchmark, "variant": variant, "commit": source_commit(),
               "command": command(), "device": dev, "device_tag": os.environ.get(DEVICE_TAG_ENV) or device_tag(dev),
               "versions": versions(), **fields, "rows": rows}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, default=str) + "\n")
    os.replace(tmp, path)


def _names(path: pathlib.Path) -> tuple[str, str]:
    """(benchmark, variant) of a result file: the running ``benchmarks.<name>`` module and what the file's
    name adds to it (an ``--out`` name that does not start with the module's is the variant whole)."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    module = spec.name if spec is not None else ""
    bench = module.rsplit(".", 1)[-1] if module.startswith("benchmarks.") else path.stem.split("-", 1)[0]
    stem = path.stem
    if stem == bench:
        return bench, ""
    return bench, stem[len(bench) + 1:] if stem.startswith(bench + "-") else stem


def read_rows(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The rows of a result file (:func:`write_rows`'s layout, or a bare list of rows)."""
    data = json.loads(pathlib.Path(path).read_text())
    return data["rows"] if isinstance(data, dict) and "rows" in data else data if isinstance(data, list) else [data]


def add_set_arguments(p: argparse.ArgumentParser, what: str = "ppo",
                      sections: tuple[str, ...] = ("train", "learner", "env")) -> None:
    """``--set section.key=value`` as the CLI takes it (``train.``, ``ppo.``, ``env.``; a bare key is
    looked up in train and the learner's config), plus ``--env-set`` / ``--train-set`` for a bare key
    of the env or train config; ``sections``: the configs this benchmark has (read by :func:`parse_sets`)."""
    names = ", ".join(f"{what if s == 'learner' else s}.*" for s in sections)
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help=f"config override as `mjxrl train --set` takes it ({names}; repeatable)")
    if "env" in sections:
        p.add_argument("--env-set", action="append", default=[], metavar="KEY=VALUE", help="env config override")
    if "train" in sections:
        p.add_argument("--train-set", action="append", default=[], metavar="KEY=VALUE", help="train config override")


def parse_sets(args: argparse.Namespace, algo: str = "ppo", sections: tuple[str, ...] = ("train", "learner", "env")
               ) -> dict[str, dict[str, str]]:
    """``{"train": ..., "learner": ..., "env": ...}`` string overrides from ``args``' ``--set``,
    ``--env-set`` and ``--train-set`` (strings: :func:`mjxrl.config.replace` coerces them).

    ``sections``: the ones this benchmark has (one that builds no env takes only the learner's);
    an override of another is an error that says which it takes.
    """
    from mjxrl import run_config

    sets = list(getattr(args, "set", []) or [])
    sets += [f"env.{kv}" for kv in getattr(args, "env_set", []) or []]
    sets += [f"train.{kv}" for kv in getattr(args, "train_set", []) or []]
    parsed = run_config.parse_set(sets, algo)
    extra = [f"{name}.{key}" for name, over in parsed.items() if name not in sections for key in over]
    if extra:
        takes = ", ".join(algo if name == "learner" else name for name in sections)
        raise SystemExit(f"--set {', '.join(extra)}: this benchmark takes overrides of {takes} only")
    return parsed


def add_env_set_argument(p: argparse.ArgumentParser) -> None:
    """``--set [env.]key=value`` for a benchmark that builds envs only (read by :func:`parse_env_sets`)."""
    p.add_argument("--set", action="append", default=[], metavar="[env.]KEY=VALUE",
                   help="env config override for every env, as `mjxrl train --set env.KEY=VALUE` (repeatable)")


def parse_env_sets(pairs: list[str]) -> dict[str, str]:
    """Env config overrides from ``--set`` of a benchmark that builds envs only: ``env.key=value``
    as the CLI takes it, a bare ``key=value`` read as an env key."""
    from mjxrl import run_config

    return run_config.parse_set([kv if kv.split("=", 1)[0].startswith("env.") else f"env.{kv}" for kv in pairs])["env"]


def block(tree: Any) -> Any:
    """``tree`` with every array ready (the end of a timed region)."""
    return jax.tree.map(lambda x: x.block_until_ready() if hasattr(x, "block_until_ready") else x, tree)


def median_time(fn: Callable[..., Any], *args: Any, repeats: int) -> float:
    """Median wall time of ``fn(*args)`` over ``repeats`` calls, after one call that compiles and warms."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def start_states(env: Any, num_envs: int, seed: int = 0) -> Any:
    """The reset states every raw-step measurement starts from (keys as the anchor's)."""
    _, k_reset = jax.random.split(jax.random.PRNGKey(seed))
    return block(jax.jit(jax.vmap(env.reset))(jax.random.split(k_reset, num_envs)))
