"""The pick-and-place scene in C MuJoCo and MJX: loads, stays finite, and the two agree."""

import mujoco
import numpy as np
import pytest
import scripted_replay as replay
from mjx_batch import CFG, N_RANDOM, REST, random_actions, run_batch
from mujoco import mjx

from dexjax import spaces
from dexjax.hand import model as M
from dexjax.sim import scripted as S

CUBE = REST


@pytest.fixture(scope="module")
def m():
    return M.load_scene_mjmodel()


@pytest.fixture(scope="module")
def mjx_run():
    """MJX on N_RANDOM = 8 worlds of random in-range controls (tests/mjx_batch.py)."""
    r = run_batch()
    return r["actions"][:N_RANDOM], r["cube"][:N_RANDOM], r["qpos"][:N_RANDOM]


def test_scene_names_and_mjx_load(m):
    for body in ("palm", "cube", "wrist_mocap"):
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body) >= 0
    assert m.body_mocapid[m.body("wrist_mocap").id] == 0
    assert m.site("goal").id >= 0
    assert m.jnt_type[m.joint("palm_free").id] == mujoco.mjtJoint.mjJNT_FREE
    assert m.jnt_type[m.joint("cube_free").id] == mujoco.mjtJoint.mjJNT_FREE
    assert [m.actuator(i).name for i in range(m.nu)] == list(spaces.HAND_JOINTS)
    assert 0.1 <= m.body("cube").subtreemass[0] <= 0.3
    mx = mjx.put_model(m)
    assert mx.nq == m.nq == 34


def test_weld_drives_the_palm_onto_the_mocap_pose(m):
    """The wrist part of an action is the palm's world pose: after settling the palm sits on the
    mocap pose (relpose identity), within the sag of the soft weld."""
    a = np.array(S.scripted_grasp(CUBE, CFG)[0])
    a[spaces.WRIST_POS] += [0.03, -0.02, 0.05]
    d = replay.initial_state_mujoco(m, np.asarray(S.scripted_grasp(CUBE, CFG)[0]), CUBE)
    d.mocap_pos[0] = a[spaces.WRIST_POS]
    mujoco.mj_step(m, d, nstep=480)
    np.testing.assert_allclose(d.body("palm").xpos, a[spaces.WRIST_POS], atol=1e-3)
    np.testing.assert_allclose(np.abs(d.body("palm").xquat @ d.mocap_quat[0]), 1.0, atol=1e-5)


def test_c_mujoco_500_steps_random_controls_no_nan(m):
    actions = random_actions(m, N_RANDOM, seed=0)
    n_frames = 63  # 63 frames x 8 substeps = 504 physics steps
    for b in range(N_RANDOM):
        _, qpos = replay.rollout_mujoco(m, actions[b, :n_frames], CUBE)
        assert np.isfinite(qpos).all()
        assert np.abs(qpos).max() < 10.0


def test_mjx_batch_of_8_random_controls_no_nan(mjx_run):
    _, _, qpos = mjx_run
    assert qpos.shape[0] == 8 and qpos.shape[2] == 34 and qpos.shape[1] * 8 >= 500
    assert np.isfinite(qpos).all()
    assert np.abs(qpos).max() < 10.0


def test_mjx_agrees_with_c_mujoco_after_56_steps(m, mjx_run):
    """Same start, same controls: qpos after 7 control frames = 56 physics steps (>= 50).

    Tolerances, per kind of coordinate: positions (palm, cube) 1e-6 m, quaternions 2e-5, hinge
    angles 2e-4 rad. MJX runs in float32 (eps 1.2e-7), C MuJoCo in float64, with the same
    Newton solver settings (C converges in 1-2 of its 6 iterations here, so the iteration cap
    is not a source of difference). Measured on these 8 worlds: positions <= 3e-8 m,
    quaternions <= 2e-6, hinges <= 3e-5 rad; the hinges are the largest because random targets
    slam the thumb into the fingers, and a contact that starts one step earlier or later in
    float32 changes the impulse. The bounds keep a ~8x margin over that and are still far
    below the task's observation noise (5 mm, 2 deg = 0.035 rad), so the two backends are
    interchangeable for it; a real modelling difference (a lost contact, a wrong sign) shows up
    as 1e-3 and more. (Rounding the float64 inputs to float32 and rerunning C MuJoCo moves qpos
    by only 1e-12: the gap is float32 arithmetic all along, not chaotic growth of input error.)
    """
    actions, _, qpos_mjx = mjx_run
    pq, cq = m.jnt_qposadr[m.joint("palm_free").id], m.jnt_qposadr[m.joint("cube_free").id]
    pos = np.r_[pq : pq + 3, cq : cq + 3]
    quat = np.r_[pq + 3 : pq + 7, cq + 3 : cq + 7]
    hinge = np.setdiff1d(np.arange(m.nq), np.r_[pos, quat])
    frame = 6  # qpos after frame index 6 = 7 frames
    for b in range(N_RANDOM):
        _, qpos_c = replay.rollout_mujoco(m, actions[b, : frame + 1], CUBE)
        err = np.abs(qpos_mjx[b, frame] - qpos_c[frame])
        assert err[pos].max() < 1e-6, (b, err[pos].max())
        assert err[quat].max() < 2e-5, (b, err[quat].max())
        assert err[hinge].max() < 2e-4, (b, err[hinge].max())
