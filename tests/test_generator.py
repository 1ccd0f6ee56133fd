"""The synthetic prior: skeleton FK against rotation-matrix chains, constant bones, real bone
lengths, coverage of every grasp type, smoothness, reproducibility."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dexjax.data import generator as G
from dexjax.data.generator import GRASPS, GeneratorConfig, generate_motions
from dexjax.data.handframe import hand_frame, split_world_keypoints
from dexjax.spaces import quat_to_matrix

PARENTS = [0, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19]
CFG = GeneratorConfig(num_sequences=24, seq_len=120)


@pytest.fixture(scope="module")
def generated():
    return generate_motions(CFG, seed=3, return_angles=True)


def _bone_lengths(kp):
    return np.linalg.norm(kp[..., 1:, :] - kp[..., PARENTS[1:], :], axis=-1)


def test_fk_matches_a_chain_of_scipy_rotations():
    rng = np.random.default_rng(0)
    angles = rng.uniform(-0.5, 1.2, size=(5, 4))
    got = G.forward_kinematics(angles, G.BASES, G.BONES)
    rest = G.finger_rest_frames()
    for f in range(5):
        rot = Rotation.from_matrix(rest[f]) * Rotation.from_euler("z", angles[f, 0])
        p = G.BASES[f].copy()
        np.testing.assert_allclose(got[1 + 4 * f], p, atol=1e-12)
        for k in range(3):
            rot = rot * Rotation.from_euler("x", -angles[f, k + 1])
            p = p + rot.apply([0.0, G.BONES[f, k], 0.0])
            np.testing.assert_allclose(got[2 + 4 * f + k], p, atol=1e-12)


def test_bone_lengths_constant_and_those_of_a_real_hand(generated):
    from tests.conftest import REAL_SEQUENCE
    motions, _ = generated
    kp = np.stack([m.keypoints for m in motions])
    lengths = _bone_lengths(kp)  # [S, T, 20]
    assert np.max(lengths.std(axis=1)) < 1e-12
    real = np.median(_bone_lengths(np.load(REAL_SEQUENCE)), axis=0)
    ratio = np.median(lengths[:, 0], axis=0) / real
    assert np.all((ratio > 0.85) & (ratio < 1.15)), ratio
    # sizes differ between sequences
    assert lengths[:, 0, 4].std() / lengths[:, 0, 4].mean() > 0.03


def test_keypoints_are_in_the_hand_frame_and_world_pose_round_trips(generated):
    motions, _ = generated
    m = motions[0]
    np.testing.assert_allclose(hand_frame(m.keypoints), np.broadcast_to(np.eye(3), (120, 3, 3)),
                               atol=1e-6)
    world = m.wrist_pos[:, None] + np.einsum("tij,tkj->tki", quat_to_matrix(m.wrist_quat, xp=np),
                                             m.keypoints)
    local, pos, _ = split_world_keypoints(world)
    np.testing.assert_allclose(local, m.keypoints, atol=1e-7)
    np.testing.assert_allclose(pos, m.wrist_pos, atol=1e-12)
    assert m.fps == 30 and np.ptp(m.wrist_pos, axis=0).max() > 0.02


def test_reproducible_from_seed_and_differs_across_seeds():
    a = generate_motions(GeneratorConfig(num_sequences=5, seq_len=40, chunk=2), seed=7)
    b = generate_motions(GeneratorConfig(num_sequences=5, seq_len=40, chunk=2), seed=7)
    c = generate_motions(GeneratorConfig(num_sequences=5, seq_len=40, chunk=2), seed=8)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.keypoints, y.keypoints)
        np.testing.assert_array_equal(x.wrist_quat, y.wrist_quat)
    assert not np.allclose(a[0].keypoints, c[0].keypoints)


def test_covers_every_grasp_type(generated):
    motions, _ = generated
    seen = set().union(*(m.meta["grasps"] for m in motions))
    assert seen == set(GRASPS)


def test_smooth_joint_angles_and_keypoints(generated):
    motions, angles = generated
    vel = np.diff(angles, axis=1) * 30.0  # rad/s
    acc = np.diff(angles, 2, axis=1) * 900.0  # rad/s^2
    # minimum-jerk bounds: peak speed 1.875 A / D, peak acceleration 5.77 A / D^2 for a move of
    # amplitude A (< 2.1 rad here) over D >= 0.4 s
    assert np.abs(vel).max() < 1.875 * 2.1 / 0.4
    assert np.abs(acc).max() < 5.78 * 2.1 / 0.4 ** 2
    kp = np.stack([m.keypoints for m in motions])
    jump = np.linalg.norm(np.diff(kp, axis=1), axis=-1).max()
    # a keypoint moves at most sum_j (joint j's step) * (its distance to the joint): per-frame
    # steps are bounded as above, distances by the longest finger at the largest scale and jitter
    step = 1.875 * 2.1 / 0.4 / 30.0
    cfg = GeneratorConfig()
    longest = G.BONES.sum(axis=1).max() * cfg.hand_scale[1] * (1 + 2 * cfg.bone_jitter)
    lever = 4 * longest  # each of the 4 joints is at most the finger length from a keypoint
    assert jump < step * lever
    assert jump < 0.1  # and the bound itself is physical: < 10 cm per frame


def test_min_jerk_profile_closed_form():
    u = np.linspace(0, 1, 101)
    s = G.min_jerk(u)
    np.testing.assert_allclose(s, 10 * u ** 3 - 15 * u ** 4 + 6 * u ** 5, atol=1e-12)
    assert s[0] == 0 and s[-1] == 1


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="transition_s"):
        GeneratorConfig(transition_s=(0.01, 0.2))
    with pytest.raises(ValueError, match="num_sequences"):
        GeneratorConfig(num_sequences=0)
