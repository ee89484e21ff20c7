"""Whole-training-state checkpoints with orbax, and clear errors when they are bad."""

from __future__ import annotations

import json
import pathlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    """A checkpoint is missing, truncated, corrupt or does not fit the run's config."""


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


def save(directory: str | pathlib.Path, step: int, state: Any, meta: dict[str, Any]) -> None:
    """Write ``state`` (any pytree of arrays) and JSON ``meta`` as checkpoint ``step``.

    Orbax writes into a temporary folder and renames it when complete, so a process
    killed mid-write leaves the previous checkpoints intact.
    """
    directory = pathlib.Path(directory)
    state = _flat(state)
    meta = dict(meta, num_leaves=len(jax.tree.leaves(state)))
    with _manager(directory) as mgr:
        mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)))
        mgr.wait_until_finished()


def latest_step(directory: str | pathlib.Path) -> int | None:
    """The newest complete checkpoint step in ``directory`` (``None`` if there is none)."""
    directory = pathlib.Path(directory)
    if not directory.exists():
        return None
    with _manager(directory) as mgr:
        return mgr.latest_step()


def restore(directory: str | pathlib.Path, like: Any, step: int | None = None) -> tuple[Any, dict[str, Any]]:
    """Restore checkpoint ``step`` (default: latest) into the structure of ``like``.

    Raises:
      CheckpointError: nothing to restore, or the files are truncated/corrupt/mismatched.
    """
    directory = pathlib.Path(directory)
    step = latest_step(directory) if step is None else step
    if step is None:
        raise CheckpointError(f"no checkpoint found in {directory}; train first or pass the run's folder")
    abstract = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in _flat(like).items()}
    try:
        with _manager(directory) as mgr:
            out = mgr.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
            )
    except Exception as exc:  # orbax raises many types for damaged files
        raise CheckpointError(
            f"checkpoint {step} in {directory} is corrupt, truncated or from a different config "
            f"({type(exc).__name__}: {str(exc)[:200]}); delete {directory / str(step)} to resume from an "
            "earlier checkpoint, or start a new run"
        ) from exc
    flat = dict(out["state"])
    if set(flat) != set(abstract) or any(flat[k].shape != abstract[k].shape for k in abstract):
        raise CheckpointError(f"checkpoint {step} in {directory} does not match this run's state structure")
    return _unflat(flat, like), dict(out["meta"])


def write_json(path: str | pathlib.Path, obj: Any) -> None:
    """Write JSON atomically (temp file + rename)."""
    path = pathlib.Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True))
    tmp.replace(path)
