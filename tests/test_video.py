"""Policy videos: ``mjxrl video``, ``mjxrl train --video-every`` (MP4 + TensorBoard GIF), both renderers.

One tiny PointMassEasy run (20-step episodes, 3 chunks, a clip every chunk) serves every
test; its second clip is made to fail, which checks that a failing video warns once and
training goes on without further clips.
"""

from __future__ import annotations

import contextlib
import io
import pathlib
import struct

import imageio.v3 as iio
import jax
import numpy as np
import pytest

from mjxrl import checkpoint, cli, gl_render, loops, video

from conftest import small_run_args

EPISODE = 20


def _decode(path: pathlib.Path) -> np.ndarray:
    with gl_render.child_processes():  # imageio decodes through an ffmpeg child process
        return iio.imread(path, plugin="FFMPEG")


def _tb_images(tb_dir: pathlib.Path) -> list[tuple[int, str, object]]:
    """(step, tag, Summary.Image) of every image summary in a TensorBoard folder (TFRecord framing read by hand)."""
    from tensorboardX.proto.event_pb2 import Event

    out = []
    for path in tb_dir.glob("events.out.tfevents.*"):
        raw = path.read_bytes()
        at = 0
        while at < len(raw):
            (n,) = struct.unpack("<Q", raw[at:at + 8])
            event = Event.FromString(raw[at + 12:at + 12 + n])  # length, its crc, the event, its crc
            at += 12 + n + 4
            out += [(event.step, v.tag, v.image) for v in event.summary.value if v.HasField("image")]
    return out


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A trained run folder (3 chunks of 2 iterations, a checkpoint and a clip each, the second
    clip failing), what its training printed to stderr, and how many clips were attempted."""
    out = tmp_path_factory.mktemp("video") / "run"
    calls = []
    real = video.policy_frames

    def second_fails(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("injected video failure")
        return real(*args, **kwargs)

    args = small_run_args(out, "--total-steps", "960", "--set", f"env.episode_length={EPISODE}", "--video-every", "1")
    err = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stderr(err):
        mp.setattr(video, "policy_frames", second_fails)
        rc = cli.main(args)
    assert rc == 0, err.getvalue()
    return out, err.getvalue(), len(calls)


@pytest.fixture(scope="module")
def loaded(run):
    return loops.load_run(run[0])


def test_video_every_writes_clips_to_files_and_tensorboard(run):
    out, err, calls = run
    clip = _decode(out / "videos" / "iter_2.mp4")
    assert clip.shape == (EPISODE, 120, 160, 3), "one 20-step episode at 160x120"
    with gl_render.child_processes():
        assert iio.immeta(out / "videos" / "iter_2.mp4", plugin="FFMPEG")["fps"] == 50.0, "PointMassEasy: dt 0.02 s"
    images = _tb_images(out / "tb")
    assert [(step, tag) for step, tag, _ in images] == [(2 * 160, "seed0/video")], "one clip, at its env steps"
    image = images[0][2]
    assert (image.height, image.width, image.colorspace) == (120, 160, 3)
    gif = iio.imread(image.encoded_image_string, extension=".gif", index=None)
    assert image.encoded_image_string[:4] == b"GIF8" and gif.shape[1:3] == (120, 160)
    assert len(gif) == EPISODE // 2, "50 frames/s subsampled to 25 for the GIF"
    # the second clip failed: one warning, no more clips, and the run went to its end
    assert err.count("mjxrl: warning: no video at iteration 4 (injected video failure)") == 1, err
    assert calls == 2 and sorted(p.name for p in (out / "videos").iterdir()) == ["iter_2.mp4"]
    assert checkpoint.latest_step(out / "checkpoints") == 6


def test_video_command_raycast(run, capsys):
    out = run[0]
    target = out / "two.mp4"
    assert cli.main(["video", str(out), "--episodes", "2", "--renderer", "raycast", "--width", "64", "--height", "48",
                     "--out", str(target)]) == 0
    assert f"wrote {target}: {2 * EPISODE} frames, 64x48, renderer raycast" in capsys.readouterr().out
    frames = _decode(target)
    assert frames.shape == (2 * EPISODE, 48, 64, 3)
    # the episodes start apart (codec noise is far smaller than the point mass moving)
    assert np.abs(frames[0].astype(int) - frames[EPISODE]).max() > 60


def test_frames_change_within_an_episode(loaded):
    setup, state = loaded
    frames, used = video.policy_frames(setup, state.learner, jax.random.PRNGKey(0), 1, width=64, height=48,
                                       renderer="raycast")
    assert used == "raycast" and frames.dtype == np.uint8 and frames.shape == (EPISODE, 48, 64, 3)
    assert (frames[-1] != frames[0]).any(), "the policy moves the point mass"


def test_mujoco_renderer(loaded, tmp_path, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "egl")  # the tests' default (conftest) turns GL off
    reason = gl_render.unavailable_reason()
    if reason is not None:
        pytest.skip(f"MuJoCo's renderer is unavailable here: {reason}")
    setup, state = loaded
    frames, used = video.policy_frames(setup, state.learner, jax.random.PRNGKey(0), 1, "cam0", 64, 48, "auto")
    assert used == "mujoco", "auto prefers MuJoCo's renderer where a GL context exists"
    assert frames.shape == (EPISODE, 48, 64, 3) and (frames[-1] != frames[0]).any()
    path = video.write_mp4(tmp_path / "m.mp4", frames, video.video_fps(setup.env))
    assert _decode(path).shape == frames.shape and not list(tmp_path.glob(".*")), "no temporary file left"


def test_auto_falls_back_to_raycast_without_gl(loaded, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "disable")
    assert "turns OpenGL off" in gl_render.unavailable_reason()
    setup, state = loaded
    _, used = video.policy_frames(setup, state.learner, jax.random.PRNGKey(0), 1, width=64, height=48)
    assert used == "raycast"
    with pytest.raises(gl_render.GLUnavailable, match="the raycast renderer needs no OpenGL"):
        video.policy_frames(setup, state.learner, jax.random.PRNGKey(0), 1, width=64, height=48, renderer="mujoco")


def test_bad_camera_and_size_are_clear_errors(run, capsys):
    out = str(run[0])
    assert cli.main(["video", out, "--camera", "nope"]) == 2
    err = capsys.readouterr().err
    assert "mjxrl: error: unknown camera 'nope'; this model's cameras: fixed, cam0" in err and "Traceback" not in err
    assert cli.main(["video", out, "--width", "63"]) == 2
    assert "video size must be even" in capsys.readouterr().err


def test_camera_resolution_and_raycast_needs_a_camera():
    import mujoco

    bare = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='0.1'/></worldbody></mujoco>")
    assert video.resolve_camera(bare, None) == video.FREE_CAMERA
    states = video.PhysicalStates(np.zeros((1, 0)), np.zeros((1, 0)))
    with pytest.raises(ValueError, match=r"needs one of the model's cameras \(this model has none\)"):
        video.render_states(bare, states, video.FREE_CAMERA, 64, 48, "raycast")
    with pytest.raises(ValueError, match="unknown renderer 'gl'; valid: auto, mujoco, raycast"):
        video.render_states(bare, states, video.FREE_CAMERA, 64, 48, "gl")


def test_multi_seed_runs_render_the_chosen_seed():
    cfg = loops.make_config({"env_id": "PointMassEasy", "num_envs": 8, "num_seeds": 2, "total_steps": 160},
                            {"unroll_length": 10, "batch_size": 8, "num_minibatches": 2, "policy_hidden": [16, 16]},
                            {"episode_length": 8, "solver_iterations": 1, "ls_iterations": 1})
    setup = loops.build(cfg)
    # a leading seed axis, each seed its own initial policy (the learner only: no env states needed)
    learner = jax.vmap(setup.program.learner.init)(jax.random.split(jax.random.PRNGKey(1), 2))
    key = jax.random.PRNGKey(0)
    first, second = (video.rollout_states(setup, learner, key, 1, seed_index=i) for i in (0, 1))
    assert first.qpos.shape == (8, 2)
    assert not np.array_equal(first.qpos, second.qpos), "the two seeds' policies act differently"
    with pytest.raises(ValueError, match=r"seed index 2 is out of range: this run has 2 seeds \(0..1\)"):
        video.rollout_states(setup, learner, key, 1, seed_index=2)
