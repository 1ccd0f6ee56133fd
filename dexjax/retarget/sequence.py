"""Per-finger fingertip IK along whole sequences, every finger of every sequence at its own pace.

Shape letters: B sequences, T frames, F = 5 fingers, C = 4 keypoints of a chain, S starts,
J = 16 joints; K evaluated keypoints, n = 4 joints of a chain, P = F * B slots.

Every finger of every sequence is a *slot* that runs through its frames at its own pace, all 5 B
slots in one ``lax.while_loop`` whose problems lie on a trailing axis, so that every operation is
elementwise (structure of arrays; dexjax.retarget.batch's closed-form kinematics, dexjax.ik's LM
step functions). Each frame is the two stages of dexjax.retarget.stages. The 3-DoF fingers take
the thumb's structure (``batch_chains``), so one loop body serves all five fingers: one loop over
5 B slots replaces a thumb loop and a finger loop run one after the other, and one body compiles
faster. Each
loop iteration evaluates each slot's kinematics once; a slot that finishes a stage or a frame goes
on with the next one in the same iteration, so no finger waits for the slowest problem of the
batch (a synchronised batch runs every frame for as many iterations as its slowest member
needs). Each slot solves frame 0 from ``cfg.num_starts`` starts spread over the joint limits, one
after the other in the same loop (with the larger first-frame budget), keeping the start with the
lowest stage-1 keypoint cost; every later frame starts from the previous frame's solution. One
loop body serves both (solving the starts as extra parallel slots in a second loop doubled the
compiled program: XLA compile 43 s against 17 s on 2 cores).

What an iteration costs on a CPU is what XLA makes of the loop body: about 125 kernels, each a
fixed ~0.3 us plus its elements. XLA fuses a cheap elementwise producer into every kernel that
reads it and there evaluates it once per element written, so values read by many kernels (the
hinge frames, the keypoints and their Jacobians, the LM state, the per-slot masks) are
materialised once (``_barrier``; without it the chain's trigonometry was evaluated in 8 kernels
per iteration, 31 cosines for 4), the carry is packed into a few arrays (``_Packing``), and only
the thumbs' intermediate keypoints are evaluated (dexjax.retarget.batch). On 8 sequences (40
slots) an iteration costs about half what it did before these (same process, 2-core CPU).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from flax import struct

from dexjax.ik import LMState, box_starts, lm_propose, lm_running, lm_start, lm_update
from dexjax.retarget.batch import (
    KEYPOINTS_EVALUATED,
    BatchChains,
    Kinematics,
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
        q: [n, P] rad. kin: Kinematics at q.
        err: [P] fingertip residual, m. conv: [P] bool, the stage that gave it converged.
        cost: [P] the frame's stage-1 keypoint cost, m^2 (picks among frame 0's starts).
    """

    q: jnp.ndarray
    kin: Kinematics
    err: jnp.ndarray
    conv: jnp.ndarray
    cost: jnp.ndarray


@struct.dataclass
class _Slots:
    """The carry of ``_solve_slots``: P independent finger chains, each at its own frame, start
    and stage (problems on the trailing axis; n joints, T frames).

    Attributes:
        t: [P] int32 frame being solved (T once the slot is done).
        k: [P] int32 the start being solved on frame 0 (S - 1 after frame 0).
        mode: [P] int32: 0 stage 1, 1 polish, 2 pick the pose after evaluating the polish as
            its step limit cut it (``limit_polish``), 3 done.
        lm: LMState of the current stage ([n, P] ...).
        kin: Kinematics at ``lm.x``.
        kp_cost: [P] the keypoint cost at ``lm.x`` (without the pull), m^2.
        q_ref: [n, P] the current stage's pull reference. w_reg: [P] its weight, m/rad.
        x0: [n, P] the frame's start.
        stage1: _Pose, the frame's stage-1 result. it1: [P] int32 its iterations.
        best: _Pose, frame 0's best start so far (lowest stage-1 keypoint cost; ties: the
            earlier start). it0: [P] int32 frame 0's iterations summed over the starts so far.
    """

    t: jnp.ndarray
    k: jnp.ndarray
    mode: jnp.ndarray
    lm: LMState
    kin: Kinematics
    kp_cost: jnp.ndarray
    q_ref: jnp.ndarray
    w_reg: jnp.ndarray
    x0: jnp.ndarray
    stage1: _Pose
    it1: jnp.ndarray
    best: _Pose
    it0: jnp.ndarray


def _select(mask, new, old):
    """Per slot (mask [P]), ``new`` where True, else ``old`` (matching pytrees whose arrays have
    P or, for the first M slots alone, M on their trailing axis)."""
    return jax.tree.map(lambda a, b: jnp.where(mask[: a.shape[-1]], a, b), new, old)


class _Packing:
    """The arrays of a pytree packed into one array per kind (float or int32, bools as 0 / 1) and
    trailing size (P or M), and back; the layout is read from an example tree."""

    def __init__(self, tree):
        leaves, self.treedef = jax.tree.flatten(tree)
        self.specs = [(a.shape, a.dtype, self._group(a)) for a in leaves]
        self.groups = sorted({g for _, _, g in self.specs})

    @staticmethod
    def _group(a) -> tuple[bool, int]:
        return bool(jnp.issubdtype(a.dtype, jnp.floating)), a.shape[-1]

    def pack(self, tree) -> tuple[jnp.ndarray, ...]:
        leaves = jax.tree.leaves(tree)
        packed = []
        for group in self.groups:
            rows = [
                a.reshape(math.prod(shape[:-1]), shape[-1]).astype(a.dtype if g[0] else jnp.int32)
                for a, (shape, _, g) in zip(leaves, self.specs)
                if g == group
            ]
            packed.append(jnp.concatenate(rows))
        return tuple(packed)

    def unpack(self, packed):
        offsets = dict.fromkeys(self.groups, 0)
        arrays = dict(zip(self.groups, packed))
        leaves = []
        for shape, dtype, g in self.specs:
            rows, o = math.prod(shape[:-1]), offsets[g]
            leaves.append(arrays[g][o : o + rows].reshape(shape).astype(dtype))
            offsets[g] = o + rows
        return self.treedef.unflatten(leaves)


def _barrier(one, tree):
    """Every array of ``tree`` computed once, into a buffer (a fusion barrier).

    XLA fuses a cheap elementwise producer into every fusion that reads it, and a fusion evaluates
    it once per element it writes: the slot loop's kinematics, LM state and masks, read by dozens
    of selects over [3, n, P] arrays, would be recomputed many times per iteration. A division is
    an operation XLA does not duplicate, so ``a / one`` (``one`` an int32 1 it cannot fold, read
    from the loop carry) is computed once and read by the others; ``a / 1`` is ``a`` exactly. The
    arrays are packed first (``_Packing``), so that a barrier is a kernel or two.
    """
    packing = _Packing(tree)
    return packing.unpack(
        tuple(
            jax.lax.div(a, jnp.broadcast_to(one.astype(a.dtype), a.shape))
            for a in packing.pack(tree)
        )
    )


def _finite_cost(c):
    return jnp.where(jnp.isnan(c), jnp.inf, c)


def _solve_slots(ch: BatchChains, targets: jnp.ndarray, starts: jnp.ndarray, cfg):
    """Solve P finger chains along their frames, each chain at its own pace (module docstring).

    One ``lax.while_loop`` iteration evaluates every slot's kinematics once: at its LM trial
    point, or (mode 2) at its polish pose as the step limit cut it; a stage that ends (or a pick)
    starts the next stage, start or frame in the same iteration from kinematics already at hand
    (one set of normal equations for all such starts), and a polish that the limit leaves as it
    is is picked as it ends. Frame 0 is solved from each of the S starts in turn (cold: no pull,
    no polish limit, budget ``cfg.first_frame_iters``), keeping the start of the lowest stage-1
    keypoint cost; every later frame starts warm from the previous one (budget
    ``cfg.lm.max_iters``). A slot that finishes a frame starts its next one at once, so no slot
    waits for the slowest problem of a batch, and the loop runs about as many iterations as the
    busiest slot needs. One loop (one compiled body) serves the starts, the sequence and every
    finger. The loop carries its state packed into a few arrays (``_Packing``) and materialises
    what many parts of an iteration read (``_barrier``).

    Args:
        ch: the P chains (``batch_chains``).
        targets: [K, 3, T, P] palm-frame targets of the evaluated keypoints, m.
        starts: [S, n, P] the starts of frame 0, rad.
        cfg: settings.

    Returns:
        (out_f [n + 2, T, P]: per frame the pose (rad), tip residual (m) and stage-1 cost (m^2);
        out_i [2, T, P] int32: iterations and converged). Frame 0: the best start, its
        iterations summed over the starts.
    """
    s_num, n, p = starts.shape
    t_max = targets.shape[2]
    dtype = starts.dtype
    iota = jnp.arange(p)
    w_p = jnp.full(p, cfg.polish_weight, dtype)
    skin = jax.vmap(functools.partial(batch_kinematics, ch))(starts)  # at every start

    def frame_targets(t):
        return targets[:, :, jnp.minimum(t, t_max - 1), iota]

    def budget(t):
        return jnp.where(t == 0, cfg.first_frame_iters, cfg.lm.max_iters)

    def stage_mid_weight(stage1):
        return jnp.where(stage1[: ch.mid], ch.w_mid, 0.0)

    def begin(x, kin, t, polish, tgt):
        """The LM state of a stage starting at x (kinematics kin) on frame t: the polish, or
        stage 1 (with the temporal pull on warm frames) -> (lm, keypoint cost, w_reg)."""
        polish = jnp.broadcast_to(polish, (p,))
        w_pull = jnp.where(t > 0, temporal_weight(kin.tip, tgt[-1], ch.w_q, cfg), 0.0)
        w_reg = jnp.where(polish, w_p, w_pull)
        w_mid = stage_mid_weight(~polish)
        cost, grad, jtj, kp_cost = normal_equations(kin, tgt, w_mid, x, x, w_reg, ch.active)
        return lm_start(x, cost, grad, jtj, ch.lower, ch.upper, cfg.lm), kp_cost, w_reg

    def body(carry):
        s, out_f, out_i = carry
        keep = functools.partial(_barrier, (s.t[0] >= 0).astype(jnp.int32))
        limit = budget(s.t)
        masks = ((s.mode < 2) & lm_running(s.lm, limit), s.mode == 2)
        tgt, limit, (running, evaluated) = keep((frame_targets(s.t), limit, masks))
        # the LM trial point, or (a cut polish, mode 2) the polish as its step limit cut it
        x_pick = limit_polish(s.x0, s.stage1.q, s.lm.x, s.t > 0, cfg)
        x_eval = keep(jnp.where(evaluated, x_pick, lm_propose(s.lm, ch.lower, ch.upper)))
        kin = keep(batch_kinematics(ch, x_eval, keep))
        w_mid = stage_mid_weight(s.mode == 0)
        normal = normal_equations(kin, tgt, w_mid, x_eval, s.q_ref, s.w_reg, ch.active)
        cost, grad, jtj, kp_cost = keep(normal)
        lm, accept = lm_update(s.lm, x_eval, cost, grad, jtj, ch.lower, ch.upper, cfg.lm)
        lm, accept = keep((_select(running, lm, s.lm), accept & running))
        kin_x = keep(_select(accept, kin, s.kin))
        kp_cost_x = jnp.where(accept, kp_cost, s.kp_cost)
        # stage ends: stage 1 -> the polish (started below), the polish -> the pick
        done1 = (s.mode == 0) & ~lm_running(lm, limit)
        done2 = (s.mode == 1) & ~lm_running(lm, limit)
        stage1 = _Pose(lm.x, kin_x, tip_error(kin_x, tgt), lm.converged, kp_cost_x)
        stage1 = _select(done1, stage1, s.stage1)
        it1 = jnp.where(done1, lm.it, s.it1)
        # pick: the (limited) polish where it brings the fingertip closer than stage 1 did. A
        # polish the limit leaves as it is is picked as it ends, from its kinematics at hand; a
        # cut one is evaluated first (mode 2, the next iteration).
        cut = done2 & jnp.any(limit_polish(s.x0, s.stage1.q, lm.x, s.t > 0, cfg) != lm.x, axis=0)
        picking = evaluated | (done2 & ~cut)
        done1, cut, picking = keep((done1, cut, picking))
        kin_p = _select(evaluated, kin, kin_x)
        e2 = tip_error(kin_p, tgt)
        q_p = jnp.where(evaluated, x_pick, lm.x)
        polished = _Pose(q_p, kin_p, e2, lm.converged, s.stage1.cost)
        cand = keep(_select(e2 <= s.stage1.err, polished, s.stage1))
        it = s.it1 + lm.it
        # frame 0: keep the best start so far; after the last start, frame 0's result is it
        first = picking & (s.t == 0)
        better = first & ((s.k == 0) | (_finite_cost(cand.cost) < _finite_cost(s.best.cost)))
        best = _select(better, cand, s.best)
        it0 = jnp.where(first, jnp.where(s.k == 0, 0, s.it0) + it, s.it0)
        next_start = first & (s.k < s_num - 1)
        last = first & ~next_start
        next_start, last = keep((next_start, last))
        res = keep(_select(last, best, cand))
        # a slot with nothing to emit writes to the spare row T (a plain scatter, in place)
        tw = jnp.where(picking & ~next_start, s.t, t_max)
        row_f = jnp.concatenate([res.q, res.err[None], res.cost[None]])
        row_i = jnp.stack([jnp.where(last, it0, it), res.conv.astype(jnp.int32)])
        # the next start of frame 0, or the next frame warm from this one
        k_next = jnp.where(next_start, jnp.minimum(s.k + 1, s_num - 1), s.k)
        t_next = jnp.where(next_start, s.t, s.t + 1)
        start = jax.tree.map(
            lambda a: jnp.take_along_axis(
                a, k_next[: a.shape[-1]].reshape(1, *([1] * (a.ndim - 2)), a.shape[-1]), 0
            )[0],
            (starts, skin),
        )
        x0, kin0 = keep(_select(next_start, start, (res.q, res.kin)))
        # one set of normal equations for the stages that start: the polish (done1) at the
        # stage-1 pose, stage 1 of the next start or frame (picking) at its start
        t_new = jnp.where(picking, t_next, s.t)
        lm_new, kp_cost_new, w_new = keep(
            begin(
                jnp.where(done1, lm.x, x0),
                _select(done1, kin_x, kin0),
                t_new,
                done1,
                jnp.where(done1, tgt, frame_targets(t_new)),
            )
        )
        starting = done1 | picking
        mode = jnp.where(cut, 2, s.mode)
        mode = jnp.where(picking, jnp.where(t_next < t_max, 0, 3), mode)
        s = s.replace(
            t=t_new,
            k=k_next,
            mode=jnp.where(done1, 1, mode),
            lm=_select(starting, lm_new, lm),
            kin=_select(starting, _select(done1, kin_x, kin0), kin_x),
            kp_cost=jnp.where(starting, kp_cost_new, kp_cost_x),
            q_ref=jnp.where(starting, lm_new.x, s.q_ref),
            w_reg=jnp.where(starting, w_new, s.w_reg),
            x0=jnp.where(picking, x0, s.x0),
            stage1=stage1,
            it1=it1,
            best=best,
            it0=it0,
        )
        return s, out_f.at[:, tw, iota].set(row_f), out_i.at[:, tw, iota].set(row_i)

    izeros = jnp.zeros(p, jnp.int32)
    skin0 = jax.tree.map(lambda a: a[0], skin)
    blank = _Pose(starts[0], skin0, jnp.zeros(p, dtype), jnp.zeros(p, bool), jnp.zeros(p, dtype))
    lm0, kp_cost0, w0 = begin(starts[0], skin0, izeros, False, frame_targets(izeros))
    s = _Slots(
        t=izeros,
        k=izeros,
        mode=izeros,
        lm=lm0,
        kin=skin0,
        kp_cost=kp_cost0,
        q_ref=starts[0],
        w_reg=w0,
        x0=starts[0],
        stage1=blank,
        it1=izeros,
        best=blank,
        it0=izeros,
    )
    packing = _Packing(s)

    def packed_body(c):
        s, out_f, out_i = body((packing.unpack(c[0]), c[1], c[2]))
        return packing.pack(s), out_f, out_i

    def running(c):
        return jnp.any(packing.unpack(c[0]).mode != 3)

    outs = (jnp.zeros((n + 2, t_max + 1, p), dtype), jnp.zeros((2, t_max + 1, p), jnp.int32))
    _, out_f, out_i = jax.lax.while_loop(running, packed_body, (packing.pack(s), *outs))
    return out_f[:, :t_max], out_i[:, :t_max]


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
    out_f, out_i = _solve_slots(ch, tgt, jnp.repeat(jnp.moveaxis(starts, 1, -1), b, axis=-1), cfg)
    res = out_f.reshape(n + 2, t_max, f, b)
    ints = out_i.reshape(2, t_max, f, b)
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
