"""Whole-training-state checkpoints with orbax: content checksums, clear errors when they
are bad, and no orbax thread noise on the user's terminal."""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import pathlib
import shutil
import sys
import tempfile
import time
from typing import Any, Iterator

import jax
import numpy as np
import orbax.checkpoint as ocp

from mjxrl import files

# free space a save needs beyond the state's bytes (orbax's metadata files)
SAVE_MARGIN_BYTES = 1 << 20


class CheckpointError(RuntimeError):
    """A checkpoint is missing, truncated, corrupt or does not fit the run's config."""


class ConfigMismatchError(CheckpointError, ValueError):
    """The requested config cannot resume the saved checkpoint (bad input, not damage)."""


def _manager(directory: pathlib.Path, max_to_keep: int = 3) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(directory.absolute(), options=options)


def _to_host(state: Any) -> Any:
    # Checkpoints hold whole host arrays, so a state sharded over any devices restores on
    # any others; under multi-host jax.distributed a shard may live on another process.
    if any(isinstance(x, jax.Array) and not x.is_fully_addressable for x in jax.tree.leaves(state)):
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(state, tiled=True)
    return jax.device_get(state)


def _flat(state: Any) -> dict[str, np.ndarray]:
    # orbax cannot store zero-size arrays (MJX data has many): keep the others by index
    leaves = jax.tree.leaves(_to_host(state))
    return {f"leaf_{i:05d}": np.asarray(x) for i, x in enumerate(leaves) if np.size(x) > 0}


def _unflat(flat: dict[str, Any], like: Any) -> Any:
    leaves, treedef = jax.tree.flatten(_to_host(like))
    out = [flat.get(f"leaf_{i:05d}", x) if np.size(x) > 0 else x for i, x in enumerate(leaves)]
    return jax.tree.unflatten(treedef, out)


def checksum(flat: dict[str, np.ndarray]) -> str:
    """SHA-256 over every leaf's name, dtype, shape and bytes (the checkpoint's content)."""
    h = hashlib.sha256()
    for name in sorted(flat):
        x = np.ascontiguousarray(flat[name])
        h.update(f"{name}|{x.dtype.str}|{x.shape}|".encode())
        h.update(x.tobytes())
    return h.hexdigest()


@contextlib.contextmanager
def _quiet_orbax() -> Iterator[None]:
    """Keep orbax's and tensorstore's background-thread logs and tracebacks off stderr.

    A failed save or restore makes orbax's worker threads log the error and tensorstore's
    callbacks print "Event loop is closed" tracebacks, some after the call returns; the
    caller reports the one error that matters. Captured text is shown again on success
    (it is then a real warning), dropped on failure.
    """
    absl = logging.getLogger("absl")
    level = absl.level
    sys.stderr.flush()
    saved_fd = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        absl.setLevel(logging.CRITICAL)
        failed = True
        try:
            yield
            failed = False
        finally:
            if failed:
                time.sleep(0.3)  # let the pending callbacks print into the capture
            sys.stderr.flush()
            os.dup2(saved_fd, 2)
            os.close(saved_fd)
            absl.setLevel(level)
            if not failed:
                captured.seek(0)
                text = captured.read().decode(errors="replace")
                if text.strip():
                    print(text, end="", file=sys.stderr, flush=True)


def _then(directory: pathlib.Path) -> str:
    """What to do after a failed save: resume if an earlier checkpoint exists."""
    if all_steps(directory):
        return f"the previous checkpoints are intact: continue with `mjxrl train --resume {directory.parent}`"
    return "no checkpoint of this run exists yet: start it again"


def _check_space(directory: pathlib.Path, step: int, flat: dict[str, np.ndarray]) -> None:
    need = sum(x.nbytes for x in flat.values()) + SAVE_MARGIN_BYTES
    free = shutil.disk_usage(directory).free
    if free < need:
        raise CheckpointError(
            f"not enough disk space for checkpoint {step} in {directory}: it needs about {need / 2**20:.1f} MiB, "
            f"{free / 2**20:.1f} MiB are free; free disk space, then {_then(directory)}"
        )


def _remove_partial(directory: pathlib.Path, step: int) -> None:
    for tmp in directory.glob(f"{step}.orbax-checkpoint-tmp*"):
        shutil.rmtree(tmp, ignore_errors=True)


def save(directory: str | pathlib.Path, step: int, state: Any, meta: dict[str, Any]) -> None:
    """Write ``state`` (any pytree of arrays) and JSON ``meta`` as checkpoint ``step``, with
    the content's :func:`checksum` in its meta.

    Orbax writes into a temporary folder and renames it when complete, so a process
    killed mid-write leaves the previous checkpoints intact.

    Raises:
      CheckpointError: not enough free space (checked first), or the write failed; the
        partial folder is removed and the previous checkpoints are intact.
    """
    directory = pathlib.Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    flat = _flat(state)
    # the stored dtypes: a `like` state given at restore may hold a leaf as a Python scalar (e.g. a
    # state fresh from init, before jit made it an array), which must not recast what was saved
    meta = dict(meta, num_leaves=len(flat), sha256=checksum(flat), dtypes={k: v.dtype.str for k, v in flat.items()})
    _check_space(directory, step, flat)
    try:
        with _quiet_orbax(), _manager(directory) as mgr:
            mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(flat), meta=ocp.args.JsonSave(meta)))
            mgr.wait_until_finished()
    except Exception as exc:  # orbax raises many types (ValueError for a full disk)
        _remove_partial(directory, step)
        raise CheckpointError(f"could not write checkpoint {step} in {directory}: {_short(exc)}; fix the cause, "
                              f"then {_then(directory)}") from None


def _short(exc: BaseException) -> str:
    text = str(exc)
    if "No space left on device" in text:
        return "No space left on device"
    return f"{type(exc).__name__}: {text[:200]}"


def latest_step(directory: str | pathlib.Path) -> int | None:
    """The newest complete checkpoint step in ``directory`` (``None`` if there is none)."""
    directory = pathlib.Path(directory)
    if not directory.exists():
        return None
    with _manager(directory) as mgr:
        return mgr.latest_step()


def all_steps(directory: str | pathlib.Path) -> list[int]:
    """Every complete checkpoint step in ``directory``, oldest first."""
    directory = pathlib.Path(directory)
    if not directory.exists():
        return []
    with _manager(directory) as mgr:
        return sorted(mgr.all_steps())


def _restore_step(directory: pathlib.Path, step: int, like: Any) -> tuple[Any, dict[str, Any]]:
    abstract = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in _flat(like).items()}
    stored = _stored_dtypes(directory, step)
    abstract = {k: jax.ShapeDtypeStruct(a.shape, np.dtype(stored.get(k, a.dtype))) for k, a in abstract.items()}
    try:
        with _quiet_orbax(), _manager(directory) as mgr:
            out = mgr.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
            )
    except Exception as exc:  # orbax raises many types for damaged files
        raise CheckpointError(
            f"checkpoint {step} in {directory} is corrupt, truncated or from a different config "
            f"({_short(exc)}); delete {directory / str(step)} to resume from an earlier checkpoint, "
            "or start a new run"
        ) from None
    flat = {k: np.asarray(v) for k, v in dict(out["state"]).items()}
    meta = dict(out["meta"])
    if set(flat) != set(abstract) or any(flat[k].shape != abstract[k].shape for k in abstract):
        raise CheckpointError(f"checkpoint {step} in {directory} does not match this run's state structure")
    if "sha256" in meta and checksum(flat) != meta["sha256"]:
        raise CheckpointError(
            f"checkpoint {step} in {directory} is corrupt (its content does not match its checksum); "
            f"delete {directory / str(step)} to resume from an earlier checkpoint, or start a new run"
        )
    return _unflat(flat, like), meta


def _stored_dtypes(directory: pathlib.Path, step: int) -> dict[str, str]:
    """The leaf dtypes checkpoint ``step`` recorded (none for older checkpoints or unreadable meta)."""
    try:
        with _quiet_orbax(), _manager(directory) as mgr:
            meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        return dict(meta.get("dtypes", {}))
    except Exception:  # a damaged meta is reported by the full restore that follows
        return {}


def restore(
    directory: str | pathlib.Path, like: Any, step: int | None = None, fallback: bool = False
) -> tuple[Any, dict[str, Any]]:
    """Restore checkpoint ``step`` (default: latest) into the structure of ``like``, verifying
    its checksum.

    With ``fallback`` (and no ``step``), a damaged newest checkpoint is skipped for the newest
    intact one; the returned meta then lists the skipped steps and why under ``"skipped"``.

    Raises:
      CheckpointError: nothing to restore, or the files are truncated/corrupt/mismatched
        (with ``fallback``: every checkpoint is; the error is the newest one's).
    """
    directory = pathlib.Path(directory)
    steps = [step] if step is not None else all_steps(directory)[::-1]
    if not steps:
        raise CheckpointError(f"no checkpoint found in {directory}; train first or pass the run's folder")
    if not fallback:
        steps = steps[:1]
    skipped: list[tuple[int, str]] = []
    for s in steps:
        try:
            state, meta = _restore_step(directory, s, like)
        except CheckpointError as exc:
            skipped.append((s, str(exc)))
            continue
        if skipped:
            meta["skipped"] = skipped
        return state, meta
    if len(skipped) == 1:
        raise CheckpointError(skipped[0][1])
    raise CheckpointError(f"every checkpoint in {directory} is damaged (steps {', '.join(str(s) for s, _ in skipped)}; "
                          f"the newest: {skipped[0][1].split('; delete')[0]}); start a new run")


def move_aside(directory: str | pathlib.Path, step: int) -> pathlib.Path:
    """Move damaged checkpoint ``step`` out of ``directory`` (into ``<directory>.damaged/``), so
    that the step can be written again; returns where it went."""
    directory = pathlib.Path(directory)
    target = directory.with_name(directory.name + ".damaged") / f"{step}-{time.strftime('%Y%m%d-%H%M%S')}"
    target.parent.mkdir(parents=True, exist_ok=True)
    (directory / str(step)).rename(target)
    return target


def write_json(path: str | pathlib.Path, obj: Any) -> None:
    """Write JSON atomically (:func:`mjxrl.files.write_json`)."""
    files.write_json(path, obj)
