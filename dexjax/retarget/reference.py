"""The retargeting solve in numpy and scipy: the tests' independent reference, the honest baseline.

Shape letters: T frames, F = 5 fingers, C = 4 chain keypoints, S steps, n a finger's joints,
J = 16 joints.

The algorithm of dexjax.retarget.sequence (two stages per finger and frame, the temporal pull grown
with the start's fingertip error, the polish step limit, the first frame from ``cfg.num_starts``
starts), written the way a user of numpy and scipy writes it: each finger's forward kinematics and
its analytic Jacobian in numpy from the model constants of HandKinematics (read once as float64
numpy arrays), and each stage one ``scipy.optimize.least_squares`` solve (``trf``, box bounds).
It shares no solver or kinematics code with the JAX path: tests/test_retarget.py compares the JAX
solver with it, benchmarks/bench_retarget.py times it as the baseline a user would pick.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.optimize

from dexjax.ik import box_starts
from dexjax.retarget.config import RetargetConfig
from dexjax.spaces import FINGER_JOINTS, FINGER_KEYPOINTS, FINGERS, NUM_HAND_JOINTS


@dataclasses.dataclass(frozen=True)
class NumpyChain:
    """One finger's chain of hinges as float64 numpy arrays (dexjax.hand.kinematics' steps).

    Attributes:
        pos: [S, 3] body offsets, m. rot: [S, 3, 3] body orientations.
        anchor: [S, 3] hinge anchors, m. axis: [S, 3] unit hinge axes.
        c0: [S] rad. c1: [S]: hinge angle ``c0 + c1 q[src]``.
        src: [S] the finger's joint driving each step (-1: none).
        kp_frame: [C] frame of each chain keypoint (0 = palm, s + 1 = after step s).
        kp_offset: [C, 3] keypoint offsets in their frames, m.
        joints: [n] the finger's joints among the 16 (``FINGER_JOINTS`` order).
        lower, upper: [n] joint limits, rad.
    """

    pos: np.ndarray
    rot: np.ndarray
    anchor: np.ndarray
    axis: np.ndarray
    c0: np.ndarray
    c1: np.ndarray
    src: tuple[int, ...]
    kp_frame: tuple[int, ...]
    kp_offset: np.ndarray
    joints: tuple[int, ...]
    lower: np.ndarray
    upper: np.ndarray


def numpy_chains(hand) -> tuple[NumpyChain, ...]:
    """The five chains of a HandKinematics, ``FINGERS`` order."""
    chains = []
    for f, finger in enumerate(FINGERS):
        joints = FINGER_JOINTS[finger]
        kps = FINGER_KEYPOINTS[finger]
        chains.append(
            NumpyChain(
                pos=np.asarray(hand.step_pos[f], float),
                rot=np.asarray(hand.step_rot[f], float),
                anchor=np.asarray(hand.step_anchor[f], float),
                axis=np.asarray(hand.step_axis[f], float),
                c0=np.asarray(hand.step_c0[f], float),
                c1=np.asarray(hand.step_c1[f], float),
                src=tuple(joints.index(s) if s >= 0 else -1 for s in hand.step_src[f]),
                kp_frame=tuple(hand.kp_frame[k] for k in kps),
                kp_offset=np.asarray(hand.kp_offset, float)[list(kps)],
                joints=joints,
                lower=np.asarray(hand.lower, float)[list(joints)],
                upper=np.asarray(hand.upper, float)[list(joints)],
            )
        )
    return tuple(chains)


def _rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    """[3, 3] rotation about a unit axis [3] by angle (rad)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def chain_forward(chain: NumpyChain, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints of a chain and their Jacobian.

    Args:
        chain: NumpyChain. q: [n] the finger's joints, rad.

    Returns:
        (kp [C, 3] palm frame, m; jac [C, 3, n] m/rad). A hinge turns what follows it about the
        line through its anchor o along its axis w, so ``d x / d q_j`` sums ``c1 w x (x - o)``
        over the steps that q_j drives.
    """
    p, r = np.zeros(3), np.eye(3)
    frames, hinges = [(p, r)], []
    for s, src in enumerate(chain.src):
        angle = chain.c0[s] + (chain.c1[s] * q[src] if src >= 0 else 0.0)
        p = p + r @ chain.pos[s]
        r = r @ chain.rot[s]
        o = p + r @ chain.anchor[s]
        hinges.append((o, r @ chain.axis[s]))
        r = r @ _rodrigues(chain.axis[s], angle)
        p = o - r @ chain.anchor[s]
        frames.append((p, r))
    kp = np.zeros((len(chain.kp_frame), 3))
    jac = np.zeros((len(chain.kp_frame), 3, len(q)))
    for c, f in enumerate(chain.kp_frame):
        pf, rf = frames[f]
        kp[c] = pf + rf @ chain.kp_offset[c]
        for s in range(f):
            if chain.src[s] >= 0:
                o, w = hinges[s]
                jac[c, :, chain.src[s]] += chain.c1[s] * np.cross(w, kp[c] - o)
    return kp, jac


@dataclasses.dataclass
class _Stage:
    """One stage's residual ``[w (kp[1:] - targets[1:]), w_reg (q - q_ref)]`` and its Jacobian,
    sharing one kinematics evaluation between scipy's ``fun`` and ``jac`` calls at the same x."""

    chain: NumpyChain
    targets: np.ndarray  # [C, 3]
    weights: np.ndarray  # [C - 1]
    q_ref: np.ndarray  # [n]
    w_reg: float
    _at: np.ndarray | None = None
    _kp_jac: tuple[np.ndarray, np.ndarray] | None = None

    def _eval(self, q):
        if self._at is None or not np.array_equal(q, self._at):
            self._at, self._kp_jac = q.copy(), chain_forward(self.chain, q)
        return self._kp_jac

    def fun(self, q):
        kp, _ = self._eval(q)
        r_kp = (self.weights[:, None] * (kp[1:] - self.targets[1:])).ravel()
        return np.concatenate([r_kp, self.w_reg * (q - self.q_ref)])

    def jac(self, q):
        _, jac = self._eval(q)
        j_kp = (self.weights[:, None, None] * jac[1:]).reshape(-1, q.shape[0])
        return np.concatenate([j_kp, self.w_reg * np.eye(q.shape[0])])


def _solve_stage(stage: _Stage, x0: np.ndarray, tol: tuple[float, float, float]):
    """least_squares on one stage -> (x [n], keypoint cost [] m^2 without the joint pull)."""
    xtol, ftol, gtol = tol
    sol = scipy.optimize.least_squares(
        stage.fun,
        x0,
        jac=stage.jac,
        bounds=(stage.chain.lower, stage.chain.upper),
        method="trf",
        xtol=xtol,
        ftol=ftol,
        gtol=gtol,
    )
    r_kp = sol.fun[: sol.fun.shape[0] - x0.shape[0]]
    return sol.x, 0.5 * float(r_kp @ r_kp)


def solve_finger_scipy(
    chain: NumpyChain,
    finger: str,
    targets: np.ndarray,
    x0: np.ndarray,
    warm: bool,
    cfg: RetargetConfig,
    tol: tuple[float, float, float],
) -> tuple[np.ndarray, float, float]:
    """One finger of one frame, the two stages of dexjax.retarget.stages.

    Args:
        chain: the finger's NumpyChain. finger: its name in FINGERS.
        targets: [C, 3] palm frame, m. x0: [n] start, rad (the previous frame's pose if warm).
        warm: x0 is the previous frame's pose (temporal pull and polish limit apply).
        cfg: settings. tol: scipy's (xtol, ftol, gtol).

    Returns:
        (q [n] rad, fingertip residual [] m, stage-1 keypoint cost [] m^2).
    """
    if finger == "thumb":
        w_k, w_q = cfg.thumb_keypoint_weight, cfg.thumb_joint_weight
    else:
        w_k, w_q = cfg.finger_keypoint_weight, cfg.finger_joint_weight
    x0 = np.clip(x0, chain.lower, chain.upper)
    w_pull = 0.0
    if warm:
        err = np.linalg.norm(chain_forward(chain, x0)[0][-1] - targets[-1])
        grow = 1.0 if cfg.pull_error_scale == 0 else err / cfg.pull_error_scale
        w_pull = w_q * min(max(grow, 1.0), cfg.pull_max_factor)
    x1, cost1 = _solve_stage(_Stage(chain, targets, np.array([w_k, w_k, 1.0]), x0, w_pull), x0, tol)
    polish = _Stage(chain, targets, np.array([0.0, 0.0, 1.0]), x1, cfg.polish_weight)
    x2, _ = _solve_stage(polish, x1, tol)
    if warm:
        allow = cfg.polish_step_ratio * np.abs(x1 - x0) + cfg.polish_max_step
        x2 = x1 + np.clip(x2 - x1, -allow, allow)
    e1, e2 = (np.linalg.norm(chain_forward(chain, x)[0][-1] - targets[-1]) for x in (x1, x2))
    return (x2, e2, cost1) if e2 <= e1 else (x1, e1, cost1)


def solve_sequence_scipy(
    hand, targets: np.ndarray, cfg: RetargetConfig, tol: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """IK along one sequence with scipy: frame 0 from the starts, then warm starts.

    Args:
        hand: HandKinematics. targets: [T, F, C, 3] palm frame, m.
        cfg: settings (weights, pulls, polish limit, num_starts).
        tol: scipy's (xtol, ftol, gtol) of every least_squares call.

    Returns:
        (q [T, J] rad, fingertip residual [T, F] m). Frame 0 keeps, per finger, the start of the
        lowest stage-1 keypoint cost (ties: the earlier start), as dexjax.retarget.sequence does.
    """
    targets = np.asarray(targets, float)
    chains = numpy_chains(hand)
    starts = np.asarray(box_starts(hand.lower, hand.upper, cfg.num_starts), float)
    q = np.zeros((targets.shape[0], NUM_HAND_JOINTS))
    err = np.zeros(targets.shape[:2])
    for t in range(targets.shape[0]):
        for f, (finger, chain) in enumerate(zip(FINGERS, chains)):
            idx = list(chain.joints)
            if t == 0:
                sols = [
                    solve_finger_scipy(chain, finger, targets[0, f], s[idx], False, cfg, tol)
                    for s in starts
                ]
                x, e, _ = min(sols, key=lambda s: s[2])
            else:
                x0 = q[t - 1, idx]
                x, e, _ = solve_finger_scipy(chain, finger, targets[t, f], x0, True, cfg, tol)
            q[t, idx], err[t, f] = x, e
    return q, err
