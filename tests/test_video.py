"""Episode videos (dexjax.analysis.video, `dexjax evaluate --video K`, `dexjax demos show
--video`): the caption and the mp4 from synthetic frames, read back with ffmpeg; the choice of
successes and failures; the one-line message without OpenGL (MUJOCO_GL=disable); real renders
where a renderer runs."""

import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from dexjax.analysis import video
from dexjax.cli import main

imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg",
                                     reason="imageio-ffmpeg is in the test extra")

needs_gl = pytest.mark.skipif(video.video_unavailable(video.VideoConfig(32, 32)) is not None,
                              reason="no offscreen OpenGL here (libosmesa6 / EGL)")


def read_mp4(path):
    """(frames [N, H, W, 3] uint8, fps) decoded by ffmpeg."""
    gen = imageio_ffmpeg.read_frames(str(path))
    with warnings.catch_warnings():  # JAX warns on any fork; ffmpeg is exec'd at once
        warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
        meta = next(gen)
    w, h = meta["size"]
    frames = np.stack([np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in gen])
    return frames, meta["fps"]


def test_caption_names_the_episode_head_noise_and_outcome():
    text = video.episode_caption("episode 3", {"success": False, "final_distance_m": 0.0423},
                                 head="latent", noise=1.0)
    assert text == "episode 3 | head latent | noise 1 | failure, 42 mm from the goal"
    assert video.episode_caption("demo_001", {"success": True, "passed": True}) == \
        "demo_001 | success"
    assert "failed validation" in video.episode_caption("d", {"passed": False})


def test_the_caption_is_drawn_on_a_dark_band_at_the_bottom():
    frame = np.full((120, 160, 3), 200, np.uint8)
    out = video.draw_caption(frame, "episode 3 | head latent | noise 1 | failure, a long line")
    assert out.shape == frame.shape and (frame == 200).all()  # a copy; the input is untouched
    band = out[-10:]
    assert band.max() > 150 and np.median(band) < 100  # light text on a darkened band
    np.testing.assert_array_equal(out[:90], frame[:90])
    assert (out[-10:, -3:] == 70).all()  # no text in the last columns: shrunk to fit the width


def test_mp4_round_trip_frame_count_order_and_rate(tmp_path):
    colours = np.linspace(20, 230, 12).astype(np.uint8)
    frames = [np.full((48, 64, 3), c, np.uint8) for c in colours]
    assert video.write_mp4(tmp_path / "v.mp4", iter(frames), 30.0) == 12
    back, fps = read_mp4(tmp_path / "v.mp4")
    assert back.shape == (12, 48, 64, 3) and fps == 30.0
    np.testing.assert_allclose(back.reshape(12, -1).mean(1), colours, atol=3)
    assert [p.name for p in tmp_path.iterdir()] == ["v.mp4"]  # no temporary file left


def test_bad_frames_are_named_and_leave_no_file(tmp_path):
    with pytest.raises(ValueError, match="frame 0 has shape \\(47, 64, 3\\); expected .* even"):
        video.write_mp4(tmp_path / "odd.mp4", [np.zeros((47, 64, 3), np.uint8)], 30.0)
    good = np.zeros((48, 64, 3), np.uint8)
    with pytest.raises(ValueError, match="frame 2 has shape \\(48, 32, 3\\)"):
        video.write_mp4(tmp_path / "mixed.mp4", [good, good, good[:, :32]], 30.0)
    with pytest.raises(ValueError, match="no frames"):
        video.write_mp4(tmp_path / "none.mp4", [], 30.0)
    assert list(tmp_path.iterdir()) == []


def test_successes_and_failures_in_turn():
    outcomes = [False, False, True, False, True, True]
    assert video.pick_mixed(outcomes, 4) == [2, 0, 4, 1]
    assert video.pick_mixed(outcomes, 10) == [2, 0, 4, 1, 5, 3]
    assert video.pick_mixed([False] * 3, 2) == [0, 1]
    assert video.pick_mixed(outcomes, 0) == []


@pytest.fixture(scope="module")
def demos_dir(tmp_path_factory):
    """A demos folder of one short demo (the scripted grasp's first 24 actions, replayed)."""
    from dexjax.configs import to_dict
    from dexjax.data.containers import Demo
    from dexjax.sim import scripted
    from dexjax.sim.cenv import CEnv
    from dexjax.sim.demos import write_dataset
    from dexjax.sim.task import EnvConfig

    cube = np.array([0.0, 0.0, 0.05])
    actions = np.asarray(scripted.scripted_grasp(cube))[:24]
    robot, obj, _ = CEnv(EnvConfig()).replay(actions, cube_pos=cube, start=actions[0])
    out = tmp_path_factory.mktemp("demos")
    rec = {"name": "demo_000", "file": "demo_000.npz", "passed": False, "success": False,
           "frames": 24, "raw_frames": 20, "replay_error": 0.0, "final_dist_goal": 0.1,
           "lifted": False, "reason": "cube not lifted"}
    index = {"fps": 30.0, "task": to_dict(EnvConfig()), "demos": [rec], "num_demos": 1,
             "num_passed": 0, "num_success": 0, "goal": [0.1, 0.0, 0.1], "reference": "demo_000"}
    write_dataset(out, {"demo_000.npz": Demo(actions, robot, obj, 30.0, {"name": "demo_000"})},
                  index)
    return out


@needs_gl
def test_demos_show_video_writes_one_captioned_mp4_per_demo(demos_dir, capsys):
    assert main(["demos", "show", str(demos_dir), "--video"]) == 0
    assert f"video: {demos_dir / 'videos' / 'demo_demo_000.mp4'}" in capsys.readouterr().out
    frames, fps = read_mp4(demos_dir / "videos" / "demo_demo_000.mp4")
    assert frames.shape == (24, 240, 320, 3) and fps == 30.0
    assert frames[0, -8:].max() > 200  # the caption's white text along the bottom


def test_demos_show_video_without_opengl_is_one_line_exit_3(demos_dir):
    env = {**os.environ, "MUJOCO_GL": "disable"}
    proc = subprocess.run([sys.executable, "-m", "dexjax.cli", "demos", "show", str(demos_dir),
                           "--video"], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3, proc.stderr
    assert proc.stderr.strip().startswith("dexjax demos show: cannot write videos on this machine")
    assert len(proc.stderr.strip().splitlines()) == 1  # what to install, on one line:
    assert "no offscreen OpenGL" in proc.stderr and "apt-get install libosmesa6" in proc.stderr
    assert "MUJOCO_GL=egl" in proc.stderr


@needs_gl
def test_evaluate_video_writes_k_captioned_episodes(tmp_path, monkeypatch, capsys):
    from dexjax.sim.demos import read_index, task_config
    from tests.test_cli import demos_folder, trained_by_the_pipeline

    task = task_config(read_index(demos_folder(tmp_path / "d", (0.4, 0.0, 0.1), episode_len=6)))
    policy = trained_by_the_pipeline(tmp_path / "policy", task, monkeypatch)
    out = tmp_path / "eval"
    assert main(["evaluate", "--policy", str(policy), "--episodes", "3", "--backend", "c",
                 "--video", "2", "--out", str(out)]) == 0
    lines = [s for s in capsys.readouterr().out.splitlines() if s.startswith("video: ")]
    assert lines == [f"video: {out / 'videos' / f'direct_episode_{i}.mp4'}" for i in (0, 1)]
    assert len(list((out / "rollouts").glob("*.npz"))) == 3  # every episode kept to choose from
    frames, _ = read_mp4(out / "videos" / "direct_episode_1.mp4")
    assert len(frames) == 6


def test_evaluate_video_needs_out_and_the_c_backend(tmp_path, capsys):
    base = ["evaluate", "--policy", str(tmp_path), "--video", "2"]
    assert main(base) == 2
    assert "--video needs --out" in capsys.readouterr().err
    assert main([*base, "--backend", "mjx", "--out", str(tmp_path / "o")]) == 2
    assert "--video needs --backend c" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
