"""The LeRobotDataset v3.0 folder of our layout: its paths, feature names and dtypes, the
Episode that goes in and out, and LeRobot's per-feature statistics (dexjax.lerobot)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from dexjax.spaces import HAND_JOINTS

CODEBASE_VERSION = "v3.0"
ROBOT_TYPE = "dexjax_hand_16dof"
TASK = "pick up the cube and place it at the goal"
CHUNKS_SIZE = 1000  # LeRobot's default: files per chunk
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
INSTALL = "pip install 'dexjax[lerobot]' (pyarrow)"

STATE_NAMES: tuple[str, ...] = (
    tuple(f"{j}_rad" for j in HAND_JOINTS)
    + ("wrist_x_m", "wrist_y_m", "wrist_z_m")
    + tuple(f"wrist_rot6d_r{i}{j}" for j in range(2) for i in range(3))
)
"""The 25 names of observation.state and action: joints (rad), wrist position (m, world), wrist
rotation as rot6d (entries R[i, j] of world <- wrist, columns 0 and 1)."""

OBJECT_POSE_NAMES: tuple[str, ...] = ("object_x_m", "object_y_m", "object_z_m",
                                      "object_qw", "object_qx", "object_qy", "object_qz")
"""The 7 names of observation.object_pose: position (m, world), unit quaternion (w, x, y, z)."""

VECTORS: dict[str, tuple[str, ...]] = {
    "observation.state": STATE_NAMES,
    "observation.object_pose": OBJECT_POSE_NAMES,
    "action": STATE_NAMES,
}
"""The float32 vector features of a dataset of our layout and their names."""

INDEX_FEATURES: dict[str, str] = {"timestamp": "float32", "frame_index": "int64",
                                  "episode_index": "int64", "index": "int64",
                                  "task_index": "int64"}
"""LeRobot's default per-frame features and their dtypes (shape [1], no names)."""


@dataclasses.dataclass(frozen=True)
class Episode:
    """One episode of a dataset.

    Attributes:
        actions: [T, 25] (dexjax.spaces layout).
        state: [T, 25] measured robot state before each action.
        object_pose: [T, 7] object position (m) + quaternion (w, x, y, z) before each action.
        meta: JSON scalars kept as ``dexjax/<key>`` columns of the episodes table (name, passed,
            success, final distance, policy, noise, ...).
        replay: how to replay it for a video: (cube_pos [3] m, start [25] or None, seed).
    """

    actions: np.ndarray
    state: np.ndarray
    object_pose: np.ndarray
    meta: dict[str, Any]
    replay: tuple[np.ndarray, np.ndarray | None, int]

    @property
    def length(self) -> int:
        return len(self.actions)


def require_pyarrow():
    """(pyarrow, pyarrow.parquet); RuntimeError naming the extra when pyarrow is missing."""
    try:  # the optional extra dexjax[lerobot]
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:
        raise RuntimeError(f"LeRobot datasets need pyarrow, which is not installed; {INSTALL}") \
            from e
    return pa, pq


# ---------------------------------------------------------------------------------- statistics


def feature_stats(x: np.ndarray) -> dict[str, list]:
    """LeRobot's statistics of one feature over frames: x [N, D] -> min, max, mean, std
    (population), count [1] and the quantiles q01, q10, q50, q90, q99, each [D]."""
    x = np.asarray(x, np.float64)
    out: dict[str, list] = {"min": x.min(0).tolist(), "max": x.max(0).tolist(),
                            "mean": x.mean(0).tolist(), "std": x.std(0).tolist(),
                            "count": [len(x)]}
    for q in QUANTILES:
        out[f"q{round(100 * q):02d}"] = np.quantile(x, q, axis=0).tolist()
    return out


class ImageStats:
    """Running statistics of uint8 RGB frames, as LeRobot keeps them for a camera: per channel
    over all pixels, scaled to [0, 1], each [3, 1, 1]; count = number of frames. Quantiles are
    exact (from 256-bin histograms)."""

    def __init__(self):
        self.hist = np.zeros((3, 256), np.int64)
        self.frames = 0

    def add(self, frame: np.ndarray) -> None:
        """frame: [H, W, 3] uint8."""
        for c in range(3):
            self.hist[c] += np.bincount(frame[..., c].ravel(), minlength=256)
        self.frames += 1

    def stats(self) -> dict[str, list]:
        v = np.arange(256) / 255.0
        n = self.hist.sum(1)
        mean = (self.hist * v).sum(1) / n
        std = np.sqrt((self.hist * (v - mean[:, None]) ** 2).sum(1) / n)
        cdf = np.cumsum(self.hist, 1) / n[:, None]

        def col(a):
            return np.asarray(a, float).reshape(3, 1, 1).tolist()

        out = {"min": col([v[np.nonzero(h)[0][0]] for h in self.hist]),
               "max": col([v[np.nonzero(h)[0][-1]] for h in self.hist]),
               "mean": col(mean), "std": col(std), "count": [self.frames]}
        for q in QUANTILES:
            out[f"q{round(100 * q):02d}"] = col([v[np.searchsorted(c, q)] for c in cdf])
        return out


