"""The one definition of dexjax's action / robot-state layout, object pose and rotations.

Shape letters: B batch (any number of leading axes), A = 25 action dims, J = 16 hand joints.

Action / robot state a, [A] (FACTS.md 1):
    a[HAND]         a[0:16]   hand joint angles, radians, in the order of ``HAND_JOINTS``
    a[WRIST_POS]    a[16:19]  wrist position, metres, world frame
    a[WRIST_ROT6D]  a[19:25]  wrist rotation as rot6d: the first two columns of the rotation
                              matrix R (world <- wrist), stacked as [R[:, 0], R[:, 1]]
                              (Zhou et al. 2020)

Object pose s_obj, [7]: s_obj[OBJ_POS] position (metres, world) then s_obj[OBJ_QUAT] unit
quaternion (w, x, y, z), MuJoCo's convention.

Why rot6d and not quaternions: a quaternion q and -q are the same rotation, so a continuous
rotation path can come out of a sensor or a conversion with sign flips, which a regression target
must not have; the rot6d of a continuous path is continuous (tests/test_spaces.py shows both).

All functions take any number of leading batch axes and are jit/vmap-friendly; the rotation
conversions (and split_action / make_action) take ``xp``, the array module (jax.numpy by default,
or numpy for host code), so numpy and JAX code share one definition.

Modules, by concern (everything is re-exported here: ``from dexjax.spaces import X``):
    layout      the 25-D layout and its named slices, the hand's names and indices, object pose
    rotations   rotation conversions (rot6d, matrices, quaternions, rotation vectors)
    frames      the hand's own (anchor) frame, anchor offsets, plan states, object features
    tolerances  task tolerances and the loss weights made from them
"""

from dexjax.spaces.frames import (
    CHUNK_FRAMES,
    OBJECT_FEATURE_DIM,
    OBJECT_INPUTS,
    OFFSET_DIM,
    OFFSET_UNITS,
    STATE_SOURCES,
    check_chunk_frame,
    check_object_input,
    chunk_in_frame,
    chunk_to_world,
    estimate_states,
    from_anchor_frame,
    object_features,
    offset_chunk,
    perturb_wrist,
    plan_states,
    to_anchor_frame,
)
from dexjax.spaces.layout import (
    ACTION_DIM,
    FINGER_JOINTS,
    FINGER_KEYPOINTS,
    FINGERS,
    FINGERTIPS,
    HAND,
    HAND_JOINTS,
    KEYPOINTS,
    NUM_HAND_JOINTS,
    OBJ_POS,
    OBJ_QUAT,
    OBJECT_POSE_DIM,
    WRIST_POS,
    WRIST_ROT6D,
    check_action_shape,
    make_action,
    split_action,
)
from dexjax.spaces.rotations import (
    axis_angle_to_matrix,
    axis_angle_to_quat,
    matrix_to_quat,
    matrix_to_rot6d,
    quat_mul,
    quat_to_matrix,
    quat_to_rot6d,
    rot6d_to_matrix,
    rot6d_to_quat,
    rotate_rot6d,
)
from dexjax.spaces.tolerances import Tolerances, loss_weights

__all__ = [
    "ACTION_DIM", "CHUNK_FRAMES", "FINGERS", "FINGERTIPS", "FINGER_JOINTS", "FINGER_KEYPOINTS",
    "HAND", "HAND_JOINTS", "KEYPOINTS", "NUM_HAND_JOINTS", "OBJECT_FEATURE_DIM", "OBJECT_INPUTS",
    "OBJECT_POSE_DIM", "OBJ_POS", "OBJ_QUAT", "OFFSET_DIM", "OFFSET_UNITS", "STATE_SOURCES",
    "WRIST_POS", "WRIST_ROT6D", "Tolerances", "axis_angle_to_matrix", "axis_angle_to_quat",
    "check_action_shape", "check_chunk_frame", "check_object_input", "chunk_in_frame",
    "chunk_to_world", "estimate_states", "from_anchor_frame", "loss_weights", "make_action",
    "matrix_to_quat", "matrix_to_rot6d", "object_features", "offset_chunk", "perturb_wrist",
    "plan_states", "quat_mul", "quat_to_matrix", "quat_to_rot6d", "rot6d_to_matrix",
    "rot6d_to_quat", "rotate_rot6d", "split_action", "to_anchor_frame",
]
