"""Policy videos: a run's deterministic policy rolled out and rendered to MP4 (``mjxrl video``, ``--video-every``).

:func:`policy_frames` runs ``episodes`` episodes of the learner's deterministic policy on
the run's env (one env per episode, one vmapped batch; each cut at its first end),
records the physical state after every step (``qpos``, ``qvel``, mocap poses: frame ``i``
shows the state the ``i``-th action led to, the last one the episode's outcome) and
renders it with one of two renderers:

  * ``mujoco``: MuJoCo's own OpenGL renderer (``mujoco.Renderer``: shadows, reflections,
    skybox, sites) on the host, in a worker process (:mod:`mjxrl.gl_render`); needs an
    OpenGL context (Mesa's EGL works headless, on a CPU too). Also MuJoCo's free camera.
  * ``raycast``: mjxrl's pure-JAX ray caster (:mod:`mjxrl.render`), jitted on the run's
    device; needs a camera of the model, and draws geoms only.
  * ``auto``: ``mujoco`` when an OpenGL context can be made, else ``raycast``.

:func:`write_mp4` encodes H.264 with imageio's ffmpeg (``imageio-ffmpeg``), atomically;
:func:`write_run_video` does both for a run folder; :func:`log_training_video` is the
engine's ``train.video_every_chunks`` hook.
"""

from __future__ import annotations

import functools
import pathlib
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjxrl import files, gl_render, render, rollout

RENDERERS = ("auto", "mujoco", "raycast")
FREE_CAMERA = gl_render.FREE_CAMERA
MAX_FPS = 60.0  # faster control rates play slowed down: players and browsers handle up to 60 frames/s well
# rays per ray-caster batch: bounds the [rays, geoms] intermediates (a 320x240 frame is 76,800 rays)
_RAYS_PER_BATCH = 1 << 18


@struct.dataclass
class PhysicalStates:
    """What a frame is rendered from, per recorded step (leading axes: steps, or steps and episodes)."""

    qpos: jax.Array
    qvel: jax.Array
    mocap_pos: jax.Array | None = None
    mocap_quat: jax.Array | None = None


def video_fps(env: Any) -> float:
    """Frames per second that play ``env`` in real time (one frame per control step), capped at :data:`MAX_FPS`."""
    return round(min(MAX_FPS, max(1.0, 1.0 / env.dt)), 3)


def camera_names(mj_model: Any) -> list[str]:
    """The model's camera names, by index."""
    return [mj_model.camera(i).name for i in range(mj_model.ncam)]


def default_camera(env: Any) -> int:
    """The camera an env's video uses: its pixel observations' camera (``env.scene``, through
    wrappers), else the model's camera 0, else :data:`FREE_CAMERA` (MuJoCo's free camera)."""
    scene = getattr(env, "scene", None)
    if isinstance(scene, render.Scene):
        return int(scene.camera_id)
    return 0 if env.physics.mj_model.ncam else FREE_CAMERA


def resolve_camera(mj_model: Any, camera: str | int | None, env: Any = None) -> int:
    """A camera name or index as an index (``None``: :func:`default_camera` of ``env``; ``-1``:
    the free camera); an unknown one is a ``ValueError`` listing the model's cameras."""
    if camera is None:
        if env is None:
            return 0 if mj_model.ncam else FREE_CAMERA
        return default_camera(env)
    names = camera_names(mj_model)
    if isinstance(camera, str) and camera not in names and camera.lstrip("-").isdigit():
        camera = int(camera)  # from the command line
    if isinstance(camera, (int, np.integer)) and FREE_CAMERA <= camera < mj_model.ncam:
        return int(camera)
    if isinstance(camera, str) and camera in names:
        return names.index(camera)
    raise ValueError(f"unknown camera {camera!r}; this model's cameras: {', '.join(names) or 'none'} "
                     f"(a name, an index 0..{mj_model.ncam - 1}, or -1 for MuJoCo's free camera)")


def _check_size(width: int, height: int) -> None:
    # H.264 in yuv420p (what players expect) stores colour at half resolution: even sizes only
    if width < 2 or height < 2 or width % 2 or height % 2:
        raise ValueError(f"video size must be even and at least 2x2 (MP4/H.264), got {width}x{height}")


def check_renderer(renderer: str) -> None:
    """``ValueError`` unless ``renderer`` is one of :data:`RENDERERS`."""
    if renderer not in RENDERERS:
        raise ValueError(f"unknown renderer {renderer!r}; valid: {', '.join(RENDERERS)}")


# --- rollout ---------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _rollout_fn(setup: Any, episodes: int):
    """The jitted rollout of ``episodes`` episodes for a setup (Setup hashes by identity: compiled once per run)."""
    env, learner = setup.env, setup.program.learner
    mocap = env.physics.mj_model.nmocap > 0

    def physical(data):
        return PhysicalStates(data.qpos, data.qvel, *((data.mocap_pos, data.mocap_quat) if mocap else ()))

    def run(learner_state, key):
        k_reset, k_act = jax.random.split(key)
        start = jax.vmap(env.reset)(jax.random.split(k_reset, episodes))
        policy = rollout._learner_policy(learner, learner_state, deterministic=True)
        carry = (learner.initial_carry((episodes,)), k_act)
        # env.step without auto-reset (unlike VecEnv): the state after an episode's last step
        # is its real end, not the next episode's start
        record = lambda s, a, e, nxt: (physical(nxt.data), nxt.done)  # noqa: E731
        _, (states, done) = rollout.scan_steps(jax.vmap(env.step), policy, record, start, carry,
                                               length=env.episode_length)
        return states, done  # [T, E, ...], [T, E]

    return jax.jit(run)


def rollout_states(setup: Any, learner_state: Any, key: jax.Array, episodes: int = 1,
                   seed_index: int = 0) -> PhysicalStates:
    """Host arrays [N, ...] of the physical state after each step of ``episodes`` deterministic
    episodes, in episode order, each cut at its first end (a step that goes non-finite ends
    it before that step)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    num_seeds = setup.config.train.num_seeds
    if num_seeds > 1:
        if not 0 <= seed_index < num_seeds:
            raise ValueError(f"seed index {seed_index} is out of range: this run has {num_seeds} seeds "
                             f"(0..{num_seeds - 1})")
        learner_state = jax.tree.map(lambda x: x[seed_index], learner_state)
    elif seed_index != 0:
        raise ValueError(f"seed index {seed_index} is out of range: this run has one seed (0)")
    states, done = jax.device_get(_rollout_fn(setup, episodes)(learner_state, key))
    states = jax.tree.map(np.asarray, states)
    done = np.asarray(done, bool)
    bad = ~np.isfinite(states.qpos).all(-1) | ~np.isfinite(states.qvel).all(-1)
    pieces = []
    for e in range(episodes):
        ends = np.flatnonzero(done[:, e] | bad[:, e])
        n = done.shape[0] if not len(ends) else ends[0] + (0 if bad[ends[0], e] else 1)
        pieces.append(jax.tree.map(lambda x: x[:n, e], states))
    out = jax.tree.map(lambda *xs: np.concatenate(xs), *pieces)
    if not len(out.qpos):
        raise ValueError(f"every episode's first step went non-finite: no frames to render ({episodes} episodes)")
    return out


# --- renderers -------------------------------------------------------------------------------

_RAYCASTERS: dict[tuple, tuple] = {}


def _raycast(mj_model: Any, states: PhysicalStates, camera: int, width: int, height: int) -> np.ndarray:
    if camera == FREE_CAMERA:
        names = camera_names(mj_model)
        have = f"pick one of {', '.join(names)}" if names else "this model has none"
        raise ValueError(f"the raycast renderer needs one of the model's cameras ({have}); MuJoCo's free camera "
                         "needs --renderer mujoco")
    key = (id(mj_model), camera, height, width)
    if key not in _RAYCASTERS:
        scene = render.make_scene(mj_model, camera, height, width)
        chunk = max(1, _RAYS_PER_BATCH // (height * width))
        fn = jax.jit(lambda s: jax.lax.map(lambda d: render.render_data(scene, d).rgb, s, batch_size=chunk))
        _RAYCASTERS[key] = (mj_model, chunk, fn)  # the model is kept so that its id is not reused
    _, chunk, fn = _RAYCASTERS[key]
    n = len(states.qpos)
    # padded to whole batches (repeating the last state): few distinct shapes, so few compiles
    pad = -n % chunk
    padded = jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], pad, 0)]).astype(np.float32), states)
    return np.asarray(fn(jax.tree.map(jnp.asarray, padded)))[:n]


def render_states(mj_model: Any, states: PhysicalStates, camera: int, width: int = 320, height: int = 240,
                  renderer: str = "auto") -> tuple[np.ndarray, str]:
    """Frames uint8[N, H, W, 3] of recorded states and the renderer that drew them
    (``mujoco`` or ``raycast``; ``auto`` picks ``mujoco`` where an OpenGL context can be made).

    Raises:
      mjxrl.gl_render.GLUnavailable: ``renderer="mujoco"`` and no OpenGL context here.
      ValueError: ``raycast`` without a camera of the model, or an unknown renderer.
    """
    check_renderer(renderer)
    if renderer == "auto":
        renderer = "mujoco" if gl_render.unavailable_reason() is None else "raycast"
    if renderer == "raycast":
        return _raycast(mj_model, states, camera, width, height), "raycast"
    try:
        frames = gl_render.render_states(mj_model, states.qpos, states.qvel, camera, height, width,
                                         states.mocap_pos, states.mocap_quat)
    except gl_render.GLUnavailable as exc:
        raise gl_render.GLUnavailable(f"{exc}; the raycast renderer needs no OpenGL") from None
    return frames, "mujoco"


def policy_frames(setup: Any, learner_state: Any, key: jax.Array, episodes: int = 1, camera: str | int | None = None,
                  width: int = 320, height: int = 240, renderer: str = "auto",
                  seed_index: int = 0) -> tuple[np.ndarray, str]:
    """Frames uint8[T, H, W, 3] of the learner's deterministic policy on ``setup.env``, and the renderer used.

    Args:
      setup: the run's :class:`mjxrl.loops.Setup`.
      learner_state: the learner's state (a leading seed axis when ``num_seeds > 1``).
      key: draws the episodes' starts.
      episodes: episodes, run side by side and concatenated in order (each cut at its end).
      camera: name or index (``-1``: MuJoCo's free camera); default :func:`default_camera`.
      width, height: frame size.
      renderer: ``auto``, ``mujoco`` or ``raycast`` (module docstring).
      seed_index: which seed of a multi-seed run (0-based).
    """
    check_renderer(renderer)
    mj_model = setup.env.physics.mj_model
    cam = resolve_camera(mj_model, camera, setup.env)  # errors before the rollout
    if width < 1 or height < 1:
        raise ValueError(f"frame size must be positive, got {width}x{height}")
    states = rollout_states(setup, learner_state, key, episodes, seed_index)
    return render_states(mj_model, states, cam, width, height, renderer)


# --- files -----------------------------------------------------------------------------------


def write_mp4(path: str | pathlib.Path, frames: np.ndarray, fps: float) -> pathlib.Path:
    """Encode uint8 frames [T, H, W, 3] (even H and W) as H.264 MP4 at ``fps`` into ``path``,
    atomically (:mod:`mjxrl.files`: a crash or a full disk leaves no partial file)."""
    import imageio.v3 as iio

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
        raise ValueError(f"frames must be uint8 [T >= 1, H, W, 3], got {frames.dtype} {frames.shape}")
    _check_size(frames.shape[2], frames.shape[1])
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    # macro_block_size=1: keep the size as given (imageio would otherwise resize to multiples of 16)
    with gl_render.child_processes():  # imageio runs ffmpeg as a child process
        data = iio.imwrite("<bytes>", frames, extension=".mp4", plugin="FFMPEG", fps=fps, codec="libx264",
                           pixelformat="yuv420p", macro_block_size=1, ffmpeg_log_level="error")
    path = pathlib.Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise files.write_error(exc, path) from None
    return files.write_atomic(path, lambda f: f.write(data), binary=True)


def write_run_video(run_dir: str | pathlib.Path, out: str | pathlib.Path | None = None, episodes: int = 1,
                    camera: str | int | None = None, width: int = 320, height: int = 240, renderer: str = "auto",
                    seed: int = 0, seed_index: int = 0) -> tuple[pathlib.Path, str, int]:
    """Render the policy of a run folder's newest checkpoint to MP4: ``(path, renderer used, frames)``.

    ``out`` defaults to ``RUN_DIR/videos/latest.mp4``; ``seed`` draws the episodes' starts;
    ``seed_index`` picks the seed of a multi-seed run. Other arguments: :func:`policy_frames`.
    """
    from mjxrl import loops

    check_renderer(renderer)  # argument errors before the (slow) restore
    _check_size(width, height)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    setup, state = loops.load_run(run_dir)
    frames, used = policy_frames(setup, state.learner, jax.random.PRNGKey(seed), episodes, camera, width, height,
                                 renderer, seed_index)
    path = pathlib.Path(out) if out is not None else pathlib.Path(run_dir) / "videos" / "latest.mp4"
    write_mp4(path, frames, video_fps(setup.env))
    return path, used, len(frames)


# --- the training hook -----------------------------------------------------------------------

TRAINING_VIDEO_SIZE = (160, 120)  # width, height: small, so a clip costs little next to a chunk


def log_training_video(setup: Any, state: Any, out: pathlib.Path, iteration: int, env_steps: int,
                       logger: Any) -> bool:
    """The engine's ``train.video_every_chunks`` hook: one episode of the first seed's policy to
    ``out/videos/iter_<iteration>.mp4`` and to TensorBoard (``seed<seed>/video``, an animated GIF).

    Uses the ray caster (on the training device, no OpenGL) unless the model has no camera
    (then ``auto``: MuJoCo's free camera where OpenGL works). Returns ``False`` after printing
    one warning if the video failed; training goes on either way.
    """
    width, height = TRAINING_VIDEO_SIZE
    try:
        cam = default_camera(setup.env)
        renderer = "raycast" if cam != FREE_CAMERA else "auto"
        # one fixed key: every clip of a run starts from the same states, so clips compare across iterations
        frames, _ = policy_frames(setup, state.learner, jax.random.PRNGKey(0), 1, cam, width, height, renderer)
        fps = video_fps(setup.env)
        write_mp4(out / "videos" / f"iter_{iteration}.mp4", frames, fps)
        if logger is not None:
            logger.log_video(f"seed{setup.config.train.seed}/video", frames, env_steps, fps)
    except Exception as exc:  # noqa: BLE001 - a video is never worth a training run
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"mjxrl: warning: no video at iteration {iteration} ({reason}); training goes on without videos",
              file=sys.stderr, flush=True)
        return False
    return True

