"""Recording -> HandMotion: glove/camera synchronisation, `dexjax record`, and the end-to-end path
synthetic recording -> `dexjax record` -> retarget -> demo preprocessing -> policy data."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dexjax import schema as S
from dexjax.acquisition import camera as cam
from dexjax.acquisition import geometry as geo
from dexjax.acquisition import glove_recording as gr
from dexjax.acquisition import record as rc
from dexjax.acquisition import synthetic as sy
from dexjax.acquisition import tag_track as tk
from dexjax.cli import main as cli_main
from dexjax.data.containers import HandMotion, load


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 2 s synthetic recording (50 frames, a 5-frame wrist dropout) through `dexjax record`."""
    out = tmp_path_factory.mktemp("rec")
    cfg = sy.SyntheticConfig(num_frames=50, dropouts=((20, 5),), seed=7)
    paths = sy.make_recording(out, cfg)
    motion_path = out / "motion.npz"
    rc_ = cli_main(["record", "--video", str(paths["video"]), "--glove", str(paths["glove"]),
                    "--camera", str(paths["camera"]), "--tags", str(paths["tags"]),
                    "--out", str(motion_path), "--name", "synthetic_demo"])
    assert rc_ == 0
    return paths, cfg, load(motion_path, expect=HandMotion), sy.load_truth(paths["truth"])


def test_glove_on_grid_interpolates_and_applies_offset_and_rotation():
    t = np.arange(0, 2.0, 1 / 60)
    kp = np.zeros((t.size, 21, 3))
    kp[:, 8] = np.stack([t, 2 * t, -t], axis=1)  # linear in time: interpolation is exact
    rec = gr.GloveRecording(t + 100.0, kp, np.zeros((t.size, 3)), np.tile([1.0, 0, 0, 0],
                                                                          (t.size, 1)), {})
    out_t = np.arange(0, 2.5, 1 / 25)
    rot = Rotation.from_euler("z", 90, degrees=True)
    got = rc.glove_on_grid(rec, out_t, offset_s=0.3,
                           glove_to_wrist=rot.as_quat(scalar_first=True))
    inside = (out_t >= 0.3) & (out_t <= 0.3 + t[-1])
    tau = out_t[inside] - 0.3
    ref = rot.apply(np.stack([tau, 2 * tau, -tau], axis=1))
    np.testing.assert_allclose(got[inside, 8], ref, atol=1e-12)
    assert np.isnan(got[~inside]).all()


def test_record_matches_ground_truth(recorded):
    paths, cfg, motion, truth = recorded
    assert motion.fps == cfg.fps and motion.num_frames == cfg.num_frames
    assert motion.meta["name"] == "synthetic_demo"
    assert motion.meta["wrist_detections"] == cfg.num_frames - 5
    assert motion.meta["missing_frames"] == 0  # the 0.2 s dropout is bridged
    err_pos = np.linalg.norm(motion.wrist_pos - truth.wrist[:, :3], axis=1)
    assert np.median(err_pos) < 0.001 and err_pos.max() < 0.01
    ang = (Rotation.from_quat(motion.wrist_quat, scalar_first=True).inv()
           * Rotation.from_quat(truth.wrist[:, 3:], scalar_first=True)).magnitude()
    assert np.degrees(np.median(ang)) < 0.5
    np.testing.assert_allclose(motion.keypoints, truth.keypoints, atol=0.003)  # glove noise
    assert np.linalg.norm(motion.object_pose[:, :3] - truth.object[:, :3], axis=1).max() < 0.005


def test_long_gaps_are_nan_not_invented(recorded):
    paths, cfg, motion, truth = recorded
    layout = geo.load_layout(paths["tags"])
    track = tk.track_frames(cam.read_video(paths["video"]), layout,
                            cam.load_intrinsics(paths["camera"]), fps=cfg.fps)
    strict = rc.assemble(track, gr.load_recording(paths["glove"]),
                         rc.RecordConfig(max_gap_s=0.05), cfg.fps)
    gap = ~np.isfinite(strict.wrist_pos).all(axis=1)
    assert gap.sum() == 3 and gap[21:24].all()  # frames more than 0.05 s from a detection
    assert np.isnan(strict.keypoints[gap]).all()
    assert strict.meta["missing_frames"] == 3
    no_glove = rc.assemble(track, None, rc.RecordConfig(), cfg.fps)
    assert np.isnan(no_glove.keypoints).all() and np.isfinite(no_glove.wrist_pos).all()


def test_auto_sync_recovers_a_glove_offset(recorded):
    paths, cfg, motion, truth = recorded
    rec = gr.load_recording(paths["glove"])
    late = rec.times >= rec.times[0] + 0.3  # the glove started 0.3 s after the video
    cut = gr.GloveRecording(rec.times[late] + 50.0, rec.keypoints[late], rec.hand_pos[late],
                            rec.hand_quat[late], {})
    t = np.arange(motion.num_frames) / motion.fps
    offset = rc.estimate_glove_offset(t, motion.wrist_pos, cut, max_lag_s=0.8)
    assert offset == pytest.approx(rec.times[late][0] - rec.times[0], abs=0.01)


def test_record_config_and_cli_errors(tmp_path, capsys):
    with pytest.raises(ValueError, match="glove_to_wrist"):
        rc.RecordConfig(glove_to_wrist=(2.0, 0.0, 0.0, 0.0))
    assert cli_main(["record", "--out", str(tmp_path / "m.npz")]) == 2  # a usage error
    assert "--video" in capsys.readouterr().err


def test_end_to_end_recording_to_policy_data(recorded, tmp_path):
    """synthetic recording -> `dexjax record` (fixture) -> `dexjax retarget` -> resample, filter,
    DTW (dexjax.data.preprocess) -> Demo replayed on C MuJoCo -> policy training data.

    The synthetic hand does not grasp the cube, so the demo would fail the dataset's lift
    validation; what is checked is that every stage accepts the recorded file unchanged."""
    pytest.importorskip("dexjax.sim.demos")
    pytest.importorskip("dexjax.commands.retarget")
    from dexjax.data.containers import Demo, Trajectory
    from dexjax.data.preprocess import preprocess
    from dexjax.sim.cenv import CEnv
    from dexjax.sim.demos import DemosConfig, check_demo, check_motion
    from dexjax.spaces import ACTION_DIM
    from dexjax.train.policy_data import make_normalizer, make_policy_data

    paths, cfg, motion, truth = recorded
    dcfg = DemosConfig(num=1)
    check_motion(motion, cfg.fps, min_frames=30)
    motion_path = paths["truth"].parent / "motion.npz"
    assert cli_main(["retarget", str(motion_path), "--out", str(tmp_path / "traj")]) == 0
    traj = load(tmp_path / "traj" / "motion.npz", expect=Trajectory)
    assert traj.num_frames == motion.num_frames and np.isfinite(traj.actions).all()
    assert not np.asarray(traj.extras["nan_frames"]).any()
    traj = dataclasses.replace(traj, meta={**traj.meta, "name": motion.meta["name"]})
    half = motion.num_frames // 2 + 5  # a second, shorter demo for the DTW step
    traj2 = dataclasses.replace(traj, actions=traj.actions[:half],
                                extras={k: v[:half] for k, v in traj.extras.items()})
    acts, objs, _, _ = preprocess([traj, traj2], [motion.object_pose, motion.object_pose[:half]],
                                  dcfg.preprocessing)
    env = CEnv(dcfg.demonstrator.env)
    robot, _, metrics = env.replay(acts[0], cube_pos=objs[0][0, :3], start=acts[0][0])
    assert not metrics[S.NAN]
    demo = Demo(actions=acts[0], robot_state=robot, object_pose=objs[0], fps=dcfg.fps,
                meta={"name": motion.meta["name"]})
    check_demo(demo, dcfg.fps)
    norm = make_normalizer(np.zeros(ACTION_DIM), np.ones(ACTION_DIM), np.zeros(ACTION_DIM),
                           np.ones(ACTION_DIM), [demo])
    data = make_policy_data([demo], norm)
    assert data.states.shape == (demo.num_frames, ACTION_DIM)
    assert np.isfinite(np.asarray(data.object_pose)).all()


def _still_track(frames=10, fps=25.0):
    t = np.arange(frames) / fps
    wrist = np.tile([0.0, 0.2, 0.1, 1.0, 0.0, 0.0, 0.0], (frames, 1))
    return tk.TagTrack(t, np.eye(4), {}, wrist, np.full((frames, 7), np.nan),
                       np.ones(frames, bool), np.zeros(frames, bool))


def _glove(times):
    n = len(times)
    return gr.GloveRecording(np.asarray(times, float), np.zeros((n, 21, 3)), np.zeros((n, 3)),
                             np.tile([1.0, 0, 0, 0], (n, 1)), {})


def test_L7_glove_timestamps_all_equal_are_refused():
    """L7: a glove recording whose 95 samples share one timestamp is refused, not reduced to
    one sample."""
    with pytest.raises(ValueError, match=r"all 95 samples have the time 3.0 s; expected "
                       r"increasing timestamps"):
        rc.assemble(_still_track(), _glove(np.full(95, 3.0)), rc.RecordConfig(), 25.0)


def test_L7_an_image_folder_missing_a_frame_is_refused(tmp_path):
    """L7: an image folder with frame 2 missing is refused naming the frame, not read as if
    every later frame came 40 ms earlier; a complete folder reads every frame."""
    import cv2

    for i in (0, 1, 3, 4):
        cv2.imwrite(str(tmp_path / f"frame_{i:04d}.png"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match=r"1 frame\(s\) missing from the numbered images 0\.\.4 "
                       r"\(first \[2\]\)"):
        list(cam.read_video(tmp_path))
    cv2.imwrite(str(tmp_path / "frame_0002.png"), np.zeros((4, 4, 3), np.uint8))
    assert len(list(cam.read_video(tmp_path))) == 5


def test_L7_skipped_glove_lines_are_counted_in_the_meta(tmp_path):
    """L7: lines of the glove .jsonl skipped when read are counted in the recording's meta,
    not only in a warning."""
    path = tmp_path / "g.jsonl"
    with gr.RecordingWriter(path) as w:
        for s in _glove(np.arange(20) / 50.0).samples():
            w.write(s)
    with open(path, "a") as fh:
        fh.write("not json\n")
    with pytest.warns(RuntimeWarning, match="skipped 1 of 21"):
        rec = gr.load_recording(path)
    meta = rc.assemble(_still_track(), rec, rc.RecordConfig(), 25.0).meta
    assert meta["glove_skipped_lines"] == 1 and sum(meta["glove_skipped"].values()) == 1


def test_L7_a_glove_offset_beyond_the_video_is_refused():
    """L7: --glove-offset-s 1e9 puts the glove past the video: refused (no frame would have
    keypoints), naming the offset; a small offset still records."""
    glove = _glove(np.arange(20) / 50.0)
    with pytest.raises(ValueError, match=r"glove offset of 1e\+09 s\) does not overlap the video"):
        rc.assemble(_still_track(), glove, rc.RecordConfig(glove_offset_s=1e9), 25.0)
    motion = rc.assemble(_still_track(), glove, rc.RecordConfig(glove_offset_s=0.01), 25.0)
    assert np.isfinite(motion.keypoints).all(axis=(1, 2)).sum() >= 8
