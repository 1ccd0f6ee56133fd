"""Pure-JAX forward kinematics of dexjax's Faive-like hand, read from its MjModel.

Shape letters: F = 5 fingers (``spaces.FINGERS`` order), S = steps per finger chain (4 here: one per
hinge), K = 21 keypoints (``spaces.KEYPOINTS`` order), J = 16 controlled joints
(``spaces.HAND_JOINTS`` order).

Everything numeric (link offsets, joint axes and anchors, joint limits, the DIP coupling) is read
from the compiled MuJoCo model by :func:`load_hand`, so the kinematics cannot drift from the MJCF.
A finger chain is a list of *steps*, one per hinge, applied to the frame of the previous step
exactly as ``mj_kinematics`` does::

    p <- p + R t;  R <- R Q          (the body's offset, only on the body's first hinge)
    p <- p + R c;  R <- R rot(a, th);  p <- p - R c    (hinge with anchor c, axis a, angle th)

with ``th = c0 + c1 * q[src]``: a controlled joint has (c0, c1) = (0, 1); a coupled DIP joint takes
the polynomial of its joint equality (DIP = 0.71 * PIP). A keypoint is its site's offset in the
frame of its body's last step. All positions are in the palm frame, metres; angles in radians.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from dexjax import spaces
from dexjax.hand import model as hand_model


@struct.dataclass
class HandKinematics:
    """The hand's kinematic chains (a pytree: arrays are leaves, index tables are static).

    Attributes:
        step_pos: [F, S, 3] body offset in the parent frame (zero on a body's later hinges), m.
        step_rot: [F, S, 3, 3] body orientation in the parent frame (identity likewise).
        step_anchor: [F, S, 3] hinge anchor in the body frame, m.
        step_axis: [F, S, 3] unit hinge axis in the body frame.
        step_c0: [F, S] constant term of the hinge angle, rad (0 for padding steps).
        step_c1: [F, S] gain on the source joint (1 controlled, 0.71 coupled DIP, 0 padding).
        kp_offset: [K, 3] keypoint site position in its body frame, m.
        lower: [J] lower joint limits, rad.
        upper: [J] upper joint limits, rad.
        dip_ratio: [4] DIP / PIP coupling gain of index, middle, ring, pinky.
        step_src: static [F][S] index into the 16 joints of each hinge's source joint (-1: none).
        step_joint: static [F][S] MuJoCo joint name of each step ('' for padding).
        kp_finger: static [K] finger whose chain carries each keypoint (0 for the wrist).
        kp_frame: static [K] frame index along that chain (0 = palm, s + 1 = after step s).
    """

    step_pos: jax.Array
    step_rot: jax.Array
    step_anchor: jax.Array
    step_axis: jax.Array
    step_c0: jax.Array
    step_c1: jax.Array
    kp_offset: jax.Array
    lower: jax.Array
    upper: jax.Array
    dip_ratio: jax.Array
    step_src: tuple[tuple[int, ...], ...] = struct.field(pytree_node=False)
    step_joint: tuple[tuple[str, ...], ...] = struct.field(pytree_node=False)
    kp_finger: tuple[int, ...] = struct.field(pytree_node=False)
    kp_frame: tuple[int, ...] = struct.field(pytree_node=False)

    @property
    def num_steps(self) -> int:
        return len(self.step_src[0])


def joint_index(name: str) -> int:
    """Index of a controlled joint in ``spaces.HAND_JOINTS`` (and in the 16 hand actions).

    Raises:
        ValueError: for a name that is not one of the 16 controlled joints.
    """
    try:
        return spaces.HAND_JOINTS.index(name)
    except ValueError:
        raise ValueError(
            f"unknown hand joint {name!r}; expected one of {', '.join(spaces.HAND_JOINTS)}"
        ) from None


def finger_index(finger: str) -> int:
    """Index of a finger in ``spaces.FINGERS``; ValueError for an unknown name."""
    try:
        return spaces.FINGERS.index(finger)
    except ValueError:
        raise ValueError(
            f"unknown finger {finger!r}; expected one of {', '.join(spaces.FINGERS)}"
        ) from None


def _name(m: mujoco.MjModel, obj: mujoco.mjtObj, i: int) -> str:
    return mujoco.mj_id2name(m, obj, i) or ""


def _require_id(m: mujoco.MjModel, obj: mujoco.mjtObj, name: str, what: str) -> int:
    i = mujoco.mj_name2id(m, obj, name)
    if i < 0:
        raise ValueError(f"the hand model has no {what} named {name!r}")
    return i


def _joint_sources(m: mujoco.MjModel) -> dict[int, tuple[int, float, float]]:
    """Map every hand hinge id -> (source joint index in HAND_JOINTS, c0, c1)."""
    src: dict[int, tuple[int, float, float]] = {}
    for j, name in enumerate(spaces.HAND_JOINTS):
        jid = _require_id(m, mujoco.mjtObj.mjOBJ_JOINT, name, "joint")
        src[jid] = (j, 0.0, 1.0)
    for e in range(m.neq):
        if m.eq_type[e] != mujoco.mjtEq.mjEQ_JOINT:
            continue
        j1, j2 = int(m.eq_obj1id[e]), int(m.eq_obj2id[e])
        coef = np.asarray(m.eq_data[e, :5], dtype=np.float64)
        if j2 not in src or src[j2][2] != 1.0 or src[j2][1] != 0.0:
            raise ValueError(
                f"joint equality {_name(m, mujoco.mjtObj.mjOBJ_EQUALITY, e)!r} couples "
                f"{_name(m, mujoco.mjtObj.mjOBJ_JOINT, j1)!r} to a joint that is not controlled"
            )
        if np.any(coef[2:] != 0.0):
            raise ValueError(
                f"joint equality on {_name(m, mujoco.mjtObj.mjOBJ_JOINT, j1)!r} is not linear "
                f"(polycoef {coef.tolist()}); expected 'c0 c1 0 0 0'"
            )
        src[j1] = (src[j2][0], float(coef[0]), float(coef[1]))
    return src


def _body_chain(m: mujoco.MjModel, body: int, palm: int) -> list[int]:
    """Bodies from the palm's child down to ``body`` (inclusive); [] for the palm itself."""
    chain = []
    while body != palm:
        if body == 0:
            raise ValueError("a keypoint site is not below the palm body")
        chain.append(body)
        body = int(m.body_parentid[body])
    return chain[::-1]


def load_hand(m: mujoco.MjModel | None = None) -> HandKinematics:
    """Read the kinematic chains of the hand from a compiled model.

    Args:
        m: a model containing the hand (the fixed-base hand.xml by default; the scene works too:
            everything is read relative to the ``palm`` body).

    Returns:
        HandKinematics with float arrays in JAX's default float dtype (float64 under x64).

    Raises:
        ValueError: if a joint of ``spaces.HAND_JOINTS``, a ``kp_<name>`` site or the palm is
            missing, if a hinge in a finger chain is neither controlled nor coupled, or if a
            chain holds a joint that is not a hinge.
    """
    if m is None:
        m = hand_model.load_hand_mjmodel()
    palm = _require_id(m, mujoco.mjtObj.mjOBJ_BODY, hand_model.PALM_BODY, "body")
    sources = _joint_sources(m)
    site_ids = [
        _require_id(m, mujoco.mjtObj.mjOBJ_SITE, f"kp_{k}", "keypoint site")
        for k in spaces.KEYPOINTS
    ]

    chains_steps = []  # per finger: list of (pos, rot, anchor, axis, src, c0, c1, joint name)
    body_last_frame: dict[int, tuple[int, int]] = {palm: (0, 0)}
    for f, finger in enumerate(spaces.FINGERS):
        tip_site = site_ids[spaces.FINGER_KEYPOINTS[finger][-1]]
        steps = []
        for b in _body_chain(m, int(m.site_bodyid[tip_site]), palm):
            pos = np.asarray(m.body_pos[b], dtype=np.float64)
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, np.asarray(m.body_quat[b], dtype=np.float64))
            rot = rot.reshape(3, 3)
            jids = range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b])
            if len(jids) == 0:  # a rigid link: a step with no rotation
                steps.append((pos, rot, np.zeros(3), np.array([0.0, 0.0, 1.0]), -1, 0.0, 0.0, ""))
            for k, jid in enumerate(jids):
                jname = _name(m, mujoco.mjtObj.mjOBJ_JOINT, jid)
                if m.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE:
                    raise ValueError(f"joint {jname!r} in the {finger} chain is not a hinge")
                if jid not in sources:
                    raise ValueError(
                        f"joint {jname!r} in the {finger} chain is neither one of "
                        "spaces.HAND_JOINTS nor coupled to one by a joint equality"
                    )
                j, c0, c1 = sources[jid]
                if j not in spaces.FINGER_JOINTS[finger]:
                    raise ValueError(
                        f"joint {jname!r} drives the {finger} chain but is not listed "
                        f"in spaces.FINGER_JOINTS[{finger!r}]"
                    )
                axis = np.asarray(m.jnt_axis[jid], dtype=np.float64)
                steps.append(
                    (
                        pos if k == 0 else np.zeros(3),
                        rot if k == 0 else np.eye(3),
                        np.asarray(m.jnt_pos[jid], dtype=np.float64),
                        axis / np.linalg.norm(axis),
                        j,
                        c0,
                        c1,
                        jname,
                    )
                )
            body_last_frame[b] = (f, len(steps))
        chains_steps.append(steps)

    n_steps = max(len(s) for s in chains_steps)
    pad = (np.zeros(3), np.eye(3), np.zeros(3), np.array([0.0, 0.0, 1.0]), -1, 0.0, 0.0, "")
    chains_steps = [s + [pad] * (n_steps - len(s)) for s in chains_steps]

    kp_finger, kp_frame, kp_offset = [], [], []
    for k, sid in enumerate(site_ids):
        b = int(m.site_bodyid[sid])
        if b not in body_last_frame:
            raise ValueError(f"site kp_{spaces.KEYPOINTS[k]} is not on a finger chain")
        f, frame = body_last_frame[b]
        if b != palm and k not in (0, *spaces.FINGER_KEYPOINTS[spaces.FINGERS[f]]):
            raise ValueError(f"site kp_{spaces.KEYPOINTS[k]} sits on the {spaces.FINGERS[f]} chain")
        kp_finger.append(f)
        kp_frame.append(frame)
        kp_offset.append(np.asarray(m.site_pos[sid], dtype=np.float64))

    jids = [_require_id(m, mujoco.mjtObj.mjOBJ_JOINT, n, "joint") for n in spaces.HAND_JOINTS]
    rng = np.asarray(m.jnt_range[jids], dtype=np.float64)
    dip_ratio = []
    for finger in spaces.FINGERS[1:]:
        dip = _require_id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{finger}_dip", "joint")
        if dip not in sources:
            raise ValueError(f"joint {finger}_dip is not coupled to its PIP by a joint equality")
        dip_ratio.append(sources[dip][2])

    def col(i):
        return jnp.asarray(np.array([[s[i] for s in c] for c in chains_steps], dtype=np.float64))

    return HandKinematics(
        step_pos=col(0),
        step_rot=col(1),
        step_anchor=col(2),
        step_axis=col(3),
        step_c0=col(5),
        step_c1=col(6),
        kp_offset=jnp.asarray(np.array(kp_offset)),
        lower=jnp.asarray(rng[:, 0]),
        upper=jnp.asarray(rng[:, 1]),
        dip_ratio=jnp.asarray(np.array(dip_ratio)),
        step_src=tuple(tuple(int(s[4]) for s in c) for c in chains_steps),
        step_joint=tuple(tuple(s[7] for s in c) for c in chains_steps),
        kp_finger=tuple(kp_finger),
        kp_frame=tuple(kp_frame),
    )


def _axis_rotation(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rotation matrix [3, 3] about a unit axis [3] by angle (rad); Rodrigues, smooth everywhere."""
    x, y, z = axis[0], axis[1], axis[2]
    zero = jnp.zeros_like(x)
    k = jnp.stack([jnp.stack([zero, -z, y]), jnp.stack([z, zero, -x]), jnp.stack([-y, x, zero])])
    return jnp.eye(3, dtype=k.dtype) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def _chain_frames(
    pos: jax.Array, rot: jax.Array, anchor: jax.Array, axis: jax.Array, angle: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Frames along one chain. Inputs [S, ...], angle [S] rad -> (p [S+1, 3], R [S+1, 3, 3])."""
    p = jnp.zeros(3, dtype=pos.dtype)
    r = jnp.eye(3, dtype=pos.dtype)
    ps, rs = [p], [r]
    for s in range(pos.shape[0]):
        p = p + r @ pos[s]
        r = r @ rot[s]
        p = p + r @ anchor[s]
        r = r @ _axis_rotation(axis[s], angle[s])
        p = p - r @ anchor[s]
        ps.append(p)
        rs.append(r)
    return jnp.stack(ps), jnp.stack(rs)


def _gather(q: jax.Array, src: tuple[int, ...]) -> jax.Array:
    """q[src] with 0 where src == -1 (src static)."""
    idx = np.array([max(s, 0) for s in src])
    valid = jnp.asarray(np.array([s >= 0 for s in src]))
    return jnp.where(valid, q[idx], 0.0)


def _check_q(q: jax.Array, n: int, what: str) -> jax.Array:
    q = jnp.asarray(q)
    if q.shape != (n,):
        raise ValueError(f"{what} has shape {q.shape}; expected ({n},) joint angles in radians")
    return q


def hinge_angles(hand: HandKinematics, q: jax.Array) -> jax.Array:
    """Angles of every hinge of every chain, [F, S] rad, from the 16 joint angles q [J] rad."""
    q = _check_q(q, spaces.NUM_HAND_JOINTS, "q")
    qs = jnp.stack([_gather(q, src) for src in hand.step_src])
    return hand.step_c0 + hand.step_c1 * qs


def forward_kinematics(hand: HandKinematics, q: jax.Array) -> jax.Array:
    """The 21 keypoints of the hand.

    Args:
        hand: from :func:`load_hand`.
        q: [16] joint angles, rad, ``spaces.HAND_JOINTS`` order (DIPs follow their PIPs).

    Returns:
        [21, 3] keypoint positions, metres, palm frame, ``spaces.KEYPOINTS`` order.
    """
    angles = hinge_angles(hand, q)
    p, r = jax.vmap(_chain_frames)(
        hand.step_pos, hand.step_rot, hand.step_anchor, hand.step_axis, angles
    )  # [F, S+1, 3], [F, S+1, 3, 3]
    f = np.array(hand.kp_finger)
    s = np.array(hand.kp_frame)
    return p[f, s] + jnp.einsum("kij,kj->ki", r[f, s], hand.kp_offset)


def finger_forward(hand: HandKinematics, finger: str, q_finger: jax.Array) -> jax.Array:
    """One finger's keypoint chain.

    Args:
        hand: from :func:`load_hand`.
        finger: one of ``spaces.FINGERS`` (static).
        q_finger: [4] (thumb) or [3] joint angles, rad, in ``spaces.FINGER_JOINTS[finger]`` order.

    Returns:
        [4, 3] positions, metres, palm frame, of the finger's keypoints
        (``spaces.FINGER_KEYPOINTS[finger]`` order, base to tip).
    """
    fi = finger_index(finger)
    joints = spaces.FINGER_JOINTS[finger]
    q_finger = _check_q(q_finger, len(joints), f"q_finger of the {finger}")
    local = tuple(joints.index(s) if s >= 0 else -1 for s in hand.step_src[fi])
    angles = hand.step_c0[fi] + hand.step_c1[fi] * _gather(q_finger, local)
    p, r = _chain_frames(
        hand.step_pos[fi], hand.step_rot[fi], hand.step_anchor[fi], hand.step_axis[fi], angles
    )
    kps = spaces.FINGER_KEYPOINTS[finger]
    s = np.array([hand.kp_frame[k] for k in kps])
    return p[s] + jnp.einsum("kij,kj->ki", r[s], hand.kp_offset[np.array(kps)])


def hinge_values(hand: HandKinematics, q: jax.Array) -> dict[str, jax.Array]:
    """Value of every MuJoCo hinge of the hand (the DIPs included), by joint name, from q [16] rad.

    Handy to write a hand pose into ``qpos`` (``d.joint(name).qpos = value``).
    """
    angles = hinge_angles(hand, q)
    return {
        name: angles[f, s]
        for f, names in enumerate(hand.step_joint)
        for s, name in enumerate(names)
        if name
    }
