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

The four 3-DoF fingers are one vmapped solve (``stacked_fingers``); the thumb is another.

Along sequences (``solve_sequences``, B at once) every finger of every sequence is a *slot*
that runs through its frames at its own pace, all slots in one ``lax.while_loop`` per finger
structure (thumb; the four 3-DoF fingers) whose problems lie on a trailing axis, so that every
operation is elementwise (structure of arrays; dexjax.retarget.chain's closed-form kinematics,
dexjax.ik's LM step functions). Each loop iteration evaluates each slot's kinematics once; a slot
that finishes a stage or a frame goes on with the next one in the same iteration, so no finger
waits for the slowest problem of the batch (a synchronised batch runs every frame for as many
iterations as its slowest member needs). Each slot solves frame 0 from ``cfg.num_starts``
starts spread over the joint limits, one after the other in the same loop (with the larger
first-frame budget), keeping the start with the lowest stage-1 keypoint cost; every later frame
starts from the previous frame's solution. One loop body per finger structure serves both
(solving the starts as extra parallel slots in a second loop doubled the compiled program: XLA
compile 43 s against 17 s on 2 cores). ``solve_frame`` is the same solve for one frame with the
generic ``dexjax.ik.solve`` (forward-mode Jacobians of dexjax.hand.kinematics), as the
previous, synchronised solver ran it; the tests compare the two.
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

_JOINT_FINGER = np.array(
    [
        next(f for f, n in enumerate(FINGERS) if j in FINGER_JOINTS[n])
        for j in range(NUM_HAND_JOINTS)
    ]
)
"""[J] the finger of each joint."""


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
        w_q: the finger's configured pull, m/rad.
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
        return jnp.full(tip_start.shape[1:], w_q, tip_start.dtype)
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


def _keep_better(best: FrameSolution, new: FrameSolution) -> FrameSolution:
    """Per finger, the solution of lower stage-1 cost (ties: ``best``)."""
    better = new.cost < best.cost  # [F]
    per_joint = better[jnp.asarray(_JOINT_FINGER)]
    return FrameSolution(
        q=jnp.where(per_joint, new.q, best.q),
        tip_residual=jnp.where(better, new.tip_residual, best.tip_residual),
        converged=jnp.where(better, new.converged, best.converged),
        iterations=best.iterations + new.iterations,
        cost=jnp.where(better, new.cost, best.cost),
    )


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
        q_ref: [n, P] the current stage's pull reference. w_reg: [P] its weight, m/rad.
        x0: [n, P] the frame's start.
        x1, kp1, jac1: the stage-1 pose and its keypoints and Jacobian.
        e1: [P] its fingertip residual, m. conv1: [P]. it1: [P] int32. cost1: [P] keypoint cost.
        bq, bkp, bjac, berr, bconv, bcost: frame 0's best start so far (lowest stage-1 keypoint
            cost; ties: the earlier start): pose, its keypoints and Jacobian, residual, converged,
            cost. bit: [P] int32 frame 0's iterations summed over the starts so far.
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
    q_ref: jnp.ndarray
    w_reg: jnp.ndarray
    x0: jnp.ndarray
    x1: jnp.ndarray
    kp1: jnp.ndarray
    jac1: jnp.ndarray
    e1: jnp.ndarray
    conv1: jnp.ndarray
    it1: jnp.ndarray
    cost1: jnp.ndarray
    bq: jnp.ndarray
    bkp: jnp.ndarray
    bjac: jnp.ndarray
    berr: jnp.ndarray
    bconv: jnp.ndarray
    bcost: jnp.ndarray
    bit: jnp.ndarray
    out_f: jnp.ndarray
    out_i: jnp.ndarray


def _select(mask, new, old):
    """Per slot (mask [P]), ``new`` where True, else ``old`` (matching pytrees, P trailing)."""
    return jax.tree.map(lambda a, b: jnp.where(mask, a, b), new, old)


def _normal_equations(kp, jac, tgt, wsq, x, q_ref, w_reg):
    """Cost, J^T r and J^T J of ``r = [w_k (kp_k - tgt_k) for each keypoint, w_reg (x - q_ref)]``.

    Args:
        kp: [K, 3, P] m. jac: [K, 3, n, P] m/rad. tgt: [K, 3, P] m. wsq: [K, P] squared weights.
        x, q_ref: [n, P] rad. w_reg: [P] m/rad.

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
    return cost, grad, jtj + w2 * jnp.eye(n, dtype=x.dtype)[:, :, None], kp_cost


def _tip_error(kp, tgt):
    """[P] distance of the fingertip (the last evaluated keypoint) to its target, m."""
    d = kp[-1] - tgt[-1]
    return jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])


def _solve_slots(
    consts: ChainConstants,
    targets: jnp.ndarray,
    starts: jnp.ndarray,
    lower: jnp.ndarray,
    upper: jnp.ndarray,
    weights: tuple[tuple[float, ...], tuple[float, ...]],
    keypoints: tuple[int, ...],
    w_q: float,
    cfg: RetargetConfig,
) -> _Slots:
    """Solve P finger chains along their frames, each chain at its own pace (module docstring).

    One ``lax.while_loop`` iteration evaluates every slot's kinematics once: at its LM trial
    point, or (mode 2) at its limited polish pose; the stage changes that need no new
    kinematics (a stage's end, the next stage's, start's or frame's start) follow in the same
    iteration. Frame 0 is solved from each of the S starts in turn (cold: no pull, no polish
    limit, budget ``cfg.first_frame_iters``), keeping the start of the lowest stage-1 keypoint
    cost; every later frame starts warm from the previous one (budget ``cfg.lm.max_iters``).
    A slot that finishes a frame starts its next one at once, so no slot waits for the slowest
    problem of a batch, and the loop runs about as many iterations as the busiest slot needs.
    One loop (one compiled body) serves the starts and the sequence.

    Args:
        consts: ChainConstants with a trailing P axis.
        targets: [K, 3, T, P] palm-frame targets of the evaluated keypoints, m.
        starts: [S, n, P] the starts of frame 0, rad.
        lower, upper: [n, P] joint limits, rad.
        weights: static (stage 1, polish) weights of the evaluated keypoints.
        keypoints: static chain indices evaluated (the tip last).
        w_q: the temporal pull of stage 1 on warm frames, m/rad.
        cfg: settings.

    Returns:
        the final _Slots; its ``out_f`` and ``out_i`` hold the per-frame results (frame 0: the best start;
        its iterations summed over the starts).
    """
    s_num, n, p = starts.shape
    t_max = targets.shape[2]
    dtype = starts.dtype
    iota = jnp.arange(p)
    wsq1, wsq2 = (jnp.asarray(w, dtype)[:, None] ** 2 for w in weights)
    # the kinematics at every start, once: [S, K, 3, P], [S, K, 3, n, P]
    skp, sjac = chain_forward(
        jax.tree.map(lambda c: jnp.tile(c, s_num), consts),
        jnp.moveaxis(starts, 0, 1).reshape(n, s_num * p),
        keypoints,
    )
    skp = jnp.moveaxis(skp.reshape(*skp.shape[:-1], s_num, p), -2, 0)
    sjac = jnp.moveaxis(sjac.reshape(*sjac.shape[:-1], s_num, p), -2, 0)

    def frame_targets(t):
        return targets[:, :, jnp.minimum(t, t_max - 1), iota]

    def start_frame(s: _Slots, mask, x0, kp, jac, t) -> _Slots:
        tgt = frame_targets(t)
        w_pull = jnp.where(t > 0, temporal_weight(kp[-1], tgt[-1], w_q, cfg), 0.0)
        eqs = _normal_equations(kp, jac, tgt, wsq1, x0, x0, w_pull)[:3]
        lm = lm_start(x0, *eqs, lower, upper, cfg.lm)
        new = s.replace(
            t=t,
            mode=jnp.where(t < t_max, 0, 3),
            lm=lm,
            kp=kp,
            jac=jac,
            q_ref=x0,
            w_reg=w_pull,
            x0=x0,
        )
        return _select(mask, new, s)

    def advance(s: _Slots) -> _Slots:
        """Stage ends and starts that need no kinematics: stage 1 -> polish -> pick."""
        budget = jnp.where(s.t == 0, cfg.first_frame_iters, cfg.lm.max_iters)
        tgt = frame_targets(s.t)
        done1 = (s.mode == 0) & ~lm_running(s.lm, budget)
        *_, kp_cost = _normal_equations(s.kp, s.jac, tgt, wsq1, s.lm.x, s.q_ref, s.w_reg)
        w_p = jnp.full(p, cfg.polish_weight, dtype)
        eqs = _normal_equations(s.kp, s.jac, tgt, wsq2, s.lm.x, s.lm.x, w_p)[:3]
        polish = s.replace(
            mode=jnp.ones_like(s.mode),
            lm=lm_start(s.lm.x, *eqs, lower, upper, cfg.lm),
            q_ref=s.lm.x,
            w_reg=w_p,
            x1=s.lm.x,
            kp1=s.kp,
            jac1=s.jac,
            e1=_tip_error(s.kp, tgt),
            conv1=s.lm.converged,
            it1=s.lm.it,
            cost1=kp_cost,
        )
        s = _select(done1, polish, s)
        done2 = (s.mode == 1) & ~lm_running(s.lm, budget)
        return s.replace(mode=jnp.where(done2, 2, s.mode))

    def body(s: _Slots) -> _Slots:
        tgt = frame_targets(s.t)
        iterating = s.mode < 2
        picking = s.mode == 2
        x_try = lm_propose(s.lm, lower, upper)
        x_pick = limit_polish(s.x0, s.x1, s.lm.x, s.t > 0, cfg)
        x_eval = jnp.where(picking, x_pick, x_try)
        kp, jac = chain_forward(consts, x_eval, keypoints)
        wsq = jnp.where(s.mode == 0, wsq1, wsq2)
        eqs = _normal_equations(kp, jac, tgt, wsq, x_eval, s.q_ref, s.w_reg)[:3]
        lm, accept = lm_update(s.lm, x_try, *eqs, lower, upper, cfg.lm)
        accept = accept & iterating
        s = s.replace(
            lm=_select(iterating, lm, s.lm),
            kp=jnp.where(accept, kp, s.kp),
            jac=jnp.where(accept, jac, s.jac),
        )
        # pick: the (limited) polish where it brings the fingertip closer than stage 1 did
        e2 = _tip_error(kp, tgt)
        use2 = e2 <= s.e1
        cur = (
            jnp.where(use2, x_pick, s.x1),
            jnp.where(use2, kp, s.kp1),
            jnp.where(use2, jac, s.jac1),
            jnp.where(use2, e2, s.e1),
            jnp.where(use2, s.lm.converged, s.conv1),
            s.cost1,
        )
        it = s.it1 + s.lm.it
        # frame 0: keep the best start so far; after the last start, frame 0's result is it
        first = picking & (s.t == 0)
        cost_c = jnp.where(jnp.isnan(s.cost1), jnp.inf, s.cost1)
        best_c = jnp.where(jnp.isnan(s.bcost), jnp.inf, s.bcost)
        better = first & ((s.k == 0) | (cost_c < best_c))
        old = (s.bq, s.bkp, s.bjac, s.berr, s.bconv, s.bcost)
        best = tuple(jnp.where(better, c, o) for c, o in zip(cur, old))
        bit = jnp.where(first, jnp.where(s.k == 0, 0, s.bit) + it, s.bit)
        s = s.replace(
            bq=best[0], bkp=best[1], bjac=best[2], berr=best[3], bconv=best[4], bcost=best[5],
            bit=bit,
        )
        next_start = first & (s.k < s_num - 1)
        last = first & ~next_start
        q, kp_q, jac_q, err_q, conv_q, cost_q = (
            jnp.where(last, b_, c) for b_, c in zip(best, cur)
        )
        it_q = jnp.where(last, bit, it)
        # a slot with nothing to emit writes to the spare row T (a plain scatter, in place)
        tw = jnp.where(picking & ~next_start, s.t, t_max)
        s = s.replace(
            out_f=s.out_f.at[:, tw, iota].set(jnp.concatenate([q, err_q[None], cost_q[None]])),
            out_i=s.out_i.at[:, tw, iota].set(jnp.stack([it_q, conv_q.astype(jnp.int32)])),
        )
        # the next start of frame 0, or the next frame warm from this one
        k_next = jnp.minimum(s.k + 1, s_num - 1)
        x0 = jnp.where(next_start, jnp.take_along_axis(starts, k_next[None, None], 0)[0], q)
        kp0 = jnp.where(next_start, jnp.take_along_axis(skp, k_next[None, None, None], 0)[0], kp_q)
        jac0 = jnp.where(
            next_start, jnp.take_along_axis(sjac, k_next[None, None, None, None], 0)[0], jac_q
        )
        s = s.replace(k=jnp.where(next_start, k_next, s.k))
        s = start_frame(s, picking, x0, kp0, jac0, jnp.where(next_start, s.t, s.t + 1))
        return advance(s)

    x_init, kp0, jac0 = starts[0], skp[0], sjac[0]
    zeros = jnp.zeros(p, dtype)
    blank_lm = lm_start(
        x_init, zeros, jnp.zeros_like(x_init), jnp.zeros((n, n, p), dtype), lower, upper, cfg.lm
    )
    izeros = jnp.zeros(p, jnp.int32)
    s = _Slots(
        t=izeros,
        k=izeros,
        mode=izeros,
        lm=blank_lm,
        kp=kp0,
        jac=jac0,
        q_ref=x_init,
        w_reg=zeros,
        x0=x_init,
        x1=x_init,
        kp1=kp0,
        jac1=jac0,
        e1=zeros,
        conv1=jnp.zeros(p, bool),
        it1=izeros,
        cost1=zeros,
        bq=x_init,
        bkp=kp0,
        bjac=jac0,
        berr=zeros,
        bconv=jnp.zeros(p, bool),
        bcost=zeros,
        bit=izeros,
        out_f=jnp.zeros((n + 2, t_max + 1, p), dtype),
        out_i=jnp.zeros((2, t_max + 1, p), jnp.int32),
    )
    s = advance(start_frame(s, jnp.ones(p, bool), x_init, kp0, jac0, izeros))
    return jax.lax.while_loop(lambda s: jnp.any(s.mode != 3), body, s)


def _solve_group(hand, fingers: tuple[str, ...], targets, cfg: RetargetConfig):
    """Fingers of one structure (the thumb, or the four 3-DoF fingers) of B sequences.

    Args:
        fingers: names in FINGERS, all with the same chain structure and stage weights.
        targets: [B, T, G, C, 3] their palm-frame targets, m (G = len(fingers)).

    Returns:
        (q [G, n, T, B] rad, tip residual, converged, iterations, stage-1 cost: [G, T, B]).
    """
    b, t_max, g = targets.shape[:3]
    dtype = targets.dtype
    w_k, w_q = stage_weights(fingers[0], cfg)
    keypoints = (1, 2, 3) if w_k > 0 else (3,)
    stage1 = tuple(w_k if c < 3 else 1.0 for c in keypoints)
    polish = tuple(0.0 if c < 3 else 1.0 for c in keypoints)
    joints = np.array([FINGER_JOINTS[f] for f in fingers])  # [G, n]
    n = joints.shape[1]
    per = [chain_constants(hand, f) for f in fingers]
    consts = jax.tree.map(lambda *xs: jnp.stack(xs, axis=-1).astype(dtype), *per)

    def slots(x):  # [..., G] -> [..., G * B], slot = (finger, sequence)
        return jnp.repeat(x, b, axis=-1)

    tgt = targets[:, :, :, jnp.asarray(keypoints)].transpose(3, 4, 1, 2, 0)  # [K, 3, T, G, B]
    tgt = tgt.reshape(*tgt.shape[:3], g * b)
    lower = jnp.asarray(hand.lower, dtype)[joints.T]  # [n, G]
    upper = jnp.asarray(hand.upper, dtype)[joints.T]
    starts = box_starts(hand.lower, hand.upper, cfg.num_starts).astype(dtype)[:, joints]  # [S, G, n]
    out = _solve_slots(
        jax.tree.map(slots, consts),
        tgt,
        slots(jnp.moveaxis(starts, -1, 1)),
        slots(lower),
        slots(upper),
        weights=(stage1, polish),
        keypoints=keypoints,
        w_q=w_q,
        cfg=cfg,
    )
    f, i = out.out_f[:, :t_max], out.out_i[:, :t_max]
    q = jnp.moveaxis(f[:n].reshape(n, t_max, g, b), 2, 0)
    rest = (f[n], i[1].astype(bool), i[0], f[n + 1])
    return (q, *(a.reshape(t_max, g, b).swapaxes(0, 1) for a in rest))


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
    b, t_max = targets.shape[:2]
    q = jnp.zeros((b, t_max, NUM_HAND_JOINTS), targets.dtype)
    per_finger = []
    for group in (("thumb",), STACKED):
        idx = [FINGERS.index(f) for f in group]
        gq, *rest = _solve_group(hand, group, targets[:, :, idx], cfg)
        for i, f in enumerate(group):
            qf = jnp.moveaxis(gq[i], 0, -1).swapaxes(0, 1)  # [B, T, n]
            q = q.at[:, :, jnp.asarray(FINGER_JOINTS[f])].set(qf)
        per_finger.append(rest)
    fields = [
        jnp.concatenate([a, b_], axis=0).transpose(2, 1, 0) for a, b_ in zip(*per_finger)
    ]  # [B, T, F]
    return FrameSolution(q, *fields)


def solve_sequence(hand, targets: jnp.ndarray, cfg: RetargetConfig) -> FrameSolution:
    """``solve_sequences`` of one sequence: targets [T, F, C, 3] -> FrameSolution with a
    leading T axis."""
    return jax.tree.map(lambda a: a[0], solve_sequences(hand, targets[None], cfg))
