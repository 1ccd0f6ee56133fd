"""Resampling of time series between frame rates (e.g. 25 -> 30 fps, GRAB's 120 -> 30 fps).

Output frames sit at t_k = k / fps_out seconds, k = 0 .. floor((T - 1) * fps_out / fps_in), so the
first input frame is kept and no frame is extrapolated past the last one. Values are linear
interpolations of the two neighbouring input frames; quaternions use slerp after sign alignment
(q and -q are one rotation); the rot6d part of 25-D actions is re-orthonormalised. An output frame
whose neighbours include a NaN frame is NaN (unless it falls exactly on a finite input frame), so
missing frames are never invented.

Shape letters: T input frames, T' output frames.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dexjax.data.containers import HandMotion
from dexjax.spaces import (
    ACTION_DIM,
    OBJ_POS,
    OBJ_QUAT,
    WRIST_ROT6D,
    matrix_to_rot6d,
    rot6d_to_matrix,
)


def _check_rates(fps_in: float, fps_out: float) -> None:
    for name, v in (("fps_in", fps_in), ("fps_out", fps_out)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} is {v!r}; expected a positive frame rate (frames per second)")


def sample_positions(num_frames: int, fps_in: float, fps_out: float) -> np.ndarray:
    """Positions of the output frames on the input frame axis: [T'] float64 (frame units)."""
    _check_rates(fps_in, fps_out)
    if num_frames < 1:
        raise ValueError(f"cannot resample {num_frames} frames; expected at least 1")
    n_out = int(np.floor((num_frames - 1) * fps_out / fps_in + 1e-9)) + 1
    return np.arange(n_out, dtype=np.float64) * (fps_in / fps_out)


def _neighbours(num_frames: int, fps_in: float, fps_out: float):
    u = sample_positions(num_frames, fps_in, fps_out)
    i0 = np.minimum(np.floor(u + 1e-9).astype(np.int64), num_frames - 1)
    i1 = np.minimum(i0 + 1, num_frames - 1)
    w = np.clip(u - i0, 0.0, 1.0)
    w[np.abs(w) < 1e-9] = 0.0
    return i0, i1, w


def resample(x: np.ndarray, fps_in: float, fps_out: float) -> np.ndarray:
    """Linear resampling along axis 0.

    Args:
        x: [T, ...] values sampled at fps_in.
        fps_in, fps_out: frames per second.

    Returns:
        [T', ...] float64 values at fps_out.
    """
    x = np.asarray(x, dtype=np.float64)
    i0, i1, w = _neighbours(x.shape[0], fps_in, fps_out)
    wb = w.reshape((-1,) + (1,) * (x.ndim - 1))
    x0, x1 = x[i0], x[i1]
    return np.where(wb == 0.0, x0, (1.0 - wb) * x0 + wb * x1)


def align_quat_signs(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs so consecutive frames lie in the same hemisphere.

    q: [T, 4] -> [T, 4] (the same rotations). NaN frames do not flip the frames after them.
    """
    q = np.asarray(q, dtype=np.float64)
    dots = np.sum(q[1:] * q[:-1], axis=-1)
    flips = np.where(np.nan_to_num(dots, nan=1.0) < 0.0, -1.0, 1.0)
    signs = np.concatenate([[1.0], np.cumprod(flips)])
    return q * signs[:, None]


def slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions [..., 4] with weights w [...] in [0, 1],
    along the shorter arc."""
    q0 = q0 / np.linalg.norm(q0, axis=-1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
    d = np.sum(q0 * q1, axis=-1)
    q1 = np.where(d[..., None] < 0, -q1, q1)
    d = np.clip(np.abs(d), -1.0, 1.0)
    theta = np.arccos(d)
    s = np.sin(theta)
    small = s < 1e-8
    s_safe = np.where(small, 1.0, s)
    a = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / s_safe)
    b = np.where(small, w, np.sin(w * theta) / s_safe)
    out = a[..., None] * q0 + b[..., None] * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def resample_quat(q: np.ndarray, fps_in: float, fps_out: float) -> np.ndarray:
    """Slerp resampling of quaternions. q: [T, 4] (w, x, y, z) -> [T', 4] unit quaternions."""
    q = align_quat_signs(q)
    i0, i1, w = _neighbours(q.shape[0], fps_in, fps_out)
    out = slerp(q[i0], q[i1], w)
    return np.where((w == 0.0)[:, None], q[i0] / np.linalg.norm(q[i0], axis=-1, keepdims=True), out)


def orthonormalize_actions(actions: np.ndarray) -> np.ndarray:
    """actions [T, 25] with their rot6d part (dexjax.spaces.WRIST_ROT6D) re-orthonormalised: the
    nearest valid [R[:, 0], R[:, 1]] pair, by rot6d_to_matrix's Gram-Schmidt."""
    out = np.array(actions, dtype=np.float64)
    out[..., WRIST_ROT6D] = matrix_to_rot6d(rot6d_to_matrix(out[..., WRIST_ROT6D], xp=np), xp=np)
    return out


def resample_actions(actions: np.ndarray, fps_in: float, fps_out: float) -> np.ndarray:
    """Resample 25-D actions [T, 25] -> [T', 25]: linear, then the rot6d part re-orthonormalised."""
    actions = np.asarray(actions)
    if actions.ndim != 2 or actions.shape[1] != ACTION_DIM:
        raise ValueError(f"actions has shape {actions.shape}; expected [T, {ACTION_DIM}]")
    return orthonormalize_actions(resample(actions, fps_in, fps_out))


def resample_pose7(pose: np.ndarray, fps_in: float, fps_out: float) -> np.ndarray:
    """Object poses [T, 7] (position m | quaternion w, x, y, z) -> [T', 7]."""
    return np.concatenate([resample(pose[:, OBJ_POS], fps_in, fps_out),
                           resample_quat(pose[:, OBJ_QUAT], fps_in, fps_out)], axis=-1)


def resample_motion(motion: HandMotion, fps_out: float = 30.0) -> HandMotion:
    """A HandMotion at fps_out (default 30 fps): keypoints and positions linear, rotations slerp.

    A motion already at fps_out is returned unchanged. meta gains ``resampled_from_fps``.
    """
    fps_in = float(motion.fps)
    if abs(fps_in - fps_out) < 1e-9:
        return motion
    obj = None if motion.object_pose is None else resample_pose7(
        np.asarray(motion.object_pose), fps_in, fps_out)
    return dataclasses.replace(
        motion,
        keypoints=resample(motion.keypoints, fps_in, fps_out),
        wrist_pos=resample(motion.wrist_pos, fps_in, fps_out),
        wrist_quat=resample_quat(motion.wrist_quat, fps_in, fps_out),
        fps=float(fps_out), object_pose=obj,
        meta={**motion.meta, "resampled_from_fps": fps_in})
