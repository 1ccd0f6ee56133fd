"""A simulated human demonstrator of the pick-and-place task, standing in for a recorded demo.

It is a simulated HUMAN: it makes what the acquisition pipeline makes of a person (dexjax.
acquisition), a HandMotion at 25 fps of 21 human keypoints in the hand's own frame plus the
hand's world pose, never robot joint angles. A simulated demo then enters exactly the path of a
recorded one: retarget -> resample 25 -> 30 fps -> filter -> DTW (dexjax.sim.demos).

The person (one demo, one seed):
1. Hand: the human skeleton of the motion prior's generator (dexjax.data.generator: real bone
   lengths, the hand scaled by ``hand_scale`` and each phalanx by ``bone_jitter``), so the
   demonstrator's hands are hands the prior has seen.
2. Postures from the human grasp taxonomy, the generator's own families: ``ready`` (the flat hand
   before a hook: index to ring extended and drawn together, pinky tucked, thumb relaxed) to
   slide under the handle, ``carry`` (the hook grasp with index to ring, as when carrying a bag by
   its handle; pinky tucked) to hold it. Each demo perturbs every angle of each posture once
   (``posture_noise_deg``): a person's own way of holding it.
3. Wrist path (world, the palm's pose): settle, reach (minimum-jerk, from a start drawn around
   ``start_offset`` through a via point drawn off the straight line), insert (slide the fingers
   under the bar), close (fingers ready -> carry), lift, hold, carry (to above the place target,
   drawn in the place region), lower, release (carry -> ready), withdraw (slide out), retreat (up).
   The insert pose and the hand's orientation (palm up, tilted per demo by up to
   ``tilt_deg``) vary per demo. Every segment is a minimum-jerk transition (human reaching,
   Flash & Hogan 1985); each phase's duration is scaled by the demo's speed factor and a per-phase
   factor; at each phase boundary a pause is held with probability ``pause_prob``.
4. Physiological tremor (8-12 Hz, a sum of sinusoids) on the wrist position, orientation and
   the finger angles; glove noise on the keypoints, tag jitter on the wrist pose.

The object's track is what the physics makes of the demonstrated motion: ``record_object_track``
replays the retargeted motion in C MuJoCo (the robot stands in for the human's hand on the
object), with tag jitter, like AprilTag poses of a recording.

Shape letters: T frames, K = 21 keypoints, P key poses.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from dexjax import schema as S
from dexjax.data import generator
from dexjax.data.containers import HandMotion
from dexjax.data.handframe import hand_frame
from dexjax.data.resample import resample_actions, resample_pose7
from dexjax.sim.cenv import CEnv
from dexjax.sim.task import EnvConfig
from dexjax.spaces import (
    OBJ_POS,
    OBJ_QUAT,
    axis_angle_to_matrix,
    axis_angle_to_quat,
    matrix_to_quat,
    quat_mul,
    quat_to_matrix,
)

PHASES: tuple[str, ...] = ("settle", "reach", "insert", "close", "lift", "hold", "carry", "lower",
                           "release", "withdraw", "retreat")
"""All phases of a demo, in order."""

GRASP_OF_PHASE: tuple[str, ...] = ("ready", "ready", "ready", "carry", "carry", "carry", "carry",
                                   "carry", "ready", "ready", "ready")
"""The posture each phase ends in (a transition phase moves from the previous one to it)."""

PALM_UP_QUAT = (0.0, 0.0, 1.0, 0.0)
"""Palm pose orientation (w, x, y, z): pi about world y. Palm frame x -> -x, y -> y, z -> -z: the
fingers point along world +y and flex upward (toward world +z)."""


@dataclasses.dataclass(frozen=True)
class DemonstratorConfig:
    """Settings of the simulated human demonstrator.

    Attributes:
        env: the task (physics, cube start region).
        fps: frames per second of the output HandMotion (25, the acquisition rate).
        durations: s, nominal duration of each phase, ``PHASES`` order.
        insert_offset: m, palm position relative to the cube's centre with the fingers under the
            bar (the bar across the proximal phalanges, halfway up the 44 mm gap).
        insert_jitter: m, half-widths (x, y, z) of the per-demo offset of the insert pose.
        pre_insert_dy: m, palm y relative to the insert pose before sliding in (fingertips clear
            of the bar).
        start_offset: m, palm start relative to the pre-insert pose (back and up).
        start_jitter: m, half-widths (x, y, z) of the per-demo start offset.
        via_jitter: m, half-width of the reach's via point off the straight line (x and z).
        lift_height: m, the palm's rise in the lift.
        retreat_height: m, the palm's rise in the retreat.
        place_offset: m, centre of the place region relative to the scene's cube position (x, y).
        place_range: m, half-widths (x, y) of the place region.
        tilt_deg: deg, per-axis half-width of the per-demo tilt of the palm-up orientation.
        posture_noise_deg: deg, std of the per-demo perturbation of every flexion angle of a
            posture.
        abduction_noise_deg: deg, the same for the abduction angles (smaller: the fingers are
            drawn together to fit between the handle's posts, 80 mm apart, which a person does
            consistently; 3 deg there makes one grasp in eight miss the handle).
        hand_scale: (min, max) uniform scale of the demonstrator's hand.
        bone_jitter: relative std of each phalanx length (clipped at 2 sigma).
        speed_range: the demo's speed factor is uniform in [1 - r, 1 + r] (durations divided).
        phase_jitter: each phase's duration is scaled by a factor uniform in [1 - j, 1 + j].
        pause_prob: probability of a pause at each phase boundary.
        pause_range: s, (min, max) of a pause's length.
        tremor_hz: Hz, (min, max) frequency of the tremor's sinusoids.
        tremor_pos: m, RMS tremor of the wrist position per axis.
        tremor_rot: rad, RMS tremor of the wrist orientation per axis.
        tremor_joint: rad, RMS tremor of the finger angles.
        keypoint_sigma: m, glove noise per keypoint coordinate.
        tag_pos_sigma: m, tag jitter of the wrist and object positions per axis.
        tag_rot_sigma: rad, tag jitter of the wrist and object orientations per axis.
    """

    env: EnvConfig = EnvConfig()
    fps: float = 25.0
    durations: tuple[float, ...] = (0.3, 1.2, 0.8, 0.8, 1.2, 0.3, 1.5, 1.0, 0.6, 0.8, 0.6)
    insert_offset: tuple[float, float, float] = (-0.006, -0.135, 0.092)
    insert_jitter: tuple[float, float, float] = (0.003, 0.004, 0.002)
    pre_insert_dy: float = -0.12
    start_offset: tuple[float, float, float] = (0.0, -0.03, 0.10)
    start_jitter: tuple[float, float, float] = (0.03, 0.02, 0.03)
    via_jitter: float = 0.02
    lift_height: float = 0.112
    retreat_height: float = 0.06
    place_offset: tuple[float, float] = (0.12, 0.03)
    place_range: tuple[float, float] = (0.015, 0.015)
    tilt_deg: float = 1.5
    posture_noise_deg: float = 3.0
    abduction_noise_deg: float = 1.0
    hand_scale: tuple[float, float] = (0.92, 1.08)
    bone_jitter: float = 0.03
    speed_range: float = 0.3
    phase_jitter: float = 0.1
    pause_prob: float = 0.3
    pause_range: tuple[float, float] = (0.1, 0.5)
    tremor_hz: tuple[float, float] = (8.0, 12.0)
    tremor_pos: float = 0.0005
    tremor_rot: float = math.radians(0.3)
    tremor_joint: float = math.radians(0.5)
    keypoint_sigma: float = 0.001
    tag_pos_sigma: float = 0.0015
    tag_rot_sigma: float = math.radians(0.5)

    def __post_init__(self):
        def check(name, ok, want):
            if not ok:
                raise ValueError(f"DemonstratorConfig.{name} is {getattr(self, name)!r}; "
                                 f"expected {want}")

        check("fps", self.fps > 0, "> 0 frames per second")
        check("durations", len(self.durations) == len(PHASES)
              and all(d > 0 for d in self.durations), f"{len(PHASES)} durations > 0 s ({PHASES})")
        check("speed_range", 0 <= self.speed_range < 1, "in [0, 1)")
        check("phase_jitter", 0 <= self.phase_jitter < 1, "in [0, 1)")
        check("pause_prob", 0 <= self.pause_prob <= 1, "a probability")
        check("pause_range", 0 <= self.pause_range[0] <= self.pause_range[1], "(min, max) >= 0")
        check("hand_scale", 0 < self.hand_scale[0] <= self.hand_scale[1], "0 < min <= max")
        check("tremor_hz", 0 < self.tremor_hz[0] <= self.tremor_hz[1] < self.fps / 2,
              f"(min, max) Hz > 0 and below the Nyquist rate {self.fps / 2:g} Hz of the output")
        for name in ("insert_jitter", "start_jitter", "start_offset", "insert_offset"):
            check(name, len(getattr(self, name)) == 3, "3 entries (x, y, z; m)")
        for name in ("tremor_pos", "tremor_rot", "tremor_joint", "keypoint_sigma",
                     "tag_pos_sigma", "tag_rot_sigma", "posture_noise_deg", "bone_jitter",
                     "abduction_noise_deg",
                     "tilt_deg", "via_jitter"):
            check(name, math.isfinite(getattr(self, name)) and getattr(self, name) >= 0,
                  "a finite number >= 0")
        check("pre_insert_dy", math.isfinite(self.pre_insert_dy), "a finite number of m")
        check("lift_height", math.isfinite(self.lift_height) and self.lift_height > 0,
              "a finite number > 0 (m)")
        check("retreat_height", math.isfinite(self.retreat_height) and self.retreat_height >= 0,
              "a finite number >= 0 (m)")
        for name in ("insert_offset", "insert_jitter", "start_offset", "start_jitter",
                     "place_offset", "place_range", "hand_scale", "pause_range", "durations"):
            check(name, all(math.isfinite(v) for v in getattr(self, name)), "finite numbers")


def _tremor(rng: np.random.Generator, t: np.ndarray, shape: tuple, rms: float, hz) -> np.ndarray:
    """[T, *shape] a sum of 4 sinusoids per channel, frequencies uniform in hz, RMS = rms."""
    f = rng.uniform(hz[0], hz[1], size=(4, *shape))
    ph = rng.uniform(0, 2 * np.pi, size=(4, *shape))
    x = np.sin(2 * np.pi * f[None] * t.reshape((-1, 1) + (1,) * len(shape)) + ph[None]).sum(1)
    return x * (rms / math.sqrt(2.0))  # the sum of 4 unit sinusoids has RMS sqrt(2)


@dataclasses.dataclass(frozen=True)
class Plan:
    """A demo's human motion at the output rate.

    Attributes:
        angles: [T, 5, 4] rad, the skeleton's finger angles (dexjax.data.generator layout).
        palm_pos: [T, 3] m, world position of the palm (the hand's wrist keypoint).
        palm_rot: [T, 3, 3] world <- palm rotation the demonstrator aims the hand at.
        phase: [T] int, index into PHASES of each frame.
        bases, bones: [5, 3] m, the demonstrator's skeleton (generator.forward_kinematics).
        cube_pos: [3] m, the cube start. place_pos: [3] m, the place target.
        speed: the demo's speed factor.
    """

    angles: np.ndarray
    palm_pos: np.ndarray
    palm_rot: np.ndarray
    phase: np.ndarray
    bases: np.ndarray
    bones: np.ndarray
    cube_pos: np.ndarray
    place_pos: np.ndarray
    speed: float


def _keys(cfg: DemonstratorConfig, rng: np.random.Generator, cube_pos, place_pos, postures):
    """The key poses at the phase boundaries: palm positions [P, 3] and finger angles
    [P, 5, 4], P = len(PHASES) + 1 (the start, then the end of each phase)."""
    ins = cube_pos + np.asarray(cfg.insert_offset) + rng.uniform(-1, 1, 3) * cfg.insert_jitter
    pre = ins + np.array([0.0, cfg.pre_insert_dy, 0.0])
    start = pre + np.asarray(cfg.start_offset) + rng.uniform(-1, 1, 3) * cfg.start_jitter
    up = ins + np.array([0.0, 0.0, cfg.lift_height])
    above = place_pos + (ins - cube_pos) + np.array([0.0, 0.0, cfg.lift_height])
    down = above - np.array([0.0, 0.0, cfg.lift_height])
    out = down + np.array([0.0, cfg.pre_insert_dy, 0.0])
    retreat = out + np.array([0.0, 0.0, cfg.retreat_height])
    #        start  settle reach insert close lift hold carry  lower release withdraw retreat
    pos = [start, start, pre, ins, ins, up, up, above, down, down, out, retreat]
    fingers = [postures[GRASP_OF_PHASE[0]]] + [postures[g] for g in GRASP_OF_PHASE]
    return np.stack(pos), np.stack(fingers)


def _durations(cfg: DemonstratorConfig, rng: np.random.Generator, speed: float) -> np.ndarray:
    jitter = rng.uniform(1 - cfg.phase_jitter, 1 + cfg.phase_jitter, size=len(PHASES))
    return np.asarray(cfg.durations) * jitter / speed


def demo_postures(cfg: DemonstratorConfig, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """This demonstrator's ``ready`` and ``carry`` postures: the generator's families, each angle
    perturbed once (posture_noise_deg on flexions, abduction_noise_deg on abductions) and kept
    within the generator's anatomical limits. Returns {name: [5, 4] rad}."""
    lim = np.deg2rad(generator.LIMITS_DEG)
    sigma = np.deg2rad([cfg.abduction_noise_deg] + [cfg.posture_noise_deg] * 3)
    return {g: np.clip(generator.POSES_RAD[generator.GRASPS.index(g)]
                       + sigma * rng.standard_normal((5, 4)), lim[..., 0], lim[..., 1])
            for g in ("ready", "carry")}


def make_plan(cfg: DemonstratorConfig, rng: np.random.Generator, env: CEnv) -> Plan:
    """The human motion of one demo (steps 1-4 of the module docstring but the keypoint noise),
    at cfg.fps. env: a CEnv of cfg.env (its cube start region and the scene's resting cube)."""
    lo, hi = env.start_region
    cube_pos = np.concatenate([rng.uniform(lo, hi), env.cube_rest[2:3]])
    place_xy = (env.cube_rest[:2] + np.asarray(cfg.place_offset)
                + rng.uniform(-1, 1, 2) * np.asarray(cfg.place_range))
    place_pos = np.array([place_xy[0], place_xy[1], cube_pos[2]])
    speed = rng.uniform(1 - cfg.speed_range, 1 + cfg.speed_range)
    postures = demo_postures(cfg, rng)
    pos_keys, finger_keys = _keys(cfg, rng, cube_pos, place_pos, postures)

    # the reach passes a via point off the straight line (a human reach is slightly curved)
    durs = _durations(cfg, rng, speed)
    reach = PHASES.index("reach")
    via = 0.5 * (pos_keys[reach] + pos_keys[reach + 1])
    via[[0, 2]] += rng.uniform(-1, 1, 2) * cfg.via_jitter
    # key times; a via point splits the reach; pauses repeat a key
    keys_p, keys_f, times, phase_at = [pos_keys[0]], [finger_keys[0]], [0.0], []
    for k in range(len(PHASES)):
        if k == reach:
            keys_p.append(via)
            keys_f.append(finger_keys[k + 1])
            times.append(times[-1] + durs[k] / 2)
            phase_at.append(k)
            durs_k = durs[k] / 2
        else:
            durs_k = durs[k]
        keys_p.append(pos_keys[k + 1])
        keys_f.append(finger_keys[k + 1])
        times.append(times[-1] + durs_k)
        phase_at.append(k)
        if k < len(PHASES) - 1 and rng.uniform() < cfg.pause_prob:
            keys_p.append(pos_keys[k + 1])
            keys_f.append(finger_keys[k + 1])
            times.append(times[-1] + rng.uniform(*cfg.pause_range))
            phase_at.append(k)
    times = np.asarray(times)
    t = np.arange(int(math.floor(times[-1] * cfg.fps)) + 1) / cfg.fps
    # minimum-jerk segments meet at rest at every key, the via point too: a reach in two
    # sub-movements, as human reaches often are
    palm_pos = generator.interpolate_keys(times[None], np.stack(keys_p)[None], t)[0]
    angles = generator.interpolate_keys(times[None], np.stack(keys_f)[None], t)[0]
    seg = np.minimum(np.searchsorted(times, t, side="right") - 1, len(phase_at) - 1)
    phase = np.asarray(phase_at)[np.maximum(seg, 0)]

    tilt = axis_angle_to_matrix(np.deg2rad(cfg.tilt_deg) * rng.uniform(-1, 1, 3), xp=np)
    base_rot = tilt @ quat_to_matrix(np.asarray(PALM_UP_QUAT, float), xp=np)
    palm_pos = palm_pos + _tremor(rng, t, (3,), cfg.tremor_pos, cfg.tremor_hz)
    palm_rot = axis_angle_to_matrix(_tremor(rng, t, (3,), cfg.tremor_rot, cfg.tremor_hz),
                                    xp=np) @ base_rot
    angles = angles + _tremor(rng, t, (5, 4), cfg.tremor_joint, cfg.tremor_hz)

    scale = rng.uniform(*cfg.hand_scale)
    jitter = np.clip(rng.standard_normal((5, 3)), -2, 2) * cfg.bone_jitter
    return Plan(angles=angles, palm_pos=palm_pos, palm_rot=palm_rot, phase=phase,
                bases=generator.BASES * scale, bones=generator.BONES * scale * (1.0 + jitter),
                cube_pos=cube_pos, place_pos=place_pos, speed=float(speed))


def robot_hand_frame(robot_keypoints_q0: np.ndarray) -> np.ndarray:
    """``A_r``: the anatomical hand frame (dexjax.data.handframe) of the robot's own keypoints at
    q = 0, in palm coordinates [3, 3]. A human hand frame held at R_palm A_r (world) is
    retargeted to the palm rotation R_palm (dexjax.retarget.mapping)."""
    return hand_frame(np.asarray(robot_keypoints_q0, float))


def demonstrate(cfg: DemonstratorConfig, seed: int, robot_frame: np.ndarray) -> HandMotion:
    """One simulated human demonstration, as the glove and the tags would record it.

    Args:
        cfg: settings.
        seed: seeds everything random in the demo (numpy Generator).
        robot_frame: [3, 3] ``robot_hand_frame`` of the robot the task runs on (where the palm
            should be for the hand to be where the person aims it).

    Returns:
        HandMotion at cfg.fps: keypoints [T, 21, 3] (the hand's own frame, glove noise),
        wrist_pos [T, 3], wrist_quat [T, 4] (tag jitter), no object track yet
        (``record_object_track``); meta: name, seed, cube_start, place_target, speed, phase per
        frame, hand_scale.
    """
    rng = np.random.default_rng(seed)
    plan = make_plan(cfg, rng, CEnv(cfg.env))
    kp = generator.forward_kinematics(plan.angles, plan.bases, plan.bones)  # [T, 21, 3]
    kp = kp + rng.normal(0, cfg.keypoint_sigma, kp.shape)
    kp[:, 0] = 0.0  # the wrist keypoint is the hand frame's origin
    n = len(kp)
    wrist_pos = plan.palm_pos + rng.normal(0, cfg.tag_pos_sigma, (n, 3))
    jitter = axis_angle_to_matrix(rng.normal(0, cfg.tag_rot_sigma, (n, 3)), xp=np)
    wrist_quat = matrix_to_quat(jitter @ plan.palm_rot @ np.asarray(robot_frame, float), xp=np)
    meta = {
        "name": f"demo_{seed:03d}", "seed": int(seed), "source": "dexjax.sim.demonstrator",
        "cube_start": plan.cube_pos.tolist(), "place_target": plan.place_pos.tolist(),
        "speed": plan.speed, "phase": plan.phase.tolist(),
        "hand_scale": float(plan.bases[2, 1] / generator.BASES[2, 1]),
    }
    return HandMotion(keypoints=kp, wrist_pos=wrist_pos, wrist_quat=wrist_quat, fps=cfg.fps,
                      meta=meta)


def record_object_track(motion: HandMotion, actions: np.ndarray, cfg: DemonstratorConfig,
                        env: CEnv) -> HandMotion:
    """The object's track of a simulated demo: the retargeted motion ``actions`` [T, 25] (at
    motion.fps) replayed open loop in C MuJoCo from the cube start, resampled back to motion.fps,
    with tag jitter. Returns the motion with object_pose [T, 7] and the physics outcome in meta
    (sim_lifted, sim_nan, sim_final_pos, sim_place_error)."""
    rng = np.random.default_rng([int(motion.meta.get("seed", 0)), 1])
    rate = 1.0 / cfg.env.ctrl_dt
    acts = resample_actions(np.asarray(actions, float), motion.fps, rate)
    cube = np.asarray(motion.meta["cube_start"], float)
    env.reset(int(motion.meta.get("seed", 0)), cube_pos=cube, start=acts[0])
    track = [env.measure()[1]]
    for a in acts[1:]:
        env.step(a)
        track.append(env.measure()[1])
    metrics = env.metrics()
    track = np.asarray(track)
    obj = resample_pose7(track, rate, motion.fps)
    n = motion.num_frames
    obj = np.concatenate([obj, np.repeat(obj[-1:], max(n - len(obj), 0), axis=0)])[:n]
    opos = obj[:, OBJ_POS] + rng.normal(0, cfg.tag_pos_sigma, (n, 3))
    oq = quat_mul(axis_angle_to_quat(rng.normal(0, cfg.tag_rot_sigma, (n, 3)), xp=np),
                  obj[:, OBJ_QUAT], xp=np)
    place = np.asarray(motion.meta["place_target"], float)
    meta = {**motion.meta, "sim_lifted": bool(metrics[S.LIFTED]), "sim_nan": bool(metrics[S.NAN]),
            "sim_final_pos": track[-1, :3].tolist(),
            "sim_place_error": float(np.linalg.norm(track[-1, :3] - place))}
    return dataclasses.replace(motion, object_pose=np.concatenate([opos, oq], axis=1), meta=meta)
