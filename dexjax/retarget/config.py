"""RetargetConfig: every setting of the retargeter, frozen and validated."""

from __future__ import annotations

import dataclasses
import math

from dexjax.configs import check_positive_ints
from dexjax.ik import LMConfig

_DEFAULT_LM = LMConfig(max_iters=30, tau=1e-3, cost_tol=2e-12, gtol=1e-9, xtol=1e-6, ftol=1e-4)
"""float32-friendly stopping tests: a fingertip residual below ~2 micrometres, a projected
gradient below 1e-9 m^2/rad (stationary: the nearest feasible point of an unreachable target),
steps below 1e-6 of the joint vector, or an accepted step that improves a nonzero cost by less than
1e-4 of itself (at a residual of 1 mm that is a change of 0.05 micrometres)."""


@dataclasses.dataclass(frozen=True)
class RetargetConfig:
    """Settings of ``dexjax.retarget.retarget``.

    Attributes:
        lm: Levenberg-Marquardt settings of every finger solve (and of the thumb's polish).
        num_starts: starts of the first frame of each sequence (box centre + a low-discrepancy
            spread over the joint limits); later frames start from the previous frame's solution.
        first_frame_iters: iteration budget of the first frame's solves (no warm start there).
        calibration: how human finger lengths are measured: "sequence" (median bone lengths over
            the sequence) or "first_frame" (one reference pose). See dexjax.retarget.mapping.
        finger_keypoint_weight: weight of the two intermediate keypoints (PIP, DIP) of the 3-DoF
            fingers relative to the fingertip. 0 makes the fingertip exact (3 DoF, 3 equations).
        finger_joint_weight: temporal pull (m/rad) of a 3-DoF finger's joints towards the previous
            frame's solution in the first stage of warm frames: a joint direction whose fingertip
            sensitivity is well below this barely moves per frame (the abduction of a curled
            finger), so ill-determined directions do not jump; dexjax.retarget.stages. 0.04 keeps
            the real sequence's robot bone angles within 1.5x the human's + 0.1 rad.
        thumb_keypoint_weight: weight of the thumb's MCP and IP keypoint targets in the thumb's
            first stage. The thumb has 4 DoF for a 3-D fingertip, one redundant direction: these
            terms pick the solution whose shape resembles the human thumb.
        thumb_joint_weight: the same temporal pull for the thumb (keeps its redundant direction
            on one branch).
        pull_error_scale, pull_max_factor: the temporal pulls grow by the factor
            ``clip(e / pull_error_scale, 1, pull_max_factor)`` with the previous pose's fingertip
            distance e to this frame's target (metres; scale 0: fixed pull;
            dexjax.retarget.stages.temporal_weight). On the real sequence the factor trades jumps
            for lag on targets out of reach: cap 3 leaves 4 joint steps > 0.3 rad on frames
            whose human bone angles change < 0.3 rad, p95 residual 16 mm; no cap: none, 26 mm.
        polish_weight: weight (m/rad) of the second, fingertip-only stage, which pulls towards the
            first stage's solution: the fingertip becomes exact while the redundant direction stays
            where the first stage put it.
        polish_max_step, polish_step_ratio: on warm frames the polish may move each joint from
            the stage-1 pose by at most ``polish_step_ratio`` times that joint's stage-1 move plus
            ``polish_max_step`` (radians); a longer polish step is cut there and later frames
            approach the target through the temporal pull (dexjax.retarget.stages.limit_polish).
        hand_size_range: accepted median wrist -> middle-MCP distance of the input in metres;
            outside it the input is rejected as wrong units (e.g. centimetres) or not a hand.
        min_palm_size: a frame whose wrist -> middle-MCP distance is below this (metres) has no
            defined hand frame and is treated like a NaN frame (flagged and bridged).
        length_bucket: sequences of a batch are padded (repeating the last frame) to a multiple
            of this many frames, so batches of similar lengths share one compiled program.
    """

    lm: LMConfig = _DEFAULT_LM
    num_starts: int = 8
    first_frame_iters: int = 60
    calibration: str = "sequence"
    finger_keypoint_weight: float = 0.0
    finger_joint_weight: float = 0.04
    thumb_keypoint_weight: float = 0.3
    thumb_joint_weight: float = 0.05
    pull_error_scale: float = 0.01
    pull_max_factor: float = 3.0
    polish_weight: float = 1e-3
    polish_max_step: float = 0.07
    polish_step_ratio: float = 1.0
    hand_size_range: tuple[float, float] = (0.04, 0.2)
    min_palm_size: float = 0.01
    length_bucket: int = 64

    def __post_init__(self):
        if not isinstance(self.lm, LMConfig):
            raise ValueError(f"RetargetConfig.lm is {type(self.lm).__name__}; expected LMConfig")
        check_positive_ints(self, "num_starts", "first_frame_iters", "length_bucket")
        if self.calibration not in ("sequence", "first_frame"):
            raise ValueError(
                f"RetargetConfig.calibration is {self.calibration!r}; expected "
                "'sequence' or 'first_frame'"
            )
        if not (isinstance(self.pull_max_factor, (int, float)) and self.pull_max_factor >= 1):
            raise ValueError(
                f"RetargetConfig.pull_max_factor is {self.pull_max_factor!r}; "
                "expected a number >= 1"
            )
        for name in (
            "finger_keypoint_weight",
            "finger_joint_weight",
            "thumb_keypoint_weight",
            "thumb_joint_weight",
            "polish_weight",
            "pull_error_scale",
            "polish_max_step",
            "polish_step_ratio",
            "min_palm_size",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v >= 0 and not math.isnan(v)):
                raise ValueError(f"RetargetConfig.{name} is {v!r}; expected a number >= 0")
        lo, hi = self.hand_size_range
        if not (0 < lo < hi):
            raise ValueError(
                f"RetargetConfig.hand_size_range is {self.hand_size_range!r}; "
                "expected (low, high) metres with 0 < low < high"
            )
