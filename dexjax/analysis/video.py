"""Episodes as mp4 videos: replayed in C MuJoCo, drawn offscreen, captioned, encoded.

An episode is a dexjax.analysis.rollouts.Rollout with executed actions (an evaluation's kept
episode, or a demo): it is replayed open loop from its start action with the cube at its start
(``dexjax.sim.cenv.CEnv``, which reproduces a C-MuJoCo episode exactly), and frame t shows the
scene *before* action t, the state the policy saw (so a video of T actions has T frames, one per
row of a LeRobot dataset's episode).

Frames are drawn with MuJoCo's offscreen renderer (MUJOCO_GL: egl on a GPU machine, osmesa on a
CPU machine, dexjax.gl), shadows and reflections off (a software renderer draws ~7x faster), the
caption with OpenCV, and the mp4 (H.264, yuv420p) is encoded by imageio-ffmpeg (an ffmpeg binary
in a wheel): the optional extra ``dexjax[video]``, imported only where a video is written. Every
file is written atomically.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import warnings
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import mujoco
import numpy as np

from dexjax import schema as S
from dexjax.analysis.rollouts import load_rollout
from dexjax.hand.model import load_scene_mjmodel
from dexjax.results import atomic_path
from dexjax.sim.cenv import CEnv
from dexjax.sim.render import RenderUnavailable, gl_backend_in_use

INSTALL_VIDEO = "pip install 'dexjax[video]' (imageio-ffmpeg)"
INSTALL_GL = ("apt-get install libosmesa6 and set MUJOCO_GL=osmesa (CPU), or MUJOCO_GL=egl on an "
              "NVIDIA GPU machine")


@dataclasses.dataclass(frozen=True)
class VideoConfig:
    """How episodes are drawn.

    Attributes:
        width, height: pixels; even (H.264 in yuv420p halves both for colour).
        camera: a camera of the scene ('front', 'side').
    """

    width: int = 320
    height: int = 240
    camera: str = "front"

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 16 <= v <= 2048 and v % 2 == 0):
                raise ValueError(f"VideoConfig.{name} is {v!r}; expected an even number of "
                                 "pixels in 16..2048")


@dataclasses.dataclass(frozen=True)
class Replay:
    """An episode replayed: the clean measurements before each action and how it ended.

    Attributes:
        robot_state: [T, 25] (dexjax.spaces layout) before each action.
        object_pose: [T, 7] m + quaternion (w, x, y, z) before each action.
        metrics: CEnv.metrics() after the last action (final_dist_m, lifted, success, nan).
    """

    robot_state: np.ndarray
    object_pose: np.ndarray
    metrics: dict


def check_video_writer() -> None:
    """Raise RuntimeError, one line naming the extra to install, unless imageio-ffmpeg (the
    ffmpeg binary and its frame pipe) imports."""
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError as e:
        raise RuntimeError(f"cannot write mp4 videos: {e.name} is not installed; "
                           f"{INSTALL_VIDEO}") from e


def video_unavailable(cfg: VideoConfig = VideoConfig()) -> str | None:
    """Why no video can be made here, in one line (what to install), or None when one can: the
    mp4 writer imports and an offscreen OpenGL context of cfg's size opens on the scene."""
    try:
        check_video_writer()
        FrameRenderer(load_scene_mjmodel(), cfg).close()
    except (RuntimeError, RenderUnavailable) as e:
        return str(e)
    return None


class FrameRenderer:
    """Draws a C model's current state: ``renderer(data)`` -> [height, width, 3] uint8.

    The OpenGL context is made here, so a machine without OpenGL fails at once with
    dexjax.sim.render.RenderUnavailable (one line: what to install), not halfway through a video.
    ``close()`` (or ``with``) frees it.
    """

    def __init__(self, model, cfg: VideoConfig = VideoConfig()):
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cfg.camera) < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"VideoConfig.camera is {cfg.camera!r}; expected one of {names}")
        self.cfg = cfg
        try:
            self._renderer = mujoco.Renderer(model, height=cfg.height, width=cfg.width)
        except Exception as e:  # any GL failure: missing library, no display, no device
            reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise RenderUnavailable(
                f"no offscreen OpenGL context (MUJOCO_GL backend {gl_backend_in_use()!r}: "
                f"{reason}); {INSTALL_GL}") from e

    def __call__(self, data) -> np.ndarray:
        self._renderer.update_scene(data, camera=self.cfg.camera)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
            self._renderer.scene.flags[flag] = False
        return self._renderer.render().copy()

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> "FrameRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def replay_steps(env, actions: np.ndarray, cube_pos: np.ndarray, start: np.ndarray | None,
                 seed: int = 0, render: FrameRenderer | None = None) -> Iterator[tuple]:
    """Replay ``actions`` [T, 25] open loop on ``env`` (a dexjax.sim.cenv.CEnv) from ``start``
    [25] (None: the task's) with the cube at ``cube_pos`` [3] m. Yields, before each action t,
    (frame [H, W, 3] uint8 drawn by ``render`` or None without one, robot_state [25],
    object_pose [7]); once exhausted, ``env.metrics()`` tells how the episode ended."""
    env.reset(int(seed), cube_pos=np.asarray(cube_pos, float), start=start)
    for a in np.asarray(actions, float):
        robot, obj = env.measure()
        yield (None if render is None else render(env.data)), robot, obj
        env.step(a)


def replay(env, actions: np.ndarray, cube_pos: np.ndarray, start: np.ndarray | None,
           seed: int = 0) -> Replay:
    """``replay_steps`` without drawing: the measurements before each action and the metrics."""
    steps = list(replay_steps(env, actions, cube_pos, start, seed))
    return Replay(np.stack([s[1] for s in steps]), np.stack([s[2] for s in steps]),
                  env.metrics())


def episode_caption(label: str, outcome: dict[str, Any], head: str | None = None,
                    noise: float | None = None) -> str:
    """One line: ``"<label> | head <head> | noise <noise> | success, 12 mm from the goal"``.

    outcome: ``success`` (bool) and optionally ``final_distance_m`` (m, the kept episode's
    ``dexjax.schema.ROLLOUT_FINAL_DIST``), ``passed`` (a demo's
    validation, False adds "failed validation")."""
    parts = [label]
    if head is not None:
        parts.append(f"head {head}")
    if noise is not None:
        parts.append(f"noise {noise:g}")
    if outcome.get("passed") is False:
        parts.append("failed validation")
    result = "success" if outcome.get(S.SUCCESS) else "failure"
    dist = outcome.get(S.ROLLOUT_FINAL_DIST)
    if dist is not None and math.isfinite(float(dist)):
        result += f", {1000 * float(dist):.0f} mm from the goal"
    parts.append(result)
    return " | ".join(parts)


def draw_caption(frame: np.ndarray, text: str) -> np.ndarray:
    """A copy of ``frame`` [H, W, 3] uint8 with ``text`` in white on a dark band along its
    bottom, the font shrunk until the line fits the width."""
    frame = np.array(frame, dtype=np.uint8, copy=True)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"frame has shape {frame.shape}; expected [H, W, 3]")
    h, w = frame.shape[:2]
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.5
    while scale > 0.2 and cv2.getTextSize(text, font, scale, 1)[0][0] > w - 8:
        scale -= 0.02
    (_, th), base = cv2.getTextSize(text, font, scale, 1)
    band = th + base + 6
    frame[h - band:] = (0.35 * frame[h - band:]).astype(np.uint8)
    cv2.putText(frame, text, (4, h - base - 3), font, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return frame


def write_mp4(path: str | Path, frames: Iterable[np.ndarray], fps: float) -> int:
    """Encode ``frames`` (each [H, W, 3] uint8, H and W even, all the same size) as an H.264 mp4
    (yuv420p) at ``fps``, atomically (dexjax.results.atomic_path); frames are streamed, never
    all held. Returns the number of frames written. ValueError naming the frame when a size
    differs or is odd, or when there are none."""
    check_video_writer()
    import imageio_ffmpeg

    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps is {fps!r}; expected a positive number of frames per second")
    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise ValueError(f"{path}: no frames to write")
    size = np.shape(first)
    if len(size) != 3 or size[2] != 3 or size[0] % 2 or size[1] % 2:
        raise ValueError(f"{path}: frame 0 has shape {size}; expected [H, W, 3] with H and W "
                         "even")
    count = 0
    with atomic_path(path) as tmp:
        writer = imageio_ffmpeg.write_frames(str(tmp), (size[1], size[0]), fps=fps,
                                             codec="libx264", pix_fmt_out="yuv420p",
                                             macro_block_size=1, ffmpeg_log_level="error")
        with warnings.catch_warnings():  # JAX warns on any fork; ffmpeg is exec'd at once
            warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
            writer.send(None)  # start ffmpeg
        try:
            for frame in itertools.chain([first], frames):
                if np.shape(frame) != size:
                    raise ValueError(f"{path}: frame {count} has shape {np.shape(frame)}; "
                                     f"expected {size} like frame 0")
                writer.send(np.ascontiguousarray(frame, dtype=np.uint8))
                count += 1
        finally:
            writer.close()
    return count


def episode_video(path: str | Path, env, rollout, caption: str,
                  cfg: VideoConfig = VideoConfig(), render: FrameRenderer | None = None) -> Path:
    """Replay ``rollout`` (a dexjax.analysis.rollouts.Rollout with actions and cube_pos) on
    ``env`` (a CEnv of the rollout's task) and write it to ``path`` (mp4, ``rollout.fps``) with
    ``caption`` on every frame. ``render`` reuses a FrameRenderer of ``env.model``."""
    if rollout.actions is None:
        raise ValueError(f"rollout {rollout.label!r} has no actions; expected executed actions "
                         "[T, 25] with cube_pos [3] to replay")
    own = render is None
    render = FrameRenderer(env.model, cfg) if own else render
    try:
        steps = replay_steps(env, rollout.actions, rollout.cube_pos, rollout.start,
                             int(rollout.meta.get(S.SEED, 0) or 0), render)
        write_mp4(path, (draw_caption(f, caption) for f, _, _ in steps), rollout.fps)
    finally:
        if own:
            render.close()
    return Path(path)


def pick_mixed(outcomes: Sequence[bool], k: int) -> list[int]:
    """Indices of ``k`` episodes (all when there are fewer), successes and failures in turn
    (first success, first failure, second success, ...), topped up from whichever kind is left;
    returned in that order. outcomes: one success flag per episode."""
    if k < 0:
        raise ValueError(f"k is {k}; expected >= 0 episodes")
    wins = [i for i, s in enumerate(outcomes) if s]
    losses = [i for i, s in enumerate(outcomes) if not s]
    order = [i for pair in zip(wins, losses) for i in pair]
    n = min(len(wins), len(losses))
    order += wins[n:] + losses[n:]
    return order[:k]


def rollout_caption(rollout) -> str:
    """The caption of a dexjax.analysis.rollouts.Rollout from its meta: label, head (the
    policy's config name), noise and outcome (``episode_caption``)."""
    noise = rollout.meta.get(S.ROLLOUT_NOISE)
    return episode_caption(rollout.label, rollout.meta, head=rollout.meta.get(S.ROLLOUT_POLICY),
                           noise=None if noise is None else float(noise))


def rollout_videos(rollouts: Sequence, out_dir: str | Path,
                   cfg: VideoConfig = VideoConfig()) -> list[Path]:
    """One captioned mp4 per rollout (``<out_dir>/<label>.mp4``, '/' in a label becoming '_'),
    each replayed in C MuJoCo on its task (``rollout.env_cfg``, default EnvConfig()).

    Raises dexjax.sim.render.RenderUnavailable (one line: what to install) where no offscreen
    OpenGL context opens, RuntimeError where the mp4 writer is missing."""
    check_video_writer()
    paths, envs = [], {}
    for r in rollouts:
        key = r.env_cfg
        if key not in envs:
            envs[key] = CEnv(key) if key is not None else CEnv()
        path = Path(out_dir) / f"{r.label.replace('/', '_').replace(' ', '_')}.mp4"
        paths.append(episode_video(path, envs[key], r, rollout_caption(r), cfg))
    return paths


def evaluation_rollouts(run_dir: str | Path, config: str, env_cfg: Any = None) -> list:
    """The episodes an evaluation kept, ``<run_dir>/rollouts/<config>_ep<i>.npz``, in episode
    order, each labelled ``episode <i>`` with the task ``env_cfg``."""
    found = []
    for p in Path(run_dir, "rollouts").glob(f"{config}_ep*.npz"):
        r = load_rollout(p)
        r.label, r.env_cfg = f"{config} episode {r.meta.get(S.EPISODE, p.stem)}", env_cfg
        found.append(r)
    return sorted(found, key=lambda r: int(r.meta.get(S.EPISODE, 0)))

