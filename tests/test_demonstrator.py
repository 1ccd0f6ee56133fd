"""The simulated human demonstrator: it makes human keypoints (never robot joints), its grasp
lifts the cube through retargeting, and at tiny scale its demos fall inside the coverage of a
prior built only from the task-agnostic generator (never from the demos)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dexjax.data import generator
from dexjax.data.coverage import coverage_report
from dexjax.data.generator import GeneratorConfig
from dexjax.data.windows import load_prior
from dexjax.hand.kinematics import load_hand
from dexjax.retarget import retarget_batch, robot_reference
from dexjax.retarget.prior import PriorBuildConfig, build_prior
from dexjax.sim.cenv import CEnv
from dexjax.sim.demonstrator import (
    PHASES,
    DemonstratorConfig,
    demonstrate,
    record_object_track,
)

SEEDS = (0, 1, 2, 3)


@pytest.fixture(scope="module")
def recorded():
    """Four demos, retargeted, with their object tracks."""
    cfg = DemonstratorConfig()
    frame = np.asarray(robot_reference(load_hand()).frame, float)
    motions = [demonstrate(cfg, s, frame) for s in SEEDS]
    trajs = retarget_batch(motions)
    env = CEnv(cfg.env)
    motions = [record_object_track(m, t.actions, cfg, env) for m, t in zip(motions, trajs)]
    return cfg, motions, trajs


def test_keypoints_are_a_human_hand_with_constant_bones(recorded):
    _, motions, _ = recorded
    for m in motions:
        kp = np.asarray(m.keypoints)
        assert kp.shape[1:] == (21, 3) and np.all(np.isfinite(kp))
        # bones of a human hand (the generator's skeleton, 0.92-1.08 scaled): index MCP-PIP
        # 27-31 mm, constant up to the 1 mm glove noise; a robot's 45 mm phalanx would not fit
        bone = np.linalg.norm(kp[:, 6] - kp[:, 5], axis=1)
        ref = generator.BONES[1, 0]
        assert 0.9 * ref < np.median(bone) < 1.1 * ref
        assert np.std(bone) < 0.002
        assert set(np.unique(m.meta["phase"])) == set(range(len(PHASES)))


def test_the_demos_lift_the_cube_through_retargeting(recorded):
    _, motions, trajs = recorded
    for m, t in zip(motions, trajs):
        assert m.meta["sim_lifted"] and not m.meta["sim_nan"], m.meta["name"]
        assert m.meta["sim_place_error"] < 0.03
        assert float(np.median(np.asarray(t.extras["fingertip_residual"]))) < 0.005


def test_demos_vary_like_people(recorded):
    _, motions, _ = recorded
    lengths = {m.num_frames for m in motions}
    starts = np.array([m.wrist_pos[0] for m in motions])
    assert len(lengths) == len(motions)  # speed and pauses differ
    assert np.ptp(starts, axis=0).max() > 0.01  # approach paths differ


def test_tiny_prior_covers_the_demos(tmp_path, recorded):
    _, motions, trajs = recorded
    cfg = PriorBuildConfig(gen=dataclasses.replace(GeneratorConfig(), num_sequences=48),
                           chunk_len=15, val_fraction=0.25)
    build_prior(cfg, tmp_path / "prior")
    joints = np.concatenate([np.asarray(t.actions)[:, :16] for t in trajs])
    rep = coverage_report(load_prior(tmp_path / "prior"), joints)
    assert rep["demo_nn_rad_median"] <= 1.25 * rep["prior_nn_rad_median"], rep


def test_bad_config_is_named():
    with pytest.raises(ValueError, match="durations"):
        DemonstratorConfig(durations=(1.0, 2.0))
    with pytest.raises(ValueError, match="abduction_noise_deg"):
        DemonstratorConfig(abduction_noise_deg=-1.0)
