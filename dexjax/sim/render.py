"""Offscreen pictures of the scene: a hand pose -> an RGB image.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when it is first imported: ``egl`` on a GPU
machine, ``osmesa`` (Debian's libosmesa6) on a CPU machine; dexjax.gl says which
one fits this machine; :func:`render_rgb` raises :class:`RenderUnavailable` with a one-line reason
when no offscreen context can be made.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import mujoco
import numpy as np

from dexjax import spaces
from dexjax.data.containers import load_npy
from dexjax.hand import model as hand_model
from dexjax.results import atomic_path
from dexjax.sim import scripted
from dexjax.sim.cenv import CEnv
from dexjax.sim.task import EnvConfig

POSES: tuple[str, ...] = ("grasp", "open")
"""Named poses: ``open`` is the scripted grasp's start (hand open, behind and above the cube);
``grasp`` is the physical state 1 s into the scripted grasp's hold (cube lifted in the hook)."""


class RenderUnavailable(RuntimeError):
    """No offscreen OpenGL context on this machine (the message says why, in one line)."""


def gl_backend_in_use() -> str:
    """The backend mujoco chose at import: 'egl', 'osmesa', 'glfw', ... or 'none'."""
    ctx = getattr(getattr(mujoco, "gl_context", None), "GLContext", None)
    if ctx is None:
        return "none"
    module = getattr(ctx, "__module__", "")
    for name in ("egl", "osmesa", "glfw", "cgl", "wgl"):
        if f".{name}" in module or module.endswith(name):
            return name
    return "none"


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """What to draw and from where.

    Attributes:
        pose: 'grasp', 'open' or a path to a .npy holding a [25] action or [T, 25] actions.
        frame: which row of a [T, 25] .npy to draw.
        camera: a camera of scene.xml ('front', 'side') or 'free' (azimuth, elevation, distance,
            lookat below).
        width, height: pixels.
        azimuth, elevation: degrees, free camera.
        distance: m, free camera.
        lookat: m, world point the free camera looks at.
        cube_pos: m, cube centre at the start.
    """

    pose: str = "grasp"
    frame: int = -1
    camera: str = "front"
    width: int = 960
    height: int = 720
    azimuth: float = 135.0
    elevation: float = -20.0
    distance: float = 0.6
    lookat: tuple[float, float, float] = (0.0, -0.05, 0.12)
    cube_pos: tuple[float, float, float] = (0.0, 0.0, 0.05)

    def __post_init__(self):
        if self.pose not in POSES and not self.pose.endswith(".npy"):
            raise ValueError(
                f"RenderConfig.pose is {self.pose!r}; expected one of {POSES} or a "
                "path to a .npy of 25-D actions"
            )
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 16 <= v <= 4096:
                raise ValueError(f"RenderConfig.{name} is {v!r}; expected 16..4096 pixels")
        if not (math.isfinite(self.distance) and self.distance > 0):
            raise ValueError(f"RenderConfig.distance is {self.distance!r}; expected > 0 m")
        if len(self.lookat) != 3 or len(self.cube_pos) != 3:
            raise ValueError("RenderConfig.lookat and cube_pos need 3 entries (x, y, z; m)")


def scene_env(m: mujoco.MjModel) -> CEnv:
    """The task's C environment on the scene model ``m``, without observation noise: the one path
    that places the hand and plays actions (dexjax.sim.cenv)."""
    return CEnv(EnvConfig(noise_scale=0.0), mj_model=m)


def kinematic_state(m: mujoco.MjModel, action: np.ndarray, cube_pos: np.ndarray) -> mujoco.MjData:
    """MjData with the hand placed (not simulated) at a 25-D action and the cube at cube_pos
    (CEnv.reset: joints, wrist, the coupled DIPs, then mj_forward)."""
    action = np.asarray(action, dtype=np.float64)
    spaces.check_action_shape(action)
    if not np.isfinite(action).all():
        raise ValueError("the action to draw holds NaN or inf")
    env = scene_env(m)
    env.reset(0, cube_pos=np.asarray(cube_pos, dtype=np.float64), start=action)
    return env.data


def load_pose_action(path: str | Path, frame: int = -1) -> np.ndarray:
    """A [25] action from a .npy file of one action [25] or a sequence [T, 25] (row ``frame``)."""
    a = load_npy(path)
    if a.ndim == 2:
        if not -a.shape[0] <= frame < a.shape[0]:
            raise ValueError(f"frame {frame} is outside the {a.shape[0]} actions in {path}")
        a = a[frame]
    spaces.check_action_shape(a, f"the array in {path}")
    if a.ndim != 1:
        raise ValueError(f"{path} holds shape {a.shape}; expected [25] or [T, 25]")
    return a


def pose_state(m: mujoco.MjModel, cfg: RenderConfig) -> mujoco.MjData:
    """The MjData to draw for ``cfg.pose``."""
    cube = np.asarray(cfg.cube_pos, dtype=np.float64)
    if cfg.pose == "open":
        return kinematic_state(m, np.asarray(scripted.scripted_grasp(cube)[0]), cube)
    if cfg.pose == "grasp":
        script = scripted.ScriptedGraspConfig()
        phase = scripted.phase_index(script)
        last = int(np.nonzero(phase == scripted.PHASES.index("hold"))[0][0] + script.fps)
        actions = np.asarray(scripted.scripted_grasp(cube, script))[: last + 1]
        env = scene_env(m)
        if abs(script.fps * env.cfg.ctrl_dt - 1.0) > 1e-9:
            raise ValueError(f"the script runs at {script.fps} fps but the env steps "
                             f"{env.cfg.ctrl_dt} s per action; expected the same rate")
        env.replay(actions, cube_pos=cube, start=actions[0])
        return env.data
    return kinematic_state(m, load_pose_action(cfg.pose, cfg.frame), cube)


def _camera(m: mujoco.MjModel, cfg: RenderConfig):
    if cfg.camera == "free":
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = cfg.lookat
        cam.distance = cfg.distance
        cam.azimuth = cfg.azimuth
        cam.elevation = cfg.elevation
        return cam
    if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cfg.camera) < 0:
        names = [m.camera(i).name for i in range(m.ncam)]
        raise ValueError(
            f"no camera {cfg.camera!r} in the scene; expected 'free' or one of {names}"
        )
    return cfg.camera


def render_rgb(m: mujoco.MjModel, d: mujoco.MjData, cfg: RenderConfig) -> np.ndarray:
    """[H, W, 3] uint8 image of the state ``d`` seen by ``cfg``'s camera.

    Raises:
        RenderUnavailable: if no offscreen OpenGL context can be created here.
    """
    camera = _camera(m, cfg)
    if cfg.width > m.vis.global_.offwidth or cfg.height > m.vis.global_.offheight:
        raise ValueError(
            f"{cfg.width}x{cfg.height} exceeds the scene's offscreen buffer "
            f"{m.vis.global_.offwidth}x{m.vis.global_.offheight}"
        )
    try:
        renderer = mujoco.Renderer(m, height=cfg.height, width=cfg.width)
    except Exception as e:  # any GL failure: missing library, no display, no device
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise RenderUnavailable(
            f"no offscreen OpenGL context (MUJOCO_GL backend {gl_backend_in_use()!r}): {reason}. "
            "Use MUJOCO_GL=egl on a GPU machine or install libosmesa6 and use MUJOCO_GL=osmesa."
        ) from e
    try:
        renderer.update_scene(d, camera=camera)
        return renderer.render().copy()
    finally:
        renderer.close()


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an [H, W, 3] uint8 RGB image as PNG (OpenCV), atomically; returns the path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[..., ::-1])):
            raise OSError(f"could not write {path}")
    return path


def render_pose(cfg: RenderConfig, out: str | Path) -> Path:
    """Draw ``cfg.pose`` in the scene and write it to ``out`` (PNG)."""
    m = hand_model.load_scene_mjmodel()
    return save_png(out, render_rgb(m, pose_state(m, cfg), cfg))
