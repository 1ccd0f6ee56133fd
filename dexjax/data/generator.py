"""The built-in default prior: synthetic human hand motion, vectorised and reproducible.

Each sequence is a chain of grasp and gesture poses (power, pinch, tripod, lateral, hook, spread,
point, open, and the handle grasps ready and carry) on a human kinematic skeleton: 20 joint
angles (per finger: abduction and three flexions; for the thumb CMC abduction, CMC flexion, MCP and IP flexion). Poses are held for a
while, then reached with minimum-jerk transitions (s(u) = 10u^3 - 15u^4 + 6u^5), so velocity and
acceleration are continuous. The wrist moves along its own minimum-jerk path between random
positions and orientations. Keypoints come from forward kinematics of the skeleton, so bone lengths
are exactly constant within a sequence.

Skeleton: palm points and bone lengths are the medians of the real 621-frame MediaPipe sequence in
../shared/data (values below, metres, in the hand frame of dexjax.data.handframe); each sequence
scales the whole hand by a factor (default 0.85 .. 1.15, adult hand sizes) and each phalanx by a
further +-4 %.

Frames of the hand (dexjax.data.handframe): +y from the wrist to the middle MCP, +x from the index
toward the pinky, +z the back of the hand; fingers flex toward -z.

Shape letters: S sequences, T frames, P key poses, J = 20 angles, K = 21 keypoints.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from dexjax.data.containers import HandMotion
from dexjax.spaces import axis_angle_to_matrix, matrix_to_quat

FPS = 30.0
GRASPS: tuple[str, ...] = ("open", "power", "pinch", "tripod", "lateral", "hook", "spread",
                           "point", "ready", "carry")

# Palm points (m, hand frame): thumb CMC, index/middle/ring/pinky MCP. Medians of the real sequence.
BASES = np.array([[-0.0265, 0.0263, -0.0174],
                  [-0.0255, 0.0958, -0.0070],
                  [0.0, 0.0966, 0.0],
                  [0.0221, 0.0906, -0.0032],
                  [0.0387, 0.0747, -0.0070]])
# Bone lengths (m) of each finger's three segments after its base (thumb: CMC-MCP, MCP-IP, IP-tip;
# others: MCP-PIP, PIP-DIP, DIP-tip). Medians of the real sequence.
BONES = np.array([[0.0337, 0.0356, 0.0295],
                  [0.0291, 0.0207, 0.0296],
                  [0.0387, 0.0265, 0.0278],
                  [0.0321, 0.0245, 0.0249],
                  [0.0222, 0.0227, 0.0199]])
# Rest splay of the fingers about +z (deg; positive toward the thumb), and the thumb's rest
# direction and flexion direction (toward the palm centre) in the hand frame.
SPLAY_DEG = np.array([0.0, 8.0, 0.0, -8.0, -16.0])
THUMB_DIR = np.array([-0.57, 0.78, -0.27])
THUMB_FLEX_TOWARD = np.array([0.6, 0.1, -1.0])

# Key poses, degrees, [5 fingers, 4]: (abduction, flex1, flex2, flex3); thumb (CMC abduction,
# CMC flexion, MCP, IP). Abduction is positive toward the thumb.
_D = {
    "open": [[0, 0, 5, 5], [2, 5, 5, 3], [0, 5, 5, 3], [-2, 5, 5, 3], [-4, 5, 5, 3]],
    "power": [[5, 50, 40, 30], [0, 70, 90, 60], [0, 75, 95, 60], [0, 75, 95, 60], [0, 80, 90, 55]],
    "pinch": [[5, 55, 25, 20], [0, 45, 50, 30], [0, 25, 30, 15], [0, 20, 25, 15], [0, 20, 25, 15]],
    "tripod": [[5, 60, 25, 15], [0, 45, 45, 25], [0, 45, 45, 25], [0, 60, 70, 45],
               [0, 65, 75, 45]],
    "lateral": [[-10, 15, 20, 10], [0, 70, 95, 50], [0, 75, 95, 50], [0, 75, 95, 50],
                [0, 80, 90, 50]],
    "hook": [[-5, 0, 10, 5], [0, 10, 90, 60], [0, 10, 95, 60], [0, 10, 95, 60], [0, 10, 90, 60]],
    "spread": [[25, -5, 0, 0], [12, 0, 0, 0], [0, 0, 0, 0], [-10, 0, 0, 0], [-20, 0, 0, 0]],
    "point": [[5, 45, 40, 30], [0, 0, 5, 5], [0, 80, 95, 60], [0, 80, 95, 60], [0, 80, 90, 55]],
    # the hook grasp with index to ring (carrying a bag or a handle: the pinky tucked, the thumb
    # relaxed), and the flat hand that slides under a handle before it (fingers drawn together)
    "ready": [[0, 15, 15, 10], [-9, 5, 5, 3], [0, 5, 5, 3], [5, 5, 5, 3], [0, 85, 95, 60]],
    "carry": [[0, 15, 15, 10], [-9, 10, 95, 60], [0, 10, 95, 60], [5, 10, 95, 60],
              [0, 85, 95, 60]],
}
POSES_RAD = np.deg2rad(np.array([_D[g] for g in GRASPS], dtype=np.float64))  # [len(GRASPS), 5, 4]
# Joint limits (deg) used to clip noisy poses: abduction, flex1, flex2, flex3.
LIMITS_DEG = np.array([[[-20, 35], [-10, 75], [-10, 70], [-10, 85]]]
                      + [[[-25, 25], [-15, 95], [0, 110], [0, 90]]] * 4, dtype=np.float64)


@dataclasses.dataclass(frozen=True)
class GeneratorConfig:
    """Size and variability of the synthetic prior.

    Attributes:
        num_sequences: number of sequences (paper scale: 10000 x 300 frames = 3M frames).
        seq_len: frames per sequence at 30 fps.
        hold_s: (min, max) seconds a pose is held.
        transition_s: (min, max) seconds of a minimum-jerk transition between poses.
        pose_noise_deg: std (deg) of the per-key-pose perturbation of every joint angle.
        hand_scale: (min, max) uniform scale of the whole hand per sequence.
        bone_jitter: relative std of each phalanx length per sequence (clipped at 2 sigma).
        wrist_range_m: half-size of the box the wrist moves in (m, around (0, 0, 0.3)).
        wrist_rot_deg: max rotation (deg) of wrist key orientations about the sequence's base
            orientation.
        wrist_move_s: (min, max) seconds between wrist key poses.
        random_finger_fraction: probability that a finger's key pose is drawn uniformly within
            its anatomical limits instead of from the named grasp (coverage of the joint space).
        chunk: sequences generated per vectorised block (bounds memory).
    """

    num_sequences: int = 64
    seq_len: int = 150
    hold_s: tuple[float, float] = (0.15, 0.7)
    transition_s: tuple[float, float] = (0.4, 1.1)
    pose_noise_deg: float = 6.0
    hand_scale: tuple[float, float] = (0.85, 1.15)
    bone_jitter: float = 0.04
    wrist_range_m: float = 0.15
    wrist_rot_deg: float = 50.0
    wrist_move_s: tuple[float, float] = (0.6, 1.6)
    random_finger_fraction: float = 0.3
    chunk: int = 512

    def __post_init__(self):
        if self.num_sequences < 1 or self.seq_len < 2 or self.chunk < 1:
            raise ValueError(f"num_sequences={self.num_sequences}, seq_len={self.seq_len}, "
                             f"chunk={self.chunk}; expected >= 1, >= 2, >= 1")
        for name in ("hold_s", "transition_s", "hand_scale", "wrist_move_s"):
            lo, hi = getattr(self, name)
            if not (0 < lo <= hi and math.isfinite(hi)):
                raise ValueError(f"{name} is {(lo, hi)}; expected 0 < min <= max")
        if self.transition_s[0] < 0.1:
            raise ValueError(f"transition_s min is {self.transition_s[0]} s; expected >= 0.1 s "
                             "(faster is not human)")
        for name in ("pose_noise_deg", "bone_jitter", "wrist_range_m", "wrist_rot_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):  # NaN fails every comparison: check first
                raise ValueError(f"GeneratorConfig.{name} is {v!r}; expected a finite number "
                                 ">= 0")
        if not 0.0 <= self.random_finger_fraction <= 1.0:
            raise ValueError(f"random_finger_fraction is {self.random_finger_fraction}; "
                             "expected a probability in [0, 1]")


def min_jerk(u: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile s(u) for u in [0, 1] (clipped): s(0)=0, s(1)=1, s', s'' zero at ends."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10.0 + u * (-15.0 + 6.0 * u))


def interpolate_keys(times: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Minimum-jerk interpolation between key values, per sequence.

    Args:
        times: [S, P] increasing key times (s), times[:, 0] = 0, times[:, -1] >= t[-1].
        values: [S, P, ...] key values.
        t: [T] frame times (s).

    Returns:
        [S, T, ...] values.
    """
    s, p = times.shape
    seg = (t[None, :, None] >= times[:, None, 1:]).sum(-1)  # [S, T] index of the segment
    seg = np.minimum(seg, p - 2)
    t0 = np.take_along_axis(times, seg, 1)
    t1 = np.take_along_axis(times, seg + 1, 1)
    w = min_jerk((t[None] - t0) / np.maximum(t1 - t0, 1e-9))
    rows = np.arange(s)[:, None]
    v0, v1 = values[rows, seg], values[rows, seg + 1]
    w = w.reshape(w.shape + (1,) * (values.ndim - 2))
    return v0 + w * (v1 - v0)


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1),
                     np.stack([z, z, o], -1)], -2)


def finger_rest_frames() -> np.ndarray:
    """[5, 3, 3] rest orientation of each finger's base (columns: flexion axis x, bone y, z).

    Fingers: a splay about +z. Thumb: y along THUMB_DIR, flexion moving the thumb toward
    THUMB_FLEX_TOWARD (i.e. toward local -z)."""
    frames = _rot_z(np.deg2rad(SPLAY_DEG))
    y = THUMB_DIR / np.linalg.norm(THUMB_DIR)
    f = THUMB_FLEX_TOWARD - THUMB_FLEX_TOWARD @ y * y
    z = -f / np.linalg.norm(f)
    frames[0] = np.stack([np.cross(y, z), y, z], axis=-1)
    return frames


def forward_kinematics(angles: np.ndarray, bases: np.ndarray, bones: np.ndarray) -> np.ndarray:
    """Keypoints of the skeleton.

    Args:
        angles: [..., 5, 4] radians (abduction, flex1, flex2, flex3 per finger, FINGERS order).
        bases: [..., 5, 3] base points (thumb CMC, finger MCPs), metres, hand frame.
        bones: [..., 5, 3] segment lengths, metres.

    Returns:
        [..., 21, 3] keypoints in MANO order, metres, hand frame (wrist at the origin).
    """
    # Every flexion turns about the same local x axis (after the abduction about z), so the
    # chain is planar in the finger's frame: bone k points along Rz(abd) (0, cos c_k, -sin c_k),
    # c_k the summed flexion up to joint k.
    abd = angles[..., 0]
    cum = np.cumsum(angles[..., 1:], axis=-1)  # [..., 5, 3]
    ca, sa = np.cos(abd)[..., None], np.sin(abd)[..., None]
    local = np.stack([-sa * np.cos(cum), ca * np.cos(cum), -np.sin(cum)], axis=-1)  # [..., 5, 3, 3]
    dirs = np.einsum("fij,...fkj->...fki", finger_rest_frames(), local)
    seg = np.cumsum(dirs * bones[..., None], axis=-2)  # [..., 5, 3, 3]
    pts = [np.broadcast_to(bases[..., None, :], seg.shape[:-2] + (1, 3)), bases[..., None, :] + seg]
    chain = np.concatenate(pts, axis=-2)  # [..., 5, 4, 3]
    lead = chain.shape[:-3]
    wrist = np.zeros(lead + (1, 3))
    return np.concatenate([wrist, chain.reshape(lead + (20, 3))], axis=-2)


def _key_times(rng, s, duration, durations):
    """[S, P] key times from 0 past ``duration`` with steps drawn from ``durations`` [(lo, hi)]
    in turn."""
    p = int(np.ceil(duration / min(d[0] for d in durations))) + 2
    steps = np.stack([rng.uniform(*durations[k % len(durations)], size=s) for k in range(p - 1)],
                     axis=1)
    times = np.concatenate([np.zeros((s, 1)), np.cumsum(steps, axis=1)], axis=1)
    return times


def _generate_block(cfg: GeneratorConfig, rng: np.random.Generator, s: int, t: np.ndarray):
    duration = t[-1]
    # finger poses: keys alternate arrive/leave, so even segments are holds
    ktimes = _key_times(rng, s, duration, [cfg.hold_s, cfg.transition_s])
    n_poses = (ktimes.shape[1] + 1) // 2
    types = rng.integers(0, len(GRASPS), size=(s, n_poses))
    types[:, 0] = rng.integers(0, len(GRASPS), size=s)
    noise = np.deg2rad(cfg.pose_noise_deg) * rng.standard_normal((s, n_poses, 5, 4))
    lim = np.deg2rad(LIMITS_DEG)
    poses = np.clip(POSES_RAD[types] + noise, lim[..., 0], lim[..., 1])
    # free finger poses: each finger of a key pose is, with probability random_finger_fraction,
    # drawn uniformly within its anatomical limits, so the prior also covers postures (and
    # combinations of fingers) that the named grasps don't
    free = rng.uniform(size=(s, n_poses, 5, 1)) < cfg.random_finger_fraction
    uniform = lim[..., 0] + rng.uniform(size=(s, n_poses, 5, 4)) * (lim[..., 1] - lim[..., 0])
    poses = np.where(free, uniform, poses)
    keys = np.repeat(poses, 2, axis=1)[:, : ktimes.shape[1]]
    angles = interpolate_keys(ktimes, keys, t)  # [S, T, 5, 4]
    # which grasps are actually visited within the sequence
    visited = [sorted({GRASPS[types[i, k]] for k in range(n_poses) if ktimes[i, 2 * k] <= duration})
               for i in range(s)]
    # skeleton
    scale = rng.uniform(*cfg.hand_scale, size=(s, 1, 1))
    jitter = np.clip(rng.standard_normal((s, 5, 3)), -2, 2) * cfg.bone_jitter
    bases = BASES[None] * scale
    bones = BONES[None] * scale * (1.0 + jitter)
    kp = forward_kinematics(angles, bases[:, None], bones[:, None])  # [S, T, 21, 3]
    # wrist: min-jerk between random key positions / orientations
    wtimes = _key_times(rng, s, duration, [cfg.wrist_move_s])
    pw = wtimes.shape[1]
    centre = np.array([0.0, 0.0, 0.3])
    wpos_keys = centre + rng.uniform(-cfg.wrist_range_m, cfg.wrist_range_m, size=(s, pw, 3))
    base_rv = rng.normal(size=(s, 3))
    base_rv *= rng.uniform(0, np.pi, size=(s, 1)) / np.linalg.norm(base_rv, axis=1, keepdims=True)
    rv_dir = rng.normal(size=(s, pw, 3))
    rv_dir /= np.linalg.norm(rv_dir, axis=-1, keepdims=True)
    rv_keys = rv_dir * rng.uniform(0, np.deg2rad(cfg.wrist_rot_deg), size=(s, pw, 1))
    wpos = interpolate_keys(wtimes, wpos_keys, t)
    wrot = (axis_angle_to_matrix(base_rv, xp=np)[:, None]
            @ axis_angle_to_matrix(interpolate_keys(wtimes, rv_keys, t), xp=np))
    meta = [{"grasps": visited[i], "hand_scale": float(scale[i, 0, 0])} for i in range(s)]
    return kp, wpos, matrix_to_quat(wrot, xp=np), angles, meta


def generate_motions(cfg: GeneratorConfig = GeneratorConfig(), seed: int = 0,
                     return_angles: bool = False):
    """Generate the synthetic prior.

    Args:
        cfg: sizes and variability.
        seed: integer seed; the same (cfg, seed) gives the same motions (blocks of cfg.chunk
            sequences draw from independent child generators of numpy's SeedSequence(seed)).
        return_angles: also return the joint angles [S, T, 5, 4] radians.

    Returns:
        list of S HandMotion at 30 fps (keypoints in the hand frame, wrist pose in the world
        frame; meta: source, name, seed, grasps visited, hand_scale); with return_angles also
        the angles.
    """
    if not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed is {seed!r}; expected an integer")
    t = np.arange(cfg.seq_len) / FPS
    n_blocks = -(-cfg.num_sequences // cfg.chunk)
    children = np.random.SeedSequence(int(seed)).spawn(n_blocks)
    motions, all_angles = [], []
    for b in range(n_blocks):
        s = min(cfg.chunk, cfg.num_sequences - b * cfg.chunk)
        kp, wpos, wquat, angles, meta = _generate_block(cfg, np.random.default_rng(children[b]),
                                                        s, t)
        for i in range(s):
            idx = b * cfg.chunk + i
            motions.append(HandMotion(kp[i], wpos[i], wquat[i], FPS, meta={
                "source": "generator", "name": f"gen_{seed}_{idx:06d}", "seed": int(seed),
                **meta[i]}))
        if return_angles:
            all_angles.append(angles)
    if return_angles:
        return motions, np.concatenate(all_angles)
    return motions
