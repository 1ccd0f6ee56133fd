"""The C MuJoCo task (dexjax.sim.cenv) and the shared task definition (dexjax.sim.task)."""

import dataclasses

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scripted_replay import rollout_mujoco

from dexjax import schema as S
from dexjax.hand.model import load_scene_mjmodel
from dexjax.sim.cenv import CEnv
from dexjax.sim.scripted import ScriptedGraspConfig, scripted_grasp
from dexjax.sim.task import EnvConfig
from dexjax.spaces import quat_to_rot6d, rot6d_to_matrix, rot6d_to_quat


@pytest.fixture(scope="module")
def env():
    return CEnv(EnvConfig())


def test_numpy_rotation_conversions_match_jax_and_mujoco():
    """The conversions CEnv uses (dexjax.spaces with xp=numpy) agree with the JAX ones MJX uses
    and with MuJoCo's own mju_mat2Quat / mju_quat2Mat (an independent reference)."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        r6 = rng.normal(size=6)
        q = rot6d_to_quat(r6, xp=np)
        ref = np.asarray(rot6d_to_quat(jnp.asarray(r6)), float)
        assert abs(abs(q @ ref) - 1) < 1e-6
        mj_q = np.zeros(4)
        mujoco.mju_mat2Quat(mj_q, rot6d_to_matrix(r6, xp=np).reshape(-1))
        assert abs(abs(q @ mj_q) - 1) < 1e-12
        assert q[0] >= 0
        back = quat_to_rot6d(q, xp=np)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, q)
        np.testing.assert_allclose(back, np.concatenate([mat.reshape(3, 3)[:, 0],
                                                         mat.reshape(3, 3)[:, 1]]), atol=1e-12)
        np.testing.assert_allclose(rot6d_to_quat(back, xp=np), q, atol=1e-9)


def test_reset_places_hand_and_cube(env):
    lo, hi = env.start_region
    for seed in range(5):
        env.reset(seed)
        robot, obj = env.measure()
        assert np.all(obj[:2] >= lo) and np.all(obj[:2] <= hi)
        assert obj[2] == pytest.approx(env.cube_rest[2])
        np.testing.assert_allclose(robot, env._start, atol=1e-9)
    env.reset(0, cube_pos=np.array([0.01, 0.02, 0.05]))
    np.testing.assert_allclose(env.measure()[1][:3], [0.01, 0.02, 0.05])


def test_replay_matches_the_scripted_reference_rollout(env):
    """The env's action path (ctrl, mocap) equals tests/scripted_replay.rollout_mujoco, written
    separately."""
    cube = np.array([0.01, -0.01, 0.05])
    cfg = ScriptedGraspConfig(hold_s=0.5)
    actions = np.asarray(scripted_grasp(cube, cfg), float)
    cube_ref, _ = rollout_mujoco(load_scene_mjmodel(), actions, cube)
    env.reset(0, cube_pos=cube, start=actions[0])
    track = []
    for a in actions:
        env.step(a)
        track.append(env.measure()[1][:3])
    np.testing.assert_allclose(np.array(track), cube_ref, atol=1e-9)
    m = env.metrics()
    assert m[S.LIFTED] and not m[S.NAN]
    assert env.max_lift == pytest.approx(cube_ref[:, 2].max() - cube[2], abs=1e-9)


def test_metrics_success_and_goal():
    cube = np.array([0.0, 0.0, 0.05])
    actions = np.asarray(scripted_grasp(cube, ScriptedGraspConfig(hold_s=0.5)), float)
    probe = CEnv(EnvConfig())
    probe.replay(actions, cube_pos=cube, start=actions[0])
    final = probe.measure()[1][:3]
    near = CEnv(EnvConfig(goal_pos=tuple(float(x) for x in final + [0.02, 0, 0])))
    _, _, m = near.replay(actions, cube_pos=cube, start=actions[0])
    assert m[S.SUCCESS] and m[S.FINAL_DIST] == pytest.approx(0.02, abs=1e-9)
    far = CEnv(EnvConfig(goal_pos=tuple(float(x) for x in final + [0.2, 0, 0])))
    _, _, m = far.replay(actions, cube_pos=cube, start=actions[0])
    assert not m[S.SUCCESS] and m[S.FINAL_DIST] == pytest.approx(0.2, abs=1e-9)
    still = np.repeat(actions[:1], 20, axis=0)  # never lifted
    _, _, m = near.replay(still, cube_pos=cube, start=actions[0])
    assert not m[S.LIFTED] and not m[S.SUCCESS]


def test_nan_is_flagged(env):
    env.reset(0)
    a = env._start.copy()
    a[16] = np.nan
    env.step(a)
    assert env.metrics()[S.NAN] and not env.metrics()[S.SUCCESS]


def test_observation_noise_fixed_per_step_and_scaled():
    env = CEnv(EnvConfig(noise_scale=1.0))
    env.reset(3)
    o1, o2 = env.observe(), env.observe()
    np.testing.assert_array_equal(o1[0], o2[0])
    clean = env.measure()
    assert 0 < np.abs(o1[0][:16] - clean[0][:16]).max() < np.radians(2) * 6
    env.step(env._start)
    assert not np.array_equal(env.observe()[0] - env.measure()[0], o1[0] - clean[0])
    quiet = CEnv(EnvConfig(noise_scale=0.0))
    quiet.reset(3)
    np.testing.assert_array_equal(quiet.observe()[0], quiet.measure()[0])


def test_timestep_and_config_validation():
    env = CEnv(EnvConfig(substeps=4))
    assert env.model.opt.timestep == pytest.approx(1 / 120)
    for bad in (dict(substeps=0), dict(ctrl_dt=-1.0), dict(noise_scale=-0.1),
                dict(goal_pos=(0.0, 1.0)), dict(start_action=(0.0,) * 24),
                dict(cube_range=(-0.01, 0.01)), dict(success_threshold=0.0)):
        with pytest.raises(ValueError, match="EnvConfig"):
            EnvConfig(**bad)
    with pytest.raises(ValueError, match="action has shape"):
        CEnv(EnvConfig()).step(np.zeros(24))


def test_missing_scene_names_are_reported():
    m = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
    with pytest.raises(ValueError, match="no joint named 'thumb_cmc'"):
        CEnv(EnvConfig(), mj_model=m)


def test_frozen_config():
    with pytest.raises(dataclasses.FrozenInstanceError):
        EnvConfig().substeps = 3
