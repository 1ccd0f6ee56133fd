"""The task demonstrations: made, preprocessed, validated, and kept on disk.

Path of every demo (simulated or recorded alike, from a HandMotion with an object track):

1. retarget (dexjax.retarget.retarget_batch, given by the caller) -> 25-D actions at the
   recording rate (25 fps);
2.-4. preprocess (dexjax.data.preprocess): resample to 30 fps, low-pass filter (a centred moving
   average of ``filter_window`` frames that keeps the start and end poses), DTW onto the medoid
   demo along one smooth, strictly monotone time map that never jumps more than the raw demos;
5. validation: each processed demo is replayed open loop on C MuJoCo from its own first action
   with the cube at its recorded start. It passes when the physics stays finite, the cube is
   lifted and its final replayed position is within ``validate_tol`` of the recorded final
   position. Failures are reported in index.json and excluded from ``load_demos``.

The task (paper): the goal is the mean final object position of the passed demos, the start pose
the mean first action (rot6d re-orthonormalised), the episode 1.1 x the demos' (aligned) length. ``task_config(index)`` gives the EnvConfig.

On disk, ``<dir>/`` (every file written atomically, index.json last: a folder is complete only
when its index.json exists):
    index.json               config, goal, start action, reference, one record per demo
    demo_NNN.npz             Demo (dexjax.data.containers): actions [T, 25], robot_state [T, 25]
                             (measured in the validation replay, before each action),
                             object_pose [T, 7] (the processed recorded track), fps 30
    raw/demo_NNN.npz         the HandMotion as recorded (25 fps, object track)
    raw/demo_NNN_retargeted.npz   its Trajectory (25 fps, before resampling and filtering)
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from dexjax import schema as S
from dexjax.configs import check_positive_ints, from_dict, to_dict
from dexjax.data.containers import Demo, HandMotion, Trajectory, load, save
from dexjax.data.preprocess import (
    PreprocessConfig,
    check_finite_frames,
    demo_error,
    mean_start_action,
    preprocess,
)
from dexjax.hand.kinematics import forward_kinematics, load_hand
from dexjax.progress import progress
from dexjax.results import atomic_write_text, savefig
from dexjax.sim.cenv import CEnv
from dexjax.sim.demonstrator import (
    DemonstratorConfig,
    demonstrate,
    record_object_track,
    robot_hand_frame,
)
from dexjax.sim.task import EnvConfig
from dexjax.spaces import HAND_JOINTS, NUM_HAND_JOINTS, OBJ_POS

INDEX = "index.json"


@dataclasses.dataclass(frozen=True)
class DemosConfig:
    """How the demo dataset is made.

    Attributes:
        num: number of demos.
        seed: demo i uses seed + i.
        demonstrator: the simulated demonstrator (its env is the task).
        fps: frames per second of the processed demos (the control rate).
        filter_window: odd frames of the moving average at fps (5 = 0.17 s).
        dtw_band: Sakoe-Chiba half-width in frames (None: unconstrained).
        validate_tol: m, accepted distance between the replayed and the recorded final object
            position.
        min_frames: fewer frames than this (at the input rate) is rejected as too short.
        max_nan_fraction: a motion with more NaN keypoint frames than this is rejected (fewer
            are bridged by the retargeter and flagged).
    """

    num: int = 20
    seed: int = 0
    demonstrator: DemonstratorConfig = DemonstratorConfig()
    fps: float = 30.0
    filter_window: int = 5
    dtw_band: int | None = None
    validate_tol: float = 0.03
    min_frames: int = 30
    max_nan_fraction: float = 0.1

    @property
    def preprocessing(self) -> PreprocessConfig:
        """Steps 2-4's settings (dexjax.data.preprocess)."""
        return PreprocessConfig(self.fps, self.filter_window, self.dtw_band)

    def __post_init__(self):
        check_positive_ints(self, "num")
        if not (isinstance(self.filter_window, int) and self.filter_window >= 1
                and self.filter_window % 2 == 1):
            raise ValueError(f"DemosConfig.filter_window is {self.filter_window!r}; expected an "
                             "odd number of frames >= 1")
        if not math.isclose(self.fps * self.demonstrator.env.ctrl_dt, 1.0):
            raise ValueError(f"DemosConfig.fps is {self.fps}; expected 1 / env.ctrl_dt = "
                             f"{1 / self.demonstrator.env.ctrl_dt:g} (demos are replayed at the "
                             "control rate)")
        if not self.validate_tol > 0:
            raise ValueError(f"DemosConfig.validate_tol is {self.validate_tol!r}; expected > 0 m")
        if not (isinstance(self.min_frames, int) and self.min_frames >= 2):
            raise ValueError(f"DemosConfig.min_frames is {self.min_frames!r}; expected >= 2")
        if not 0 <= self.max_nan_fraction < 1:
            raise ValueError(f"DemosConfig.max_nan_fraction is {self.max_nan_fraction!r}; "
                             "expected in [0, 1)")


def check_motion(motion: HandMotion, fps: float, min_frames: int,
                 max_nan_fraction: float = 0.1) -> None:
    """Raise ValueError naming the demo and field unless a recorded motion can be processed.

    Checks: fps equal to the recording rate; at least min_frames frames; an object track of the
    same length; finite wrist pose and object track; at most max_nan_fraction NaN keypoint frames.
    """
    name = motion.meta.get("name", "?")
    if not math.isclose(float(motion.fps), fps):
        raise demo_error(name, "fps", f"is {motion.fps}; expected {fps:g} (the recording rate)")
    if motion.num_frames < min_frames:
        raise demo_error(name, "keypoints", f"has {motion.num_frames} frames; expected at least "
                   f"{min_frames} (too short)")
    if motion.object_pose is None:
        raise demo_error(name, "object_pose", "is missing; expected a [T, 7] object track")
    if len(motion.object_pose) != motion.num_frames:
        raise demo_error(name, "object_pose", f"has {len(motion.object_pose)} frames and keypoints "
                   f"{motion.num_frames}; expected equal lengths")
    check_finite_frames(name, "wrist_pos", motion.wrist_pos)
    check_finite_frames(name, "wrist_quat", motion.wrist_quat)
    check_finite_frames(name, "object_pose", motion.object_pose)
    nan_frames = ~np.isfinite(np.asarray(motion.keypoints).reshape(motion.num_frames, -1)).all(1)
    if nan_frames.mean() > max_nan_fraction:
        raise demo_error(name, "keypoints", f"has {int(nan_frames.sum())} of {motion.num_frames} "
                   f"frames with NaN; expected at most {max_nan_fraction:.0%}")


def check_demo(demo: Demo, fps: float = 30.0, min_frames: int = 2) -> None:
    """Raise ValueError naming the demo and field unless a processed demo is usable: fps equal to
    the control rate, at least min_frames frames, all values finite (lengths and shapes are
    checked by the Demo container itself)."""
    name = demo.meta.get("name", "?")
    if not math.isclose(float(demo.fps), fps):
        raise demo_error(name, "fps", f"is {demo.fps}; expected {fps:g} (the control rate)")
    if demo.num_frames < min_frames:
        raise demo_error(name, "actions", f"has {demo.num_frames} frames; expected at least "
                   f"{min_frames} (too short)")
    for field in ("actions", "robot_state", "object_pose"):
        check_finite_frames(name, field, getattr(demo, field))


Retarget = Callable[[list[HandMotion]], list[Trajectory]]
"""Human motions -> robot trajectories (dexjax.retarget.retarget_batch), given to ``make_demos``
by its caller: sim/ sits beside retarget/, not above it (DESIGN.md)."""


def make_demos(cfg: DemosConfig, out_dir: str | Path, retarget: Retarget, log=print) -> dict:
    """Make, preprocess, validate and write the demo dataset (see the module docstring).
    Progress of the per-demo steps goes to stderr (dexjax.progress).

    Args:
        cfg: the dataset's settings.
        out_dir: the folder to write.
        retarget: step 1 (dexjax.retarget.retarget_batch).

    Returns:
        The index (also written to ``<out_dir>/index.json``).
    """
    out = Path(out_dir)
    (out / "raw").mkdir(parents=True, exist_ok=True)
    dcfg = cfg.demonstrator
    hand = load_hand()
    robot_frame = robot_hand_frame(np.asarray(forward_kinematics(
        hand, jnp.zeros(NUM_HAND_JOINTS, hand.lower.dtype))))
    motions = [demonstrate(dcfg, cfg.seed + i, robot_frame) for i in range(cfg.num)]
    log(f"made {len(motions)} human demonstrations; retargeting")
    trajs = retarget(motions)
    env = CEnv(dcfg.env)
    with progress(len(motions), "demos: object tracks", unit="demos") as bar:
        tracked = []
        for m, t in zip(motions, trajs):
            tracked.append(record_object_track(m, t.actions, dcfg, env))
            bar.update()
    motions = tracked
    for m in motions:
        check_motion(m, dcfg.fps, cfg.min_frames, cfg.max_nan_fraction)
    names = [m.meta["name"] for m in motions]
    for name, t in zip(names, trajs):
        t.meta["name"] = name
    acts, objs, _unaligned, al = preprocess(trajs, [m.object_pose for m in motions], cfg.preprocessing)
    log(f"aligned to the medoid {names[al.reference]} ({len(acts[0])} frames at {cfg.fps:g} fps)")

    env = CEnv(dcfg.env)
    records, replays = [], []
    bar = progress(len(names), "demos: validation replays", unit="demos")
    for i, name in enumerate(names):
        robot, _, met = env.replay(acts[i], cube_pos=objs[i][0, OBJ_POS], start=acts[i][0])
        final = env.measure()[1][OBJ_POS]
        err = float(np.linalg.norm(final - objs[i][-1, OBJ_POS]))
        reasons = []
        if met[S.NAN]:
            reasons.append("NaN in the physics")
        if not met[S.LIFTED]:
            reasons.append("cube not lifted")
        if err >= cfg.validate_tol:
            reasons.append(f"final object position {err * 1000:.0f} mm from the recorded one "
                           f"(tolerance {cfg.validate_tol * 1000:.0f} mm)")
        res = trajs[i].extras.get("fingertip_residual")
        records.append({
            "name": name, "file": f"{name}.npz", "raw": f"raw/{name}.npz",
            "retargeted": f"raw/{name}_retargeted.npz", "passed": not reasons,
            "reason": "; ".join(reasons), "frames": len(acts[i]),
            "raw_frames": motions[i].num_frames, "seed": cfg.seed + i,
            "recorded_final_pos": objs[i][-1, :3].tolist(), "replay_final_pos": final.tolist(),
            "replay_error": err, "lifted": bool(met[S.LIFTED]), "nan": bool(met[S.NAN]),
            "dtw_cost": float(al.costs[i]),
            "max_fingertip_residual": None if res is None else float(np.nanmax(res)),
        })
        replays.append(robot)
        bar.update()
    bar.close()
    passed = [r for r in records if r["passed"]]
    if not passed:
        raise RuntimeError("no demo passed validation; see the reasons: "
                           + "; ".join(f"{r['name']}: {r['reason']}" for r in records))
    ok = [i for i, r in enumerate(records) if r["passed"]]
    goal = np.mean([objs[i][-1, OBJ_POS] for i in ok], axis=0)
    start = mean_start_action(np.stack([acts[i][0] for i in ok]))
    thr = dcfg.env.success_threshold
    files: dict[str, HandMotion | Trajectory | Demo] = {}
    for i, r in enumerate(records):
        d = float(np.linalg.norm(np.asarray(r["replay_final_pos"]) - goal))
        r["final_dist_goal"] = d
        r["success"] = bool(r["passed"] and d < thr)
        demo = Demo(actions=acts[i], robot_state=replays[i], object_pose=objs[i], fps=cfg.fps,
                    meta={k: r[k] for k in ("name", "seed", "passed", "reason", "replay_error",
                                            "final_dist_goal")})
        check_demo(demo, cfg.fps)
        files.update({r["file"]: demo, r["raw"]: motions[i], r["retargeted"]: trajs[i]})
    # an episode lasts as long as the demos (aligned to one length) and a tenth more
    episode_len = max(dcfg.env.episode_len, math.ceil(1.1 * len(acts[0])))
    task = dataclasses.replace(dcfg.env, goal_pos=tuple(float(x) for x in goal),
                               start_action=tuple(float(x) for x in start),
                               episode_len=episode_len)
    index = {
        "version": 1, "fps": cfg.fps, "num_demos": len(records), "num_passed": len(passed),
        "num_success": sum(r["success"] for r in records),
        "passed": [r["name"] for r in passed],
        "failed": [{"name": r["name"], "reason": r["reason"]} for r in records if not r["passed"]],
        "goal": goal.tolist(), "start_action": start.tolist(),
        "reference": names[al.reference], "config": to_dict(cfg), "task": to_dict(task),
        "demos": records,
    }
    write_dataset(out, files, index)
    for r in records:
        if not r["passed"]:
            log(f"FAILED validation: {r['name']}: {r['reason']} (excluded)")
    log(f"{len(passed)} of {len(records)} demos passed validation; "
        f"{index['num_success']} end within {thr * 1000:.0f} mm of the goal")
    return index


def write_dataset(directory: str | Path, files: dict[str, HandMotion | Trajectory | Demo],
                  index: dict) -> Path:
    """Write a demo folder: any old index.json removed first, then each of ``files`` (path
    relative to ``directory`` -> container) atomically, then index.json atomically, last: a
    folder is complete only when its index.json exists. Returns the index path."""
    out = Path(directory)
    (out / INDEX).unlink(missing_ok=True)
    for rel, item in files.items():
        save(out / rel, item)
    return atomic_write_text(out / INDEX, json.dumps(index, indent=2) + "\n")


def read_index(directory: str | Path) -> dict:
    """The index.json of a demo dataset (ValueError naming the folder if missing or corrupt)."""
    path = Path(directory) / INDEX
    if not path.is_file():
        raise ValueError(f"{directory}: no {INDEX}; expected a folder written by make_demos")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e


def load_demos(directory: str | Path, include_failed: bool = False) -> tuple[list[Demo], dict]:
    """The demos of a dataset folder (by default only those that passed validation).

    Returns:
        (demos, index). Each demo is checked (check_demo); errors name the demo and field.
    """
    index = read_index(directory)
    demos = []
    for r in index["demos"]:
        if not (r["passed"] or include_failed):
            continue
        demo = load(Path(directory) / r["file"], expect=Demo)
        check_demo(demo, float(index["fps"]))
        demos.append(demo)
    return demos, index


def task_config(index: dict) -> EnvConfig:
    """The task's EnvConfig of a dataset: goal = mean final object position, start = mean start
    action of the passed demos."""
    return from_dict(EnvConfig, index["task"])


def summary_rows(index: dict) -> list[dict]:
    """One row per demo for printing: name, passed, frames, errors (mm), reason."""
    return [{"name": r["name"], "passed": r["passed"], "success": r.get("success", False),
             "frames": r["frames"], "raw_frames": r["raw_frames"],
             "replay_err_mm": round(1000 * r["replay_error"], 1),
             "goal_dist_mm": round(1000 * r.get("final_dist_goal", float("nan")), 1),
             "lifted": r["lifted"], "reason": r["reason"]} for r in index["demos"]]


PLOT_JOINTS = ("index_mcp", "index_pip", "thumb_cmc")
"""Hand joints shown by plot_demos (besides the wrist position)."""


def plot_demos(directory: str | Path, path: str | Path, joints=PLOT_JOINTS) -> Path:
    """The paper-like figure: raw retargeted demos (left, time in s at their own speed) against
    the filtered and DTW-aligned ones (right, frames of the reference), for a few hand joints
    and the wrist position. Failed demos are drawn dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    index = read_index(directory)
    rows = [(j, HAND_JOINTS.index(j), "rad") for j in joints]
    rows += [(f"wrist {c}", 16 + k, "m") for k, c in enumerate("xyz")]
    fig, axes = plt.subplots(len(rows), 2, figsize=(11, 2.0 * len(rows)), sharex="col")
    cmap = plt.get_cmap("viridis")
    n = len(index["demos"])
    for i, r in enumerate(index["demos"]):
        raw = load(Path(directory) / r["retargeted"], expect=Trajectory)
        demo = load(Path(directory) / r["file"], expect=Demo)
        style = dict(color=cmap(i / max(n - 1, 1)), lw=0.9, ls="-" if r["passed"] else "--")
        t_raw = np.arange(raw.num_frames) / raw.fps
        t_out = np.arange(demo.num_frames) / demo.fps
        for k, (label, col, unit) in enumerate(rows):
            axes[k, 0].plot(t_raw, raw.actions[:, col], **style)
            axes[k, 1].plot(t_out, demo.actions[:, col], **style)
            axes[k, 0].set_ylabel(f"{label} [{unit}]")
    axes[0, 0].set_title(f"raw: retargeted at {index['config']['demonstrator']['fps']:g} fps")
    axes[0, 1].set_title(f"filtered ({index['config']['filter_window']} frames) and DTW-aligned "
                         f"to {index['reference']}, {index['fps']:g} fps")
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 1].set_xlabel("time on the reference's time base [s]")
    fig.suptitle(f"{index['num_demos']} demos, {index['num_passed']} passed validation "
                 f"(failed dashed)")
    fig.tight_layout()
    path = savefig(fig, path, dpi=110)
    plt.close(fig)
    return path
