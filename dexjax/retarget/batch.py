"""The five fingers of B sequences as one batch of chains in the thumb's structure, laid out as a
structure of arrays (problems on the trailing axis P), with their kinematics and normal equations.

Shape letters: K = 3 evaluated keypoints (two intermediate ones, the tip last), n = 4 joints of a
chain, P = F * B problems, M <= P the leading problems whose intermediate keypoints are weighted.

The 3-DoF fingers take the thumb's structure (``batch_chains``: their coupled DIP hinge driven
through a fixed fourth joint), so one loop body of dexjax.retarget.sequence serves all five
fingers. Every operation is elementwise over P (dexjax.retarget.chain's closed-form kinematics).
The intermediate keypoints enter only stage 1 and only where their weight is not 0 (by default
the thumb's, ``RetargetConfig.finger_keypoint_weight`` being 0): they are evaluated for the
first M problems alone (the thumbs come first), so the other fingers' kinematics and normal
equations are those of the tip alone.
"""

from __future__ import annotations

import functools
import operator

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dexjax.retarget.chain import ChainConstants, chain_constants, chain_hinges, chain_points
from dexjax.retarget.config import RetargetConfig
from dexjax.retarget.stages import stage_weights
from dexjax.spaces import FINGER_JOINTS, FINGERS


@struct.dataclass
class BatchChains:
    """The P finger chains of a batch, every one in the thumb's structure (``batch_chains``).

    Attributes:
        consts: ChainConstants [P]; every chain's hinge s is driven by joint s.
        tie: [P] bool, the last hinge follows joint 2 (a coupled DIP: its chain input is q[2],
            and joint 3 is a padding joint fixed at 0 whose Jacobian column is 0).
        active: [n, P] 1 for a real joint, 0 for the padding joint (it gets no joint pull, so it
            does not enter the damping's ``max(diag(J^T J))``).
        lower, upper: [n, P] joint limits, rad (0 and 0 for the padding joint).
        w_mid: [M] squared stage-1 weight of the intermediate keypoints (0 in the polish; the
            tip's weight is 1 in both stages).
        w_q: [P] the stage-1 temporal pull of warm frames, m/rad.
        mid: static M, the leading problems whose intermediate keypoints are evaluated.
    """

    consts: ChainConstants
    tie: jnp.ndarray
    active: jnp.ndarray
    lower: jnp.ndarray
    upper: jnp.ndarray
    w_mid: jnp.ndarray
    w_q: jnp.ndarray
    mid: int = struct.field(pytree_node=False)


@struct.dataclass
class Kinematics:
    """The evaluated keypoints of a batch of chains and their Jacobians.

    Attributes:
        tip: [3, P] fingertips, palm frame, m. tip_jac: [3, n, P] m/rad.
        mid: [2, 3, M] the intermediate keypoints of the first M chains, m. mid_jac: [2, 3, n, M].
    """

    tip: jnp.ndarray
    tip_jac: jnp.ndarray
    mid: jnp.ndarray
    mid_jac: jnp.ndarray


KEYPOINTS_EVALUATED: tuple[int, ...] = (1, 2, 3)
"""Chain keypoints the sequence solver evaluates: the intermediate ones (``Kinematics.mid``)
and the tip (``Kinematics.tip``); the base is fixed."""


def batch_chains(hand, num: int, cfg: RetargetConfig, dtype) -> tuple[BatchChains, np.ndarray]:
    """The five fingers of ``num`` sequences as one batch of chains in the thumb's structure.

    The 3-DoF fingers' last hinge (DIP) follows their joint 2 (PIP); written as a chain driven by
    a fourth, padding joint whose input is replaced by joint 2 (``batch_kinematics``), every finger
    has the thumb's structure, so all five share one loop body. The padding joint is fixed at 0
    (bounds 0, 0), its Jacobian column and pull are 0: the LM steps of the real joints are those of
    the 3-joint problem (the appended zero row and column leave the Cholesky factor of the others
    unchanged), and the fingers' intermediate keypoints are weighted with ``finger_keypoint_weight`` (by
    default 0: not evaluated, ``BatchChains.mid``).

    Args:
        hand: HandKinematics. num: B sequences. cfg: settings (weights). dtype: float dtype.

    Returns:
        (BatchChains with P = F * B, slot ``f * B + b`` = finger f of sequence b; joints [F, n], the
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

    w_k = [stage_weights(f, cfg)[0] for f in FINGERS]
    weighted = [f for f, w in enumerate(w_k) if w > 0]
    mid = num * (weighted[-1] + 1 if weighted else 0)
    chains = BatchChains(
        consts=jax.tree.map(slots, consts),
        tie=slots(np.array(tie)),
        active=slots((joints.T >= 0).astype(dtype)),
        lower=slots(limit(hand.lower)),
        upper=slots(limit(hand.upper)),
        w_mid=slots(np.square(np.array(w_k, dtype)))[:mid],
        w_q=slots(np.array([stage_weights(f, cfg)[1] for f in FINGERS], dtype)),
        mid=mid,
    )
    return chains, joints


def _sum(terms):
    """The sum of a non-empty list of arrays, as elementwise adds (no reduction kernel)."""
    return functools.reduce(operator.add, terms)


def _lanes(tree, m: int):
    """The first m problems of every array of a pytree (trailing axis P)."""
    return jax.tree.map(lambda a: a[..., :m], tree)


def batch_kinematics(ch: BatchChains, q: jnp.ndarray, barrier=None) -> Kinematics:
    """The evaluated keypoints and their Jacobians at q [n, P]: the chain driven by q, with a
    tied chain's last input q[2] and its column added to joint 2's; the intermediate keypoints
    for the first ``ch.mid`` chains (``barrier``: see ``chain_hinges``)."""
    last = q.shape[0] - 1
    n = q.shape[0]
    q_chain = q.at[last].set(jnp.where(ch.tie, q[last - 1], q[last]))
    hinges = chain_hinges(ch.consts, q_chain, barrier)

    def tied(jac, tie):
        tail = jac[:, :, last]
        cols = [jac[:, :, j] for j in range(last - 1)]
        cols += [jac[:, :, last - 1] + jnp.where(tie, tail, 0.0), jnp.where(tie, 0.0, tail)]
        return jnp.stack(cols, axis=2)

    tip, tip_jac = chain_points(ch.consts, hinges, KEYPOINTS_EVALUATED[-1:], n, barrier)
    m = ch.mid
    mid, mid_jac = chain_points(
        _lanes(ch.consts, m), _lanes(hinges, m), KEYPOINTS_EVALUATED[:-1], n, barrier
    )
    return Kinematics(tip[0], tied(tip_jac, ch.tie)[0], mid, tied(mid_jac, ch.tie[:m]))


def _least_squares_terms(points, jac, target, weight):
    """(0.5 sum w |e|^2 [L], J^T w e [n, L], J^T w J [n, n, L]) of the points [R, 3, L] with
    Jacobians [R, 3, n, L] against targets [R, 3, L] (weight: [L] or a number), every sum
    unrolled into elementwise adds and J^T J built from its upper triangle."""
    n = jac.shape[2]
    rows = [(r, i) for r in range(points.shape[0]) for i in range(3)]
    err = {k: weight * (points[k] - target[k]) for k in rows}
    cost = 0.5 * _sum([err[k] * (points[k] - target[k]) for k in rows])
    grad = [_sum([jac[k[0], k[1], a] * err[k] for k in rows]) for a in range(n)]
    wjac = {(k, a): weight * jac[k[0], k[1], a] for k in rows for a in range(n)}
    jtj = [[None] * n for _ in range(n)]
    for a in range(n):
        for b in range(a, n):
            jtj[a][b] = jtj[b][a] = _sum([wjac[k, a] * jac[k[0], k[1], b] for k in rows])
    return cost, jnp.stack(grad), jnp.stack([jnp.stack(row) for row in jtj])


def normal_equations(kin: Kinematics, tgt, w_mid, x, q_ref, w_reg, active):
    """Cost, J^T r and J^T J of ``r = [tip - tgt_tip, w (mid_k - tgt_k) for the intermediate
    keypoints, w_reg (x - q_ref)]``.

    Args:
        kin: Kinematics at x. tgt: [K, 3, P] m (the tip last). w_mid: [M] the intermediate
            keypoints' squared weight w^2 (0 in the polish).
        x, q_ref: [n, P] rad. w_reg: [P] m/rad. active: [n, P] 1 where the pull applies.

    Returns:
        (cost [P] m^2, grad [n, P], jtj [n, n, P], keypoint cost [P] m^2 without the pull).
    """
    n, p = x.shape
    kp_cost, grad, jtj = _least_squares_terms(kin.tip[None], kin.tip_jac[None], tgt[-1:], 1.0)
    m = kin.mid.shape[-1]
    if m:
        terms = _least_squares_terms(kin.mid, kin.mid_jac, tgt[:-1, :, :m], w_mid)

        def pad(a):
            return jnp.concatenate([a, jnp.zeros((*a.shape[:-1], p - m), a.dtype)], axis=-1)

        kp_cost, grad, jtj = (a + pad(b) for a, b in zip((kp_cost, grad, jtj), terms))
    pull = x - q_ref
    w2 = w_reg * w_reg
    cost = kp_cost + 0.5 * w2 * _sum([pull[a] * pull[a] for a in range(n)])
    diag = jnp.eye(n, dtype=x.dtype)[:, :, None] * (w2 * active)[:, None]
    return cost, grad + w2 * pull, jtj + diag, kp_cost


def tip_error(kin: Kinematics, tgt):
    """[P] distance of the fingertip to its target (``tgt[-1]``), m."""
    d = kin.tip - tgt[-1]
    return jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
