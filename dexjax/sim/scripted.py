"""A scripted open-loop hook grasp of the handle cube, in 25-D actions.

Shape letters: T frames (at ``ScriptedGraspConfig.fps``), A = 25 action dims.

The motion (a hook grasp, palm up, like carrying a bag by its handle): the hand starts behind and
above the cube with the palm facing up and the fingers pointing along +y; it reaches to the
handle's height, slides the index, middle and ring fingers under the bar (the pinky is curled out
of the way, the thumb stays beside the cube), curls them around the bar, lifts the cube by
``lift_height`` and holds it for ``hold_s``. Every pose is an offset from the cube's start
position, so the same script works for any start on the table. Keyframes are joined by
smoothstep (zero velocity at each keyframe) interpolation of hand joints and wrist position; the
wrist orientation is constant.

The wrist part of each action is the world pose of the ``palm`` body (the mocap body's target),
the hand part the 16 position actuators' targets. This module only makes actions: they are played
by the task's environments (dexjax.sim.env in MJX, dexjax.sim.cenv in C MuJoCo), the one place
each backend steps the physics; tests/scripted_replay.py replays them independently to check
both.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from dexjax import spaces

PHASES: tuple[str, ...] = ("settle", "reach", "insert", "close", "lift", "hold")
"""Phases of the script, in order."""

PALM_UP_QUAT = (0.0, 0.0, 1.0, 0.0)
"""Wrist orientation (w, x, y, z): pi about world y. Palm frame x -> -x, y -> y, z -> -z: fingers
point along world +y and flex upward (toward world +z)."""


def _hand_pose(**joints: float) -> tuple[float, ...]:
    q = [0.0] * spaces.NUM_HAND_JOINTS
    for name, value in joints.items():
        q[spaces.HAND_JOINTS.index(name)] = value
    return tuple(q)


# Fingers straight and slightly drawn together (index toward the pinky side, ring toward the
# thumb side) so that index..ring fit the 80 mm handle opening; pinky fully curled; thumb relaxed
# (slightly opposed and flexed: a posture a human thumb takes, so the motion prior covers it).
OPEN_POSE = _hand_pose(thumb_cmc=0.4, thumb_mcp=0.3, index_abd=-0.08, ring_abd=0.06,
                       pinky_mcp=1.6, pinky_pip=1.9)
# Index..ring hooked around the bar: small MCP flexion, strong PIP (DIP follows at 0.71).
HOOK_POSE = _hand_pose(
    thumb_cmc=0.4, thumb_mcp=0.3,
    index_abd=-0.08, index_mcp=0.25, index_pip=1.75,
    middle_mcp=0.25, middle_pip=1.75,
    ring_abd=0.06, ring_mcp=0.25, ring_pip=1.75,
    pinky_mcp=1.6, pinky_pip=1.9,
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class ScriptedGraspConfig:
    """Timing and geometry of the scripted grasp.

    Attributes:
        fps: frames per second of the actions (30 Hz, the control rate).
        settle_s, reach_s, insert_s, close_s, lift_s, hold_s: s, duration of each phase.
        insert_offset: m, wrist position relative to the cube's centre with the fingers under the
            bar: the bar lies across the proximal phalanges, the fingers' centre line halfway up
            the 44 mm gap between the cube top and the bar, the palm's front 24 mm from the bar.
        pre_insert_dy: m, wrist y relative to ``insert_offset`` before sliding in (fingertips
            clear of the bar).
        start_offset: m, wrist start relative to the pre-insert position (back and up).
        lift_height: m, wrist rise during the lift (the cube rises by this minus the slack
            between the fingers and the bar, ~13 mm).
        open_pose, hook_pose: [16] rad, hand joint targets with open and closed fingers.
    """

    fps: float = 30.0
    settle_s: float = 0.3
    reach_s: float = 1.2
    insert_s: float = 0.8
    close_s: float = 0.8
    lift_s: float = 1.2
    hold_s: float = 2.0
    insert_offset: tuple[float, float, float] = (-0.006, -0.135, 0.092)
    pre_insert_dy: float = -0.12
    start_offset: tuple[float, float, float] = (0.0, -0.03, 0.10)
    lift_height: float = 0.112
    open_pose: tuple[float, ...] = OPEN_POSE
    hook_pose: tuple[float, ...] = HOOK_POSE

    def __post_init__(self):
        for name in ("fps", "reach_s", "insert_s", "close_s", "lift_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ScriptedGraspConfig.{name} is {v!r}; expected a number > 0")
        for name in ("settle_s", "hold_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"ScriptedGraspConfig.{name} is {v!r}; expected a number >= 0")
        for name in ("open_pose", "hook_pose"):
            if len(getattr(self, name)) != spaces.NUM_HAND_JOINTS:
                raise ValueError(
                    f"ScriptedGraspConfig.{name} has {len(getattr(self, name))} entries; "
                    f"expected {spaces.NUM_HAND_JOINTS} joint angles (rad)"
                )
        for name in ("insert_offset", "start_offset"):
            if len(getattr(self, name)) != 3:
                raise ValueError(f"ScriptedGraspConfig.{name} must have 3 entries (x, y, z; m)")

    @property
    def durations(self) -> tuple[float, ...]:
        """Seconds of each phase, ``PHASES`` order."""
        return (self.settle_s, self.reach_s, self.insert_s, self.close_s, self.lift_s,
                self.hold_s)  # fmt: skip

    @property
    def num_frames(self) -> int:
        """T, frames of the whole motion (one at t = 0 and one at the end)."""
        return round(sum(self.durations) * self.fps) + 1


def _keyframes(cube_pos: jax.Array, cfg: ScriptedGraspConfig) -> tuple[jax.Array, jax.Array]:
    """Hand joints [7, 16] rad and wrist positions [7, 3] m at the phase boundaries."""
    ins = cube_pos + jnp.asarray(cfg.insert_offset, dtype=cube_pos.dtype)
    pre = ins + jnp.asarray([0.0, cfg.pre_insert_dy, 0.0], dtype=cube_pos.dtype)
    start = pre + jnp.asarray(cfg.start_offset, dtype=cube_pos.dtype)
    up = ins + jnp.asarray([0.0, 0.0, cfg.lift_height], dtype=cube_pos.dtype)
    wrist = jnp.stack([start, start, pre, ins, ins, up, up])
    o, h = cfg.open_pose, cfg.hook_pose
    hand = jnp.asarray([o, o, o, o, h, h, h], dtype=cube_pos.dtype)
    return hand, wrist


def phase_index(cfg: ScriptedGraspConfig) -> np.ndarray:
    """[T] int, the phase (index into ``PHASES``) of each frame."""
    t = np.arange(cfg.num_frames) / cfg.fps
    ends = np.cumsum(cfg.durations)
    return np.minimum(np.searchsorted(ends, t, side="right"), len(PHASES) - 1)


def scripted_grasp(cube_pos: jax.Array, cfg: ScriptedGraspConfig = ScriptedGraspConfig()):
    """The scripted grasp-and-lift as actions.

    Args:
        cube_pos: [3] m, world position of the cube's centre at the start (resting on the table).
        cfg: timing and geometry.

    Returns:
        [T, 25] actions (``spaces`` layout; wrist = world pose of the palm), T = cfg.num_frames.
        Pure jax.numpy: jit-able, and vmap-able over cube_pos.
    """
    cube_pos = jnp.asarray(cube_pos)
    if cube_pos.shape != (3,):
        raise ValueError(f"cube_pos has shape {cube_pos.shape}; expected (3,) metres")
    if not jnp.issubdtype(cube_pos.dtype, jnp.floating):
        cube_pos = cube_pos.astype(jnp.float32)
    hand_k, wrist_k = _keyframes(cube_pos, cfg)
    # Static frame -> (segment, smoothstep weight) table: keyframe k sits at the end of phase k-1.
    t = np.arange(cfg.num_frames) / cfg.fps
    knots = np.concatenate([[0.0], np.cumsum(cfg.durations)])
    seg = np.clip(np.searchsorted(knots, t, side="right") - 1, 0, len(knots) - 2)
    span = np.maximum(knots[seg + 1] - knots[seg], 1e-9)
    u = np.clip((t - knots[seg]) / span, 0.0, 1.0)
    w = jnp.asarray((u * u * (3.0 - 2.0 * u))[:, None], dtype=cube_pos.dtype)
    hand = hand_k[seg] + w * (hand_k[seg + 1] - hand_k[seg])
    wrist = wrist_k[seg] + w * (wrist_k[seg + 1] - wrist_k[seg])
    rot = spaces.quat_to_matrix(jnp.asarray(PALM_UP_QUAT, dtype=cube_pos.dtype))
    rot = jnp.broadcast_to(rot, (cfg.num_frames, 3, 3))
    return spaces.make_action(hand, wrist, rot)
