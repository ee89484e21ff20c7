"""Devices: a one-axis mesh the env batch is sharded over, and where each state leaf lives.

Every per-env leaf (the experience source's env states and policy carry: the
``num_envs`` axis, axis 1 under a seed axis) is split over :data:`ENV_AXIS`; the
learner state, keys and counters are replicated, and XLA inserts the collectives
(gradient and statistics all-reduces, the minibatch shuffle's exchange). The program's
semantics are those of one device, so results agree with a one-device run up to float
reduction order, and a checkpoint (host arrays) restores on any device count.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import numpy as np

SEED_AXIS = "seed"
ENV_AXIS = "envs"  # mesh axis the env batch is sharded over


def make_mesh(devices: int, num_envs: int) -> jax.sharding.Mesh:
    """A one-axis (:data:`ENV_AXIS`) mesh of the first ``devices`` devices (0: all of them).

    Raises:
      ValueError: more devices asked for than exist, or ``num_envs`` does not split
        evenly over them (each message names the fix).
    """
    available = jax.devices()  # every host's devices once jax.distributed is initialised
    n = devices or len(available)
    if n > len(available):
        raise ValueError(
            f"train.devices = {devices} but only {len(available)} {available[0].platform} device(s) exist; "
            f"use --devices {len(available)} (or 0 for all of them)"
        )
    if num_envs % n:
        raise ValueError(
            f"train.num_envs = {num_envs} must be divisible by the {n} devices it is sharded over; "
            f"use --num-envs {max(n, num_envs // n * n)} or a --devices that divides {num_envs}"
        )
    return jax.sharding.Mesh(np.asarray(available[:n]), (ENV_AXIS,))


def constraint(mesh: jax.sharding.Mesh, axis: int, size: int) -> Callable[[Any], Any] | None:
    """A sharding constraint splitting ``axis`` (of ``size``) of every leaf over the mesh.

    ``None`` on one device, or when ``size`` does not divide evenly (then XLA picks the
    layout: same values, less parallel work).
    """
    n = mesh.size
    if n == 1 or size % n:
        return None
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(*(None,) * axis, ENV_AXIS))
    return lambda tree: jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, sharding), tree)


def replicated(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
    """The sharding of a leaf every device holds whole."""
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def per_env(mesh: jax.sharding.Mesh, tree: Any, env_axis: int, num_envs: int) -> Any:
    """Shardings splitting axis ``env_axis`` of every leaf of ``tree`` (each must have ``num_envs`` there).

    Raises:
      ValueError: a leaf without the env axis (a source must declare only per-env state).
    """
    split = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(*(None,) * env_axis, ENV_AXIS))

    def one(path, x):
        if x.ndim <= env_axis or x.shape[env_axis] != num_envs:
            raise ValueError(f"per-env state leaf {jax.tree_util.keystr(path)} has shape {x.shape}, "
                             f"not {num_envs} envs on axis {env_axis}")
        return split

    return jax.tree_util.tree_map_with_path(one, tree)
