"""Helpers shared by the dataset loaders."""

from __future__ import annotations

from typing import Any

import numpy as np

from dexjax.data.containers import HandMotion
from dexjax.data.handframe import motion_from_world_keypoints
from dexjax.data.mano import TO_KEYPOINTS as MANO_TO_KEYPOINTS


def detect_order(points: np.ndarray) -> str:
    """Guess the joint order of [T, 21, 3] keypoints: "keypoints" (MANO / MediaPipe order,
    joint 1 = thumb CMC, ~2-5 cm from the wrist) or "mano" (16 MANO joints + tips, joint 1 =
    index MCP, ~7-11 cm from the wrist)."""
    d = np.linalg.norm(points[:, 1] - points[:, 0], axis=-1)
    d = d[np.isfinite(d)]
    if len(d) == 0:
        return "keypoints"
    return "keypoints" if np.median(d) < 0.06 else "mano"


def to_keypoint_order(points: np.ndarray, order: str) -> tuple[np.ndarray, str]:
    """[T, 21, 3] in ``order`` ("keypoints", "mano" or "auto") -> KEYPOINTS order, and the order
    used."""
    if order == "auto":
        order = detect_order(points)
    if order == "keypoints":
        return points, order
    if order == "mano":
        return points[:, list(MANO_TO_KEYPOINTS)], order
    raise ValueError(f"joint order {order!r}; expected 'keypoints', 'mano' or 'auto'")


def mirror_x(points: np.ndarray) -> np.ndarray:
    """Reflect points [..., 3] through the x = 0 plane (a left hand becomes a right hand)."""
    out = np.array(points, dtype=np.float64)
    out[..., 0] *= -1.0
    return out


def make_motion(points: np.ndarray, fps: float, meta: dict[str, Any]) -> HandMotion:
    """A HandMotion from world / camera keypoints [T, 21, 3] (NaN = missing frame)."""
    points = np.asarray(points, dtype=np.float64)
    bad = ~np.all(np.isfinite(points), axis=(1, 2))
    points = np.where(bad[:, None, None], np.nan, points)
    return motion_from_world_keypoints(points, fps, {**meta, "num_nan_frames": int(bad.sum())})
