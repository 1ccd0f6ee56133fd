"""The scripted open-loop hook grasp lifts the handle cube 10 cm and holds it, in C MuJoCo and MJX.

This is the proof that the assets can do the task; if it fails, fix the model, not the test.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scripted_replay as replay
from mjx_batch import CFG, N_GRASP, N_RANDOM, cube_starts, run_batch

from dexjax import spaces
from dexjax.hand import model as M
from dexjax.sim import scripted as S

REST_Z = 0.05


def check_lift(cube_track, start):
    """The cube stayed down until the lift, rose >= 9 cm and stayed up through the hold."""
    phase = S.phase_index(CFG)
    rise = cube_track[:, 2] - start[2]
    assert np.isfinite(cube_track).all()
    assert np.abs(rise[phase <= S.PHASES.index("close")]).max() < 0.005
    hold = phase == S.PHASES.index("hold")
    assert rise[hold].min() > 0.09, rise[hold].min()
    assert rise[-1] < 0.13
    # Held, not swinging or slipping out: little horizontal drift during the hold.
    drift = np.linalg.norm(cube_track[hold, :2] - cube_track[hold][0, :2], axis=1).max()
    assert drift < 0.02


def test_script_shape_jit_vmap_and_validation():
    a = S.scripted_grasp(jnp.array([0.0, 0.0, REST_Z]))
    assert a.shape == (CFG.num_frames, 25)
    assert CFG.num_frames == round(sum(CFG.durations) * 30) + 1
    np.testing.assert_allclose(jax.jit(S.scripted_grasp)(jnp.array([0.0, 0.0, REST_Z])), a,
                               atol=1e-6)  # fmt: skip
    starts = jnp.asarray(cube_starts(3, seed=0))
    batch = jax.vmap(S.scripted_grasp)(starts)
    np.testing.assert_allclose(batch[1], S.scripted_grasp(starts[1]), atol=1e-6)
    # Shifting the cube shifts the wrist path and nothing else.
    shift = np.asarray(batch[1] - batch[0])
    np.testing.assert_allclose(shift[:, spaces.WRIST_POS], np.broadcast_to(
        np.asarray(starts[1] - starts[0]), (CFG.num_frames, 3)), atol=1e-6)  # fmt: skip
    np.testing.assert_allclose(shift[:, spaces.HAND], 0.0, atol=1e-7)
    np.testing.assert_allclose(shift[:, spaces.WRIST_ROT6D], 0.0, atol=1e-7)
    with pytest.raises(ValueError, match="cube_pos has shape"):
        S.scripted_grasp(jnp.zeros(2))
    with pytest.raises(ValueError, match="lift_s"):
        S.ScriptedGraspConfig(lift_s=0.0)


def test_scripted_grasp_lifts_the_cube_in_c_mujoco():
    m = M.load_scene_mjmodel()
    for start in cube_starts(3, seed=1):
        cube, _ = replay.rollout_mujoco(m, np.asarray(S.scripted_grasp(start)), start)
        check_lift(cube, start)


# slow (70 s on a 2-core CPU, MJX compile): the C-MuJoCo grasp test runs by default, and tests/test_sim_env.py checks MJX against C MuJoCo
@pytest.mark.slow
def test_scripted_grasp_lifts_the_cube_in_mjx():
    """Four cube starts, one MJX batch (shared with tests/test_scene.py, see mjx_batch.py)."""
    r = run_batch()
    for b in range(N_RANDOM, N_RANDOM + N_GRASP):
        check_lift(r["cube"][b], r["cube_start"][b])
