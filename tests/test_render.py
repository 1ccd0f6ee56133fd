"""`dexjax render` and dexjax.sim.render: pictures where OpenGL works, a clear refusal where not."""

import os
import subprocess
import sys

import numpy as np
import pytest
import scripted_replay as replay

from dexjax import spaces
from dexjax.hand import model as M
from dexjax.sim import render as R
from dexjax.sim import scripted as S


def _can_render() -> bool:
    try:
        R.render_rgb(M.load_scene_mjmodel(), R.pose_state(M.load_scene_mjmodel(),
                     R.RenderConfig(pose="open")), R.RenderConfig(width=32, height=24))  # fmt: skip
        return True
    except R.RenderUnavailable:
        return False


def test_config_validation():
    with pytest.raises(ValueError, match="RenderConfig.pose"):
        R.RenderConfig(pose="wave")
    with pytest.raises(ValueError, match="RenderConfig.width"):
        R.RenderConfig(width=0)


def test_open_pose_places_the_hand_at_the_action(tmp_path):
    m = M.load_scene_mjmodel()
    d = R.pose_state(m, R.RenderConfig(pose="open"))
    a = np.asarray(S.scripted_grasp(np.array([0.0, 0.0, 0.05]))[0])
    np.testing.assert_allclose(d.body("palm").xpos, a[spaces.WRIST_POS], atol=1e-9)
    # A .npy sequence: row `frame` is drawn.
    path = tmp_path / "actions.npy"
    seq = np.stack([a, a + np.r_[np.zeros(16), 0.05, 0, 0, np.zeros(6)]])
    np.save(path, seq)
    d2 = R.pose_state(m, R.RenderConfig(pose=str(path), frame=1))
    np.testing.assert_allclose(d2.body("palm").xpos, seq[1, spaces.WRIST_POS], atol=1e-9)
    np.save(path, np.zeros(24))
    with pytest.raises(ValueError, match="expected"):
        R.pose_state(m, R.RenderConfig(pose=str(path)))


def test_grasp_pose_is_the_scripted_grasp_played_by_an_independent_replay():
    """The 'grasp' state (played through CEnv) equals tests/scripted_replay's C MuJoCo replay of
    the same actions, and the cube hangs lifted in the hook."""
    m = M.load_scene_mjmodel()
    cfg = R.RenderConfig(pose="grasp")
    d = R.pose_state(m, cfg)
    script = S.ScriptedGraspConfig()
    last = int(np.nonzero(S.phase_index(script) == S.PHASES.index("hold"))[0][0] + script.fps)
    cube = np.asarray(cfg.cube_pos)
    actions = np.asarray(S.scripted_grasp(cube, script))[: last + 1]
    ref = replay.initial_state_mujoco(m, actions[0], cube)
    replay.play_mujoco(m, ref, actions, script.fps)
    np.testing.assert_allclose(d.qpos, ref.qpos, atol=1e-9)
    assert d.body("cube").xpos[2] > cube[2] + 0.05


@pytest.mark.skipif(not _can_render(), reason="no offscreen OpenGL here (install libosmesa6)")
def test_render_grasp_png(tmp_path):
    import cv2

    cfg = R.RenderConfig(pose="grasp", width=160, height=120)
    out = R.render_pose(cfg, tmp_path / "grasp.png")
    img = cv2.imread(str(out))
    assert img.shape == (120, 160, 3)
    assert img.std() > 10  # not a blank frame


def test_command_refuses_cleanly_without_opengl(tmp_path):
    """GLFW without a display cannot render offscreen: one line on stderr, exit code 3."""
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    env["MUJOCO_GL"] = "glfw"
    proc = subprocess.run(
        [sys.executable, "-m", "dexjax.cli", "render", "--pose", "open", "--out",
         str(tmp_path / "x.png")],
        env=env, capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert proc.returncode == 3, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("dexjax render:")]
    assert len(lines) == 1 and "cannot render" in lines[0]
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "x.png").exists()
