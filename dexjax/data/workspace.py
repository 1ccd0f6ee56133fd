"""Placing prior motion in the robot's workspace.

Human-motion datasets record the wrist in whatever frame their cameras had (DexYCB: a camera frame;
the built-in generator: an arbitrary one), while the task's 25-D actions hold the palm's world
pose in the robot's scene. A VAE trained on absolute wrist poses can only encode task chunks whose
wrist poses its prior covers, so each prior sequence is moved by one rigid transform of the world
(its relative motion, velocities and curvature unchanged) such that its first palm pose lands at an
anchor drawn from the robot's workspace: a position uniformly in a box and an orientation within a
cone of angles around a central one. Which workspace: the robot's reachable task region, not any
one demo (the prior stays task-agnostic; dexjax.pipeline uses the scene's start pose and a box
around it).

Shapes: actions [T, 25] (dexjax.spaces layout).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dexjax import spaces


@dataclasses.dataclass(frozen=True)
class WorkspaceConfig:
    """Attributes:
        enabled: move the sequences (False: keep the sources' own frames).
        centre_pos: m, world centre of the anchor box.
        half_range_m: m, half-widths (x, y, z) of the anchor box.
        centre_rot6d: the central palm orientation (rot6d; dexjax.spaces).
        max_angle_deg: anchors' orientations are within this angle of the central one.
    """

    enabled: bool = False
    centre_pos: tuple[float, float, float] = (0.0, 0.0, 0.2)
    half_range_m: tuple[float, float, float] = (0.15, 0.15, 0.08)
    centre_rot6d: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    max_angle_deg: float = 30.0

    def __post_init__(self):
        if len(self.centre_pos) != 3 or len(self.half_range_m) != 3 or min(self.half_range_m) < 0:
            raise ValueError(f"WorkspaceConfig: centre_pos {self.centre_pos} and half_range_m "
                             f"{self.half_range_m} must be 3 values (ranges >= 0 m)")
        if len(self.centre_rot6d) != 6:
            raise ValueError(f"WorkspaceConfig.centre_rot6d has {len(self.centre_rot6d)} values; "
                             "expected 6")
        if not 0 <= self.max_angle_deg <= 180:
            raise ValueError(f"WorkspaceConfig.max_angle_deg is {self.max_angle_deg}; expected "
                             "0..180")


def sample_anchor(cfg: WorkspaceConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One anchor: (position [3] m, rotation [3, 3]) in the workspace."""
    pos = np.asarray(cfg.centre_pos) + rng.uniform(-1, 1, 3) * np.asarray(cfg.half_range_m)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(cfg.max_angle_deg) * rng.uniform()
    centre = spaces.rot6d_to_matrix(np.asarray(cfg.centre_rot6d, np.float64), xp=np)
    return pos, spaces.axis_angle_to_matrix(axis * angle, xp=np) @ centre


def move_to_anchor(actions: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Apply the rigid world transform that takes the first palm pose of ``actions`` to
    (pos, rot): p_t' = pos + M (p_t - p_0), R_t' = M R_t with M = rot R_0^T. Hand joints are
    unchanged."""
    spaces.check_action_shape(actions, "actions")
    a = np.asarray(actions, np.float64)
    r_t = spaces.rot6d_to_matrix(a[:, spaces.WRIST_ROT6D], xp=np)
    m = rot @ r_t[0].T
    out = a.copy()
    out[:, spaces.WRIST_POS] = pos + (a[:, spaces.WRIST_POS] - a[0, spaces.WRIST_POS]) @ m.T
    out[:, spaces.WRIST_ROT6D] = spaces.matrix_to_rot6d(m[None] @ r_t, xp=np)
    return out.astype(actions.dtype)


def place_in_workspace(sequences: list[np.ndarray], cfg: WorkspaceConfig, seed: int
                       ) -> list[np.ndarray]:
    """Each [T, 25] sequence moved to its own anchor (reproducible from ``seed``); unchanged when
    the workspace is disabled."""
    if not cfg.enabled:
        return sequences
    rng = np.random.default_rng([seed, 0x5EED])
    return [move_to_anchor(s, *sample_anchor(cfg, rng)) for s in sequences]
