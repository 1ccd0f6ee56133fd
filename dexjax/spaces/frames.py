"""The hand's own frame: chunks relative to an anchor pose, anchor offsets and jitter, the
states a plan starts from, and the object as a policy sees it.

Shapes: [..., N, 25] a chunk of N actions (dexjax.spaces.layout), [..., 25] an anchor pose or
robot state, [..., 7] an object pose. Pure jax.numpy, jit/vmap-friendly.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from dexjax.spaces.layout import (
    HAND,
    NUM_HAND_JOINTS,
    OBJ_POS,
    OBJECT_POSE_DIM,
    WRIST_POS,
    WRIST_ROT6D,
    check_action_shape,
    make_action,
)
from dexjax.spaces.rotations import axis_angle_to_matrix, matrix_to_rot6d, rot6d_to_matrix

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
    turn = axis_angle_to_matrix(rot_sigma_rad * eps[..., 3:6])
    rot = turn @ rot6d_to_matrix(pose[..., WRIST_ROT6D])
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
    lead = offset.shape[:-1]
    identity = make_action(jnp.zeros(lead + (NUM_HAND_JOINTS,), chunk.dtype),
                           jnp.zeros(lead + (3,), chunk.dtype),
                           jnp.broadcast_to(jnp.eye(3, dtype=chunk.dtype), lead + (3, 3)))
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
    joints_pos = slice(0, WRIST_POS.stop)  # HAND then WRIST_POS: the entries offset linearly
    off = jnp.mean(sensed[..., joints_pos] - commanded[..., joints_pos], axis=-2, keepdims=True)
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
"""Size of the "pose_reach" object input: the object pose [7] (world) and its position in the
hand's own frame [3]."""

OBJECT_INPUTS: dict[str, int] = {"pose_reach": OBJECT_FEATURE_DIM, "pose": OBJECT_POSE_DIM}
"""What a policy may see of the object (``object_features``'s ``kind``) -> its size:
"pose_reach" = the world pose and the reach from the hand (dexjax's default); "pose" = the world
pose alone (the paper's 7-D object input)."""


def check_object_input(kind: str, where: str = "object_input") -> None:
    """Raise ValueError unless ``kind`` is one of OBJECT_INPUTS."""
    if kind not in OBJECT_INPUTS:
        raise ValueError(f"{where} is {kind!r}; expected one of {tuple(OBJECT_INPUTS)}")


def object_features(object_pose: jnp.ndarray, state: jnp.ndarray, kind: str) -> jnp.ndarray:
    """What a policy sees of the object: its world pose, and with "pose_reach" where it lies
    from the hand.

    Args:
        object_pose: [..., 7] position (m, world) and quaternion (w, x, y, z).
        state: [..., 25] the robot state sensed with it (only the wrist pose is used).
        kind: one of OBJECT_INPUTS.

    Returns:
        [..., OBJECT_INPUTS[kind]]: the object pose; for "pose_reach" then
        R_w^T (p_obj - p_wrist) (m, in the wrist's frame), the reach the hand must make, the
        same wherever the cube stands.
    """
    check_object_input(kind)
    if kind == "pose":
        return object_pose
    rot = rot6d_to_matrix(state[..., WRIST_ROT6D])
    rel = jnp.einsum("...ji,...j->...i", rot, object_pose[..., OBJ_POS] - state[..., WRIST_POS])
    return jnp.concatenate([object_pose, rel], axis=-1)
