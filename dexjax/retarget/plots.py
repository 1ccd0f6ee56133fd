"""A picture of retargeting: human keypoints beside the robot hand's keypoints, a few frames.

Both hands are drawn in the robot palm frame (x towards the pinky, y along the fingers, z the back
of the hand), the human one through the calibration rotation of dexjax.retarget.mapping (not
scaled: its true size), the robot one from forward kinematics of the retargeted joints, with its
fingertip targets as crosses.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dexjax.data.containers import HandMotion, Trajectory
from dexjax.hand.kinematics import forward_kinematics, load_hand
from dexjax.results import savefig
from dexjax.retarget.config import RetargetConfig
from dexjax.retarget.mapping import finger_targets, hand_frame
from dexjax.retarget.pipeline import prepare_motion, robot_reference
from dexjax.spaces import FINGER_KEYPOINTS, FINGERS, HAND

_COLOURS = ("tab:red", "tab:orange", "tab:green", "tab:blue", "tab:purple")


def _draw_hand(ax, kp: np.ndarray, title: str, targets: np.ndarray | None = None) -> None:
    """kp: [21, 3] metres. targets: optional [F, 3] fingertip targets."""
    kp_mm = 1e3 * kp
    for colour, finger in zip(_COLOURS, FINGERS):
        chain = kp_mm[[0, *FINGER_KEYPOINTS[finger]]]
        ax.plot(chain[:, 0], chain[:, 1], chain[:, 2], "-o", color=colour, ms=2.5, lw=1.5)
    palm = kp_mm[[FINGER_KEYPOINTS[f][0] for f in FINGERS[1:]]]
    ax.plot(palm[:, 0], palm[:, 1], palm[:, 2], "-", color="grey", lw=1)
    if targets is not None:
        t = 1e3 * targets
        ax.scatter(t[:, 0], t[:, 1], t[:, 2], marker="x", color="k", s=25)
    ax.set_title(title, fontsize=8)
    ax.set_xlim(-150, 90)
    ax.set_ylim(-20, 240)
    ax.set_zlim(-130, 110)
    ax.set_box_aspect((240, 260, 240))
    ax.view_init(elev=25, azim=-60)
    ax.tick_params(labelsize=5)
    ax.set_xlabel("x mm", fontsize=6)
    ax.set_ylabel("y mm", fontsize=6)


def plot_strip(
    human_kp: np.ndarray,
    robot_kp: np.ndarray,
    frames: Sequence[int],
    path: str | Path,
    targets: np.ndarray | None = None,
    residual: np.ndarray | None = None,
) -> Path:
    """Write a PNG: one column per frame, the human hand above the robot hand.

    Args:
        human_kp: [T, 21, 3] human keypoints in the palm frame, metres.
        robot_kp: [T, 21, 3] robot keypoints, palm frame, metres.
        frames: indices into T to draw.
        path: output .png.
        targets: optional [T, F, 3] fingertip targets, palm frame, metres.
        residual: optional [T, F] fingertip residuals, metres (shown in the titles).

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = list(frames)
    fig = plt.figure(figsize=(2.6 * len(frames), 5.4), dpi=130)
    for col, t in enumerate(frames):
        ax = fig.add_subplot(2, len(frames), col + 1, projection="3d")
        _draw_hand(ax, human_kp[t], f"human, frame {t}")
        ax = fig.add_subplot(2, len(frames), len(frames) + col + 1, projection="3d")
        title = f"robot, frame {t}"
        if residual is not None:
            title += f"\nmax tip err {1e3 * float(np.max(residual[t])):.1f} mm"
        _draw_hand(ax, robot_kp[t], title, None if targets is None else targets[t])
    fig.tight_layout()
    path = savefig(fig, path)
    plt.close(fig)
    return path


def plot_retarget_strip(
    motion: HandMotion,
    trajectory: Trajectory,
    path: str | Path,
    frames: Sequence[int] | None = None,
    cfg: RetargetConfig = RetargetConfig(),
    hand=None,
) -> Path:
    """``plot_strip`` of a motion and its retargeted trajectory.

    Args:
        motion: the input HandMotion. trajectory: ``retarget(motion, cfg)``.
        path: output .png. frames: default 6 frames evenly spread over the sequence.
        cfg: the config used for retargeting (for the calibration). hand: HandKinematics.

    Returns:
        The path written.
    """
    hand = load_hand() if hand is None else hand
    prep = prepare_motion(motion, cfg)
    ref = robot_reference(hand)
    kp = jnp.asarray(prep.keypoints, ref.frame.dtype)
    rot = jax.vmap(lambda k: ref.frame @ hand_frame(k).T)(kp)  # palm <- wrist frame, [T, 3, 3]
    human = np.asarray(jnp.einsum("tij,tkj->tki", rot, kp - kp[:, :1]))
    scales = ref.lengths / jnp.asarray(prep.human_lengths, ref.frame.dtype)
    targets = jax.vmap(lambda k: finger_targets(k, scales, ref.bases, ref.frame)[0])(kp)
    q = jnp.asarray(trajectory.actions[:, HAND], ref.frame.dtype)
    robot = np.asarray(jax.vmap(lambda x: forward_kinematics(hand, x))(q))
    if frames is None:
        frames = np.linspace(0, motion.num_frames - 1, 6).round().astype(int).tolist()
    return plot_strip(
        human,
        robot,
        frames,
        path,
        np.asarray(targets[:, :, -1]),
        trajectory.extras.get("fingertip_residual"),
    )
