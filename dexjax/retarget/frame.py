"""One frame's IK with the generic ``dexjax.ik.solve``: the previous, synchronised solver.

Shape letters: F = 5 fingers, C = 4 keypoints of a chain, J = 16 joints.

``solve_frame`` runs the two stages of dexjax.retarget.stages for all five fingers of one frame
with forward-mode Jacobians of dexjax.hand.kinematics (the four 3-DoF fingers one vmapped solve,
``stacked_fingers``, the thumb another), as the previous solver ran it along a sequence (all
fingers of a frame synchronised). tests/test_retarget.py compares the sequence solver
(dexjax.retarget.sequence) with it.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from dexjax.hand.kinematics import finger_forward
from dexjax.ik import solve
from dexjax.retarget.config import RetargetConfig
from dexjax.retarget.stages import FrameSolution, limit_polish, stage_weights, temporal_weight
from dexjax.spaces import FINGER_JOINTS, FINGER_KEYPOINTS, FINGERS, NUM_HAND_JOINTS

STACKED: tuple[str, ...] = ("index", "middle", "ring", "pinky")
"""The 3-DoF fingers, solved as one vmapped batch (``stacked_fingers``); FINGERS = thumb +
STACKED."""
assert FINGERS == ("thumb", *STACKED)


def _finger_residual(q, hand, targets, weights, q_ref, w_reg, *, finger):
    """Weighted keypoint errors of a finger's chain (entries 1..3) and a joint pull.

    Args:
        q: [n] the finger's joints, radians.
        targets: [C, 3] palm frame, metres. weights: [C - 1] for keypoints 1..3 (tip last).
        q_ref: [n] radians. w_reg: [] m/rad.

    Returns:
        [3 (C - 1) + n] metres.
    """
    kp = finger_forward(hand, finger, q)
    r_kp = (weights[:, None] * (kp[1:] - targets[1:])).reshape(-1)
    return jnp.concatenate([r_kp, w_reg * (q - q_ref)])


def _keypoint_cost(res) -> jnp.ndarray:
    """The keypoint part of a stage's cost (without the joint pull, which depends on the start:
    starts are compared by how well they fit the targets alone)."""
    r = res.residual[: res.residual.shape[0] - res.x.shape[0]]
    return 0.5 * jnp.sum(r * r)


def solve_finger(
    hand,
    finger: str,
    targets: jnp.ndarray,
    x0: jnp.ndarray,
    warm: jnp.ndarray,
    cfg: RetargetConfig,
    max_iters: jnp.ndarray | int,
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """IK of one finger of one frame (two stages, module docstring).

    Args:
        hand: HandKinematics.
        finger: a name in FINGERS (static).
        targets: [C, 3] palm-frame targets of the finger's chain, metres (entry 0 unused).
        x0: [n] start, radians: the previous frame's solution on warm frames.
        warm: [] bool, x0 is the previous frame's solution (the temporal pull and the polish
            step limit apply); False on the first frame's starts.
        cfg: retargeting settings (static).
        max_iters: LM budget of each stage (may be traced).

    Returns:
        (q [n] rad, tip residual [] m, converged [] bool, iterations [] int32, stage-1 cost []).
    """
    idx = jnp.asarray(FINGER_JOINTS[finger])
    lower, upper = hand.lower[idx], hand.upper[idx]
    dtype = targets.dtype
    fn = functools.partial(_finger_residual, finger=finger)
    w_k, w_q = stage_weights(finger, cfg)

    def body(x, inp):
        w, w_reg = inp
        # q_ref: the start of each stage (stage 1: the previous frame on warm frames; stage 2:
        # the stage-1 pose).
        res = solve(
            fn,
            x,
            lower,
            upper,
            cfg.lm,
            hand,
            targets,
            w,
            x,
            w_reg,
            max_iters=max_iters,
        )
        return res.x, (res.x, res.converged, res.iterations, _keypoint_cost(res))

    weights = jnp.asarray([[w_k, w_k, 1.0], [0.0, 0.0, 1.0]], dtype)
    w_pull = temporal_weight(finger_forward(hand, finger, x0)[-1], targets[-1], w_q, cfg)
    w_regs = jnp.stack([jnp.where(warm, w_pull, 0.0), jnp.asarray(cfg.polish_weight)]).astype(dtype)
    _, (qs, convs, its, costs) = jax.lax.scan(body, x0, (weights, w_regs))
    cands = jnp.stack([qs[0], limit_polish(x0, qs[0], qs[1], warm, cfg)])
    tips = jax.vmap(lambda x: finger_forward(hand, finger, x)[-1])(cands)
    errs = jnp.linalg.norm(tips - targets[-1], axis=-1)
    # The (limited) polish is kept where it brings the fingertip closer than stage 1 did.
    k = jnp.where(errs[1] <= errs[0], 1, 0)
    return cands[k], errs[k], convs[k], jnp.sum(its), costs[0]


def stacked_fingers(hand):
    """The four 3-DoF fingers as one batch of hands, so one vmapped solve serves them all.

    Index, middle, ring and pinky have the same kinematic structure (same steps, same keypoint
    frames, DIP following PIP); only their numbers differ. Returned is a HandKinematics pytree
    with a leading axis of 4 whose *index-finger* slot holds, in row i, the parameters of finger
    ``STACKED[i]``: ``finger_forward(h_i, "index", q)`` then is that finger's kinematics, and
    ``jax.vmap`` runs the four fingers in one LM loop instead of four.

    Raises:
        ValueError: if a finger's structure differs from the index finger's.
    """
    ref = FINGERS.index("index")
    ref_joints = jnp.asarray(FINGER_JOINTS["index"])
    ref_kps = FINGER_KEYPOINTS["index"]

    def local(f):
        joints = FINGER_JOINTS[FINGERS[f]]
        return tuple(joints.index(j) if j >= 0 else -1 for j in hand.step_src[f])

    hands = []
    for name in STACKED:
        f = FINGERS.index(name)
        kps = FINGER_KEYPOINTS[name]
        same = local(f) == local(ref) and [hand.kp_frame[k] for k in kps] == [
            hand.kp_frame[k] for k in ref_kps
        ]
        if not same:
            raise ValueError(
                f"the {name} chain is not structured like the index chain; "
                "expected equal steps and keypoint frames"
            )
        sub = {
            k: getattr(hand, k).at[ref].set(getattr(hand, k)[f])
            for k in ("step_pos", "step_rot", "step_anchor", "step_axis", "step_c0", "step_c1")
        }
        sub["kp_offset"] = hand.kp_offset.at[jnp.asarray(ref_kps)].set(
            hand.kp_offset[jnp.asarray(kps)]
        )
        joints = jnp.asarray(FINGER_JOINTS[name])
        sub["lower"] = hand.lower.at[ref_joints].set(hand.lower[joints])
        sub["upper"] = hand.upper.at[ref_joints].set(hand.upper[joints])
        hands.append(hand.replace(**sub))
    return jax.tree.map(lambda *xs: jnp.stack(xs), *hands)


def solve_frame(
    hand,
    fingers,
    targets: jnp.ndarray,
    q_init: jnp.ndarray,
    warm: jnp.ndarray,
    cfg: RetargetConfig,
    max_iters: jnp.ndarray | int,
) -> FrameSolution:
    """IK of all five fingers of one frame from one start.

    Args:
        hand: HandKinematics.
        fingers: ``stacked_fingers(hand)``.
        targets: [F, C, 3] palm frame, metres (FINGERS order, FINGER_KEYPOINTS chains).
        q_init: [J] start, radians.
        warm: [] bool, q_init is the previous frame's solution (solve_finger).
        cfg: static settings.
        max_iters: LM budget per stage (may be traced).

    Returns:
        FrameSolution.
    """
    dtype = targets.dtype
    thumb_idx = jnp.asarray(FINGER_JOINTS["thumb"])
    idx4 = jnp.asarray([FINGER_JOINTS[f] for f in STACKED])  # [4, 3]
    q_init = q_init.astype(dtype)
    thumb = solve_finger(hand, "thumb", targets[0], q_init[thumb_idx], warm, cfg, max_iters)
    fing = jax.vmap(lambda h, t, x: solve_finger(h, "index", t, x, warm, cfg, max_iters))(
        fingers, targets[1:], q_init[idx4]
    )
    q = jnp.zeros(NUM_HAND_JOINTS, dtype).at[thumb_idx].set(thumb[0]).at[idx4].set(fing[0])
    per_finger = [jnp.concatenate([a[None], b]) for a, b in zip(thumb[1:], fing[1:])]
    return FrameSolution(q, *per_finger)
