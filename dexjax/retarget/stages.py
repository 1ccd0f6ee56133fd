"""The two stages of one finger's IK on one frame, shared by both solvers.

Each finger is its own small box-constrained least-squares problem, in two stages:

- stage 1: ``r(q) = [tip - t_tip, w_k (k1 - t_k1), w_k (k2 - t_k2), w_q (q - q_prev)]``: the
  fingertip, optionally the two intermediate keypoints (for the 4-DoF thumb, whose one redundant
  direction they resolve towards the human thumb's shape), and, on warm frames only, a temporal
  pull to the previous frame's solution (``w_q`` m/rad, so ``w_q * 1 rad`` weighs like that many
  metres of fingertip error). One warm frame is then a proximal step: a joint direction whose
  fingertip sensitivity sigma (m/rad) is well above ``w_q`` takes most of the step the target
  asks for, one with sigma << w_q (the abduction of a curled finger, whose fingertip lies near the
  abduction axis; the thumb's redundant direction) barely moves. Without it the exact solution
  of such directions jumps: abduction from limit to limit, thumb branches 0.8 rad apart with
  the fingertip met. On the first frame's starts there is no previous frame and no pull, so the
  cold solve is the plain (nearest-feasible) fingertip IK.
- stage 2 ("polish"): ``r(q) = [tip - t_tip, w_p (q - q_stage1)]`` from the stage-1 solution
  makes a reachable fingertip exact (to O(w_p^2)). On warm frames its step from the stage-1 pose
  is limited joint by joint (``limit_polish``) to what stage 1 moved that joint plus
  ``polish_max_step``: the polish finishes well-determined steps and cannot bring back the jumps
  along ill-determined ones; later frames then approach the target through the pull. The
  (limited) polish is kept where it brings the fingertip closer than stage 1, and the residual
  of the returned pose is reported.

dexjax.retarget.frame solves one frame this way with the generic ``dexjax.ik.solve`` (the
previous, synchronised solver, the tests' reference); dexjax.retarget.sequence solves whole
sequences, every finger at its own pace.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from dexjax.retarget.config import RetargetConfig


@struct.dataclass
class FrameSolution:
    """IK result of one frame (leading axes added by scan/vmap).

    Attributes:
        q: [J] joint angles, radians, inside the limits.
        tip_residual: [F] fingertip distance to its target, metres.
        converged: [F] bool, the final LM stage of each finger met a stopping test.
        iterations: [F] int32, LM iterations used (all stages).
        cost: [F] stage-1 keypoint cost (fingertip and keypoint terms, not the joint pull), m^2;
            picks among starts.
    """

    q: jnp.ndarray
    tip_residual: jnp.ndarray
    converged: jnp.ndarray
    iterations: jnp.ndarray
    cost: jnp.ndarray


def stage_weights(finger: str, cfg: RetargetConfig) -> tuple[float, float]:
    """(intermediate keypoint weight, temporal pull weight) of a finger's first stage."""
    if finger == "thumb":
        return cfg.thumb_keypoint_weight, cfg.thumb_joint_weight
    return cfg.finger_keypoint_weight, cfg.finger_joint_weight


def temporal_weight(tip_start, tip_target, w_q: float, cfg: RetargetConfig) -> jnp.ndarray:
    """The stage-1 temporal pull (m/rad) of a warm frame, grown with the start's fingertip error.

    Args:
        tip_start: [3, ...] fingertip at the start (the previous frame's pose), palm frame, metres
            (trailing axes: a batch).
        tip_target: [3, ...] this frame's fingertip target, metres.
        w_q: the finger's configured pull, m/rad ([] or [...]).
        cfg: settings (``pull_error_scale`` metres, ``pull_max_factor``).

    Returns:
        [...] ``w_q * clip(|tip_start - tip_target| / pull_error_scale, 1, pull_max_factor)``.
        The fingertip term's pull on an ill-determined joint grows with the distance to the
        target (its curvature along the abduction of a curled finger is about lever arm x
        error), so a fixed pull that is enough near the target lets a target centimetres out of
        reach swing a joint from limit to limit; growing the pull with the error keeps such
        frames on the warm-start side. The cap bounds how far the pose may lag behind far-off
        targets. ``pull_error_scale = 0`` disables the growth.
    """
    if cfg.pull_error_scale == 0:
        return jnp.broadcast_to(jnp.asarray(w_q, tip_start.dtype), tip_start.shape[1:])
    err = jnp.sqrt(jnp.sum((tip_start - tip_target) ** 2, axis=0))
    return w_q * jnp.clip(err / cfg.pull_error_scale, 1.0, cfg.pull_max_factor)


def limit_polish(q_start, q_stage1, q_polish, warm, cfg: RetargetConfig) -> jnp.ndarray:
    """The polish (stage 2) pose with its step from the stage-1 pose limited, joint by joint.

    Args:
        q_start: [n, ...] the stage-1 start (the previous frame's pose on warm frames), radians
            (trailing axes: a batch).
        q_stage1: [n, ...] stage-1 pose. q_polish: [n, ...] polish pose.
        warm: [...] bool, the frame was warm-started from the previous frame.
        cfg: settings (``polish_max_step`` radians, ``polish_step_ratio``).

    Returns:
        [n, ...] on warm frames ``q_stage1 + clip(q_polish - q_stage1, -a, a)`` with
        ``a = polish_step_ratio * |q_stage1 - q_start| + polish_max_step`` (exactly ``q_polish``
        in the joints the limit does not cut); ``q_polish`` on cold frames. Where the fingertip
        determines a joint well, the temporally regularised stage 1 already takes most of the step
        and the polish finishes it within the limit; a polish that must move a joint much further
        than stage 1 did follows an ill-conditioned direction (the abduction of a curled finger,
        the thumb's redundant direction) and would make the trajectory jump: it is cut, and later
        frames approach the target through the pull.
    """
    allow = cfg.polish_step_ratio * jnp.abs(q_stage1 - q_start) + cfg.polish_max_step
    step = q_polish - q_stage1
    cut = warm & (jnp.abs(step) > allow)
    return jnp.where(cut, q_stage1 + jnp.clip(step, -allow, allow), q_polish)
