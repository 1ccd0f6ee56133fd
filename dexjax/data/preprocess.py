"""The demos' preprocessing, one function for recorded and simulated demos alike: resample to the
control rate, low-pass filter, DTW-align onto the medoid (steps 2-4 of dexjax.sim.demos).

- resample (dexjax.data.resample): actions linearly with rot6d re-orthonormalised, object
  quaternions by slerp;
- filter (dexjax.data.filters): a centred moving average of ``filter_window`` frames with edge
  mode "shrink", so the first and last poses do not move; object positions likewise, object
  quaternions averaged (signs aligned first) then normalised;
- align (dexjax.data.dtw.align_to_reference): onto the medoid demo, on z-scored hand joints and
  wrist positions; every channel, the object track too, follows one smooth, strictly monotone
  time map.

Also the per-field checks that name the demo (``demo_error``, ``check_finite_frames``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from dexjax.data.containers import Trajectory
from dexjax.data.dtw import Alignment, align_to_reference
from dexjax.data.filters import filter_actions, moving_average
from dexjax.data.resample import (
    align_quat_signs,
    orthonormalize_actions,
    resample_actions,
    resample_pose7,
)
from dexjax.spaces import ACTION_DIM, HAND, OBJ_POS, OBJ_QUAT, OBJECT_POSE_DIM, WRIST_POS


@dataclasses.dataclass(frozen=True)
class PreprocessConfig:
    """Attributes:
        fps: frames per second of the processed demos (the control rate).
        filter_window: odd frames of the moving average at fps (5 = 0.17 s at 30 fps).
        dtw_band: Sakoe-Chiba half-width in frames (None: unconstrained).
    """

    fps: float = 30.0
    filter_window: int = 5
    dtw_band: int | None = None


def demo_error(name: str, field: str, what: str) -> ValueError:
    """The error for one field of one demo: ``demo '<name>': <field> <what>``."""
    return ValueError(f"demo {name!r}: {field} {what}")


def check_finite_frames(name: str, field: str, x: np.ndarray) -> None:
    """ValueError naming the demo, the field and the first bad frames unless x [T, ...] is
    finite."""
    x = np.asarray(x, float)
    bad = ~np.isfinite(x.reshape(len(x), -1)).all(axis=1)
    if bad.any():
        frames = np.nonzero(bad)[0]
        raise demo_error(name, field, f"has NaN or infinite values at {len(frames)} frames "
                         f"(first {frames[:5].tolist()}); expected finite values")


def filter_pose7(pose: np.ndarray, window: int) -> np.ndarray:
    """Object poses [T, 7] (position m, quaternion w x y z) low-passed: positions by the moving
    average, quaternions sign-aligned, averaged, normalised."""
    pos = moving_average(pose[:, OBJ_POS], window, edge="shrink")
    q = moving_average(align_quat_signs(pose[:, OBJ_QUAT]), window, edge="shrink")
    return np.concatenate([pos, q / np.linalg.norm(q, axis=1, keepdims=True)], axis=1)


def preprocess(trajectories: Sequence[Trajectory], object_poses: Sequence[np.ndarray],
               cfg: PreprocessConfig
               ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], Alignment]:
    """Resample, filter and DTW-align demos.

    Args:
        trajectories: retargeted actions, each [T_i, 25] at its fps.
        object_poses: object tracks [T_i, 7] at the same fps.
        cfg: settings.

    Returns:
        (actions list of [T_ref, 25], object poses list of [T_ref, 7], filtered-but-unaligned
        actions list of [T'_i, 25], the dtw Alignment).
    """
    acts, objs = [], []
    for traj, obj in zip(trajectories, object_poses):
        name = traj.meta.get("name", "?")
        if len(obj) != traj.num_frames:
            raise demo_error(name, "object_pose", f"has {len(obj)} frames and actions "
                             f"{traj.num_frames}; expected equal lengths")
        check_finite_frames(name, "actions", traj.actions)
        a = resample_actions(np.asarray(traj.actions), traj.fps, cfg.fps)
        o = resample_pose7(np.asarray(obj, float), traj.fps, cfg.fps)
        acts.append(filter_actions(a, cfg.filter_window, edge="shrink"))
        objs.append(filter_pose7(o, cfg.filter_window))
    feats = [np.concatenate([a[:, HAND], a[:, WRIST_POS]], axis=1) for a in acts]
    pooled = np.concatenate(feats)
    mean, std = pooled.mean(0), np.maximum(pooled.std(0), 1e-2)
    feats = [(f - mean) / std for f in feats]
    seqs = [np.concatenate([a, o], axis=1) for a, o in zip(acts, objs)]
    al = align_to_reference(seqs, feats, reference="medoid", band=cfg.dtw_band)
    out_a = [orthonormalize_actions(s[:, :ACTION_DIM]) for s in al.aligned]
    out_o = []
    for s in al.aligned:
        obj = s[:, ACTION_DIM:ACTION_DIM + OBJECT_POSE_DIM]
        q = obj[:, OBJ_QUAT]  # signs aligned in filter_pose7, so interpolating them is meaningful
        out_o.append(np.concatenate([obj[:, OBJ_POS], q / np.linalg.norm(q, axis=1, keepdims=True)],
                                    1))
    return out_a, out_o, acts, al


def mean_start_action(actions0: np.ndarray) -> np.ndarray:
    """Mean of first actions [n, 25], its rot6d re-orthonormalised -> [25]."""
    return orthonormalize_actions(np.mean(actions0, axis=0)[None])[0]
