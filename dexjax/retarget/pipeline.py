"""retarget / retarget_batch: HandMotion -> Trajectory of 25-D robot actions.

Shape letters: B sequences, T frames, F = 5 fingers, C = 4 chain keypoints, A = 25.

Steps for each sequence:

1. Checks on the host (numpy): a frame is *invalid* when any of its keypoints or its wrist pose is
   not finite, or its palm is degenerate (wrist -> middle MCP shorter than ``min_palm_size``).
   Invalid frames are flagged (``nan_frames``), counted (``meta["num_nan_frames"]``) and bridged:
   keypoints and wrist positions linearly interpolated between the nearest valid neighbours
   (held constant before the first and after the last valid frame), wrist quaternions
   sign-aligned and normalised-linearly interpolated. Nothing is solved on NaN. A sequence with no
   valid frame, or whose median palm size is outside ``hand_size_range`` (metres; a hand 10x too
   large means centimetres or millimetres went in), raises ValueError. Frames whose solution
   depends on the bridged values are flagged ``bridge_affected`` (``bridge_affected`` below:
   compared with the sequence solved again without its invalid frames).
2. Human finger lengths calibrated per sequence (dexjax.retarget.mapping).
3. On the device, one jitted program for the whole batch (``vmap`` over sequences): the hand
   frame and per-finger scaled palm-frame targets of every frame, the per-finger IK along time
   of the whole batch (warm starts; dexjax.retarget.sequence.solve_sequences), the palm's world
   pose, the 25-D actions.

Sequences of one batch are padded to a common length (a multiple of ``length_bucket``, repeating
the last frame) and cut back afterwards.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dexjax.configs import to_dict
from dexjax.data.containers import HandMotion, Trajectory
from dexjax.hand.kinematics import forward_kinematics, load_hand
from dexjax.retarget.config import RetargetConfig
from dexjax.retarget.mapping import (
    FINGER_CHAINS,
    calibrate_human_lengths,
    finger_targets,
    hand_frame,
    palm_pose,
    palm_size,
)
from dexjax.retarget.sequence import solve_sequences
from dexjax.spaces import FINGERS, NUM_HAND_JOINTS, make_action, quat_to_matrix

_MIN_FINGER_LENGTH = 0.01  # metres; a shorter human finger chain is a broken input


@struct.dataclass
class RobotReference:
    """Constants of the robot hand used by the mapping, from its keypoints at q = 0.

    Attributes:
        bases: [F, 3] base keypoint of each finger chain, palm frame, metres.
        frame: [3, 3] the robot's anatomical hand frame ``A_r`` in palm coordinates.
        lengths: [F] summed bone lengths base -> tip, metres.
    """

    bases: jnp.ndarray
    frame: jnp.ndarray
    lengths: jnp.ndarray


def robot_reference(hand) -> RobotReference:
    """RobotReference of a HandKinematics (pure JAX)."""
    kp = forward_kinematics(hand, jnp.zeros(NUM_HAND_JOINTS, hand.lower.dtype))
    chains = kp[jnp.asarray(FINGER_CHAINS)]
    lengths = jnp.linalg.norm(jnp.diff(chains, axis=-2), axis=-1).sum(-1)
    return RobotReference(bases=chains[:, 0], frame=hand_frame(kp), lengths=lengths)


@struct.dataclass
class PreparedMotion:
    """A HandMotion checked and bridged on the host, ready for the device (numpy arrays).

    Attributes:
        keypoints: [T, 21, 3] wrist frame, metres, invalid frames bridged.
        wrist_pos: [T, 3] metres. wrist_quat: [T, 4] (w, x, y, z), unit.
        invalid: [T] bool, frames that were bridged.
        human_lengths: [F] calibrated human finger lengths, metres.
    """

    keypoints: np.ndarray
    wrist_pos: np.ndarray
    wrist_quat: np.ndarray
    invalid: np.ndarray
    human_lengths: np.ndarray


def bridge(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid frames by linear interpolation in time between valid neighbours.

    Args:
        x: [T, ...] values (anything on invalid frames, NaN included).
        valid: [T] bool with at least one True.

    Returns:
        [T, ...] with valid frames unchanged, invalid frames interpolated, and frames before the
        first / after the last valid one equal to it.
    """
    x = np.asarray(x, dtype=float)
    t = np.arange(x.shape[0])
    flat = x.reshape(x.shape[0], -1)
    out = np.empty_like(flat)
    for c in range(flat.shape[1]):
        out[:, c] = np.interp(t, t[valid], flat[valid, c])
    return out.reshape(x.shape)


def _bridge_quat(quat: np.ndarray, valid: np.ndarray) -> np.ndarray:
    q = np.asarray(quat, float).copy()
    q[~valid] = np.nan
    prev = None
    for i in np.flatnonzero(valid):  # make q and -q choices continuous before interpolating
        q[i] /= np.linalg.norm(q[i])
        if prev is not None and np.dot(q[i], prev) < 0:
            q[i] = -q[i]
        prev = q[i]
    q = bridge(q, valid)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


BRIDGE_TOLERANCE = 1e-4  # radians / metres of an action value


def without_invalid(prep: PreparedMotion) -> PreparedMotion:
    """The sequence with its invalid frames left out instead of bridged (the same calibrated
    finger lengths: they come from the valid frames alone)."""
    keep = ~prep.invalid
    return prep.replace(keypoints=prep.keypoints[keep], wrist_pos=prep.wrist_pos[keep],
                        wrist_quat=prep.wrist_quat[keep], invalid=np.zeros(keep.sum(), bool))


def bridge_affected(invalid: np.ndarray, actions: np.ndarray, reference: np.ndarray,
                    tol: float = BRIDGE_TOLERANCE) -> np.ndarray:
    """Frames whose solution depends on the bridged (invalid) frames' invented values.

    The reference is the same sequence solved with the invalid frames left out
    (``without_invalid``): the finger lengths are the same (both calibrations use valid frames
    only) and the palm pose is per frame, so a valid frame's actions differ from the reference
    only through the IK's warm start carried across the bridged frames. Flagged: every bridged
    frame, and every valid frame whose actions differ from its reference by more than ``tol``
    in some value. Frames before the first bridged frame are never flagged; after a gap the
    warm start's memory can carry its effect hundreds of frames on (tests/test_retarget.py), and
    then all of those are flagged. (A frame's distance from what the missing frames' true values
    would have given is not known; the lengths themselves shift by leaving frames out.)

    Args:
        invalid: [T] bool, the bridged frames.
        actions: [T, A], the bridged solution.
        reference: [T - invalid.sum(), A], the solution without the invalid frames.
        tol: the largest difference that is not flagged.

    Returns:
        [T] bool.
    """
    invalid = np.asarray(invalid, bool)
    flag = invalid.copy()
    if invalid.any():
        diff = np.abs(np.asarray(actions)[~invalid] - np.asarray(reference))
        flag[~invalid] = diff.max(axis=1) > tol
    return flag


def prepare_motion(motion: HandMotion, cfg: RetargetConfig) -> PreparedMotion:
    """Host-side checks, invalid-frame bridging and length calibration (module docstring).

    Raises:
        ValueError: naming the motion, on no valid frame, a median palm size outside
            ``cfg.hand_size_range`` or a degenerate finger.
    """
    if not isinstance(motion, HandMotion):
        raise ValueError(f"retarget expects a HandMotion, got {type(motion).__name__}")
    name = motion.meta.get("name", "?")
    kp = np.asarray(motion.keypoints, float)
    pos = np.asarray(motion.wrist_pos, float)
    quat = np.asarray(motion.wrist_quat, float)
    if kp.shape[0] == 0:
        raise ValueError(f"HandMotion({name}) has 0 frames; expected at least 1")
    with np.errstate(invalid="ignore"):
        size = palm_size(kp)
        valid = (
            np.isfinite(kp).all(axis=(1, 2))
            & np.isfinite(pos).all(axis=1)
            & np.isfinite(quat).all(axis=1)
            & (np.linalg.norm(quat, axis=1) > 1e-6)
            & (size >= cfg.min_palm_size)
        )
    if not valid.any():
        raise ValueError(
            f"HandMotion({name}): none of its {kp.shape[0]} frames is valid (all "
            "have NaN/inf keypoints or wrist poses, or a degenerate palm)"
        )
    median_size = float(np.median(size[valid]))
    lo, hi = cfg.hand_size_range
    if not lo <= median_size <= hi:
        raise ValueError(
            f"HandMotion({name}): median wrist -> middle-MCP distance is {median_size:.4g} m; "
            f"expected {lo}..{hi} m. Keypoints must be in metres (a value 10x or 100x too large "
            "means decimetres/centimetres; 1000x, millimetres)"
        )
    lengths = calibrate_human_lengths(kp, valid, cfg.calibration)
    short = [f"{f}={v:.4g} m" for f, v in zip(FINGERS, lengths) if not v >= _MIN_FINGER_LENGTH]
    if short:
        raise ValueError(
            f"HandMotion({name}): degenerate finger chains {short}; expected each "
            f"finger base -> tip to be >= {_MIN_FINGER_LENGTH} m"
        )
    return PreparedMotion(
        keypoints=bridge(kp, valid),
        wrist_pos=bridge(pos, valid),
        wrist_quat=_bridge_quat(quat, valid),
        invalid=~valid,
        human_lengths=lengths,
    )


def sequence_targets(hand, keypoints, human_lengths):
    """Per-frame palm-frame finger targets [T, F, C, 3] and human hand frames [T, 3, 3] of one
    sequence (keypoints [T, 21, 3], human_lengths [F] metres)."""
    ref = robot_reference(hand)
    scales = ref.lengths / human_lengths
    return jax.vmap(finger_targets, in_axes=(0, None, None, None))(
        keypoints, scales, ref.bases, ref.frame
    )


def _retarget_batch(hand, keypoints, wrist_pos, wrist_quat, human_lengths, cfg: RetargetConfig):
    """The device part for B sequences (pure JAX): every array argument with a leading B axis;
    the IK of the whole batch is one call of ``solve_sequences``."""
    ref = robot_reference(hand)
    targets, a_h = jax.vmap(lambda k, n: sequence_targets(hand, k, n))(keypoints, human_lengths)
    sol = solve_sequences(hand, targets, cfg)
    pose = jax.vmap(jax.vmap(palm_pose, in_axes=(0, 0, 0, 0, None)), in_axes=(0, 0, 0, 0, None))
    pos, rot = pose(keypoints, wrist_pos, quat_to_matrix(wrist_quat), a_h, ref.frame)
    return {
        "actions": make_action(sol.q, pos, rot),
        "fingertip_residual": sol.tip_residual,
        "converged": sol.converged,
        "iterations": sol.iterations,
        "targets": targets,
    }


def retarget_arrays(hand, keypoints, wrist_pos, wrist_quat, human_lengths, cfg: RetargetConfig):
    """The device part for one sequence (pure JAX; jit at the caller; for a batch use
    ``retarget_arrays_batch``, which solves the sequences together).

    Args:
        hand: HandKinematics.
        keypoints: [T, 21, 3] wrist frame, metres, all finite.
        wrist_pos: [T, 3] metres. wrist_quat: [T, 4] (w, x, y, z).
        human_lengths: [F] metres.
        cfg: static settings.

    Returns:
        dict with actions [T, A], fingertip_residual [T, F] metres, converged [T, F] bool,
        iterations [T, F] int32, targets [T, F, C, 3] palm frame metres.
    """
    args = (keypoints, wrist_pos, wrist_quat, human_lengths)
    out = _retarget_batch(hand, *(jnp.asarray(a)[None] for a in args), cfg)
    return jax.tree.map(lambda a: a[0], out)


@functools.partial(jax.jit, static_argnames=("cfg",))
def retarget_arrays_batch(
    hand, keypoints, wrist_pos, wrist_quat, human_lengths, cfg: RetargetConfig
):
    """``retarget_arrays`` of B sequences at once (a leading B axis on every array argument),
    jitted once per (shapes, cfg)."""
    return _retarget_batch(hand, keypoints, wrist_pos, wrist_quat, human_lengths, cfg)


def retarget_arrays_split(
    hand,
    keypoints,
    wrist_pos,
    wrist_quat,
    human_lengths,
    cfg: RetargetConfig,
    workers: int | None = None,
):
    """``retarget_arrays_batch`` with the batch split into ``workers`` equal chunks solved at
    once from a thread pool, by default one per CPU core (``os.cpu_count()``, at most B) on the
    CPU backend and one chunk (no split) on an accelerator, where one call fills the device.

    The solver's loops run one XLA CPU thread each, so one call uses one core; JAX releases the
    GIL while a computation runs, and chunks of one shape share one compiled program (a short
    last chunk is padded by repeating its first sequence, and cut back). Results are those of
    ``retarget_arrays_batch`` (a sequence's result does not depend on the others in its batch).
    Returns the same dict as numpy arrays (leading B axis); inputs and outputs are split and
    joined on the host.
    """
    arrays = [np.asarray(a) for a in (keypoints, wrist_pos, wrist_quat, human_lengths)]
    b = arrays[0].shape[0]
    default = (os.cpu_count() or 1) if jax.default_backend() == "cpu" else 1
    workers = max(1, min(workers or default, b))
    if workers == 1:
        return jax.device_get(retarget_arrays_batch(hand, *arrays, cfg=cfg))
    size = math.ceil(b / workers)
    chunks = []  # split and joined on the host: no eager device ops to compile
    for w in range(workers):
        part = [a[w * size : (w + 1) * size] for a in arrays]
        if part[0].shape[0] == 0:
            continue
        short = size - part[0].shape[0]
        if short:
            part = [np.concatenate([a, np.repeat(a[:1], short, axis=0)]) for a in part]
        chunks.append(part)

    def run(part):
        return jax.device_get(retarget_arrays_batch(hand, *part, cfg=cfg))

    # The first call of a shape runs one chunk alone: threads that all missed the compilation
    # cache at once would each compile the same program.
    key = (tuple((a.shape, str(a.dtype)) for a in chunks[0]), cfg)
    outs = []
    if key not in _SPLIT_COMPILED:
        outs.append(run(chunks[0]))
        _SPLIT_COMPILED.add(key)
    with ThreadPoolExecutor(len(chunks) - len(outs)) as pool:
        outs += list(pool.map(run, chunks[len(outs) :]))
    return {k: np.concatenate([o[k] for o in outs])[:b] for k in outs[0]}


_SPLIT_COMPILED: set = set()
"""(chunk shapes, cfg) that ``retarget_arrays_split`` has run once (compiled)."""


def _pad_time(x: np.ndarray, length: int) -> np.ndarray:
    pad = length - x.shape[0]
    return np.concatenate([x, np.repeat(x[-1:], pad, axis=0)]) if pad else x


def retarget_batch(
    motions: Sequence[HandMotion],
    cfg: RetargetConfig = RetargetConfig(),
    hand=None,
    batch_size: int | None = None,
) -> list[Trajectory]:
    """Retarget several sequences in one compiled batch.

    Args:
        motions: B HandMotions (right hands), any lengths and fps.
        cfg: settings.
        hand: HandKinematics (default ``load_hand()``).
        batch_size: pad the batch to this many sequences (repeating the first) so that chunks of
            a long list share one compiled program; default B.

    Returns:
        B Trajectories at the input fps: actions [T, 25]; extras fingertip_residual [T, 5] metres,
        converged [T, 5] bool, nan_frames [T] bool, bridge_affected [T] bool (``bridge_affected``),
        iterations [T, 5]; meta with the name, num_nan_frames, num_bridge_affected_frames, scales
        and the config.

    Raises:
        ValueError: on bad input (see ``prepare_motion``), naming the motion.
    """
    motions = list(motions)
    if not motions:
        return []
    if batch_size is not None and batch_size < len(motions):
        raise ValueError(f"batch_size {batch_size} is smaller than the {len(motions)} motions")
    hand = load_hand() if hand is None else hand
    prepared = [prepare_motion(m, cfg) for m in motions]
    lengths = [p.keypoints.shape[0] for p in prepared]
    t_pad = cfg.length_bucket * math.ceil(max(lengths) / cfg.length_bucket)
    padded = prepared + [prepared[0]] * ((batch_size or len(prepared)) - len(prepared))
    dtype = jnp.zeros(()).dtype

    def solve(seqs):
        def stack(field):
            return jnp.asarray(np.stack([_pad_time(getattr(p, field), t_pad) for p in seqs]),
                               dtype)

        return jax.device_get(retarget_arrays_split(
            hand,
            stack("keypoints"),
            stack("wrist_pos"),
            stack("wrist_quat"),
            jnp.asarray(np.stack([p.human_lengths for p in seqs]), dtype),
            cfg=cfg,
        ))

    out = solve(padded)
    # bridge_affected's reference: the batch again with the invalid frames left out (the same
    # shapes, so the same compiled program), only when some sequence has one
    reference = (solve([without_invalid(p) for p in padded])["actions"]
                 if any(p.invalid.any() for p in prepared) else None)
    ref_lengths = np.asarray(robot_reference(hand).lengths)
    trajectories = []
    for b, (motion, prep, t) in enumerate(zip(motions, prepared, lengths)):
        affected = (np.zeros(t, bool) if reference is None else bridge_affected(
            prep.invalid, out["actions"][b, :t], reference[b, :t - prep.invalid.sum()]))
        extras = {
            "fingertip_residual": np.asarray(out["fingertip_residual"][b, :t]),
            "converged": np.asarray(out["converged"][b, :t], bool),
            "nan_frames": prep.invalid.copy(),
            "bridge_affected": affected,
            "iterations": np.asarray(out["iterations"][b, :t]),
        }
        meta = {
            "name": motion.meta.get("name", f"motion{b}"),
            "source": "dexjax.retarget",
            "input_meta": motion.meta,
            "input_fps": float(motion.fps),
            "num_nan_frames": int(prep.invalid.sum()),
            "num_bridge_affected_frames": int(affected.sum()),
            "human_finger_lengths": prep.human_lengths.tolist(),
            "finger_scales": (ref_lengths / prep.human_lengths).tolist(),
            "retarget_config": to_dict(cfg),
        }
        trajectories.append(
            Trajectory(
                actions=np.asarray(out["actions"][b, :t], np.float64),
                fps=motion.fps,
                meta=meta,
                extras=extras,
            )
        )
    return trajectories


def retarget(motion: HandMotion, cfg: RetargetConfig = RetargetConfig(), hand=None) -> Trajectory:
    """Retarget one sequence; see ``retarget_batch``."""
    return retarget_batch([motion], cfg, hand)[0]
