"""The five fingers of B sequences as one batch of chains in the thumb's structure, laid out as a
structure of arrays (problems on the trailing axis P), with their kinematics and normal equations.

Shape letters: K evaluated keypoints, n = 4 joints of a chain, P = F * B problems.

The 3-DoF fingers take the thumb's structure (``batch_chains``: their coupled DIP hinge driven
through a fixed fourth joint), so one loop body of dexjax.retarget.sequence serves all five
fingers. Every operation is elementwise over P (dexjax.retarget.chain's closed-form kinematics).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dexjax.retarget.chain import ChainConstants, chain_constants, chain_forward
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


def batch_chains(hand, num: int, cfg: RetargetConfig, dtype) -> tuple[BatchChains, np.ndarray]:
    """The five fingers of ``num`` sequences as one batch of chains in the thumb's structure.

    The 3-DoF fingers' last hinge (DIP) follows their joint 2 (PIP); written as a chain driven by
    a fourth, padding joint whose input is replaced by joint 2 (``batch_kinematics``), every finger
    has the thumb's structure, so all five share one loop body. The padding joint is fixed at 0
    (bounds 0, 0), its Jacobian column and pull are 0: the LM steps of the real joints are those of
    the 3-joint problem (the appended zero row and column leave the Cholesky factor of the others
    unchanged), and its keypoint weights of 0 make the fingers' extra keypoints cost nothing.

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

    weights1, weights2 = [], []
    for finger in FINGERS:
        w_k, _ = stage_weights(finger, cfg)
        weights1.append([w_k if c < 3 else 1.0 for c in KEYPOINTS_EVALUATED])
        weights2.append([0.0 if c < 3 else 1.0 for c in KEYPOINTS_EVALUATED])
    chains = BatchChains(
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


def batch_kinematics(ch: BatchChains, q: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Evaluated keypoints [K, 3, P] m and their Jacobian [K, 3, n, P] m/rad at q [n, P]: the
    chain driven by q, with a tied chain's last input q[2] and its column added to joint 2's."""
    last = q.shape[0] - 1
    q_chain = q.at[last].set(jnp.where(ch.tie, q[last - 1], q[last]))
    kp, jac = chain_forward(ch.consts, q_chain, KEYPOINTS_EVALUATED)
    tail = jac[:, :, last]
    cols = [jac[:, :, j] for j in range(last - 1)]
    cols += [jac[:, :, last - 1] + jnp.where(ch.tie, tail, 0.0), jnp.where(ch.tie, 0.0, tail)]
    return kp, jnp.stack(cols, axis=2)


def normal_equations(kp, jac, tgt, wsq, x, q_ref, w_reg, active):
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


def tip_error(kp, tgt):
    """[P] distance of the fingertip (the last evaluated keypoint) to its target, m."""
    d = kp[-1] - tgt[-1]
    return jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
