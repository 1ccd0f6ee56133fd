"""An independent replay of 25-D actions in the scene, C MuJoCo and MJX: the reference that the
task's environments (dexjax.sim.cenv, dexjax.sim.env) are checked against, written separately
from them (its own ids, its own initial state through dexjax.hand.kinematics.hinge_values, ctrl
clipped to the actuators' ranges). Used by tests only.

The wrist part of each action is applied through the mocap body (``mocap_pos`` / ``mocap_quat``),
the hand part through the 16 position actuators; ``1 / (fps * timestep)`` physics steps per action.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from dexjax import spaces
from dexjax.hand import model as hand_model
from dexjax.hand.kinematics import hinge_values, load_hand


def _substeps(m: mujoco.MjModel, fps: float) -> int:
    n = 1.0 / (fps * m.opt.timestep)
    if abs(n - round(n)) > 1e-6:
        raise ValueError(f"1 / (fps * timestep) = {n}; expected an integer number of substeps")
    return round(n)


def _scene_ids(m: mujoco.MjModel) -> dict[str, np.ndarray | int]:
    act = np.array([m.actuator(n).id for n in spaces.HAND_JOINTS])
    mocap = int(m.body_mocapid[m.body(hand_model.MOCAP_BODY).id])
    cube_q = int(m.jnt_qposadr[m.joint(hand_model.CUBE_JOINT).id])
    palm_q = int(m.jnt_qposadr[m.joint(hand_model.PALM_JOINT).id])
    return {"act": act, "mocap": mocap, "cube_q": cube_q, "palm_q": palm_q}


def initial_state_mujoco(m: mujoco.MjModel, action0: np.ndarray, cube_pos: np.ndarray):
    """MjData with the cube at cube_pos (upright) and the hand at action0 (joints and wrist)."""
    ids = _scene_ids(m)
    d = mujoco.MjData(m)
    action0 = np.asarray(action0, dtype=np.float64)
    quat = np.asarray(spaces.rot6d_to_quat(action0[spaces.WRIST_ROT6D]), dtype=np.float64)
    d.qpos[ids["cube_q"] : ids["cube_q"] + 7] = [*cube_pos, 1.0, 0.0, 0.0, 0.0]
    d.qpos[ids["palm_q"] : ids["palm_q"] + 7] = [*action0[spaces.WRIST_POS], *quat]
    for name, value in hinge_values(load_hand(m), action0[spaces.HAND]).items():
        d.joint(name).qpos = float(value)
    _apply_mujoco(m, d, ids, action0)
    mujoco.mj_forward(m, d)
    return d


def _apply_mujoco(m, d, ids, action):
    lo, hi = m.actuator_ctrlrange[ids["act"]].T
    d.ctrl[ids["act"]] = np.clip(action[spaces.HAND], lo, hi)
    d.mocap_pos[ids["mocap"]] = action[spaces.WRIST_POS]
    d.mocap_quat[ids["mocap"]] = np.asarray(spaces.rot6d_to_quat(action[spaces.WRIST_ROT6D]))


def play_mujoco(m: mujoco.MjModel, d: mujoco.MjData, actions: np.ndarray, fps: float = 30.0):
    """Play actions open loop on ``d`` (advanced in place), ``1 / (fps * timestep)`` steps each.

    Args:
        m: the scene model (load_scene_mjmodel()).
        d: its state, e.g. from :func:`initial_state_mujoco`.
        actions: [T, 25] actions at ``fps``.

    Returns:
        (cube_pos [T, 3] m after each action, qpos [T, nq]).
    """
    actions = np.asarray(actions, dtype=np.float64)
    spaces.check_action_shape(actions, "actions")
    n_sub = _substeps(m, fps)
    ids = _scene_ids(m)
    cube, qpos = [], []
    for a in actions:
        _apply_mujoco(m, d, ids, a)
        mujoco.mj_step(m, d, nstep=n_sub)
        cube.append(d.qpos[ids["cube_q"] : ids["cube_q"] + 3].copy())
        qpos.append(d.qpos.copy())
    return np.array(cube), np.array(qpos)


def rollout_mujoco(m: mujoco.MjModel, actions: np.ndarray, cube_pos: np.ndarray, fps: float = 30.0):
    """Play actions open loop in C MuJoCo from the first action's pose, the cube at cube_pos [3] m.

    Returns:
        (cube_pos [T, 3] m after each action, qpos [T, nq]).
    """
    actions = np.asarray(actions, dtype=np.float64)
    spaces.check_action_shape(actions, "actions")
    d = initial_state_mujoco(m, actions[0], np.asarray(cube_pos, dtype=np.float64))
    return play_mujoco(m, d, actions, fps)


def initial_states_mjx(m: mujoco.MjModel, actions0: np.ndarray, cube_pos: np.ndarray):
    """A batch of mjx.Data (leading axis B) from first actions [B, 25] and cube starts [B, 3] m."""
    ds = [
        mjx.put_data(m, initial_state_mujoco(m, a, c))
        for a, c in zip(np.asarray(actions0), np.asarray(cube_pos))
    ]
    return jax.tree.map(lambda *x: jnp.stack(x), *ds)


def make_rollout_mjx(m: mujoco.MjModel, fps: float = 30.0):
    """A jit-able MJX rollout of actions from an initial MjData, for checking the script in MJX.

    Returns:
        (mx, rollout) where mx is the mjx.Model and ``rollout(mx, d0, actions [T, 25]) ->
        (cube_pos [T, 3], qpos [T, nq])`` plays the actions open loop (a lax.scan over frames,
        ``substeps`` physics steps each). Build d0 with
        ``mjx.put_data(m, initial_state_mujoco(...))``; vmap over d0 and actions for a batch.
    """
    n_sub = _substeps(m, fps)
    ids = _scene_ids(m)
    act = jnp.asarray(ids["act"])
    lo = jnp.asarray(m.actuator_ctrlrange[ids["act"], 0])
    hi = jnp.asarray(m.actuator_ctrlrange[ids["act"], 1])
    mx = mjx.put_model(m)
    cq = ids["cube_q"]

    def rollout(mx, d0, actions):
        def frame(d, a):
            d = d.replace(
                ctrl=d.ctrl.at[act].set(jnp.clip(a[spaces.HAND], lo, hi)),
                mocap_pos=d.mocap_pos.at[ids["mocap"]].set(a[spaces.WRIST_POS]),
                mocap_quat=d.mocap_quat.at[ids["mocap"]].set(
                    spaces.rot6d_to_quat(a[spaces.WRIST_ROT6D])
                ),
            )
            d = jax.lax.fori_loop(0, n_sub, lambda _, dd: mjx.step(mx, dd), d)
            return d, (d.qpos[cq : cq + 3], d.qpos)

        _, (cube, qpos) = jax.lax.scan(frame, d0, actions)
        return cube, qpos

    return mx, rollout
