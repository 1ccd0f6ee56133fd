"""Resampling, the moving-average filter and the hand frame, against independent references."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from dexjax.data.containers import HandMotion
from dexjax.data.filters import filter_actions, moving_average
from dexjax.data.handframe import hand_frame, motion_from_world_keypoints, split_world_keypoints
from dexjax.data.resample import (
    align_quat_signs,
    resample,
    resample_actions,
    resample_motion,
    resample_quat,
    sample_positions,
)
from dexjax.spaces import WRIST_ROT6D


def test_resample_matches_np_interp_25_to_30():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 3, 2))
    y = resample(x, 25.0, 30.0)
    t_in = np.arange(50) / 25.0
    t_out = np.arange(y.shape[0]) / 30.0
    assert t_out[-1] <= t_in[-1] + 1e-12 and t_out[-1] + 1 / 30 > t_in[-1]
    for a in range(3):
        for b in range(2):
            np.testing.assert_allclose(y[:, a, b], np.interp(t_out, t_in, x[:, a, b]), atol=1e-12)


def test_resample_120_to_30_keeps_every_fourth_frame():
    x = np.random.default_rng(1).normal(size=(121, 4))
    np.testing.assert_allclose(resample(x, 120, 30), x[::4], atol=1e-12)
    assert len(sample_positions(121, 120, 30)) == 31


def test_resample_nan_is_not_invented_or_spread_to_exact_frames():
    x = np.arange(10.0)[:, None].repeat(2, 1)
    x[4] = np.nan
    y = resample(x, 10, 20)  # output k at input k / 2
    assert np.isnan(y[7]).all() and np.isnan(y[8]).all() and np.isnan(y[9]).all()
    np.testing.assert_allclose(y[6], x[3])
    np.testing.assert_allclose(y[10], x[5])


def test_slerp_resampling_matches_scipy_and_handles_sign_flips():
    rng = np.random.default_rng(2)
    rotvecs = np.cumsum(rng.normal(scale=0.15, size=(40, 3)), axis=0)
    rot = Rotation.from_rotvec(rotvecs)
    q_xyzw = rot.as_quat()
    q = np.concatenate([q_xyzw[:, 3:], q_xyzw[:, :3]], axis=1)
    q[::3] *= -1  # the same rotations with flipped signs
    out = resample_quat(q, 25, 30)
    t_in, t_out = np.arange(40) / 25, np.arange(len(out)) / 30
    ref = Slerp(t_in, rot)(t_out)
    got = Rotation.from_quat(np.concatenate([out[:, 1:], out[:, :1]], axis=1))
    assert np.max((got.inv() * ref).magnitude()) < 1e-9
    aligned = align_quat_signs(q)
    assert np.all(np.sum(aligned[1:] * aligned[:-1], axis=1) > 0)


def test_resample_actions_reorthonormalises_rot6d():
    rng = np.random.default_rng(3)
    rot = Rotation.random(20, random_state=4).as_matrix()
    a = np.concatenate([rng.normal(size=(20, 19)), rot[:, :, 0], rot[:, :, 1]], axis=1)
    out = resample_actions(a, 25, 30)
    c1, c2 = out[:, WRIST_ROT6D][:, :3], out[:, WRIST_ROT6D][:, 3:]
    np.testing.assert_allclose(np.linalg.norm(c1, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(c2, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(np.sum(c1 * c2, axis=1), 0, atol=1e-12)
    np.testing.assert_allclose(out[:, :19], resample(a[:, :19], 25, 30))
    with pytest.raises(ValueError, match="expected"):
        resample_actions(a[:, :24], 25, 30)
    with pytest.raises(ValueError, match="fps_in"):
        resample(a, 0, 30)


def test_resample_motion_to_30fps():
    rng = np.random.default_rng(5)
    m = HandMotion(rng.normal(size=(25, 21, 3)), rng.normal(size=(25, 3)),
                   np.tile([1.0, 0, 0, 0], (25, 1)), 25.0,
                   object_pose=np.concatenate([rng.normal(size=(25, 3)),
                                               np.tile([0, 1.0, 0, 0], (25, 1))], 1))
    out = resample_motion(m, 30)
    assert out.fps == 30 and out.num_frames == 29 and out.meta["resampled_from_fps"] == 25
    np.testing.assert_allclose(out.keypoints[0], m.keypoints[0])
    np.testing.assert_allclose(np.abs(out.object_pose[:, 4]), 1)
    assert resample_motion(out, 30) is out


def _brute_nearest(x, window):
    h = window // 2
    idx = np.clip(np.arange(-h, len(x) + h), 0, len(x) - 1)
    xp = x[idx]
    return np.stack([np.convolve(xp[:, c], np.ones(window) / window, mode="valid")
                     for c in range(x.shape[1])], axis=1)


def test_moving_average_nearest_matches_convolution():
    x = np.random.default_rng(6).normal(size=(37, 4))
    for w in (1, 3, 5, 9, 41):
        np.testing.assert_allclose(moving_average(x, w), _brute_nearest(x, w), atol=1e-12)
    np.testing.assert_allclose(moving_average(np.full((10, 2), 3.0), 5), 3.0)


def test_moving_average_shrink_matches_loop():
    x = np.random.default_rng(7).normal(size=(23, 2, 3))
    w = 7
    ref = np.empty_like(x)
    for t in range(len(x)):
        m = min(w // 2, t, len(x) - 1 - t)
        ref[t] = x[t - m:t + m + 1].mean(0)
    np.testing.assert_allclose(moving_average(x, w, edge="shrink"), ref, atol=1e-12)
    np.testing.assert_allclose(moving_average(x, w, edge="shrink")[[0, -1]], x[[0, -1]])


def test_moving_average_rejects_bad_window_and_keeps_rot6d_valid():
    with pytest.raises(ValueError, match="odd"):
        moving_average(np.zeros((5, 2)), 4)
    with pytest.raises(ValueError, match="edge"):
        moving_average(np.zeros((5, 2)), 3, edge="wrap")
    rot = Rotation.random(30, random_state=8).as_matrix()
    a = np.concatenate([np.zeros((30, 19)), rot[:, :, 0], rot[:, :, 1]], axis=1)
    out = filter_actions(a, 5)
    np.testing.assert_allclose(np.linalg.norm(out[:, 19:22], axis=1), 1, atol=1e-12)


def test_hand_frame_recovers_a_known_pose():
    from tests.conftest import REAL_SEQUENCE
    local = np.load(REAL_SEQUENCE)[:50]
    local, _, _ = split_world_keypoints(local)  # in the hand frame by construction
    np.testing.assert_allclose(hand_frame(local), np.broadcast_to(np.eye(3), (50, 3, 3)),
                               atol=1e-6)
    rot = Rotation.random(50, random_state=9)
    pos = np.random.default_rng(10).normal(size=(50, 3))
    world = np.einsum("tij,tkj->tki", rot.as_matrix(), local) + pos[:, None]
    m = motion_from_world_keypoints(world, 30.0, {"name": "x"})
    np.testing.assert_allclose(m.keypoints, local, atol=1e-7)
    np.testing.assert_allclose(m.wrist_pos, pos, atol=1e-12)
    q = rot.as_quat()
    q = np.concatenate([q[:, 3:], q[:, :3]], 1) * np.sign(q[:, 3:])
    np.testing.assert_allclose(m.wrist_quat, q, atol=1e-6)


def test_numpy_twins_agree_with_the_jax_functions_they_mirror():
    import jax.numpy as jnp

    from dexjax.retarget.mapping import hand_frame as retarget_hand_frame
    from dexjax.spaces import matrix_to_quat, quat_to_matrix
    from tests.conftest import REAL_SEQUENCE

    noise = np.random.default_rng(0).normal(scale=0.01, size=(40, 21, 3))
    pts = np.load(REAL_SEQUENCE)[:40] + noise
    np.testing.assert_allclose(hand_frame(pts), np.asarray(retarget_hand_frame(jnp.asarray(pts))),
                               atol=1e-6)
    # the rotation conversions: one definition, with xp=numpy (float64) and xp=jax.numpy
    rot = Rotation.random(200, random_state=1).as_matrix()
    q = matrix_to_quat(rot, xp=np)
    assert q.dtype == np.float64
    np.testing.assert_allclose(q, np.asarray(matrix_to_quat(jnp.asarray(rot))), atol=1e-6)
    np.testing.assert_allclose(quat_to_matrix(q, xp=np), np.asarray(quat_to_matrix(jnp.asarray(q))),
                               atol=1e-6)
    np.testing.assert_allclose(quat_to_matrix(q, xp=np), rot, atol=1e-12)
    ref = Rotation.from_matrix(rot).as_quat(scalar_first=True)  # scipy, an independent reference
    np.testing.assert_allclose(q, ref * np.sign(ref[:, :1]), atol=1e-12)
    # NaN in, NaN out (no error, no arbitrary rotation), for both array modules
    bad = rot[:3].copy()
    bad[1, 0, 0] = np.nan
    for xp in (np, jnp):
        out = np.asarray(matrix_to_quat(xp.asarray(bad), xp=xp))
        assert np.all(np.isnan(out[1])) and np.all(np.isfinite(out[[0, 2]]))
