"""One finger's keypoints and their analytic Jacobian in closed form, for batches laid out as
structures of arrays.

Shape letters: C = 4 keypoints of a chain, n = the finger's joints (4 thumb, 3 others), S steps;
``...`` trailing batch axes (none for one finger, [P] for P problems of the retargeting solver).

The chain is the one of dexjax.hand.kinematics (read from its public HandKinematics fields): per
step ``p <- p + R t; R <- R Q; o = p + R c; w = R a; R <- R rot(a, th); p <- o - R c`` with the
hinge angle ``th = c0 + c1 q[src]``. Written in each hinge's own frame, whose z axis is the hinge
axis (``B e_z = a``, so ``rot(a, th) = B Rz(th) B^T``), the constant parts of consecutive steps
fold into one constant rotation and offset per step, computed once:

    M_0 = Q_0 B_0,  o_0 = t_0 + Q_0 c_0;   N_s = M_s Rz(th_s);
    M_{s+1} = N_s A_{s+1},  o_{s+1} = o_s + N_s d_{s+1},
    A_{s+1} = B_s^T Q_{s+1} B_{s+1},  d_{s+1} = B_s^T (t_{s+1} + Q_{s+1} c_{s+1} - c_s);

a keypoint of the frame after step s is ``x = o_s + N_s u`` with ``u = B_s^T (k - c_s)``, and
the hinge axis is ``w_s = M_s e_z``. A hinge turns everything after it about the line through
``o_s`` along ``w_s``, so ``dx / d q_j = sum over the steps s driven by q_j of c1_s w_s x (x -
o_s)`` (the coupled DIP adds its share to the PIP's column). Per step that is two columns turned
by a cosine and a sine, one 3x3 product and one offset: all elementwise, so a batch with its
problems on the trailing axis vectorises on the CPU without small batched matrix products.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from dexjax.hand.kinematics import finger_index
from dexjax.spaces import FINGER_JOINTS, FINGER_KEYPOINTS


@struct.dataclass
class ChainConstants:
    """The folded constants of one chain (add trailing batch axes for a batch of chains).

    Attributes:
        m0: [3, 3, ...] first hinge frame. o0: [3, ...] first hinge anchor, palm frame, m.
        a: [S - 1, 3, 3, ...] and d: [S - 1, 3, ...] (m): from each hinge frame to the next.
        u: [C, 3, ...] keypoint offsets in their hinge frames, m (palm frame for frame 0).
        c0: [S, ...] rad, c1: [S, ...]: hinge angle ``c0 + c1 q[src]``.
        src: static [S] the finger's joint driving each step (-1: none).
        kp_frame: static [C] frame of each keypoint (0 = palm, s + 1 = after step s).
    """

    m0: jnp.ndarray
    o0: jnp.ndarray
    a: jnp.ndarray
    d: jnp.ndarray
    u: jnp.ndarray
    c0: jnp.ndarray
    c1: jnp.ndarray
    src: tuple[int, ...] = struct.field(pytree_node=False)
    kp_frame: tuple[int, ...] = struct.field(pytree_node=False)


def _axis_frame(axis: jnp.ndarray) -> jnp.ndarray:
    """[3, 3] rotation B with ``B e_z = axis`` (unit [3])."""
    helper = jnp.eye(3, dtype=axis.dtype)[jnp.argmin(jnp.abs(axis))]
    e1 = jnp.cross(helper, axis)
    e1 = e1 / jnp.linalg.norm(e1)
    return jnp.stack([e1, jnp.cross(axis, e1), axis], axis=1)


def chain_constants(hand, finger: str) -> ChainConstants:
    """Fold a finger's chain of HandKinematics into ChainConstants (module docstring); pure JAX,
    in the dtype of the hand's arrays, so ``hand`` may be traced."""
    fi = finger_index(finger)
    joints = FINGER_JOINTS[finger]
    t, q_rot, c = hand.step_pos[fi], hand.step_rot[fi], hand.step_anchor[fi]
    axis = hand.step_axis[fi] / jnp.linalg.norm(hand.step_axis[fi], axis=-1, keepdims=True)
    b = [_axis_frame(ax) for ax in axis]
    steps = range(t.shape[0] - 1)
    kps = FINGER_KEYPOINTS[finger]
    kp_frame = tuple(hand.kp_frame[k] for k in kps)
    u = [
        hand.kp_offset[k] if f == 0 else b[f - 1].T @ (hand.kp_offset[k] - c[f - 1])
        for k, f in zip(kps, kp_frame)
    ]
    return ChainConstants(
        m0=q_rot[0] @ b[0],
        o0=t[0] + q_rot[0] @ c[0],
        a=jnp.stack([b[s].T @ q_rot[s + 1] @ b[s + 1] for s in steps]),
        d=jnp.stack([b[s].T @ (t[s + 1] + q_rot[s + 1] @ c[s + 1] - c[s]) for s in steps]),
        u=jnp.stack(u),
        c0=hand.step_c0[fi],
        c1=hand.step_c1[fi],
        src=tuple(joints.index(s) if s >= 0 else -1 for s in hand.step_src[fi]),
        kp_frame=kp_frame,
    )


def _matvec(m: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """[3, 3, ...] x [3, ...] -> [3, ...], elementwise over the batch axes."""
    return m[:, 0] * v[0] + m[:, 1] * v[1] + m[:, 2] * v[2]


def _cross(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """[3, ...] x [3, ...] -> [3, ...]."""
    return jnp.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def chain_hinges(k: ChainConstants, q: jnp.ndarray, barrier=None) -> list:
    """Every hinge of a chain at the joints q: [(o_s [3, ...] anchor, m; N_s [3, 3, ...] frame
    after the hinge turned)] for the steps s.

    Args:
        k: ChainConstants [...]. q: [n, ...] the finger's joints, rad.
        barrier: optional function applied to each hinge's (anchor, frame) as they are computed
            (dexjax.retarget.sequence passes a fusion barrier, so that XLA evaluates each once
            instead of once in every array computed from it).
    """
    barrier = barrier or (lambda a: a)
    zero = jnp.zeros_like(q[0])
    m, o = k.m0, k.o0
    hinges = []
    for s, src in enumerate(k.src):
        angle = k.c0[s] + k.c1[s] * q[src] if src >= 0 else k.c0[s] + zero
        cos, sin = jnp.cos(angle), jnp.sin(angle)
        cols = (cos * m[:, 0] + sin * m[:, 1], cos * m[:, 1] - sin * m[:, 0], m[:, 2])
        o, turned = barrier((o, jnp.stack(cols, axis=1)))
        hinges.append((o, turned))
        if s + 1 < len(k.src):
            o = o + _matvec(turned, k.d[s])
            m = jnp.stack([_matvec(turned, k.a[s][:, j]) for j in range(3)], axis=1)
    return hinges


def chain_points(
    k: ChainConstants, hinges: list, keypoints: tuple[int, ...], n: int, barrier=None
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Keypoints of a chain and their Jacobian from its hinges (``chain_hinges``).

    Args:
        k: ChainConstants [...]. hinges: ``chain_hinges(k, q)``.
        keypoints: static chain indices (0 = base .. C - 1 = tip) to evaluate.
        n: the chain's number of joints. barrier: as in ``chain_hinges``, for the keypoints.

    Returns:
        (kp [K, 3, ...] palm frame, m; jac [K, 3, n, ...] m/rad) for the K = len(keypoints).
    """
    barrier = barrier or (lambda a: a)
    zero = jnp.zeros_like(hinges[0][0][0])
    frames = [k.kp_frame[c] for c in keypoints]
    points = barrier(
        [
            hinges[f - 1][0] + _matvec(hinges[f - 1][1], k.u[c])
            for c, f in zip(keypoints, frames)
            if f
        ]
    )
    kps, jacs = [], []
    for c, f in zip(keypoints, frames):
        if f == 0:
            kps.append(k.u[c] + zero)
            jacs.append(jnp.zeros((3, n, *zero.shape), zero.dtype))
            continue
        x = points.pop(0)
        cols = [jnp.zeros_like(x) for _ in range(n)]
        for s in range(f):
            if k.src[s] >= 0:
                o_s, n_s = hinges[s]
                cols[k.src[s]] = cols[k.src[s]] + k.c1[s] * _cross(n_s[:, 2], x - o_s)
        kps.append(x)
        jacs.append(jnp.stack(cols, axis=1))
    return jnp.stack(kps), jnp.stack(jacs)


def chain_forward(
    k: ChainConstants, q: jnp.ndarray, keypoints: tuple[int, ...]
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Keypoints of a chain and their Jacobian.

    Args:
        k: ChainConstants [...]. q: [n, ...] the finger's joints, rad.
        keypoints: static chain indices (0 = base .. C - 1 = tip) to evaluate.

    Returns:
        (kp [K, 3, ...] palm frame, m; jac [K, 3, n, ...] m/rad) for the K = len(keypoints).
    """
    return chain_points(k, chain_hinges(k, q), keypoints, q.shape[0])


def finger_chain_jacobian(hand, finger: str, q: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Keypoints of one finger and their Jacobian with respect to its joints.

    Args:
        hand: HandKinematics (dexjax.hand.kinematics.load_hand).
        finger: a name in ``spaces.FINGERS`` (static).
        q: [n] the finger's joints, radians, ``spaces.FINGER_JOINTS[finger]`` order.

    Returns:
        (kp [C, 3] palm frame, metres, ``spaces.FINGER_KEYPOINTS[finger]`` order, as
        ``finger_forward``; jac [C, 3, n] metres per radian).

    Raises:
        ValueError: if q does not have the finger's number of joints.
    """
    n = len(FINGER_JOINTS[finger])
    if q.shape != (n,):
        raise ValueError(f"q of the {finger} has shape {q.shape}; expected ({n},) radians")
    every = tuple(range(len(FINGER_KEYPOINTS[finger])))
    return chain_forward(chain_constants(hand, finger), q, every)
