"""Rotation conversions, written once for an array module ``xp``.

Conventions: rotation matrices R [..., 3, 3] map the rotated frame's coordinates to the fixed one
(world <- body); rot6d [..., 6] = [R[:, 0], R[:, 1]] (Zhou et al. 2020); quaternions [..., 4] are
(w, x, y, z), MuJoCo's order, and come out with w >= 0; rotation vectors (axis-angle) [..., 3]
are axis * angle in radians.

Every function takes ``xp``, the array module: jax.numpy (the default; jit/vmap/grad-friendly)
or numpy (host code: C MuJoCo, loaders, the demonstrator; numpy keeps the input's float dtype, so
float64 in gives float64 out). The formulas are the same for both, so the two backends compute
the same rotations up to rounding. Any number of leading batch axes; NaN in gives NaN out.
"""

from __future__ import annotations

import jax.numpy as jnp


def _norm(v, xp=jnp):
    """Euclidean norm along the last axis, kept as a size-1 axis. v: [..., n] -> [..., 1]."""
    return xp.sqrt(xp.sum(v * v, axis=-1, keepdims=True))


def _normalize(v, eps: float = 1e-12, xp=jnp):
    """Unit vectors along the last axis (a zero vector stays zero). v: [..., n]."""
    return v / xp.maximum(_norm(v, xp), eps)


def _cross(a, b, xp=jnp):
    """a x b along the last axis [..., 3] (written out: np.cross is slow on small arrays)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return xp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def matrix_to_rot6d(rot, xp=jnp):
    """Rotation matrices [..., 3, 3] -> rot6d [..., 6] = [R[:, 0], R[:, 1]]."""
    return xp.concatenate([rot[..., :, 0], rot[..., :, 1]], axis=-1)


def rot6d_to_matrix(rot6d, xp=jnp):
    """rot6d [..., 6] -> rotation matrices [..., 3, 3], by Gram-Schmidt.

    The inputs need not be orthonormal (a network's output is not): the first column is
    normalised, the second made orthogonal to it and normalised, the third is their cross product.
    ``matrix_to_rot6d(rot6d_to_matrix(x))`` is therefore the nearest valid rot6d of ``x``.
    """
    a1, a2 = rot6d[..., 0:3], rot6d[..., 3:6]
    b1 = _normalize(a1, xp=xp)
    b2 = _normalize(a2 - xp.sum(b1 * a2, axis=-1, keepdims=True) * b1, xp=xp)
    b3 = _cross(b1, b2, xp)
    return xp.stack([b1, b2, b3], axis=-1)


def quat_to_matrix(quat, xp=jnp):
    """Quaternions [..., 4] (w, x, y, z; normalised here) -> rotation matrices [..., 3, 3]."""
    q = quat / _norm(quat, xp)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quat(rot, xp=jnp):
    """Rotation matrices [..., 3, 3] -> unit quaternions [..., 4] (w, x, y, z), w >= 0.

    Shepperd's method: of the four candidate formulas, each element uses the one with the largest
    denominator, so the result is accurate for every rotation (no branch is ill-conditioned).
    NaN in, NaN out (the choice of formula ignores NaN; every candidate of a NaN matrix is NaN).
    """
    m = rot
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # the symmetric 4 x 4 matrix K = 4 q q^T of the rotation: row i is candidate i, 4 q_i q
    tr = m00 + m11 + m22
    k00, k11, k22, k33 = 1 + tr, 1 + 2 * m00 - tr, 1 + 2 * m11 - tr, 1 + 2 * m22 - tr
    k01, k02, k03 = m21 - m12, m02 - m20, m10 - m01
    k12, k13, k23 = m01 + m10, m02 + m20, m12 + m21
    cands = xp.stack([k00, k01, k02, k03, k01, k11, k12, k13,
                      k02, k12, k22, k23, k03, k13, k23, k33], axis=-1)
    cands = cands.reshape(cands.shape[:-1] + (4, 4))  # [..., 4 candidates, 4]
    diag = xp.diagonal(cands, axis1=-2, axis2=-1)  # 4 q_i^2: the largest is best-conditioned
    best = xp.argmax(xp.where(xp.isnan(diag), 0.0, diag), axis=-1)
    pick = best[..., None, None] == xp.arange(4)[:, None]  # [..., 4, 1] one-hot over candidates
    q = _normalize(xp.sum(xp.where(pick, cands, 0.0), axis=-2), xp=xp)
    return xp.where(q[..., :1] < 0, -q, q)


def quat_to_rot6d(quat, xp=jnp):
    """Quaternions [..., 4] (w, x, y, z) -> rot6d [..., 6]."""
    return matrix_to_rot6d(quat_to_matrix(quat, xp=xp), xp=xp)


def rot6d_to_quat(rot6d, xp=jnp):
    """rot6d [..., 6] -> unit quaternions [..., 4] (w, x, y, z), w >= 0."""
    return matrix_to_quat(rot6d_to_matrix(rot6d, xp=xp), xp=xp)


def axis_angle_to_matrix(rotvec, xp=jnp):
    """Rotation vectors [..., 3] (axis * angle, radians) -> rotation matrices [..., 3, 3].

    Rodrigues' formula, with the Taylor series near zero so the result and its gradient are finite.
    """
    theta2 = xp.sum(rotvec * rotvec, axis=-1)[..., None, None]
    small = theta2 < 1e-12
    theta2_safe = xp.where(small, 1.0, theta2)
    theta = xp.sqrt(theta2_safe)
    a = xp.where(small, 1.0 - theta2 / 6.0, xp.sin(theta) / theta)
    b = xp.where(small, 0.5 - theta2 / 24.0, (1.0 - xp.cos(theta)) / theta2_safe)
    x, y, z = rotvec[..., 0], rotvec[..., 1], rotvec[..., 2]
    zero = xp.zeros_like(x)
    k = xp.stack(
        [xp.stack([zero, -z, y], -1), xp.stack([z, zero, -x], -1), xp.stack([-y, x, zero], -1)],
        axis=-2,
    )
    return xp.eye(3, dtype=rotvec.dtype) + a * k + b * (k @ k)


def axis_angle_to_quat(rotvec, xp=jnp):
    """Rotation vectors [..., 3] (axis * angle, radians) -> unit quaternions [..., 4] (w, x, y, z).

    w = cos(angle / 2) (negative past a half turn: not sign-canonicalised, so a continuous path of
    rotation vectors gives a continuous path of quaternions); the Taylor series near zero."""
    t = xp.sqrt(xp.sum(rotvec * rotvec, axis=-1, keepdims=True))
    small = t < 1e-8
    ts = xp.where(small, 1.0, t)
    s = xp.where(small, 0.5 - t * t / 48.0, xp.sin(0.5 * ts) / ts)
    return xp.concatenate([xp.cos(0.5 * t), s * rotvec], axis=-1)


def quat_mul(p, q, xp=jnp):
    """Hamilton product p * q of quaternions [..., 4] (w, x, y, z): the rotation q, then p."""
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.stack([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ], axis=-1)


def rotate_rot6d(rot6d, rot, xp=jnp):
    """Left-multiply the rotation in rot6d [..., 6] by matrices rot [..., 3, 3] -> rot6d [..., 6].

    The rot6d columns are R[:, 0] and R[:, 1], so (rot @ R)[:, j] = rot @ R[:, j] (no
    Gram-Schmidt: an orthonormal rot6d stays orthonormal).
    """
    c0 = xp.einsum("...ij,...j->...i", rot, rot6d[..., 0:3])
    c1 = xp.einsum("...ij,...j->...i", rot, rot6d[..., 3:6])
    return xp.concatenate([c0, c1], axis=-1)
