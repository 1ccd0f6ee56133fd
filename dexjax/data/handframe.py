"""The hand's own frame, built from 21 keypoints, and the split of world keypoints into
(wrist-frame keypoints, wrist pose) that every HandMotion source uses.

Frame convention (that of the robot palm, FACTS.md 2): origin at the wrist keypoint (0);
+y from the wrist toward the middle-finger MCP (9); +x across the palm from the index MCP (5)
toward the pinky MCP (17), made orthogonal to y; +z = x cross y, the back of a right hand (the
fingers flex toward -z, the thumb lies toward -x).

Shape letters: B any leading axes, K = 21 keypoints.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dexjax.data.containers import HandMotion
from dexjax.spaces import matrix_to_quat

WRIST, INDEX_MCP, MIDDLE_MCP, PINKY_MCP = 0, 5, 9, 17


# Why numpy here and not the JAX function of dexjax.retarget.mapping (which hand_frame mirrors,
# and tests/test_data_preprocess.py checks they agree): loaders call it on thousands of sequences
# of different lengths on the host; eager or jitted JAX would compile once per shape, and float64
# needs x64 mode. The rotation conversions are dexjax.spaces' own, called with xp=numpy.


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / n


def hand_frame(points: np.ndarray) -> np.ndarray:
    """Rotation world <- hand of the hand frame (numpy float64 twin of
    dexjax.retarget.mapping.hand_frame).

    Args:
        points: [B..., 21, 3] keypoints in any common frame (metres), MANO order.

    Returns:
        [B..., 3, 3] rotation matrices whose columns are the hand's x, y, z axes. Frames whose
        keypoints are NaN or degenerate (coincident palm points) give NaN.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-2:] != (21, 3):
        raise ValueError(f"points has shape {p.shape}; expected [..., 21, 3]")
    y = _unit(p[..., MIDDLE_MCP, :] - p[..., WRIST, :])
    across = p[..., PINKY_MCP, :] - p[..., INDEX_MCP, :]
    x = _unit(across - np.sum(across * y, axis=-1, keepdims=True) * y)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


def split_world_keypoints(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World (or camera) keypoints -> (wrist-frame keypoints, wrist position, wrist quaternion).

    world keypoint = wrist_pos + R(wrist_quat) @ local keypoint (the HandMotion convention).

    Args:
        points: [T, 21, 3] metres.

    Returns:
        keypoints [T, 21, 3] metres in the hand frame; wrist_pos [T, 3] metres; wrist_quat [T, 4]
        (w, x, y, z), world <- wrist. NaN frames stay NaN in all three.
    """
    p = np.asarray(points, dtype=np.float64)
    rot = hand_frame(p)
    wrist = p[..., WRIST, :]
    local = np.einsum("...kj,...ji->...ki", p - wrist[..., None, :], rot)
    return local, wrist, matrix_to_quat(rot, xp=np)


def motion_from_world_keypoints(points: np.ndarray, fps: float, meta: dict[str, Any] | None = None,
                                object_pose: np.ndarray | None = None) -> HandMotion:
    """A HandMotion from keypoints in a world or camera frame ([T, 21, 3] metres)."""
    local, wrist, quat = split_world_keypoints(points)
    return HandMotion(local, wrist, quat, float(fps), object_pose=object_pose,
                      meta=dict(meta or {}))
