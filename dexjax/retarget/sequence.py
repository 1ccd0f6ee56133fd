"""Per-finger fingertip IK along whole sequences, every finger of every sequence at its own pace.

Shape letters: B sequences, T frames, F = 5 fingers, C = 4 keypoints of a chain, S starts,
J = 16 joints; K evaluated keypoints, n = 4 joints of a chain, P = F * B slots.

Every finger of every sequence is a *slot* that runs through its frames at its own pace, all 5 B
slots in one ``lax.while_loop`` whose problems lie on a trailing axis, so that every operation is
elementwise (structure of arrays; dexjax.retarget.batch's closed-form kinematics, dexjax.ik's LM
step functions). Each frame is the two stages of dexjax.retarget.stages. The 3-DoF fingers take
the thumb's structure (``batch_chains``), so one loop body serves all five fingers: one loop over
5 B slots replaces a thumb loop and a finger loop run one after the other (on a CPU an iteration
over a few dozen slots costs little more than over a few), and one body compiles faster. Each
loop iteration evaluates each slot's kinematics once; a slot that finishes a stage or a frame goes
on with the next one in the same iteration, so no finger waits for the slowest problem of the
batch (a synchronised batch runs every frame for as many iterations as its slowest member
needs). Each slot solves frame 0 from ``cfg.num_starts`` starts spread over the joint limits, one
after the other in the same loop (with the larger first-frame budget), keeping the start with the
lowest stage-1 keypoint cost; every later frame starts from the previous frame's solution. One
loop body serves both (solving the starts as extra parallel slots in a second loop doubled the
compiled program: XLA compile 43 s against 17 s on 2 cores).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from dexjax.ik import LMState, box_starts, lm_propose, lm_running, lm_start, lm_update
from dexjax.retarget.batch import (
    KEYPOINTS_EVALUATED,
    BatchChains,
    batch_chains,
    batch_kinematics,
    normal_equations,
    tip_error,
)
from dexjax.retarget.config import RetargetConfig
from dexjax.retarget.stages import FrameSolution, limit_polish, temporal_weight
from dexjax.spaces import FINGER_JOINTS, FINGERS, NUM_HAND_JOINTS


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


def _finite_cost(c):
    return jnp.where(jnp.isnan(c), jnp.inf, c)


def _solve_slots(ch: BatchChains, targets: jnp.ndarray, starts: jnp.ndarray, cfg) -> _Slots:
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
    # the kinematics at every start
    skp, sjac = jax.vmap(functools.partial(batch_kinematics, ch))(starts)

    def frame_targets(t):
        return targets[:, :, jnp.minimum(t, t_max - 1), iota]

    def budget(t):
        return jnp.where(t == 0, cfg.first_frame_iters, cfg.lm.max_iters)

    def equations(kp, jac, tgt, wsq, x, q_ref, w_reg):
        return normal_equations(kp, jac, tgt, wsq, x, q_ref, w_reg, ch.active)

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
        kp, jac = batch_kinematics(ch, x_eval)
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
        stage1 = _Pose(lm.x, kp_x, jac_x, tip_error(kp_x, tgt), lm.converged, kp_cost_x)
        stage1 = _select(done1, stage1, s.stage1)
        it1 = jnp.where(done1, lm.it, s.it1)
        # pick: the (limited) polish where it brings the fingertip closer than stage 1 did
        e2 = tip_error(kp, tgt)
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
