"""dexjax.retarget: human hand keypoints -> 25-D robot trajectories (per-finger LM fingertip IK).

``retarget(motion, cfg) -> Trajectory`` and ``retarget_batch(motions, cfg)``; the frames, the
calibration and the scaling are explained in dexjax.retarget.mapping, the IK's two stages in
dexjax.retarget.stages (solved along sequences by dexjax.retarget.sequence, one frame by
dexjax.retarget.frame), the checks and NaN handling in dexjax.retarget.pipeline.
"""

from dexjax.retarget.config import RetargetConfig
from dexjax.retarget.frame import solve_frame, stacked_fingers
from dexjax.retarget.mapping import calibrate_human_lengths, finger_targets, hand_frame, palm_pose
from dexjax.retarget.pipeline import (
    bridge,
    prepare_motion,
    retarget,
    retarget_arrays,
    retarget_arrays_batch,
    retarget_arrays_split,
    retarget_batch,
    robot_reference,
)
from dexjax.retarget.sequence import solve_sequence, solve_sequences
from dexjax.retarget.stages import FrameSolution

__all__ = [
    "FrameSolution",
    "RetargetConfig",
    "bridge",
    "calibrate_human_lengths",
    "finger_targets",
    "hand_frame",
    "palm_pose",
    "prepare_motion",
    "retarget",
    "retarget_arrays",
    "retarget_arrays_batch",
    "retarget_arrays_split",
    "retarget_batch",
    "robot_reference",
    "solve_frame",
    "solve_sequence",
    "solve_sequences",
    "stacked_fingers",
]
