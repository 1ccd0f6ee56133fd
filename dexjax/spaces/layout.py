"""The 25-D action / robot-state layout, the object pose and the hand's names and indices.

Action / robot state a, [..., 25] (FACTS.md 1): ``a[HAND]`` the 16 hand joint angles (rad, in
``HAND_JOINTS`` order), ``a[WRIST_POS]`` the wrist position (m, world), ``a[WRIST_ROT6D]`` the
wrist rotation as rot6d (dexjax.spaces.rotations). Object pose s_obj, [..., 7]: ``s_obj[OBJ_POS]``
position (m, world), ``s_obj[OBJ_QUAT]`` unit quaternion (w, x, y, z), MuJoCo's convention.
Index with these slices, never with literal numbers.
"""

from __future__ import annotations

import jax.numpy as jnp

from dexjax.spaces.rotations import matrix_to_rot6d, rot6d_to_matrix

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
"""The hand joint angles of an action / robot state: ``a[HAND]`` [..., 16], rad."""
WRIST_POS = slice(16, 19)
"""The wrist position of an action / robot state: ``a[WRIST_POS]`` [..., 3], m, world."""
WRIST_ROT6D = slice(19, 25)
"""The wrist rotation of an action / robot state: ``a[WRIST_ROT6D]`` [..., 6], rot6d."""
OBJ_POS = slice(0, 3)
"""The position of an object pose: ``s_obj[OBJ_POS]`` [..., 3], m, world."""
OBJ_QUAT = slice(3, 7)
"""The orientation of an object pose: ``s_obj[OBJ_QUAT]`` [..., 4], quaternion (w, x, y, z)."""



def split_action(action, xp=jnp):
    """action [..., 25] -> (hand joints [..., 16] rad, wrist pos [..., 3] m, wrist rot [..., 3, 3]).
    ``xp``: the array module (jax.numpy or numpy)."""
    check_action_shape(action)
    return (action[..., HAND], action[..., WRIST_POS],
            rot6d_to_matrix(action[..., WRIST_ROT6D], xp=xp))


def make_action(hand_q, wrist_pos, wrist_rot, xp=jnp):
    """(hand joints [..., 16] rad, wrist pos [..., 3] m, wrist rot [..., 3, 3]) -> action [..., 25].
    ``xp``: the array module (jax.numpy or numpy)."""
    return xp.concatenate([hand_q, wrist_pos, matrix_to_rot6d(wrist_rot, xp=xp)], axis=-1)


def check_action_shape(action, name: str = "action") -> None:
    """Raise ValueError unless the last axis of ``action`` has 25 entries."""
    shape = getattr(action, "shape", None)
    if shape is None or len(shape) == 0 or shape[-1] != ACTION_DIM:
        raise ValueError(
            f"{name} has shape {shape}; expected [..., {ACTION_DIM}] "
            "(16 hand joints | wrist position 3 | wrist rot6d 6)"
        )
