"""Frames, rigid poses and the tag layout that sets the world frame.

Frames and conventions (used by every acquisition module):
- A tag's frame: origin at the centre of its black square, x to the right and y up in the tag
  image, z out of the printed face. Its corners, in detection order (top-left, top-right,
  bottom-right, bottom-left of the image) are (-L/2, L/2, 0), (L/2, L/2, 0), (L/2, -L/2, 0),
  (-L/2, -L/2, 0) with L the side of the black square (metres).
- The camera frame is OpenCV's (x right, y down, z forward). The world frame is set by tags on the
  table whose world poses are known (``TagLayout.table``).
- Poses are 4x4 homogeneous matrices ``T_a_b`` (a <- b) or 7-vectors (position m, quaternion
  w, x, y, z) where they leave the tag tracker (dexjax.acquisition.tag_track) or are stored
  (``TagLayout``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from dexjax.configs import load_json
from dexjax.spaces import OBJ_POS, OBJ_QUAT, matrix_to_quat, quat_to_matrix

# --------------------------------------------------------------------------------------------
# Pose helpers (numpy)


def pose_matrix(rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """[3, 3] rotation and [3] translation -> [4, 4]."""
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = pos
    return t


def pose7_to_matrix(pose: np.ndarray) -> np.ndarray:
    """[7] position + quaternion (w, x, y, z) -> [4, 4] (the layout of dexjax.spaces' object
    pose)."""
    pose = np.asarray(pose, float)
    return pose_matrix(quat_to_matrix(pose[OBJ_QUAT], xp=np), pose[OBJ_POS])


def matrix_to_pose7(t: np.ndarray) -> np.ndarray:
    """[4, 4] -> [7] position + unit quaternion (w, x, y, z) with w >= 0."""
    t = np.asarray(t, float)
    return np.concatenate([t[:3, 3], matrix_to_quat(t[:3, :3], xp=np)])


def invert_pose(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid [4, 4] transform."""
    rot = t[:3, :3]
    return pose_matrix(rot.T, -rot.T @ t[:3, 3])


def rotation_angle_between(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Angle (rad) of r1^T r2 for [..., 3, 3] rotation matrices."""
    rel = np.swapaxes(r1, -1, -2) @ r2
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def tag_object_points(size: float) -> np.ndarray:
    """[4, 3] corners of a tag of side ``size`` (m) in its own frame, detection order."""
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


# --------------------------------------------------------------------------------------------
# Tag layout

TAG_SIZE_M = (0.005, 0.5)
"""m, the tag sides a layout accepts."""


@dataclasses.dataclass(frozen=True)
class TableTag:
    """A tag fixed on the table: id, side (m) and world pose (position m, quaternion w, x, y, z)."""

    id: int
    size: float
    pose: tuple[float, float, float, float, float, float, float]


@dataclasses.dataclass(frozen=True)
class TagLayout:
    """Which tags set the world frame and which ones ride on the wrist and the object.

    Attributes:
        table: the table tags (at least one) with their world poses.
        wrist_id, wrist_size: the tag on the back of the hand and its side (m).
        tag_to_wrist: pose of the wrist (keypoint 0, the HandMotion wrist frame) in the wrist tag's
            frame, position m + quaternion (w, x, y, z); a fixed transform, measured once.
        object_id, object_size: the object's tag; object_id -1 means no object.
        tag_to_object: pose of the object's frame in its tag's frame.
    """

    table: tuple[TableTag, ...] = (
        TableTag(0, 0.08, (-0.25, 0.10, 0.0, 1.0, 0.0, 0.0, 0.0)),
        TableTag(1, 0.08, (0.25, 0.10, 0.0, 1.0, 0.0, 0.0, 0.0)),
        TableTag(2, 0.08, (-0.25, 0.45, 0.0, 1.0, 0.0, 0.0, 0.0)),
        TableTag(3, 0.08, (0.25, 0.45, 0.0, 1.0, 0.0, 0.0, 0.0)),
    )
    wrist_id: int = 10
    wrist_size: float = 0.05
    tag_to_wrist: tuple[float, ...] = (0.0, -0.05, -0.025, 1.0, 0.0, 0.0, 0.0)
    object_id: int = 20
    object_size: float = 0.05
    tag_to_object: tuple[float, ...] = (0.0, 0.0, -0.05, 1.0, 0.0, 0.0, 0.0)

    def __post_init__(self):
        if not self.table:
            raise ValueError("TagLayout.table is empty; expected at least one table tag")
        ids = [t.id for t in self.table] + [self.wrist_id] + ([self.object_id]
                                                             if self.object_id >= 0 else [])
        if len(set(ids)) != len(ids):
            raise ValueError(f"TagLayout: tag ids {ids} are not distinct")
        for i in ids:
            if not 0 <= i < 587:
                raise ValueError(f"TagLayout: tag id {i}; tag36h11 has ids 0..586")
        sizes = [(f"table tag {t.id} size", t.size) for t in self.table]
        sizes.append(("wrist_size", self.wrist_size))
        if self.object_id >= 0:
            sizes.append(("object_size", self.object_size))
        for name, v in sizes:  # a side in mm typed as m puts the wrist hundreds of m away
            if not (isinstance(v, (int, float)) and TAG_SIZE_M[0] <= v <= TAG_SIZE_M[1]):
                raise ValueError(f"TagLayout.{name} is {v!r}; expected a tag side in m, "
                                 f"{TAG_SIZE_M[0]:g} to {TAG_SIZE_M[1]:g} (5 mm to 0.5 m)")
        poses = [(f"table tag {t.id} pose", t.pose) for t in self.table]
        poses += [(name, getattr(self, name)) for name in ("tag_to_wrist", "tag_to_object")]
        for name, pose in poses:
            v = np.asarray(pose, float) if len(pose) == 7 else None
            if v is None or not np.all(np.isfinite(v)) or np.linalg.norm(v[3:]) < 1e-6:
                raise ValueError(f"TagLayout.{name} is {tuple(pose)!r}; expected 7 finite "
                                 "numbers (position m, quaternion w x y z of norm > 0)")

    def size_of(self, tag_id: int) -> float | None:
        for t in self.table:
            if t.id == tag_id:
                return t.size
        if tag_id == self.wrist_id:
            return self.wrist_size
        if tag_id == self.object_id:
            return self.object_size
        return None


def load_layout(path: str | Path) -> TagLayout:
    """Read a TagLayout from JSON (the format of dexjax.configs.save_json). Raises ValueError
    naming the file and what is wrong (invalid JSON, a field out of range)."""
    try:
        return load_json(TagLayout, path)
    except (ValueError, TypeError, KeyError, AttributeError) as e:  # JSONDecodeError is one
        raise ValueError(f"tag layout {path}: {e}") from None
