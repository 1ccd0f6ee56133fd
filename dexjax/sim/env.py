"""The pick-and-place task in MJX, as pure functions (Brax / MuJoCo Playground style).

    m = make_mjx_model(cfg)
    state = reset(m, cfg, key)                  # or cube_pos=[3] for a given cube start
    state = step(m, cfg, state, action)         # action [25], held for cfg.ctrl_dt seconds
    robot_state, object_pose = observe(state)   # [25], [7], noisy per cfg.noise_scale
    episode_metrics(cfg, state)                 # final_dist_m, lifted, success, nan

Every function works on one episode; batch with jax.vmap (``jax.jit(jax.vmap(step, (None, None,
0, 0)))`` with cfg closed over or static). The task's definition (action, measurements, metrics)
is in dexjax.sim.task; the C MuJoCo twin is dexjax.sim.cenv.

Shapes: A = 25 action dims, T control steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from flax import struct
from mujoco import mjx

from dexjax import schema as S
from dexjax.sim import noise
from dexjax.sim.task import (
    EnvConfig,
    TaskIds,
    configure_mjmodel,
    cube_default,
    cube_start_region,
    load_task_mjmodel,
    start_action,
    task_ids,
)
from dexjax.spaces import (
    HAND,
    OBJ_POS,
    OBJ_QUAT,
    WRIST_POS,
    WRIST_ROT6D,
    check_action_shape,
    quat_to_rot6d,
    rot6d_to_quat,
)

__all__ = [
    "EnvConfig",
    "EnvState",
    "episode_metrics",
    "make_mjx_model",
    "measure",
    "observe",
    "reset",
    "rollout",
    "step",
]


@struct.dataclass
class EnvState:
    """One episode's state (a pytree; vmap it for a batch).

    Attributes:
        data: mjx.Data of the scene.
        t: int32 [], control steps taken.
        key: PRNG key of the episode; the observation noise of step t uses fold_in(key, t).
        goal: [3] m, the goal position.
        cube_start: [3] m, the cube's position at reset.
        max_lift: [] m, the largest rise of the cube above its start so far.
        nan: bool [], whether the physics produced a NaN at some step.
        noise_scale: [] factor on the observation noise (traced, so it can be vmapped).
        ids: the scene's static indices.
    """

    data: mjx.Data
    t: jax.Array
    key: jax.Array
    goal: jax.Array
    cube_start: jax.Array
    max_lift: jax.Array
    nan: jax.Array
    noise_scale: jax.Array
    ids: TaskIds = struct.field(pytree_node=False)


def make_mjx_model(cfg: EnvConfig, mj_model: mujoco.MjModel | None = None) -> mjx.Model:
    """The scene on the device, with cfg's timestep and solver settings.

    Args:
        cfg: the task config.
        mj_model: a C model of the scene (default: dexjax.hand.model.load_scene_mjmodel()).
    """
    mm = load_task_mjmodel(cfg) if mj_model is None else configure_mjmodel(mj_model, cfg)
    return mjx.put_model(mm)


def _apply_action(ids: TaskIds, d: mjx.Data, action: jax.Array) -> mjx.Data:
    """Hand joint targets -> ctrl; wrist pose -> mocap (the weld makes the palm follow)."""
    ctrl = d.ctrl.at[jnp.asarray(ids.hand_act)].set(action[HAND])
    mpos = d.mocap_pos.at[ids.mocap].set(action[WRIST_POS])
    mquat = d.mocap_quat.at[ids.mocap].set(rot6d_to_quat(action[WRIST_ROT6D]))
    return d.replace(ctrl=ctrl, mocap_pos=mpos, mocap_quat=mquat)


def _set_pose(m: mjx.Model, ids: TaskIds, qpos: jax.Array, action: jax.Array,
              cube_pose: jax.Array) -> jax.Array:
    """qpos [nq] with the hand at the action's joints (DIPs coupled), the palm at its wrist pose
    and the cube at cube_pose [7]."""
    qpos = qpos.at[jnp.asarray(ids.hand_qadr)].set(action[HAND])
    for dip, pip, eq in ids.dip:
        if eq >= 0:  # joint equality: dip = c0 + c1 pip + c2 pip^2 + ...
            c = m.eq_data[eq, :5]
            p = qpos[pip]
            qpos = qpos.at[dip].set(c[0] + c[1] * p + c[2] * p**2 + c[3] * p**3 + c[4] * p**4)
    qpos = qpos.at[ids.palm_qadr:ids.palm_qadr + 3].set(action[WRIST_POS])
    qpos = qpos.at[ids.palm_qadr + 3:ids.palm_qadr + 7].set(rot6d_to_quat(action[WRIST_ROT6D]))
    return qpos.at[ids.cube_qadr:ids.cube_qadr + 7].set(cube_pose)


def reset(m: mjx.Model, cfg: EnvConfig, key: jax.Array, cube_pos: jax.Array | None = None,
          start: jax.Array | None = None) -> EnvState:
    """A new episode: hand at the start action, cube at rest in the start region.

    Args:
        m: the scene (make_mjx_model).
        cfg: the task config.
        key: PRNG key of the episode (cube start, when not given, and observation noise).
        cube_pos: [3] m, the cube's start position; None = uniform in cfg's start region at the
            scene's resting height.
        start: [25] the start action (traced, so it can be vmapped, e.g. each demo's own first
            action); None = cfg.start_action or the scene's initial pose.

    Returns:
        The episode's state at t = 0 (positions and kinematics set, velocities zero).
    """
    ids = task_ids(m)
    key, sub = jax.random.split(key)
    cube0 = cube_default(m, ids)
    if cube_pos is None:
        lo, hi = cube_start_region(m, ids, cfg)
        xy = jax.random.uniform(sub, (2,), minval=lo, maxval=hi)
        cube_pos = jnp.concatenate([xy, cube0[2:3]])
    cube_pose = jnp.concatenate([jnp.asarray(cube_pos, cube0.dtype), cube0[OBJ_QUAT]])
    action = start_action(m, ids, cfg) if start is None else jnp.asarray(start, jnp.float32)
    d = mjx.make_data(m)
    d = d.replace(qpos=_set_pose(m, ids, d.qpos, action, cube_pose))
    d = _apply_action(ids, d, action)
    # Kinematics only (site and body poses): mjx.step recomputes everything else from qpos and
    # qvel, and a full mjx.forward here would double the compile time of a reset + rollout.
    d = mjx.kinematics(m, d)
    goal = (jnp.asarray(cfg.goal_pos, jnp.float32) if cfg.goal_pos is not None
            else d.site_xpos[ids.goal_site])
    return EnvState(data=d, t=jnp.int32(0), key=key, goal=goal, cube_start=cube_pose[OBJ_POS],
                    max_lift=jnp.zeros((), d.qpos.dtype), nan=jnp.bool_(False),
                    noise_scale=jnp.float32(cfg.noise_scale), ids=ids)


def step(m: mjx.Model, cfg: EnvConfig, state: EnvState, action: jax.Array) -> EnvState:
    """Hold ``action`` [25] for cfg.ctrl_dt seconds (cfg.substeps physics steps)."""
    check_action_shape(action)
    d = _apply_action(state.ids, state.data, action)
    d = jax.lax.fori_loop(0, cfg.substeps, lambda _, x: mjx.step(m, x), d)
    cube = d.qpos[state.ids.cube_qadr:state.ids.cube_qadr + 3]
    nan = state.nan | ~jnp.all(jnp.isfinite(d.qpos)) | ~jnp.all(jnp.isfinite(d.qvel))
    lift = jnp.where(jnp.isfinite(cube[2]), cube[2] - state.cube_start[2], -jnp.inf)
    return state.replace(data=d, t=state.t + 1, max_lift=jnp.maximum(state.max_lift, lift),
                         nan=nan)


def measure(state: EnvState) -> tuple[jax.Array, jax.Array]:
    """Clean measurements: (robot_state [25], object_pose [7]), see dexjax.sim.task."""
    ids, q = state.ids, state.data.qpos
    palm = q[ids.palm_qadr:ids.palm_qadr + 7]
    robot = jnp.concatenate([q[jnp.asarray(ids.hand_qadr)], palm[:3], quat_to_rot6d(palm[3:])])
    return robot, q[ids.cube_qadr:ids.cube_qadr + 7]


def observe(state: EnvState) -> tuple[jax.Array, jax.Array]:
    """Noisy measurements (robot_state [25], object_pose [7]): noise of scale state.noise_scale
    drawn from fold_in(state.key, state.t), so it is fixed for a step and new every step."""
    robot, obj = measure(state)
    eps = noise.draw_jax(jax.random.fold_in(state.key, state.t)).astype(robot.dtype)
    return noise.apply_noise(jnp, robot, obj, eps, state.noise_scale)


def episode_metrics(cfg: EnvConfig, state: EnvState) -> dict[str, jax.Array]:
    """S.FINAL_DIST (m, cube to goal), S.LIFTED, S.SUCCESS and S.NAN of the episode so far."""
    cube = state.data.qpos[state.ids.cube_qadr:state.ids.cube_qadr + 3]
    dist = jnp.linalg.norm(cube - state.goal)
    lifted = state.max_lift > cfg.lift_height
    success = (dist < cfg.success_threshold) & lifted & ~state.nan
    return {S.FINAL_DIST: dist, S.LIFTED: lifted, S.SUCCESS: success, S.NAN: state.nan}


def rollout(m: mjx.Model, cfg: EnvConfig, state: EnvState, actions: jax.Array
            ) -> tuple[EnvState, tuple[jax.Array, jax.Array]]:
    """Replay actions [T, 25] open loop (lax.scan).

    Returns:
        (final state, (robot_state [T, 25], object_pose [T, 7])): clean measurements before each
        action (what a policy sees when it picks that action), as in CEnv.replay.
    """
    def body(s, a):
        return step(m, cfg, s, a), measure(s)

    return jax.lax.scan(body, state, actions)
