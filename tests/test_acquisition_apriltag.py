"""AprilTag poses on synthetic video with ground truth, camera files, the filter on real tracks."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dexjax.acquisition import camera as cam
from dexjax.acquisition import geometry as geo
from dexjax.acquisition import kalman as kf
from dexjax.acquisition import synthetic as sy
from dexjax.acquisition import tag_detect as td
from dexjax.acquisition import tag_track as tk

DROPOUT = (30, 10)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A 3 s MJPG recording (75 frames) with a 10-frame wrist dropout, and its tag track."""
    out = tmp_path_factory.mktemp("synthetic")
    cfg = sy.SyntheticConfig(num_frames=75, dropouts=(DROPOUT,), seed=3)
    paths = sy.make_recording(out, cfg)
    layout = geo.load_layout(paths["tags"])
    intr = cam.load_intrinsics(paths["camera"])
    track = tk.track_frames(cam.read_video(paths["video"]), layout, intr, fps=cfg.fps)
    return paths, cfg, layout, intr, track, sy.load_truth(paths["truth"])


def _tag_errors(track, truth, tag_id):
    est, ref = track.cam_poses[tag_id], truth.cam_tag[tag_id]
    ok = np.isfinite(est[:, 0, 0])
    et = np.linalg.norm(est[ok, :3, 3] - ref[ok, :3, 3], axis=1)
    er = np.degrees(geo.rotation_angle_between(est[ok, :3, :3], ref[ok, :3, :3]))
    return et, er, np.linalg.norm(ref[ok, :3, 3], axis=1)


def test_tag_pose_accuracy_over_0p3_to_0p8_m(recording):
    paths, cfg, layout, intr, track, truth = recording
    et, er, dist = [np.concatenate(v) for v in zip(*[_tag_errors(track, truth, i)
                                                     for i in (layout.wrist_id, layout.object_id)])]
    assert dist.min() < 0.35 and dist.max() > 0.75  # the sweep covers the range
    assert np.median(et) <= 0.002 and np.median(er) <= 1.0
    for sel in (dist < 0.55, dist >= 0.55):  # near and far halves each
        assert np.median(et[sel]) <= 0.002 and np.median(er[sel]) <= 1.0
    w_c = track.world_from_cam
    assert np.linalg.norm(w_c[:3, 3] - truth.world_from_cam[:3, 3]) < 0.002


def test_detected_corners_match_projected_truth(recording):
    paths, cfg, layout, intr, track, truth = recording
    frames = list(cam.read_video(paths["video"]))
    det = td.Detector()
    errs = []
    for f in (0, 15, 60):
        d = det(frames[f])
        t = truth.cam_tag[layout.object_id][f]
        ref, _ = cv2.projectPoints(geo.tag_object_points(layout.object_size),
                                   cv2.Rodrigues(t[:3, :3])[0], t[:3, 3], intr.k, intr.d)
        errs.append(np.linalg.norm(d[layout.object_id] - ref.reshape(4, 2), axis=1))
    assert np.median(np.concatenate(errs)) < 0.15  # pixels


def test_dropout_frames_are_marked_not_invented(recording):
    paths, cfg, layout, intr, track, truth = recording
    s, n = DROPOUT
    assert not track.wrist_valid[s:s + n].any()
    assert np.isnan(track.wrist[s:s + n]).all()
    assert track.wrist_valid[:s].all() and track.wrist_valid[s + n:].all()
    assert track.object_valid.all()


def test_filter_lowers_rms_and_bridges_the_dropout(recording):
    paths, cfg, layout, intr, track, truth = recording
    ok = track.wrist_valid
    kcfg = kf.KalmanConfig(out_fps=None)
    est = kf.filter_positions(track.times, track.wrist[:, :3], kcfg, ok)
    err = np.linalg.norm(est.values - truth.wrist[:, :3], axis=1)
    raw = np.linalg.norm(track.wrist[ok, :3] - truth.wrist[ok, :3], axis=1)
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    assert rms(err[ok]) < rms(raw)
    s, n = DROPOUT
    assert np.isfinite(est.values[s:s + n]).all()
    assert err[s:s + n].max() < 0.01  # 10 frames (0.4 s) bridged within 1 cm
    causal = kf.filter_positions(track.times, track.wrist[:, :3], kf.KalmanConfig(
        smooth=False, out_fps=None), ok)
    assert np.isfinite(causal.values[s:s + n]).all()
    rot = kf.filter_orientations(track.times, track.wrist[:, 3:], kcfg, ok)
    r_est = Rotation.from_quat(rot.values[s:s + n], scalar_first=True)
    r_ref = Rotation.from_quat(truth.wrist[s:s + n, 3:], scalar_first=True)
    assert np.degrees((r_est.inv() * r_ref).magnitude().max()) < 5.0


def test_video_round_trip(tmp_path):
    cfg = sy.SyntheticConfig(num_frames=4, supersample=1)
    frames = list(sy.render_frames(cfg, sy.ground_truth(cfg)))
    path = sy.write_video(tmp_path / "v.avi", frames, fps=25.0)
    back = list(cam.read_video(path))
    assert len(back) == 4 and back[0].shape == (720, 1280, 3)
    assert np.mean(np.abs(back[2].astype(float) - frames[2])) < 4.0  # JPEG drops some noise
    assert cam.video_fps(path) == pytest.approx(25.0)
    folder = sy.write_video(tmp_path / "frames", frames, fps=25.0)
    assert all(np.array_equal(a, b) for a, b in zip(cam.read_video(folder), frames))


def test_truncated_video_raises_naming_file_and_frame_counts(tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(40)]
    path = sy.write_video(tmp_path / "v.avi", frames, fps=25.0)
    assert len(list(cam.read_video(path))) == 40
    data = path.read_bytes()
    (tmp_path / "cut.avi").write_bytes(data[: len(data) // 2])  # a copy that stopped half way
    with pytest.raises(ValueError, match=r"video .*cut\.avi: read (\d|1\d|2[0-2]) frames but its "
                                         r"container reports 40; the file is truncated"):
        list(cam.read_video(tmp_path / "cut.avi"))


def test_frame_count_check_warns_when_it_cannot_tell():
    import warnings

    for reported in (0.0, -1.0, float("nan")):
        with pytest.warns(RuntimeWarning, match=r"video v\.mp4: the container reports no frame "
                                                r"count .*read 12 frames"):
            cam.check_frame_count("v.mp4", 12, reported)
    with pytest.warns(RuntimeWarning, match=r"read 13 frames but its container reports only 12"):
        cam.check_frame_count("v.mp4", 13, 12.0)
    with pytest.raises(ValueError, match=r"v\.mp4: read 11 frames but its container reports 12"):
        cam.check_frame_count("v.mp4", 11, 12.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cam.check_frame_count("v.mp4", 12, 12.0)


OPENCV_YAML = """%YAML:1.0
---
image_width: 1280
image_height: 720
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 910.5, 0., 641.2, 0., 908.25, 355.0, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0.1, -0.2, 0.001, 0.002, 0.05 ]
"""


def test_intrinsics_files(tmp_path):
    (tmp_path / "cam.yaml").write_text(OPENCV_YAML)
    intr = cam.load_intrinsics(tmp_path / "cam.yaml")
    assert intr.width == 1280 and intr.height == 720
    np.testing.assert_allclose(intr.k, [[910.5, 0, 641.2], [0, 908.25, 355.0], [0, 0, 1]])
    np.testing.assert_allclose(intr.d, [0.1, -0.2, 0.001, 0.002, 0.05])
    for suffix in (".yaml", ".xml", ".json"):
        back = cam.load_intrinsics(cam.save_intrinsics(tmp_path / f"out{suffix}", intr))
        assert back == intr
    (tmp_path / "ros.json").write_text('{"width": 640, "height": 480, "K": [500, 0, 320, 0, 500, '
                                       '240, 0, 0, 1], "D": [0, 0, 0, 0, 0]}')
    assert cam.load_intrinsics(tmp_path / "ros.json").k[0, 2] == 320
    (tmp_path / "bad.json").write_text('{"width": 640, "height": 480}')
    with pytest.raises(ValueError, match="no camera matrix"):
        cam.load_intrinsics(tmp_path / "bad.json")


def test_world_frame_from_one_table_tag_and_layout_checks(recording):
    paths, cfg, layout, intr, track, truth = recording
    frame = next(iter(cam.read_video(paths["video"])))
    det = td.Detector()(frame)
    one = geo.TagLayout(table=layout.table[:1])
    w_c = tk.camera_in_world([det], one, intr)
    assert np.linalg.norm(w_c[:3, 3] - truth.world_from_cam[:3, 3]) < 0.005
    assert tk.camera_in_world([{}], layout, intr) is None
    with pytest.raises(ValueError, match="not distinct"):
        geo.TagLayout(wrist_id=0)
    with pytest.raises(ValueError, match="refine"):
        td.DetectorConfig(refine="best")
    with pytest.raises(ValueError, match="calibration is for"):
        tk.track_frames([np.zeros((480, 640), np.uint8)], layout, intr)


def test_calibration_file_with_a_nan_distortion_is_refused_when_read(tmp_path):
    """Issue 26 M8: a NaN distortion coefficient is refused when the file is read, naming the
    file, not later as "the wrist tag was never detected"."""
    (tmp_path / "nan.json").write_text('{"width": 640, "height": 480, "K": [500, 0, 320, 0, 500, '
                                       '240, 0, 0, 1], "D": [0.1, NaN, 0, 0, 0]}')
    with pytest.raises(ValueError) as e:
        cam.load_intrinsics(tmp_path / "nan.json")
    assert str(e.value).startswith(f"camera calibration file {tmp_path / 'nan.json'}: ")
    assert "CameraIntrinsics.dist is (0.1, nan, 0.0, 0.0, 0.0); expected finite" in str(e.value)
    (tmp_path / "broken.json").write_text('{"width": 640,')
    with pytest.raises(ValueError, match=r"broken.json is not valid JSON"):
        cam.load_intrinsics(tmp_path / "broken.json")


@pytest.mark.parametrize("change, words", [
    ({"tag_to_wrist": [0.0, -0.05, -0.025, float("nan"), 0.0, 0.0, 0.0]},
     "TagLayout.tag_to_wrist is (0.0, -0.05, -0.025, nan, 0.0, 0.0, 0.0); expected 7 finite"),
    ({"tag_to_wrist": [0.0, -0.05, -0.025, 0.0, 0.0, 0.0, 0.0]}, "quaternion w x y z of norm > 0"),
    ({"table": [{"id": 0, "size": 0.08, "pose": [float("inf"), 0.1, 0, 1, 0, 0, 0]}]},
     "TagLayout.table tag 0 pose is (inf, 0.1, 0, 1, 0, 0, 0)"),
    ({"wrist_size": 50}, "TagLayout.wrist_size is 50; expected a tag side in m, 0.005 to 0.5"),
    ({"table": [{"id": 0, "size": 0.004, "pose": [0, 0, 0, 1, 0, 0, 0]}]},
     "TagLayout.table tag 0 size is 0.004"),
])
def test_layout_file_is_checked_when_read(change, words, tmp_path):
    """Issue 26 M8: a layout file with a NaN or zero tag_to_wrist quaternion, an infinite table
    tag position, or a tag side outside 5 mm - 0.5 m (50: mm typed as m) is refused when read,
    in one line naming the file and the field."""
    import json

    from dexjax.configs import to_dict

    path = tmp_path / "tags.json"
    path.write_text(json.dumps({**to_dict(geo.TagLayout()), **change}))
    with pytest.raises(ValueError) as e:
        geo.load_layout(path)
    msg = str(e.value)
    assert msg.startswith(f"tag layout {path}: ") and words in msg and "\n" not in msg, msg
    path.write_text(json.dumps(to_dict(geo.TagLayout())))
    assert geo.load_layout(path) == geo.TagLayout()
