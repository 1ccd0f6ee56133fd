"""Saved episodes of a results folder, and frames of them for the rollout viewer.

An evaluation run may keep a few episodes as ``<run>/rollouts/<label>.npz``, each holding either
  qpos     [T, nq]  the simulator's qpos after each control step (rendered as is), or
  actions  [T, 25]  the executed actions, with cube_pos [3] m (the cube's start) and optionally
                    start [25] (the start action) and seed: replayed open loop in C MuJoCo
                    (``dexjax.sim.cenv.CEnv``), which reproduces a C-MuJoCo episode exactly,
plus optional scalars, the keys ``dexjax.schema.ROLLOUT_META``: fps (default 30), policy (the
evaluation's config), noise_scale, seed, episode, success, final_distance_m. Demonstrations
(``dexjax.data.containers.Demo`` files of a demos run) are replayed the same way when no episode
was kept.

Rendering goes through ``dexjax.sim.render.render_rgb`` on the task scene.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from dexjax import schema as S
from dexjax.analysis.results import Results, Run
from dexjax.configs import from_dict
from dexjax.data.containers import Demo, load
from dexjax.sim.cenv import CEnv
from dexjax.sim.demos import read_index
from dexjax.sim.render import RenderConfig, render_rgb
from dexjax.sim.task import EnvConfig, load_task_mjmodel
from dexjax.spaces import OBJ_POS


@dataclass
class Rollout:
    """One episode to show. Exactly one of qpos / actions is set.

    Attributes:
      label: a short name (the file stem).
      qpos: [T, nq] simulator states after each control step, or None.
      actions: [T, 25] executed actions, or None.
      cube_pos: [3] m, the cube's start (with actions).
      start: [25] the start action (with actions), or None for the task's.
      fps: control steps per second.
      meta: policy, noise_scale, seed, episode, success, final_distance_m where known.
      env_cfg: the ``dexjax.sim.EnvConfig`` to replay actions with (None: the default one).
    """

    label: str
    qpos: np.ndarray | None = None
    actions: np.ndarray | None = None
    cube_pos: np.ndarray | None = None
    start: np.ndarray | None = None
    fps: float = 30.0
    meta: dict = field(default_factory=dict)
    env_cfg: Any = None

    @property
    def num_steps(self) -> int:
        return len(self.qpos if self.qpos is not None else self.actions)


def _scalar(v: np.ndarray) -> Any:
    v = np.asarray(v)
    return v.item() if v.ndim == 0 else v.tolist()


def load_rollout(path: str | Path) -> Rollout:
    """One ``rollouts/<label>.npz`` (module docstring).

    Raises:
      ValueError: the file has neither qpos nor actions with cube_pos, or bad shapes.
    """
    path = Path(path)
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    meta = {k: _scalar(data[k]) for k in S.ROLLOUT_META if k in data}
    fps = float(meta.pop(S.FPS, 30.0))
    if "qpos" in data:
        qpos = np.asarray(data["qpos"], float)
        if qpos.ndim != 2 or len(qpos) == 0:
            raise ValueError(f"{path}: qpos has shape {qpos.shape}, expected [T >= 1, nq]")
        return Rollout(path.stem, qpos=qpos, fps=fps, meta=meta)
    if "actions" in data and "cube_pos" in data:
        actions = np.asarray(data["actions"], float)
        if actions.ndim != 2 or actions.shape[1] != 25 or len(actions) == 0:
            raise ValueError(f"{path}: actions have shape {actions.shape}, expected [T >= 1, 25]")
        start = np.asarray(data["start"], float) if "start" in data else None
        return Rollout(path.stem, actions=actions, cube_pos=np.asarray(data["cube_pos"], float),
                       start=start, fps=fps, meta=meta)
    raise ValueError(f"{path} holds {sorted(data)}: expected 'qpos' [T, nq], or 'actions' "
                     "[T, 25] with 'cube_pos' [3]")


def _env_config(data: Any) -> Any:
    """The EnvConfig an evaluation run saved in its config.json ("env"), or None."""
    if not isinstance(data, dict):
        return None
    return from_dict(EnvConfig, data)


def find_rollouts(results: Results) -> list[Rollout]:
    """Every ``rollouts/*.npz`` of every run (label prefixed by the run's name when not '.'),
    each with the run's task config (config.json "env") for replays."""
    found = []
    for run in results.runs:
        files = sorted((run.path / "rollouts").glob("*.npz"))
        env_cfg = _env_config(run.config.get("env")) if files else None
        for p in files:
            r = load_rollout(p)
            r.env_cfg = env_cfg
            if run.name != ".":
                r.label = f"{run.name}/{r.label}"
            found.append(r)
    return found


def pick_success_failure(rollouts: Sequence[Rollout]) -> dict[str, Rollout]:
    """The first successful and the first failed rollout (by their ``success`` meta), labelled
    ``"success: <label>"`` / ``"failure: <label>"``; either is absent when there is none."""
    picked = {}
    for want, name in ((True, "success"), (False, "failure")):
        hit = next((r for r in rollouts
                    if S.SUCCESS in r.meta and bool(r.meta[S.SUCCESS]) == want), None)
        if hit is not None:
            picked[f"{name}: {hit.label}"] = hit
    return picked


def demo_rollouts(run: Run) -> list[Rollout]:
    """The demonstrations of a demos run (``dexjax.sim.demos`` layout: index.json listing each
    demo's file, passed and success) as rollouts to replay: executed actions, the cube's start
    from the first object pose, the first action as start, and the dataset's task config."""
    index = read_index(run.path)
    env_cfg = _env_config(index.get("task"))
    out = []
    for r in index.get("demos", []):
        demo = load(run.path / r["file"], expect=Demo)
        actions = np.asarray(demo.actions, float)
        meta = {S.SUCCESS: bool(r.get("success", r.get("passed", False))),
                "passed": bool(r.get("passed", False))}
        out.append(Rollout(f"demo {r.get('name', Path(r['file']).stem)}", actions=actions,
                           cube_pos=np.asarray(demo.object_pose[0, OBJ_POS], float),
                           start=actions[0], fps=float(demo.fps), meta=meta, env_cfg=env_cfg))
    return out


def frame_steps(rollout: Rollout, count: int) -> np.ndarray:
    """``count`` control-step indices spread evenly over the episode, first and last included."""
    if count < 1:
        raise ValueError(f"count={count}: expected >= 1")
    return np.unique(np.linspace(0, rollout.num_steps - 1, count).round().astype(int))


def frame_times(rollout: Rollout, count: int) -> list[float]:
    """Seconds of the frames ``frame_steps`` picks (after step i: (i + 1) / fps)."""
    return [(i + 1) / rollout.fps for i in frame_steps(rollout, count)]


def rollout_qpos(rollout: Rollout, steps: Sequence[int], env_cfg: Any = None) -> np.ndarray:
    """qpos [len(steps), nq] after the given control steps: read, or replayed in C MuJoCo.

    Args:
      rollout: with qpos, or actions + cube_pos (replayed with ``CEnv(env_cfg)``).
      steps: control-step indices, 0 <= i < rollout.num_steps.
      env_cfg: a ``dexjax.sim.EnvConfig`` for the replay (default the rollout's, else
        ``EnvConfig()``).
    """
    steps = np.asarray(steps, int)
    if steps.size and (steps.min() < 0 or steps.max() >= rollout.num_steps):
        raise ValueError(f"steps {steps.tolist()} outside 0..{rollout.num_steps - 1}")
    if rollout.qpos is not None:
        return rollout.qpos[steps]
    env_cfg = env_cfg if env_cfg is not None else rollout.env_cfg
    env = CEnv(env_cfg if env_cfg is not None else EnvConfig())
    env.reset(int(rollout.meta.get(S.SEED, 0) or 0), cube_pos=rollout.cube_pos,
              start=rollout.start)
    wanted, out = set(steps.tolist()), {}
    for i, a in enumerate(rollout.actions[: steps.max() + 1]):
        env.step(a)
        if i in wanted:
            out[i] = env.data.qpos.copy()
    return np.stack([out[i] for i in steps.tolist()])


def make_renderer(width: int = 320, height: int = 240, env_cfg: Any = None,
                  camera: str = "front") -> Callable[[np.ndarray], np.ndarray]:
    """A function qpos [nq] -> image [height, width, 3] uint8 of the task scene, drawn with
    ``dexjax.sim.render.render_rgb`` from the scene's ``camera``.

    One frame is drawn here, so a machine without OpenGL fails now (``RenderUnavailable``; set
    MUJOCO_GL=egl or osmesa), not halfway through a strip.
    """
    model = load_task_mjmodel(env_cfg if env_cfg is not None else EnvConfig())
    data = mujoco.MjData(model)
    cfg = RenderConfig(camera=camera, width=width, height=height)

    def render(qpos: np.ndarray) -> np.ndarray:
        data.qpos[:] = qpos
        mujoco.mj_forward(model, data)
        return render_rgb(model, data, cfg)

    mujoco.mj_forward(model, data)
    render(data.qpos.copy())
    return render


def render_frames(render: Callable[[np.ndarray], np.ndarray], rollout: Rollout, count: int = 5,
                  env_cfg: Any = None) -> np.ndarray:
    """[K, H, W, 3] uint8: ``count`` frames spread over the episode (``frame_steps``)."""
    steps = frame_steps(rollout, count)
    qpos = rollout_qpos(rollout, steps, env_cfg)
    frames = np.stack([render(q) for q in qpos])
    if frames.ndim != 4 or not math.prod(frames.shape):
        raise ValueError(f"renderer gave frames of shape {frames.shape}, expected [K, H, W, 3]")
    return frames
