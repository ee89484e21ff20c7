"""Loading DM Control suite models from the installed dm_control package."""

from __future__ import annotations

import dataclasses
import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import mujoco


def suite_dir() -> pathlib.Path:
    """Folder of the installed ``dm_control.suite`` (found without importing dm_control,
    whose import initialises an OpenGL backend)."""
    spec = importlib.util.find_spec("dm_control")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("dm_control is not installed; `pip install dm-control` (a core dependency of mjxrl)")
    return pathlib.Path(list(spec.submodule_search_locations)[0]) / "suite"


def load_suite_spec(xml_name: str) -> mujoco.MjSpec:
    """The suite's MJCF (includes resolved from the package) as an editable ``MjSpec``."""
    return mujoco.MjSpec.from_file(str(suite_dir() / xml_name))


def set_solver(spec: mujoco.MjSpec, iterations: int, ls_iterations: int) -> None:
    """Solver iteration limits (they dominate MJX step time)."""
    spec.option.iterations = iterations
    spec.option.ls_iterations = ls_iterations


@dataclasses.dataclass(frozen=True)
class JointRanges:
    """Each joint's limits, for start poses drawn inside them (the suite's tasks start so); the
    models it serves have one qpos entry per joint (hinges and slides)."""

    limited: jax.Array  # bool [njnt]
    lower: jax.Array
    upper: jax.Array

    @classmethod
    def of(cls, mj_model: mujoco.MjModel) -> "JointRanges":
        """The ranges of ``mj_model``'s joints."""
        r = mj_model.jnt_range
        return cls(jnp.asarray(mj_model.jnt_limited.astype(bool)), jnp.asarray(r[:, 0]), jnp.asarray(r[:, 1]))

    def sample(self, key: jax.Array) -> jax.Array:
        """A pose uniform within each limited joint's range, 0 for an unlimited joint."""
        return jnp.where(self.limited, jax.random.uniform(key, self.lower.shape, minval=self.lower, maxval=self.upper),
                         0.0)


def limit_contacts(spec: mujoco.MjSpec, max_contact_points: int, max_geom_pairs: int) -> None:
    """MJX collision limits (custom numerics read by ``mjx.put_model``); 0 = no limit.

    MJX-JAX allocates a contact slot for every candidate geom pair, so the solver works
    on all of them every step; keeping the nearest few is what makes a scene cheap.
    """
    if max_contact_points > 0:
        spec.add_numeric(name="max_contact_points", data=[max_contact_points])
    if max_geom_pairs > 0:
        spec.add_numeric(name="max_geom_pairs", data=[max_geom_pairs])
