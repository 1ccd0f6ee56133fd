"""The one definition of dexjax's action / robot-state layout, object pose and rotations.

Shape letters: B batch (any number of leading axes), A = 25 action dims, J = 16 hand joints.

Action / robot state a, [A] (FACTS.md 1):
    a[0:16]   hand joint angles, radians, in the order of ``HAND_JOINTS``
    a[16:19]  wrist position, metres, world frame
    a[19:25]  wrist rotation as rot6d: the first two columns of the rotation matrix R
              (world <- wrist), stacked as [R[:, 0], R[:, 1]] (Zhou et al. 2020)

Object pose s_obj, [7]: position (metres, world) then unit quaternion (w, x, y, z), MuJoCo's
convention.

Why rot6d and not quaternions: a quaternion q and -q are the same rotation, so a continuous
rotation path can come out of a sensor or a conversion with sign flips, which a regression target
must not have; the rot6d of a continuous path is continuous (tests/test_spaces.py shows both).

All functions take any number of leading batch axes, are pure jax.numpy and jit/vmap-friendly.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "pinky")

HAND_JOINTS: tuple[str, ...] = (
    "thumb_cmc",  # base rotation 1 (opposition), FACTS CMC1
    "thumb_spread",  # base rotation 2 (spread), FACTS CMC2
    "thumb_mcp",  # flexion 1
    "thumb_ip",  # flexion 2
    "index_abd",
    "index_mcp",
    "index_pip",
    "middle_abd",
    "middle_mcp",
    "middle_pip",
    "ring_abd",
    "ring_mcp",
    "ring_pip",
    "pinky_abd",
    "pinky_mcp",
    "pinky_pip",
)
"""Names of the 16 controlled joints, in action order. The MJCF uses exactly these joint names
(and an actuator of the same name for each); coupled DIP joints are named ``<finger>_dip``."""

FINGER_JOINTS: dict[str, tuple[int, ...]] = {
    "thumb": (0, 1, 2, 3),
    "index": (4, 5, 6),
    "middle": (7, 8, 9),
    "ring": (10, 11, 12),
    "pinky": (13, 14, 15),
}
"""Indices into the 16 hand joints of each finger's chain, base to tip."""

KEYPOINTS: tuple[str, ...] = (
    "wrist",
    "thumb_cmc",
    "thumb_mcp",
    "thumb_ip",
    "thumb_tip",
    "index_mcp",
    "index_pip",
    "index_dip",
    "index_tip",
    "middle_mcp",
    "middle_pip",
    "middle_dip",
    "middle_tip",
    "ring_mcp",
    "ring_pip",
    "ring_dip",
    "ring_tip",
    "pinky_mcp",
    "pinky_pip",
    "pinky_dip",
    "pinky_tip",
)
"""The 21 hand keypoints in MANO / MediaPipe order (FACTS.md 5). The robot hand has a site named
``kp_<name>`` for each, so human and robot keypoints share one index."""

FINGERTIPS: tuple[int, ...] = (4, 8, 12, 16, 20)
"""Indices into ``KEYPOINTS`` of the five fingertips, in ``FINGERS`` order."""

FINGER_KEYPOINTS: dict[str, tuple[int, ...]] = {
    "thumb": (1, 2, 3, 4),
    "index": (5, 6, 7, 8),
    "middle": (9, 10, 11, 12),
    "ring": (13, 14, 15, 16),
    "pinky": (17, 18, 19, 20),
}
"""Indices into ``KEYPOINTS`` of each finger's chain, base to tip."""

NUM_HAND_JOINTS = 16
ACTION_DIM = 25
OBJECT_POSE_DIM = 7

HAND = slice(0, 16)
WRIST_POS = slice(16, 19)
WRIST_ROT6D = slice(19, 25)
OBJ_POS = slice(0, 3)
OBJ_QUAT = slice(3, 7)


def _normalize(v: jnp.ndarray, eps: float = 1e-12) -> jnp.ndarray:
    """Unit vectors along the last axis. v: [..., 3]."""
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), eps)


def matrix_to_rot6d(rot: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrices [..., 3, 3] -> rot6d [..., 6] = [R[:, 0], R[:, 1]]."""
    return jnp.concatenate([rot[..., :, 0], rot[..., :, 1]], axis=-1)


def rot6d_to_matrix(rot6d: jnp.ndarray) -> jnp.ndarray:
    """rot6d [..., 6] -> rotation matrices [..., 3, 3], by Gram-Schmidt.

    The inputs need not be orthonormal (a network's output is not): the first column is
    normalised, the second made orthogonal to it and normalised, the third is their cross product.
    """
    a1, a2 = rot6d[..., 0:3], rot6d[..., 3:6]
    b1 = _normalize(a1)
    b2 = _normalize(a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-1)


def quat_to_matrix(quat: jnp.ndarray) -> jnp.ndarray:
    """Quaternions [..., 4] (w, x, y, z; normalised here) -> rotation matrices [..., 3, 3]."""
    q = quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quat(rot: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrices [..., 3, 3] -> unit quaternions [..., 4] (w, x, y, z), w >= 0.

    Shepperd's method: of the four candidate formulas, each element uses the one with the largest
    denominator, so the result is accurate for every rotation (no branch is ill-conditioned).
    """
    m = rot
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = jnp.stack(
        [
            jnp.stack(
                [1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                 m[..., 1, 0] - m[..., 0, 1]], axis=-1),
            jnp.stack(
                [m[..., 2, 1] - m[..., 1, 2], 1 + 2 * m[..., 0, 0] - tr,
                 m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], axis=-1),
            jnp.stack(
                [m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                 1 + 2 * m[..., 1, 1] - tr, m[..., 1, 2] + m[..., 2, 1]], axis=-1),
            jnp.stack(
                [m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0],
                 m[..., 1, 2] + m[..., 2, 1], 1 + 2 * m[..., 2, 2] - tr], axis=-1),
        ],
        axis=-2,
    )  # [..., 4 candidates, 4]; candidate i has 4 * q_i^2 at position i
    diag = jnp.stack([1 + tr, 1 + 2 * m[..., 0, 0] - tr, 1 + 2 * m[..., 1, 1] - tr,
                      1 + 2 * m[..., 2, 2] - tr], axis=-1)
    best = jnp.argmax(diag, axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = _normalize4(q)
    return jnp.where(q[..., :1] < 0, -q, q)


def _normalize4(q: jnp.ndarray) -> jnp.ndarray:
    return q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), 1e-12)


def quat_to_rot6d(quat: jnp.ndarray) -> jnp.ndarray:
    """Quaternions [..., 4] (w, x, y, z) -> rot6d [..., 6]."""
    return matrix_to_rot6d(quat_to_matrix(quat))


def rot6d_to_quat(rot6d: jnp.ndarray) -> jnp.ndarray:
    """rot6d [..., 6] -> unit quaternions [..., 4] (w, x, y, z), w >= 0."""
    return matrix_to_quat(rot6d_to_matrix(rot6d))


def axis_angle_to_matrix(rotvec, xp=jnp):
    """Rotation vectors [..., 3] (axis * angle, radians) -> rotation matrices [..., 3, 3].

    Rodrigues' formula, with the Taylor series near zero so the result and its gradient are finite.
    ``xp`` is the array module: jax.numpy (default; jit/vmap/grad) or numpy (C MuJoCo code).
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


def split_action(action: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """action [..., 25] -> (hand joints [..., 16] rad, wrist pos [..., 3] m, wrist rot [..., 3, 3])."""
    check_action_shape(action)
    return action[..., HAND], action[..., WRIST_POS], rot6d_to_matrix(action[..., WRIST_ROT6D])


def make_action(hand_q: jnp.ndarray, wrist_pos: jnp.ndarray, wrist_rot: jnp.ndarray) -> jnp.ndarray:
    """(hand joints [..., 16] rad, wrist pos [..., 3] m, wrist rot [..., 3, 3]) -> action [..., 25]."""
    return jnp.concatenate([hand_q, wrist_pos, matrix_to_rot6d(wrist_rot)], axis=-1)


def check_action_shape(action, name: str = "action") -> None:
    """Raise ValueError unless the last axis of ``action`` has 25 entries."""
    shape = getattr(action, "shape", None)
    if shape is None or len(shape) == 0 or shape[-1] != ACTION_DIM:
        raise ValueError(
            f"{name} has shape {shape}; expected [..., {ACTION_DIM}] "
            "(16 hand joints | wrist position 3 | wrist rot6d 6)"
        )


# ----------------------------------------------------------------------------- the hand's own frame

CHUNK_FRAMES: tuple[str, ...] = ("anchor", "absolute")
"""How a chunk's wrist pose is expressed. "anchor": relative to an anchor pose, the wrist pose
the hand is at when the chunk starts (the hand's own frame; translation- and rotation-invariant
chunks); "absolute": in world coordinates (the paper's original setting)."""


def check_chunk_frame(chunk_frame: str, where: str = "chunk_frame") -> None:
    """Raise ValueError unless ``chunk_frame`` is one of CHUNK_FRAMES."""
    if chunk_frame not in CHUNK_FRAMES:
        raise ValueError(f"{where} is {chunk_frame!r}; expected one of {CHUNK_FRAMES}")


def to_anchor_frame(actions: jnp.ndarray, anchor: jnp.ndarray) -> jnp.ndarray:
    """Express actions in the frame of an anchor pose: the one definition of a relative chunk.

    With the anchor's wrist pose (p_a, R_a) (world <- anchor), each action's wrist pose (p, R)
    becomes (R_a^T (p - p_a), R_a^T R); the 16 hand joints are unchanged. A chunk moved and turned
    rigidly together with its anchor therefore gives the same relative chunk.

    Args:
        actions: [..., N, 25] (or [..., 25]) actions, wrist in world coordinates (m, rot6d).
        anchor: [..., 25] the anchor pose (an action or robot state; only its wrist part is used),
            one per chunk (broadcast over the chunk's frames).

    Returns:
        [..., N, 25] (or [..., 25]) relative actions: wrist position in metres in the anchor's
        frame, wrist rotation as the rot6d of R_a^T R.
    """
    check_action_shape(actions, "actions")
    check_action_shape(anchor, "anchor")
    p_a, r_a = anchor[..., WRIST_POS], rot6d_to_matrix(anchor[..., WRIST_ROT6D])
    if actions.ndim > anchor.ndim:  # a chunk [..., N, 25] with one anchor [..., 25]
        p_a, r_a = p_a[..., None, :], r_a[..., None, :, :]
    r_at = jnp.swapaxes(r_a, -1, -2)
    pos = jnp.einsum("...ij,...j->...i", r_at, actions[..., WRIST_POS] - p_a)
    rot = r_at @ rot6d_to_matrix(actions[..., WRIST_ROT6D])
    return make_action(actions[..., HAND], pos, rot)


def from_anchor_frame(relative: jnp.ndarray, anchor: jnp.ndarray) -> jnp.ndarray:
    """Inverse of ``to_anchor_frame``: relative actions [..., N, 25] (or [..., 25]) and the anchor
    [..., 25] -> world actions, wrist (p_a + R_a p_rel, R_a R_rel); hand joints unchanged."""
    check_action_shape(relative, "relative")
    check_action_shape(anchor, "anchor")
    p_a, r_a = anchor[..., WRIST_POS], rot6d_to_matrix(anchor[..., WRIST_ROT6D])
    if relative.ndim > anchor.ndim:
        p_a, r_a = p_a[..., None, :], r_a[..., None, :, :]
    pos = p_a + jnp.einsum("...ij,...j->...i", r_a, relative[..., WRIST_POS])
    rot = r_a @ rot6d_to_matrix(relative[..., WRIST_ROT6D])
    return make_action(relative[..., HAND], pos, rot)


def perturb_wrist(pose: jnp.ndarray, eps: jnp.ndarray, pos_sigma_m: float,
                  rot_sigma_rad: float) -> jnp.ndarray:
    """A pose [..., 25] with its wrist moved by ``pos_sigma_m * eps[..., :3]`` (m, world) and
    turned by the rotation vector ``rot_sigma_rad * eps[..., 3:6]`` (world frame, left-multiplied);
    the hand joints unchanged. eps: [..., 6] standard normal draws.

    Used to train on anchors that are off the chunk's path (the VAE's anchor jitter), so a decoded
    chunk can start away from its anchor and lead back: what a plan made on a sensed pose that has
    drifted or is noisy needs."""
    check_action_shape(pose, "pose")
    pos = pose[..., WRIST_POS] + pos_sigma_m * eps[..., 0:3]
    rot = axis_angle_to_matrix(rot_sigma_rad * eps[..., 3:6]) @ rot6d_to_matrix(pose[..., WRIST_ROT6D])
    return make_action(pose[..., HAND], pos, rot)


OFFSET_DIM = 6
"""Size of an anchor offset: a wrist move (3) and a rotation vector (3), each in its unit."""

OFFSET_UNITS: tuple[float, float] = (0.01, math.radians(3.0))
"""(m, rad) per unit of an anchor offset (``offset_chunk``): a network output of order one is a
move of about a centimetre and a turn of a few degrees, the size of the drift a plan corrects."""


def offset_chunk(chunk: jnp.ndarray, offset: jnp.ndarray,
                 units: tuple[float, float] = OFFSET_UNITS) -> jnp.ndarray:
    """A chunk in the anchor frame whose own anchor is moved rigidly by ``offset``.

    A decoded chunk starts at its anchor, as every prior chunk does. When the sensed anchor has
    drifted from where the motion should be (the hand lags its commands, a plan ratchets an
    error on), the chunk must start elsewhere: the chunk is taken relative to the offset pose O
    (position ``units[0] * offset[..., :3]``, rotation ``exp(units[1] * offset[..., 3:6])``, in
    the anchor's frame), i.e. wrist (p, R) -> (p_O + R_O p, R_O R); the hand joints unchanged.

    Args:
        chunk: [..., N, 25] relative to its anchor (dexjax.spaces.to_anchor_frame).
        offset: [..., 6] the offset in ``units``; zeros leave the chunk unchanged.

    Returns:
        [..., N, 25] the chunk relative to the original anchor.
    """
    check_action_shape(chunk, "chunk")
    if offset.shape[-1] != OFFSET_DIM:
        raise ValueError(f"offset: expected [..., {OFFSET_DIM}], got {offset.shape}")
    identity = make_action(jnp.zeros(offset.shape[:-1] + (NUM_HAND_JOINTS,), chunk.dtype),
                           jnp.zeros(offset.shape[:-1] + (3,), chunk.dtype),
                           jnp.broadcast_to(jnp.eye(3, dtype=chunk.dtype), offset.shape[:-1] + (3, 3)))
    return from_anchor_frame(chunk, perturb_wrist(identity, offset, *units))


STATE_SOURCES: tuple[str, ...] = ("sensed", "estimate")
"""What a plan starts from. "sensed": the sensed robot states as they come (the paper);
"estimate": ``estimate_states`` of the sensed states and the commanded actions."""


def estimate_states(sensed: jnp.ndarray, commanded: jnp.ndarray) -> jnp.ndarray:
    """The robot states of a buffer, estimated from what was commanded and what was sensed.

    The controller knows its commanded poses exactly; the sensed states differ from them by the
    tracking error (slowly varying: the hand lags or is blocked by contact) plus sensor noise
    (independent per frame). So each state is its commanded pose plus the buffer's MEAN offset:
    joints and wrist position ``commanded + mean(sensed - commanded)``, wrist rotation
    ``R_cmd mean(R_cmd^T R_sensed)``, the mean rotation projected back onto a rotation (rot6d's
    Gram-Schmidt). Over L frames the noise shrinks by about sqrt(L); with no noise and a steady
    offset the estimate is the sensed state.

    Args:
        sensed: [..., L, 25] sensed robot states, oldest first.
        commanded: [..., L, 25] the commanded action in force at each of those frames (the one
            that led to it).

    Returns:
        [..., L, 25] estimated states.
    """
    check_action_shape(sensed, "sensed")
    check_action_shape(commanded, "commanded")
    off = jnp.mean(sensed[..., :19] - commanded[..., :19], axis=-2, keepdims=True)
    r_cmd = rot6d_to_matrix(commanded[..., WRIST_ROT6D])
    rel = jnp.mean(jnp.swapaxes(r_cmd, -1, -2) @ rot6d_to_matrix(sensed[..., WRIST_ROT6D]), axis=-3)
    rel = rot6d_to_matrix(matrix_to_rot6d(rel))[..., None, :, :]
    return make_action(commanded[..., HAND] + off[..., HAND], commanded[..., WRIST_POS]
                       + off[..., WRIST_POS], r_cmd @ rel)


def plan_states(sensed: jnp.ndarray, commanded: jnp.ndarray, state_source: str) -> jnp.ndarray:
    """The states [..., L, 25] a plan is made from (STATE_SOURCES), from the sensed states and
    commanded actions [..., L, 25]."""
    if state_source not in STATE_SOURCES:
        raise ValueError(f"state_source is {state_source!r}; expected one of {STATE_SOURCES}")
    return estimate_states(sensed, commanded) if state_source == "estimate" else sensed


def chunk_in_frame(chunk: jnp.ndarray, anchor: jnp.ndarray, chunk_frame: str) -> jnp.ndarray:
    """World chunk [..., N, 25] -> the representation ``chunk_frame`` (CHUNK_FRAMES): relative to
    ``anchor`` [..., 25] for "anchor", unchanged for "absolute"."""
    check_chunk_frame(chunk_frame)
    return to_anchor_frame(chunk, anchor) if chunk_frame == "anchor" else chunk


def chunk_to_world(chunk: jnp.ndarray, anchor: jnp.ndarray, chunk_frame: str) -> jnp.ndarray:
    """Inverse of ``chunk_in_frame``: a chunk [..., N, 25] in ``chunk_frame`` -> world actions."""
    check_chunk_frame(chunk_frame)
    return from_anchor_frame(chunk, anchor) if chunk_frame == "anchor" else chunk


OBJECT_FEATURE_DIM = OBJECT_POSE_DIM + 3
"""Size of the policy's object input: the object pose [7] (world) and its position in the hand's
own frame [3]."""


def object_features(object_pose: jnp.ndarray, state: jnp.ndarray) -> jnp.ndarray:
    """What a policy sees of the object: its world pose and where it lies from the hand.

    Args:
        object_pose: [..., 7] position (m, world) and quaternion (w, x, y, z).
        state: [..., 25] the robot state sensed with it (only the wrist pose is used).

    Returns:
        [..., 10]: the object pose, then R_w^T (p_obj - p_wrist) (m, in the wrist's frame), the
        reach the hand must make, the same wherever the cube stands.
    """
    rot = rot6d_to_matrix(state[..., WRIST_ROT6D])
    rel = jnp.einsum("...ji,...j->...i", rot, object_pose[..., OBJ_POS] - state[..., WRIST_POS])
    return jnp.concatenate([object_pose, rel], axis=-1)


# ----------------------------------------------------------------------------- loss weights


@dataclasses.dataclass(frozen=True)
class Tolerances:
    """What the task tolerates, per group of action dimensions: the scale against which the VAE
    loss and both policy losses weigh their errors.

    Why: the losses work on normalised units (per-dimension std of the data), in which a
    centimetre of wrist position can cost less than a tenth of a radian of one finger joint,
    although the pick-and-place task fails at about 2 cm of wrist error and barely notices
    0.1 rad of PIP. Weighting each normalised dimension by (std / tolerance)^2 makes the loss the
    mean squared error measured in tolerances, the same for every group.

    Attributes:
        joint_rad: rad, a hand-joint error the grasp tolerates.
        wrist_m: m, a wrist-position error per coordinate (the handle leaves ~1-2 cm).
        rot_rad: rad, a wrist-rotation error (rot6d entries move by about the angle).
    """

    joint_rad: float = 0.04
    wrist_m: float = 0.005
    rot_rad: float = math.radians(2.0)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"Tolerances.{f.name} is {v!r}; expected a number > 0")

    def per_dim(self) -> jnp.ndarray:
        """[25] the tolerance of each action dimension (rad | m | rot6d units)."""
        return jnp.concatenate([jnp.full(16, self.joint_rad), jnp.full(3, self.wrist_m),
                                jnp.full(6, self.rot_rad)]).astype(jnp.float32)


def loss_weights(std: jnp.ndarray, tol: Tolerances | None) -> jnp.ndarray:
    """Weights [25] on normalised squared errors: (std / tolerance)^2, scaled to mean 1 (so the
    loss keeps its overall size and the KL weight keeps its meaning); all ones when ``tol`` is
    None (plain normalised MSE). std: [25], the normalisation std in physical units."""
    if tol is None:
        return jnp.ones(ACTION_DIM, jnp.float32)
    w = (jnp.asarray(std, jnp.float32) / tol.per_dim()) ** 2
    return w / jnp.mean(w)
