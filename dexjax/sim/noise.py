"""Observation noise of the paper's evaluation (FACTS.md 1), for both simulation backends.

Gaussian noise with sigma = 2 deg on the 16 hand joints, 5 mm on the wrist and object positions
and 1 deg on the wrist and object orientations, all multiplied by one factor ``scale``; or, for a
study of one noise component at a time, by one factor per component (``COMPONENTS``: joint
angles, positions, orientations; ``component_scale``), the same draws either way.

Orientation noise is a small random rotation, not noise added to the components: a rotation
vector ``w`` with i.i.d. N(0, sigma^2) components (sigma = 1 deg * scale, per axis, world frame) is
turned into a rotation ``exp([w]x)`` that multiplies the measured rotation from the left. The rot6d
of the wrist and the quaternion of the object therefore stay valid rotations, and the angle of the
perturbation follows a chi distribution with 3 degrees of freedom times sigma (RMS sqrt(3) sigma).

The functions are written once for an array module ``xp`` (numpy for C MuJoCo, jax.numpy for MJX),
so the two backends apply exactly the same arithmetic to the same standard-normal draws (the
rotations are dexjax.spaces' conversions, which take ``xp`` too); each
backend draws those from its own generator (a jax key per episode and step, or a numpy Generator
seeded per episode).

Shapes: robot_state [25] (dexjax.spaces layout), object_pose [7] (pos m | quat w, x, y, z),
eps [NUM_NOISE] standard normal draws.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from dexjax.spaces import (
    HAND,
    OBJ_POS,
    OBJ_QUAT,
    WRIST_POS,
    WRIST_ROT6D,
    axis_angle_to_matrix,
    axis_angle_to_quat,
    quat_mul,
    rotate_rot6d,
)

JOINT_SIGMA = math.radians(2.0)
"""rad, per hand joint, at scale 1."""
POS_SIGMA = 0.005
"""m, per position component (wrist and object), at scale 1."""
ROT_SIGMA = math.radians(1.0)
"""rad, per rotation-vector component (wrist and object), at scale 1."""

NUM_NOISE = 16 + 3 + 3 + 3 + 3
"""Standard normal draws per observation: joints | wrist pos | wrist rot | object pos | object rot."""

_J, _WP, _WR, _OP, _OR = (slice(0, 16), slice(16, 19), slice(19, 22), slice(22, 25),
                          slice(25, 28))

COMPONENTS = ("joint", "pos", "rot")
"""The noise components, in the order of a per-component scale [3]: the hand joint angles, the
wrist and object positions, the wrist and object orientations (NoiseSigmas' fields)."""


@dataclasses.dataclass(frozen=True)
class NoiseSigmas:
    """Standard deviations at scale 1 (defaults: the paper's).

    Attributes:
        joint: rad, hand joints.
        pos: m, wrist and object positions.
        rot: rad, per rotation-vector component, wrist and object orientations.
    """

    joint: float = JOINT_SIGMA
    pos: float = POS_SIGMA
    rot: float = ROT_SIGMA

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"NoiseSigmas.{f.name} is {v!r}; expected a finite number >= 0")


def component_scale(scale: float, component: str = "all") -> np.ndarray:
    """[3] per-component factors (``COMPONENTS`` order) for noise of ``scale`` on ``component``
    alone: ``scale`` for that component, 0 for the others; ``"all"``: ``scale`` for every
    component (the same noise as the scalar ``scale``)."""
    if component != "all" and component not in COMPONENTS:
        raise ValueError(f"noise component {component!r}; expected 'all' or one of {COMPONENTS}")
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale >= 0):
        raise ValueError(f"noise scale {scale!r}; expected a finite number >= 0")
    return np.array([float(scale) if component in ("all", c) else 0.0 for c in COMPONENTS])


def _per_component(scale):
    """(joint, pos, rot) factors from a scale [] (the same for all) or [3] (COMPONENTS order)."""
    if np.ndim(scale) == 0:
        return scale, scale, scale
    if np.shape(scale) != (3,):
        raise ValueError(f"noise scale has shape {np.shape(scale)}; expected [] or [3] "
                         f"(one factor per component {COMPONENTS})")
    return scale[0], scale[1], scale[2]


def apply_noise(xp, robot_state, object_pose, eps, scale, sigmas: NoiseSigmas = NoiseSigmas()):
    """Noisy observations from clean ones and standard normal draws.

    Args:
        xp: numpy or jax.numpy.
        robot_state: [25] clean measured robot state (joints rad | wrist pos m | wrist rot6d).
        object_pose: [7] clean object pose (pos m | quat w, x, y, z).
        eps: [NUM_NOISE] standard normal draws.
        scale: noise factor [] (0 = no noise, 1 = the paper's sigmas), or [3] one factor per
            component in ``COMPONENTS`` order (joint angles, positions, orientations), e.g.
            ``component_scale(2.0, "pos")``: positions only, at twice the paper's sigma.
        sigmas: standard deviations at scale 1.

    Returns:
        (robot_state [25], object_pose [7]) with noise; rot6d and quaternion remain rotations.
    """
    s_joint, s_pos, s_rot = _per_component(scale)
    joints = robot_state[HAND] + s_joint * sigmas.joint * eps[_J]
    wpos = robot_state[WRIST_POS] + s_pos * sigmas.pos * eps[_WP]
    wrot = rotate_rot6d(robot_state[WRIST_ROT6D],
                        axis_angle_to_matrix(s_rot * sigmas.rot * eps[_WR], xp=xp), xp=xp)
    opos = object_pose[OBJ_POS] + s_pos * sigmas.pos * eps[_OP]
    oquat = quat_mul(axis_angle_to_quat(s_rot * sigmas.rot * eps[_OR], xp=xp),
                     object_pose[OBJ_QUAT], xp=xp)
    return xp.concatenate([joints, wpos, wrot]), xp.concatenate([opos, oquat])


def draw_numpy(rng: np.random.Generator) -> np.ndarray:
    """[NUM_NOISE] standard normal draws from a numpy Generator (the C MuJoCo backend)."""
    return rng.standard_normal(NUM_NOISE)


def draw_jax(key):
    """[NUM_NOISE] standard normal draws from a jax key (the MJX backend)."""
    return jax.random.normal(key, (NUM_NOISE,))
