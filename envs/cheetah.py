"""``CheetahRun``: the DM Control cheetah, run task.

Model: ``cheetah.xml`` from the installed dm_control suite, compiled unchanged except
for the solver iteration limits: Newton 4 iterations / 8 line-search iterations by
default (as MuJoCo Playground; the suite uses 100/50). With a handful of foot contacts
Newton converges in a few iterations, so the parity test against the suite passes at
these limits, while MJX step time grows with them (config fields
``solver_iterations``/``ls_iterations``). On MJX-JAX the line search ends within 4
iterations: ``ls_iterations=4`` gives the same trajectories (``tests/test_native.py``
compares MJX-JAX at 4/4 with native at 4/8) and steps faster on a GPU
(``benchmarks/results/h200/solver_settings-cheetah.json``), because under ``vmap`` MJX runs
every line-search iteration. MuJoCo's C line search
sometimes needs more than 4 (deviations up to 0.03 in 50 steps), so the default stays 8.
MJX collision is limited to the 4 nearest geom
pairs and 6 contact points (``max_geom_pairs``/``max_contact_points``, as Playground):
MJX-JAX otherwise carries all 35 candidate contacts through the solver every step, several
times slower (``benchmarks/notes/train_throughput.md``), with the same trajectories in the parity
test (the active contacts are always among the nearest).

Task (as ``dm_control.suite.cheetah.run``):
  * control timestep 0.01 s = 1 physics step; 1000 steps (10 s), truncation only.
  * observation ``state`` (17): ``qpos[1:]`` (8, root x dropped), ``qvel`` (9).
  * reward ``tolerance(speed, bounds=(10, inf), margin=10, value_at_margin=0,
    sigmoid='linear')`` where speed is the torso subtree's linear x velocity, read
    after the step (dm_control's legacy step keeps derived fields current).
  * reset: limited joints uniform in their ranges, then ``settle_steps`` (200)
    zero-control steps, time reset to 0.

``eulerdamp=False`` compiles Playground's variant of the model (implicit joint damping off).

``CheetahRunPixels``: the same task seen through :class:`mjxrl.wrappers.Pixels` (64x64 RGB
from the ``side`` camera, which tracks the cheetah's centre of mass; 3 stacked frames,
oldest first) outside :class:`mjxrl.wrappers.ActionRepeat` (2): one frame per agent step,
rewards summed over the repeated physics steps. ``protocol`` sets the episode:
``"paper"`` (Luck et al.: 420 agent steps = 840 physics steps) or ``"benchmark"`` (the
common pixel-RL setting: 1000 physics steps = 500 agent steps, returns on dm_control's
0-1000 scale). ``state`` stays in the observation dict for critics and sanity runs.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco

from mjxrl import core, physics, rewards
from mjxrl.envs import dm_suite

RUN_SPEED = 10.0


@dataclasses.dataclass(frozen=True)
class CheetahConfig(core.EnvConfig):
    """CheetahRun settings."""

    episode_length: int = 1000
    settle_steps: int = 200
    solver_iterations: int = 4
    ls_iterations: int = 8
    max_contact_points: int = 6
    max_geom_pairs: int = 4
    # False: no implicit damping in the Euler integrator, as Playground's own cheetah.xml
    # (<flag eulerdamp="disable"/>): the anchor's exact model. True keeps dm_control's.
    eulerdamp: bool = True

    def validate(self) -> None:
        super().validate()
        if self.settle_steps < 0:
            raise ValueError(f"settle_steps must be >= 0, got {self.settle_steps}")


# agent steps per episode of each pixel protocol (action repeat 2)
PIXEL_PROTOCOLS = {"paper": 420, "benchmark": 500}


@dataclasses.dataclass(frozen=True)
class CheetahPixelsConfig(CheetahConfig):
    """CheetahRunPixels settings. ``episode_length`` is in physics steps as CheetahRun's;
    0 takes the protocol's (``action_repeat`` x the protocol's agent steps)."""

    episode_length: int = 0
    protocol: str = "paper"
    image_size: int = 64
    frame_stack: int = 3
    action_repeat: int = 2
    camera: str = "side"
    pixels: bool = True  # False: the same episodes without frames (demos, physics-only timing)

    def validate(self) -> None:
        if self.protocol not in PIXEL_PROTOCOLS:
            raise ValueError(f"unknown protocol {self.protocol!r}; valid: {', '.join(PIXEL_PROTOCOLS)}")
        if self.episode_length < 0:
            raise ValueError(f"episode_length must be >= 0 (0: the protocol's), got {self.episode_length}")
        for name in ("image_size", "frame_stack", "action_repeat"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        # the shared checks, on the episode length the env will run
        super(CheetahPixelsConfig, dataclasses.replace(self, episode_length=self.physics_steps)).validate()

    @property
    def physics_steps(self) -> int:
        """Physics (control) steps of an episode."""
        return self.episode_length or self.action_repeat * PIXEL_PROTOCOLS[self.protocol]


class CheetahRun(core.Env):
    """Run forward as fast as possible (reward saturates at 10 m/s)."""

    def __init__(self, config: CheetahConfig):
        self.config = config
        spec = dm_suite.load_suite_spec("cheetah.xml")
        dm_suite.set_solver(spec, config.solver_iterations, config.ls_iterations)
        dm_suite.limit_contacts(spec, config.max_contact_points, config.max_geom_pairs)
        if not config.eulerdamp:
            spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
        mj_model = spec.compile()
        self.physics = physics.load(mj_model, n_substeps=1, **config.physics_options(), fields=("sensordata",))
        self._joints = dm_suite.JointRanges.of(mj_model)

    def _obs(self, data) -> core.Obs:
        return {"state": jnp.concatenate([data.qpos[1:], data.qvel])}

    def _reward(self, data) -> jax.Array:
        speed = data.sensordata[0]
        return rewards.tolerance(
            speed, bounds=(RUN_SPEED, float("inf")), margin=RUN_SPEED, value_at_margin=0.0, sigmoid="linear"
        )

    def _reset(self, key: jax.Array) -> core.EnvState:
        key, sub = jax.random.split(key)
        data = physics.reset_data(self.physics, self._joints.sample(sub))
        zero = jnp.zeros(self.action_size)

        def settle(d, _):
            return physics.step(self.physics, d, zero), None

        data, _ = jax.lax.scan(settle, data, None, length=self.config.settle_steps)
        data = physics.set_state(self.physics, data, time=jnp.zeros(()))
        return self.from_data(data, key)

    def from_data(self, data, key: jax.Array) -> core.EnvState:
        """An episode start at a given physics state (exact resets, parity tests)."""
        return core.EnvState.initial(data, self._obs(data), key, metrics={"speed": data.sensordata[0]})

    def _step(self, state: core.EnvState, action: jax.Array) -> core.EnvState:
        data = physics.step(self.physics, state.data, action)
        return state.replace(
            data=data,
            obs=self._obs(data),
            reward=self._reward(data),
            metrics={"speed": data.sensordata[0]},
        )


def cheetah_run_pixels(config: CheetahPixelsConfig) -> core.Env:
    """``CheetahRunPixels``: CheetahRun with action repeat under a stacked-frame camera."""
    from mjxrl import wrappers

    base = CheetahRun(dataclasses.replace(config, episode_length=config.physics_steps))
    repeated = wrappers.ActionRepeat(base, config.action_repeat)
    if not config.pixels:
        return repeated
    return wrappers.Pixels(repeated, config.camera, config.image_size, config.image_size,
                           frame_stack=config.frame_stack)


core.register("CheetahRun", CheetahRun, CheetahConfig)
core.register("CheetahRunPixels", cheetah_run_pixels, CheetahPixelsConfig)
