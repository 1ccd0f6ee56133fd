"""The retargeting overlay figure: human targets and robot keypoints of retargeted frames.

Glue over ``dexjax.retarget`` and ``dexjax.hand`` (no maths of its own): the human keypoints as the
retargeter sees them (each finger chain anchored at the robot's base keypoint and scaled to the
robot's finger length, in the robot palm frame) and the robot's keypoints at the solved joints
(``overlay_from_trajectory``, ``overlay_keypoints``), drawn over each other by
``retarget_overlay`` (one frame) and ``retarget_overlays`` (several side by side).
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from dexjax.analysis.plots import axes_or_new, pyplot
from dexjax.data.containers import HandMotion, Trajectory, load
from dexjax.hand.kinematics import forward_kinematics, load_hand
from dexjax.retarget.config import RetargetConfig
from dexjax.retarget.mapping import finger_targets
from dexjax.retarget.pipeline import prepare_motion, retarget, robot_reference
from dexjax.spaces import FINGER_KEYPOINTS, FINGERS, FINGERTIPS, HAND


def find_trajectory(run_path) -> Path | None:
    """The first ``*.npz`` in a retarget run's folder (not below checkpoints/) that loads as a
    ``Trajectory`` with ``targets`` in its extras, or None."""
    for p in sorted(Path(run_path).rglob("*.npz")):
        if "checkpoints" in p.parts:
            continue
        try:
            traj = load(p, expect=Trajectory)
        except (ValueError, KeyError, TypeError):
            continue
        if "targets" in traj.extras:
            return p
    return None


def overlay_from_trajectory(traj, hand=None) -> tuple[np.ndarray, np.ndarray]:
    """(human [T, 21, 3], robot [T, 21, 3]) metres, palm frame, of a retargeted Trajectory whose
    extras hold ``targets`` [T, 5, 4, 3] (the retargeter's palm-frame finger targets).

    human[:, 0] is the robot's wrist keypoint (the chains are anchored at the robot's bases).
    """
    if "targets" not in traj.extras:
        raise ValueError(f"trajectory extras {sorted(traj.extras)} hold no 'targets' "
                         "[T, 5, 4, 3]: retarget with dexjax.retarget to get them")
    targets = np.asarray(traj.extras["targets"])
    if targets.shape[1:] != (5, 4, 3) or targets.shape[0] != traj.actions.shape[0]:
        raise ValueError(f"targets have shape {targets.shape}: expected "
                         f"[{traj.actions.shape[0]}, 5, 4, 3]")
    hand = load_hand() if hand is None else hand
    robot = np.asarray(jax.vmap(forward_kinematics, in_axes=(None, 0))(
        hand, np.asarray(traj.actions[:, HAND], np.float32)))
    human = np.repeat(robot[:, :1], 21, axis=1)
    for f, name in enumerate(FINGERS):
        human[:, list(FINGER_KEYPOINTS[name])] = targets[:, f]
    return human, robot


def overlay_keypoints(keypoints: np.ndarray, fps: float = 30.0, cfg=None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Retarget ``keypoints`` and return both skeletons in the robot palm frame.

    Args:
      keypoints: [T, 21, 3] metres, wrist frame, ``dexjax.spaces.KEYPOINTS`` order.
      fps: frames per second of the sequence.
      cfg: a ``dexjax.retarget.config.RetargetConfig`` (default one).

    Returns:
      (human [T, 21, 3], robot [T, 21, 3]) metres, palm frame. human[:, 0] is the robot's wrist
      keypoint (the chains are anchored at the robot, not at the human wrist).
    """
    keypoints = np.asarray(keypoints, dtype=np.float64)
    if keypoints.ndim != 3 or keypoints.shape[1:] != (21, 3):
        raise ValueError(f"keypoints have shape {keypoints.shape}: expected [T, 21, 3]")
    cfg = RetargetConfig() if cfg is None else cfg
    hand = load_hand()
    motion = HandMotion.from_wrist_frame_keypoints(keypoints, fps=fps)
    traj = retarget(motion, cfg, hand)
    if "targets" not in traj.extras:  # a retargeter that keeps no targets: rebuild them its way
        prep = prepare_motion(motion, cfg)
        ref = robot_reference(hand)
        targets, _ = jax.vmap(finger_targets, in_axes=(0, None, None, None))(
            np.asarray(prep.keypoints, np.float32), ref.lengths / prep.human_lengths, ref.bases,
            ref.frame)
        traj = dataclasses.replace(traj, extras={**traj.extras, "targets": np.asarray(targets)})
    return overlay_from_trajectory(traj, hand)


def _bones() -> list[tuple[int, int]]:
    bones = []
    for chain in FINGER_KEYPOINTS.values():
        bones.append((0, chain[0]))
        bones.extend(itertools.pairwise(chain))
    return bones


def retarget_overlay(
    human: np.ndarray,
    robot: np.ndarray,
    *,
    ax: Any = None,
    plane: str | None = None,
    title: str | None = None,
    labels: tuple[str, str] = ("human (scaled)", "robot"),
) -> Any:
    """Human and robot hand skeletons of one frame drawn over each other.

    Args:
      human: [21, 3] metres, keypoints in ``dexjax.spaces.KEYPOINTS`` order, in the frame the
        retargeter matches (the robot palm frame, after its scaling).
      robot: [21, 3] metres, the robot's keypoints (forward kinematics of the retargeted joints).
      ax: an Axes; a 3-D one draws in 3-D, a 2-D one needs ``plane``.
      plane: ``"xy"``, ``"xz"`` or ``"yz"`` to draw a 2-D projection; None draws in 3-D.

    Returns:
      The Axes.
    """
    human, robot = np.asarray(human, dtype=float), np.asarray(robot, dtype=float)
    for name, k in (("human", human), ("robot", robot)):
        if k.shape != (21, 3):
            raise ValueError(f"{name} keypoints have shape {k.shape}: expected (21, 3)")
    if plane is not None and (len(plane) != 2 or not set(plane) <= set("xyz")):
        raise ValueError(f"plane={plane!r}: expected one of 'xy', 'xz', 'yz' or None")
    dims = [("xyz".index(c)) for c in plane] if plane else [0, 1, 2]
    ax = axes_or_new(ax, figsize=(4.5, 4.5), projection=None if plane else "3d")
    for pts, label, style in ((human, labels[0], {"color": "tab:blue", "ls": "--"}),
                              (robot, labels[1], {"color": "tab:orange", "ls": "-"})):
        for n, (a, b) in enumerate(_bones()):
            seg = pts[[a, b]][:, dims]
            ax.plot(*seg.T, lw=1.5, label=label if n == 0 else None, **style)
        ax.scatter(*pts[:, dims].T, s=8, color=style["color"])
    for t in FINGERTIPS:
        seg = np.stack([human[t], robot[t]])[:, dims]
        ax.plot(*seg.T, color="red", lw=0.8)
    ax.set_xlabel(f"{'xyz'[dims[0]]} (m)")
    ax.set_ylabel(f"{'xyz'[dims[1]]} (m)")
    if not plane:
        ax.set_zlabel("z (m)")
        lo, hi = np.vstack([human, robot]).min(0), np.vstack([human, robot]).max(0)
        c, r = (lo + hi) / 2, (hi - lo).max() / 2 + 1e-3
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_zlim(c[2] - r, c[2] + r)
    else:
        ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return ax


def retarget_overlays(human: np.ndarray, robot: np.ndarray, frames: Sequence[int],
                      plane: str | None = None) -> Any:
    """``retarget_overlay`` for several frames side by side. human, robot: [T, 21, 3] metres.

    Returns:
      The Figure.
    """
    human, robot = np.asarray(human), np.asarray(robot)
    if human.shape != robot.shape or human.ndim != 3:
        raise ValueError(f"human {human.shape} and robot {robot.shape}: expected two [T, 21, 3]")
    bad = [f for f in frames if not 0 <= f < len(human)]
    if bad:
        raise ValueError(f"frames {bad} are outside 0..{len(human) - 1}")
    fig = pyplot().figure(figsize=(4.0 * len(frames), 4.0))
    for i, f in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), i + 1, projection=None if plane else "3d")
        retarget_overlay(human[f], robot[f], ax=ax, plane=plane, title=f"frame {f}")
    fig.tight_layout()
    return fig
