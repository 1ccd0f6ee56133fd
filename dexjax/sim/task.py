"""What the pick-and-place task is, shared by the MJX (env.py) and C MuJoCo (cenv.py) backends.

The scene (assets/, dexjax.hand.model.load_scene_mjmodel) has a mocap body ``wrist_mocap`` welded
to the free-jointed hand base ``palm``, 16 position actuators named like dexjax.spaces.HAND_JOINTS,
a free-jointed cube ``cube`` with a handle and a site ``goal``.

Action a [25] (dexjax.spaces): hand joint targets (rad) go to the 16 actuators' ctrl; the wrist
position (m) and rot6d go to the mocap body, which the weld makes the palm follow. One action is
held for ``ctrl_dt`` seconds = ``substeps`` physics steps (timestep = ctrl_dt / substeps).

Measured robot state [25]: the 16 hand joint angles and the world pose of ``palm`` (its free
joint's qpos, i.e. the body frame, origin = keypoint 0). Object pose [7]: the cube free joint's
qpos (position m, quaternion w, x, y, z).

Metrics of an episode: ``final_dist`` (m, final cube position to the goal), ``lifted`` (the cube
rose more than ``lift_height`` above its start height at some step), ``success`` (final_dist <
``success_threshold`` and lifted and no NaN), ``nan`` (the physics produced a NaN at some step).
"""

from __future__ import annotations

import copy
import dataclasses
import math

import jax.numpy as jnp
import mujoco
import numpy as np

from dexjax.hand import model as hand_model
from dexjax.spaces import ACTION_DIM, FINGERS, HAND_JOINTS, quat_to_rot6d

SOLVERS = {"CG": mujoco.mjtSolver.mjSOL_CG, "Newton": mujoco.mjtSolver.mjSOL_NEWTON}
"""EnvConfig.solver's names -> MuJoCo's solver enum (PGS is not in MJX)."""

MJX_CAPS = ("max_geom_pairs", "max_contact_points")
"""The scene's custom numerics that cap MJX's collision work (EnvConfig fields of the same name)."""


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Configuration of the pick-and-place task (both backends).

    Attributes:
        ctrl_dt: s, control period (30 Hz, the rate of the demonstrations' actions).
        substeps: physics steps per control step; the timestep is ctrl_dt / substeps.
        episode_len: control steps per episode.
        noise_scale: factor on the paper's observation noise (dexjax.sim.noise); 0 = clean.
        goal_pos: m, world goal position; None = the scene's ``goal`` site. The demos dataset
            sets it to the mean final object position of the demos.
        start_action: [25] the action held at reset (hand joints, wrist pose); None = the
            scene's initial pose. The demos dataset sets it to the mean start action.
        cube_range: m, half-widths (x, y) of the region, centred on the scene's cube position,
            where reset samples the cube start.
        success_threshold: m, final distance to the goal below which an episode succeeds
            (half the 10 cm cube: the cube then overlaps its goal footprint).
        lift_height: m, rise of the cube above its start that counts as lifted.
        iterations: constraint solver iterations (None: the scene's value).
        ls_iterations: solver line-search iterations (None: the scene's value). For MJX on a
            GPU, iterations=2 with ls_iterations=4 runs the demos' replays 1.9x faster (float32,
            H100) and keeps every demo's verdict against C MuJoCo (benchmarks/mjx_settings.py,
            the README's "MJX settings study"); the defaults stay the scene's, which validated
            the demos.
        solver: constraint solver, "Newton" or "CG" (None: the scene's).
        max_geom_pairs: MJX only: at most this many geom pairs per collision function, the
            nearest first (None: the scene's custom numeric ``max_geom_pairs``); C MuJoCo
            ignores it.
        max_contact_points: MJX only: at most this many contacts per condim (None: the scene's
            custom numeric ``max_contact_points``); C MuJoCo ignores it.
    """

    ctrl_dt: float = 1.0 / 30.0
    substeps: int = 8
    episode_len: int = 240
    noise_scale: float = 1.0
    goal_pos: tuple[float, float, float] | None = None
    start_action: tuple[float, ...] | None = None
    cube_range: tuple[float, float] = (0.03, 0.03)
    success_threshold: float = 0.05
    lift_height: float = 0.03
    iterations: int | None = None
    ls_iterations: int | None = None
    solver: str | None = None
    max_geom_pairs: int | None = None
    max_contact_points: int | None = None

    def __post_init__(self):
        def positive(name, integer=False):
            v = getattr(self, name)
            ok = isinstance(v, int) if integer else isinstance(v, (int, float))
            if not ok or not math.isfinite(v) or v <= 0:
                kind = "a positive int" if integer else "a positive number"
                raise ValueError(f"EnvConfig.{name} is {v!r}; expected {kind}")

        for name in ("goal_pos", "start_action", "cube_range"):  # JSON gives lists
            if isinstance(getattr(self, name), list):
                object.__setattr__(self, name, tuple(getattr(self, name)))
        positive("ctrl_dt")
        positive("substeps", integer=True)
        positive("episode_len", integer=True)
        positive("success_threshold")
        positive("lift_height")
        for name in ("iterations", "ls_iterations", "max_geom_pairs", "max_contact_points"):
            if getattr(self, name) is not None:
                positive(name, integer=True)
        if self.solver is not None and self.solver not in SOLVERS:
            raise ValueError(f"EnvConfig.solver is {self.solver!r}; expected one of "
                             f"{tuple(SOLVERS)} or None (the scene's)")
        if not (isinstance(self.noise_scale, (int, float)) and self.noise_scale >= 0
                and math.isfinite(self.noise_scale)):
            raise ValueError(f"EnvConfig.noise_scale is {self.noise_scale!r}; expected >= 0")
        _check_vec("goal_pos", self.goal_pos, 3, allow_none=True)
        _check_vec("start_action", self.start_action, ACTION_DIM, allow_none=True)
        _check_vec("cube_range", self.cube_range, 2)
        if any(r < 0 for r in self.cube_range):
            raise ValueError(f"EnvConfig.cube_range is {self.cube_range}; expected half-widths >= 0")

    @property
    def timestep(self) -> float:
        """s, the physics timestep."""
        return self.ctrl_dt / self.substeps


def _check_vec(name, v, n, allow_none=False):
    if v is None and allow_none:
        return
    if (not isinstance(v, tuple) or len(v) != n
            or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)):
        raise ValueError(f"EnvConfig.{name} is {v!r}; expected a tuple of {n} finite numbers")


@dataclasses.dataclass(frozen=True)
class TaskIds:
    """Static indices into the scene (Python ints, hashable, so they can ride in jit as static).

    Attributes:
        hand_qadr: [16] qpos addresses of the hand joints (HAND_JOINTS order).
        hand_act: [16] actuator ids (HAND_JOINTS order).
        dip: per coupled DIP joint (dip qpos address, pip qpos address, equality id or -1).
        palm_body, palm_qadr, palm_dadr: palm body id, its free joint's qpos / qvel address.
        cube_body, cube_qadr, cube_dadr: the same for the cube.
        mocap_body, mocap: the mocap body id and its mocap index.
        goal_site: id of the ``goal`` site.
    """

    hand_qadr: tuple[int, ...]
    hand_act: tuple[int, ...]
    dip: tuple[tuple[int, int, int], ...]
    palm_body: int
    palm_qadr: int
    palm_dadr: int
    cube_body: int
    cube_qadr: int
    cube_dadr: int
    mocap_body: int
    mocap: int
    goal_site: int


def _lookup(m, obj, name: str) -> int:
    if isinstance(m, mujoco.MjModel):
        i = mujoco.mj_name2id(m, obj, name)
    else:
        from mujoco import mjx

        i = mjx.name2id(m, obj, name)
    if i is None or i < 0:
        raise ValueError(f"the scene has no {obj.name[6:].lower()} named {name!r}")
    return int(i)


def _free_joint(m, body: int, name: str) -> tuple[int, int]:
    jnt = int(np.asarray(m.body_jntadr)[body])
    if jnt < 0 or int(np.asarray(m.jnt_type)[jnt]) != int(mujoco.mjtJoint.mjJNT_FREE):
        raise ValueError(f"body {name!r} has no free joint as its first joint")
    return int(np.asarray(m.jnt_qposadr)[jnt]), int(np.asarray(m.jnt_dofadr)[jnt])


def task_ids(m) -> TaskIds:
    """The scene's indices. m: a mujoco.MjModel or an mjx.Model (only static fields are read)."""
    O = mujoco.mjtObj
    qadr = np.asarray(m.jnt_qposadr)
    joints = [_lookup(m, O.mjOBJ_JOINT, n) for n in HAND_JOINTS]
    acts = [_lookup(m, O.mjOBJ_ACTUATOR, n) for n in HAND_JOINTS]
    eq_type, eq_o1, eq_o2 = (np.asarray(m.eq_type), np.asarray(m.eq_obj1id),
                             np.asarray(m.eq_obj2id))
    dips = []
    for finger in FINGERS:
        try:
            dj = _lookup(m, O.mjOBJ_JOINT, f"{finger}_dip")
        except ValueError:
            continue
        pip_name = "thumb_ip" if finger == "thumb" else f"{finger}_pip"
        pj = _lookup(m, O.mjOBJ_JOINT, pip_name)
        eq = [i for i in range(len(eq_type)) if eq_type[i] == int(mujoco.mjtEq.mjEQ_JOINT)
              and eq_o1[i] == dj and eq_o2[i] == pj]
        dips.append((int(qadr[dj]), int(qadr[pj]), eq[0] if eq else -1))
    palm = _lookup(m, O.mjOBJ_BODY, hand_model.PALM_BODY)
    cube = _lookup(m, O.mjOBJ_BODY, hand_model.CUBE_BODY)
    mocap_body = _lookup(m, O.mjOBJ_BODY, hand_model.MOCAP_BODY)
    mocap = int(np.asarray(m.body_mocapid)[mocap_body])
    if mocap < 0:
        raise ValueError(f"body {hand_model.MOCAP_BODY!r} is not a mocap body")
    pq, pd = _free_joint(m, palm, "palm")
    cq, cd = _free_joint(m, cube, "cube")
    return TaskIds(
        hand_qadr=tuple(int(qadr[j]) for j in joints), hand_act=tuple(acts), dip=tuple(dips),
        palm_body=palm, palm_qadr=pq, palm_dadr=pd, cube_body=cube, cube_qadr=cq, cube_dadr=cd,
        mocap_body=mocap_body, mocap=mocap, goal_site=_lookup(m, O.mjOBJ_SITE, hand_model.GOAL_SITE))


def configure_mjmodel(mm: mujoco.MjModel, cfg: EnvConfig) -> mujoco.MjModel:
    """A copy of a C model with cfg's physics settings (timestep, solver and its iterations, the
    MJX contact caps, which mjx.put_model reads from the model's custom numerics)."""
    out = copy.deepcopy(mm)
    out.opt.timestep = cfg.timestep
    if cfg.iterations is not None:
        out.opt.iterations = cfg.iterations
    if cfg.ls_iterations is not None:
        out.opt.ls_iterations = cfg.ls_iterations
    if cfg.solver is not None:
        out.opt.solver = SOLVERS[cfg.solver]
    for name in MJX_CAPS:
        if getattr(cfg, name) is not None:
            i = mujoco.mj_name2id(out, mujoco.mjtObj.mjOBJ_NUMERIC, name)
            if i < 0:
                raise ValueError(f"EnvConfig.{name} is {getattr(cfg, name)} but the scene has no "
                                 f"custom numeric {name!r} to set; expected a scene with one")
            out.numeric_data[out.numeric_adr[i]] = getattr(cfg, name)
    return out


def load_task_mjmodel(cfg: EnvConfig) -> mujoco.MjModel:
    """The scene as a C model, configured per cfg."""
    return configure_mjmodel(hand_model.load_scene_mjmodel(), cfg)


def start_action(m, ids: TaskIds, cfg: EnvConfig) -> jnp.ndarray:
    """[25] the action held at reset: cfg.start_action, else the scene's initial pose (hand qpos0
    clipped to the actuators' control ranges; the mocap body's initial position and rot6d).

    m: a mujoco.MjModel or an mjx.Model (traceable: only array fields are read)."""
    if cfg.start_action is not None:
        return jnp.asarray(cfg.start_action, dtype=jnp.float32)
    q = jnp.asarray(m.qpos0)[jnp.asarray(ids.hand_qadr)]
    rng = jnp.asarray(m.actuator_ctrlrange)[jnp.asarray(ids.hand_act)]
    limited = jnp.asarray(np.asarray(m.actuator_ctrllimited)[list(ids.hand_act)] > 0)
    q = jnp.where(limited, jnp.clip(q, rng[:, 0], rng[:, 1]), q)
    pos = jnp.asarray(m.body_pos)[ids.mocap_body]
    rot6d = quat_to_rot6d(jnp.asarray(m.body_quat)[ids.mocap_body])
    return jnp.concatenate([q, pos, rot6d]).astype(jnp.float32)


def cube_default(m, ids: TaskIds):
    """[7] the cube's pose at qpos0 (position m, quaternion w, x, y, z)."""
    return m.qpos0[ids.cube_qadr:ids.cube_qadr + 7]


def cube_start_region(m, ids: TaskIds, cfg: EnvConfig):
    """(lo [2], hi [2]) m, the xy box where reset samples the cube start."""
    c = jnp.asarray(cube_default(m, ids))[:2]
    r = jnp.asarray(cfg.cube_range, dtype=c.dtype)
    return c - r, c + r
