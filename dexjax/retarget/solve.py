"""Per-finger fingertip IK of one frame, and of a whole sequence with warm starts.

Shape letters: T frames, F = 5 fingers, C = 4 keypoints of a chain, S starts, J = 16 joints.

Each finger is its own small box-constrained least-squares problem (dexjax.ik.solve), in two
stages that are one ``lax.scan`` over the same compiled LM loop:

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

``solve_frame`` solves one frame with the generic ``dexjax.ik.solve`` (forward-mode Jacobians of
dexjax.hand.kinematics; the four 3-DoF fingers one vmapped solve, ``stacked_fingers``, the thumb
another), as the previous, synchronised solver ran it; the tests compare the two.

Along sequences (``solve_sequences``, B at once) every finger of every sequence is a *slot* that
runs through its frames at its own pace, all 5 B slots in one ``lax.while_loop`` whose problems lie
on a trailing axis, so that every operation is elementwise (structure of arrays;
dexjax.retarget.chain's closed-form kinematics, dexjax.ik's LM step functions). The 3-DoF fingers
take the thumb's structure (``batch_chains``: their coupled DIP hinge driven through a fixed
padding joint), so one loop body serves all five fingers: one loop over 5 B slots replaces a
thumb loop and a finger loop run one after the other (on a CPU an iteration over a few dozen slots
costs little more than over a few), and one body compiles faster. Each loop iteration evaluates
each slot's kinematics once; a slot that finishes a stage or a frame goes on with the next one in
the same iteration, so no finger waits for the slowest problem of the batch (a synchronised batch
runs every frame for as many iterations as its slowest member needs). Each slot solves frame 0 from
``cfg.num_starts`` starts spread over the joint limits, one after the other in the same loop (with
the larger first-frame budget), keeping the start with the lowest stage-1 keypoint cost; every
later frame starts from the previous frame's solution. One loop body serves both (solving the
starts as extra parallel slots in a second loop doubled the compiled program: XLA compile 43 s
against 17 s on 2 cores).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dexjax.hand.kinematics import finger_forward
from dexjax.ik import LMState, box_starts, lm_propose, lm_running, lm_start, lm_update, solve
from dexjax.retarget.chain import ChainConstants, chain_constants, chain_forward
from dexjax.retarget.config import RetargetConfig
from dexjax.spaces import FINGER_JOINTS, FINGER_KEYPOINTS, FINGERS, NUM_HAND_JOINTS

STACKED: tuple[str, ...] = ("index", "middle", "ring", "pinky")
"""The 3-DoF fingers, solved as one vmapped batch (``stacked_fingers``); FINGERS = thumb +
STACKED."""
assert FINGERS == ("thumb", *STACKED)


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
        ``a = polish_step_ratio * |q_stage1 - q_start| + polish_max_step``; ``q_polish`` on cold
        frames. Where the fingertip determines a joint well, the temporally regularised stage 1
        already takes most of the step and the polish finishes it within the limit; a polish that
        must move a joint much further than stage 1 did follows an ill-conditioned direction (the
        abduction of a curled finger, the thumb's redundant direction) and would make the
        trajectory jump: it is cut, and later frames approach the target through the pull.
    """
    allow = cfg.polish_step_ratio * jnp.abs(q_stage1 - q_start) + cfg.polish_max_step
    limited = q_stage1 + jnp.clip(q_polish - q_stage1, -allow, allow)
    return jnp.where(warm, limited, q_polish)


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


@struct.dataclass
class _Chains:
    """The P finger chains of a batch, every one in the thumb's structure (``batch_chains``).

    Attributes:
        consts: ChainConstants [P]; every chain's hinge s is driven by joint s.
        tie: [P] bool, the last hinge follows joint 2 (a coupled DIP: its chain input is q[2],
            and joint 3 is a padding joint fixed at 0 whose Jacobian column is 0).
        active: [n, P] 1 for a real joint, 0 for the padding joint (it gets no joint pull, so it
            does not enter the damping's ``max(diag(J^T J))``).
        lower, upper: [n, P] joint limits, rad (0 and 0 for the padding joint).
        wsq1, wsq2: [K, P] squared weights of the evaluated keypoints in stage 1 and the polish.
        w_q: [P] the stage-1 temporal pull of warm frames, m/rad.
    """

    consts: ChainConstants
    tie: jnp.ndarray
    active: jnp.ndarray
    lower: jnp.ndarray
    upper: jnp.ndarray
    wsq1: jnp.ndarray
    wsq2: jnp.ndarray
    w_q: jnp.ndarray


KEYPOINTS_EVALUATED: tuple[int, ...] = (1, 2, 3)
"""Chain keypoints the sequence solver evaluates (the tip last); the base is fixed."""


def batch_chains(hand, num: int, cfg: RetargetConfig, dtype) -> tuple[_Chains, np.ndarray]:
    """The five fingers of ``num`` sequences as one batch of chains in the thumb's structure.

    The 3-DoF fingers' last hinge (DIP) follows their joint 2 (PIP); written as a chain driven by
    a fourth, padding joint whose input is replaced by joint 2 (``_kinematics``), every finger
    has the thumb's structure, so all five share one loop body. The padding joint is fixed at 0
    (bounds 0, 0), its Jacobian column and pull are 0: the LM steps of the real joints are those of
    the 3-joint problem (the appended zero row and column leave the Cholesky factor of the others
    unchanged), and its keypoint weights of 0 make the fingers' extra keypoints cost nothing.

    Args:
        hand: HandKinematics. num: B sequences. cfg: settings (weights). dtype: float dtype.

    Returns:
        (_Chains with P = F * B, slot ``f * B + b`` = finger f of sequence b; joints [F, n], the
        index among the 16 joints of each finger's chain joint, -1 for the padding joint).

    Raises:
        ValueError: if a finger's chain is neither structured like the thumb's nor like it with
            the last hinge following the joint before it.
    """
    ref = chain_constants(hand, "thumb")
    n = len(FINGER_JOINTS["thumb"])
    per, tie, joints = [], [], []
    for finger in FINGERS:
        c = chain_constants(hand, finger)
        coupled = c.src[:-1] + (c.src[-2],)
        ok = c.kp_frame == ref.kp_frame and (
            c.src == ref.src or (c.src == coupled and ref.src == coupled[:-1] + (n - 1,))
        )
        if not ok:
            raise ValueError(
                f"the {finger} chain (steps driven by {c.src}, keypoint frames {c.kp_frame}) is "
                f"not structured like the thumb's ({ref.src}, {ref.kp_frame})"
            )
        per.append(c.replace(src=ref.src))
        tie.append(c.src != ref.src)
        own = FINGER_JOINTS[finger]
        joints.append(list(own) + [-1] * (n - len(own)))
    joints = np.array(joints)
    consts = jax.tree.map(lambda *xs: jnp.stack(xs, axis=-1).astype(dtype), *per)

    def slots(x):  # [..., F] -> [..., F * B]
        return jnp.repeat(jnp.asarray(x), num, axis=-1)

    def limit(v):
        return jnp.where(joints.T >= 0, jnp.asarray(v, dtype)[joints.T], 0.0)  # [n, F]

    weights1, weights2 = [], []
    for finger in FINGERS:
        w_k, _ = stage_weights(finger, cfg)
        weights1.append([w_k if c < 3 else 1.0 for c in KEYPOINTS_EVALUATED])
        weights2.append([0.0 if c < 3 else 1.0 for c in KEYPOINTS_EVALUATED])
    chains = _Chains(
        consts=jax.tree.map(slots, consts),
        tie=slots(np.array(tie)),
        active=slots((joints.T >= 0).astype(dtype)),
        lower=slots(limit(hand.lower)),
        upper=slots(limit(hand.upper)),
        wsq1=slots(np.square(np.array(weights1, dtype).T)),
        wsq2=slots(np.square(np.array(weights2, dtype).T)),
        w_q=slots(np.array([stage_weights(f, cfg)[1] for f in FINGERS], dtype)),
    )
    return chains, joints


def _kinematics(ch: _Chains, q: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Evaluated keypoints [K, 3, P] m and their Jacobian [K, 3, n, P] m/rad at q [n, P]: the
    chain driven by q, with a tied chain's last input q[2] and its column added to joint 2's."""
    last = q.shape[0] - 1
    q_chain = q.at[last].set(jnp.where(ch.tie, q[last - 1], q[last]))
    kp, jac = chain_forward(ch.consts, q_chain, KEYPOINTS_EVALUATED)
    tail = jac[:, :, last]
    cols = [jac[:, :, j] for j in range(last - 1)]
    cols += [jac[:, :, last - 1] + jnp.where(ch.tie, tail, 0.0), jnp.where(ch.tie, 0.0, tail)]
    return kp, jnp.stack(cols, axis=2)


@struct.dataclass
class _Pose:
    """A finger pose with what picking among poses needs (trailing axis: P slots).

    Attributes:
        q: [n, P] rad. kp, jac: [K, 3, P] m and [K, 3, n, P] m/rad at q.
        err: [P] fingertip residual, m. conv: [P] bool, the stage that gave it converged.
        cost: [P] the frame's stage-1 keypoint cost, m^2 (picks among frame 0's starts).
    """

    q: jnp.ndarray
    kp: jnp.ndarray
    jac: jnp.ndarray
    err: jnp.ndarray
    conv: jnp.ndarray
    cost: jnp.ndarray


@struct.dataclass
class _Slots:
    """The carry of ``_solve_slots``: P independent finger chains, each at its own frame, start
    and stage (problems on the trailing axis; K evaluated keypoints, n joints, T frames).

    Attributes:
        t: [P] int32 frame being solved (T once the slot is done).
        k: [P] int32 the start being solved on frame 0 (S - 1 after frame 0).
        mode: [P] int32: 0 stage 1, 1 polish, 2 pick the pose (evaluates the limited polish),
            3 done.
        lm: LMState of the current stage ([n, P] ...).
        kp, jac: [K, 3, P], [K, 3, n, P] keypoints and Jacobian at ``lm.x``.
        kp_cost: [P] the keypoint cost at ``lm.x`` (without the pull), m^2.
        q_ref: [n, P] the current stage's pull reference. w_reg: [P] its weight, m/rad.
        x0: [n, P] the frame's start.
        stage1: _Pose, the frame's stage-1 result. it1: [P] int32 its iterations.
        best: _Pose, frame 0's best start so far (lowest stage-1 keypoint cost; ties: the
            earlier start). it0: [P] int32 frame 0's iterations summed over the starts so far.
        out_f: [n + 2, T + 1, P] the per-frame results: pose (rad), tip residual (m), stage-1
            cost (m^2); out_i: [2, T + 1, P] int32 iterations, converged. Row T is a spare
            that slots with nothing to write write to.
    """

    t: jnp.ndarray
    k: jnp.ndarray
    mode: jnp.ndarray
    lm: LMState
    kp: jnp.ndarray
    jac: jnp.ndarray
    kp_cost: jnp.ndarray
    q_ref: jnp.ndarray
    w_reg: jnp.ndarray
    x0: jnp.ndarray
    stage1: _Pose
    it1: jnp.ndarray
    best: _Pose
    it0: jnp.ndarray
    out_f: jnp.ndarray
    out_i: jnp.ndarray


def _select(mask, new, old):
    """Per slot (mask [P]), ``new`` where True, else ``old`` (matching pytrees, P trailing)."""
    return jax.tree.map(lambda a, b: jnp.where(mask, a, b), new, old)


def _normal_equations(kp, jac, tgt, wsq, x, q_ref, w_reg, active):
    """Cost, J^T r and J^T J of ``r = [w_k (kp_k - tgt_k) for each keypoint, w_reg (x - q_ref)]``.

    Args:
        kp: [K, 3, P] m. jac: [K, 3, n, P] m/rad. tgt: [K, 3, P] m. wsq: [K, P] squared weights.
        x, q_ref: [n, P] rad. w_reg: [P] m/rad. active: [n, P] 1 where the pull applies.

    Returns:
        (cost [P] m^2, grad [n, P], jtj [n, n, P], keypoint cost [P] m^2 without the pull).
    """
    err = kp - tgt
    werr = wsq[:, None] * err
    kp_cost = 0.5 * jnp.sum(werr * err, axis=(0, 1))
    pull = x - q_ref
    w2 = w_reg * w_reg
    cost = kp_cost + 0.5 * w2 * jnp.sum(pull * pull, axis=0)
    grad = jnp.sum(jac * werr[:, :, None], axis=(0, 1)) + w2 * pull
    n = x.shape[0]
    wjac = wsq[:, None, None] * jac
    jtj = jnp.sum(wjac[:, :, :, None] * jac[:, :, None, :], axis=(0, 1))
    diag = jnp.eye(n, dtype=x.dtype)[:, :, None] * (w2 * active)[:, None]
    return cost, grad, jtj + diag, kp_cost


def _tip_error(kp, tgt):
    """[P] distance of the fingertip (the last evaluated keypoint) to its target, m."""
    d = kp[-1] - tgt[-1]
    return jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])


def _finite_cost(c):
    return jnp.where(jnp.isnan(c), jnp.inf, c)


def _solve_slots(ch: _Chains, targets: jnp.ndarray, starts: jnp.ndarray, cfg) -> _Slots:
    """Solve P finger chains along their frames, each chain at its own pace (module docstring).

    One ``lax.while_loop`` iteration evaluates every slot's kinematics once: at its LM trial
    point, or (mode 2) at its limited polish pose; a stage that ends (or a pick) starts the next
    stage, start or frame in the same iteration from kinematics already at hand (one set of normal
    equations for all such starts). Frame 0 is solved from each of the S starts in turn (cold: no
    pull, no polish limit, budget ``cfg.first_frame_iters``), keeping the start of the lowest
    stage-1 keypoint cost; every later frame starts warm from the previous one (budget
    ``cfg.lm.max_iters``). A slot that finishes a frame starts its next one at once, so no slot
    waits for the slowest problem of a batch, and the loop runs about as many iterations as the
    busiest slot needs. One loop (one compiled body) serves the starts, the sequence and every
    finger.

    Args:
        ch: the P chains (``batch_chains``).
        targets: [K, 3, T, P] palm-frame targets of the evaluated keypoints, m.
        starts: [S, n, P] the starts of frame 0, rad.
        cfg: settings.

    Returns:
        the final _Slots; its ``out_f`` and ``out_i`` hold the per-frame results (frame 0: the
        best start; its iterations summed over the starts).
    """
    s_num, n, p = starts.shape
    t_max = targets.shape[2]
    dtype = starts.dtype
    iota = jnp.arange(p)
    w_p = jnp.full(p, cfg.polish_weight, dtype)
    skp, sjac = jax.vmap(functools.partial(_kinematics, ch))(starts)  # kinematics at every start

    def frame_targets(t):
        return targets[:, :, jnp.minimum(t, t_max - 1), iota]

    def budget(t):
        return jnp.where(t == 0, cfg.first_frame_iters, cfg.lm.max_iters)

    def equations(kp, jac, tgt, wsq, x, q_ref, w_reg):
        return _normal_equations(kp, jac, tgt, wsq, x, q_ref, w_reg, ch.active)

    def begin(x, kp, jac, t, polish, tgt):
        """The LM state of a stage starting at x (kinematics kp, jac) on frame t: the polish, or
        stage 1 (with the temporal pull on warm frames) -> (lm, keypoint cost, w_reg)."""
        w_pull = jnp.where(t > 0, temporal_weight(kp[-1], tgt[-1], ch.w_q, cfg), 0.0)
        w_reg = jnp.where(polish, w_p, w_pull)
        wsq = jnp.where(polish, ch.wsq2, ch.wsq1)
        cost, grad, jtj, kp_cost = equations(kp, jac, tgt, wsq, x, x, w_reg)
        return lm_start(x, cost, grad, jtj, ch.lower, ch.upper, cfg.lm), kp_cost, w_reg

    def body(s: _Slots) -> _Slots:
        tgt = frame_targets(s.t)
        limit = budget(s.t)
        running = (s.mode < 2) & lm_running(s.lm, limit)
        picking = s.mode == 2
        x_try = lm_propose(s.lm, ch.lower, ch.upper)
        x_pick = limit_polish(s.x0, s.stage1.q, s.lm.x, s.t > 0, cfg)
        x_eval = jnp.where(picking, x_pick, x_try)
        kp, jac = _kinematics(ch, x_eval)
        wsq = jnp.where(s.mode == 0, ch.wsq1, ch.wsq2)
        cost, grad, jtj, kp_cost = equations(kp, jac, tgt, wsq, x_eval, s.q_ref, s.w_reg)
        lm, accept = lm_update(s.lm, x_try, cost, grad, jtj, ch.lower, ch.upper, cfg.lm)
        accept = accept & running
        lm = _select(running, lm, s.lm)
        kp_x, jac_x = jnp.where(accept, kp, s.kp), jnp.where(accept, jac, s.jac)
        kp_cost_x = jnp.where(accept, kp_cost, s.kp_cost)
        # stage ends: stage 1 -> the polish (started below), the polish -> the pick
        done1 = (s.mode == 0) & ~lm_running(lm, limit)
        done2 = (s.mode == 1) & ~lm_running(lm, limit)
        stage1 = _Pose(lm.x, kp_x, jac_x, _tip_error(kp_x, tgt), lm.converged, kp_cost_x)
        stage1 = _select(done1, stage1, s.stage1)
        it1 = jnp.where(done1, lm.it, s.it1)
        # pick: the (limited) polish where it brings the fingertip closer than stage 1 did
        e2 = _tip_error(kp, tgt)
        polished = _Pose(x_pick, kp, jac, e2, s.lm.converged, s.stage1.cost)
        cand = _select(e2 <= s.stage1.err, polished, s.stage1)
        it = s.it1 + s.lm.it
        # frame 0: keep the best start so far; after the last start, frame 0's result is it
        first = picking & (s.t == 0)
        better = first & ((s.k == 0) | (_finite_cost(cand.cost) < _finite_cost(s.best.cost)))
        best = _select(better, cand, s.best)
        it0 = jnp.where(first, jnp.where(s.k == 0, 0, s.it0) + it, s.it0)
        next_start = first & (s.k < s_num - 1)
        last = first & ~next_start
        res = _select(last, best, cand)
        # a slot with nothing to emit writes to the spare row T (a plain scatter, in place)
        tw = jnp.where(picking & ~next_start, s.t, t_max)
        row_f = jnp.concatenate([res.q, res.err[None], res.cost[None]])
        row_i = jnp.stack([jnp.where(last, it0, it), res.conv.astype(jnp.int32)])
        # the next start of frame 0, or the next frame warm from this one
        k_next = jnp.where(next_start, jnp.minimum(s.k + 1, s_num - 1), s.k)
        t_next = jnp.where(next_start, s.t, s.t + 1)
        start = jax.tree.map(
            lambda a: jnp.take_along_axis(a, k_next.reshape(1, *([1] * (a.ndim - 2)), p), 0)[0],
            (starts, skp, sjac),
        )
        warm = (res.q, res.kp, res.jac)
        x0, kp0, jac0 = (jnp.where(next_start, a, b) for a, b in zip(start, warm))
        # one set of normal equations for the stages that start: the polish (done1) at the
        # stage-1 pose, stage 1 of the next start or frame (picking) at its start
        t_new = jnp.where(picking, t_next, s.t)
        lm_new, kp_cost_new, w_new = begin(
            jnp.where(done1, lm.x, x0),
            jnp.where(done1, kp_x, kp0),
            jnp.where(done1, jac_x, jac0),
            t_new,
            done1,
            jnp.where(done1, tgt, frame_targets(t_new)),
        )
        starting = done1 | picking
        polish_mode = jnp.where(lm_running(lm_new, limit), 1, 2)
        mode = jnp.where(done2, 2, s.mode)
        mode = jnp.where(picking, jnp.where(t_next < t_max, 0, 3), mode)
        return s.replace(
            t=t_new,
            k=k_next,
            mode=jnp.where(done1, polish_mode, mode),
            lm=_select(starting, lm_new, lm),
            kp=jnp.where(starting, jnp.where(done1, kp_x, kp0), kp_x),
            jac=jnp.where(starting, jnp.where(done1, jac_x, jac0), jac_x),
            kp_cost=jnp.where(starting, kp_cost_new, kp_cost_x),
            q_ref=jnp.where(starting, lm_new.x, s.q_ref),
            w_reg=jnp.where(starting, w_new, s.w_reg),
            x0=jnp.where(picking, x0, s.x0),
            stage1=stage1,
            it1=it1,
            best=best,
            it0=it0,
            out_f=s.out_f.at[:, tw, iota].set(row_f),
            out_i=s.out_i.at[:, tw, iota].set(row_i),
        )

    izeros = jnp.zeros(p, jnp.int32)
    blank = _Pose(
        starts[0], skp[0], sjac[0], jnp.zeros(p, dtype), jnp.zeros(p, bool), jnp.zeros(p, dtype)
    )
    lm0, kp_cost0, w0 = begin(starts[0], skp[0], sjac[0], izeros, False, frame_targets(izeros))
    s = _Slots(
        t=izeros,
        k=izeros,
        mode=izeros,
        lm=lm0,
        kp=skp[0],
        jac=sjac[0],
        kp_cost=kp_cost0,
        q_ref=starts[0],
        w_reg=w0,
        x0=starts[0],
        stage1=blank,
        it1=izeros,
        best=blank,
        it0=izeros,
        out_f=jnp.zeros((n + 2, t_max + 1, p), dtype),
        out_i=jnp.zeros((2, t_max + 1, p), jnp.int32),
    )
    return jax.lax.while_loop(lambda s: jnp.any(s.mode != 3), body, s)


def solve_sequences(hand, targets: jnp.ndarray, cfg: RetargetConfig) -> FrameSolution:
    """IK along B sequences: frame 0 from ``cfg.num_starts`` starts, then warm starts.

    Args:
        hand: HandKinematics.
        targets: [B, T, F, C, 3] palm frame, metres (FINGERS order, FINGER_KEYPOINTS chains).
        cfg: static settings.

    Returns:
        FrameSolution with leading [B, T] axes (frame 0: the best start per finger; its
        ``iterations`` summed over the starts). The result of a sequence does not depend on
        the others in the batch.
    """
    b, t_max, f = targets.shape[:3]
    dtype = targets.dtype
    ch, joints = batch_chains(hand, b, cfg, dtype)
    n = joints.shape[1]
    tgt = targets[:, :, :, jnp.asarray(KEYPOINTS_EVALUATED)].transpose(3, 4, 1, 2, 0)
    tgt = tgt.reshape(*tgt.shape[:3], f * b)  # [K, 3, T, F * B]
    starts = box_starts(hand.lower, hand.upper, cfg.num_starts).astype(dtype)  # [S, J]
    starts = jnp.where(joints >= 0, starts[:, joints], 0.0)  # [S, F, n]
    out = _solve_slots(ch, tgt, jnp.repeat(jnp.moveaxis(starts, 1, -1), b, axis=-1), cfg)
    res = out.out_f[:, :t_max].reshape(n + 2, t_max, f, b)
    ints = out.out_i[:, :t_max].reshape(2, t_max, f, b)
    q = jnp.zeros((b, t_max, NUM_HAND_JOINTS), dtype)
    for i, finger in enumerate(FINGERS):
        own = FINGER_JOINTS[finger]
        q = q.at[:, :, jnp.asarray(own)].set(res[: len(own), :, i].transpose(2, 1, 0))
    per_finger = (res[n], ints[1].astype(bool), ints[0], res[n + 1])
    return FrameSolution(q, *(a.transpose(2, 0, 1) for a in per_finger))


def solve_sequence(hand, targets: jnp.ndarray, cfg: RetargetConfig) -> FrameSolution:
    """``solve_sequences`` of one sequence: targets [T, F, C, 3] -> FrameSolution with a
    leading T axis."""
    return jax.tree.map(lambda a: a[0], solve_sequences(hand, targets[None], cfg))
