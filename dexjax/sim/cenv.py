"""The pick-and-place task on C MuJoCo (numpy): the CPU twin of dexjax.sim.env.

Same scene, same action and measurement definitions (dexjax.sim.task), same noise arithmetic
(dexjax.sim.noise) with draws from a numpy Generator seeded per episode, same metrics.

    env = CEnv(cfg)
    env.reset(seed, cube_pos=None)
    env.step(action)                  # [25], held for cfg.ctrl_dt seconds
    robot_state, object_pose = env.observe()
    env.metrics()                     # final_dist_m, lifted, success, nan
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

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
from dexjax.spaces import HAND, OBJ_QUAT, WRIST_POS, WRIST_ROT6D, quat_to_rot6d, rot6d_to_quat

__all__ = ["CEnv"]


class CEnv:
    """One episode at a time on C MuJoCo.

    Args:
        cfg: the task config.
        mj_model: a C model of the scene (default: dexjax.hand.model.load_scene_mjmodel()).
        noise_mask: [3] factors on ``cfg.noise_scale`` per noise component (dexjax.sim.noise.
            COMPONENTS order: joint angles, positions, orientations; 1 = as configured, 0 = no
            noise on that component), e.g. ``noise.component_scale(1.0, "pos")``; public and
            settable between episodes (``self.noise_mask``). The per-step draws do not depend
            on it.
    """

    def __init__(self, cfg: EnvConfig = EnvConfig(), mj_model: mujoco.MjModel | None = None,
                 noise_mask: Sequence[float] = (1.0, 1.0, 1.0)):
        self.cfg = cfg
        self.noise_mask = np.asarray(noise_mask, float)
        self.model = load_task_mjmodel(cfg) if mj_model is None else configure_mjmodel(
            mj_model, cfg)
        self.data = mujoco.MjData(self.model)
        self.ids: TaskIds = task_ids(self.model)
        self._hand_qadr = np.asarray(self.ids.hand_qadr)
        self._hand_act = np.asarray(self.ids.hand_act)
        self._start = np.asarray(start_action(self.model, self.ids, cfg), float)
        self.cube_rest = np.asarray(cube_default(self.model, self.ids), float)
        self.start_region = tuple(np.asarray(r, float) for r in cube_start_region(
            self.model, self.ids, cfg))
        # cube_rest: [7] the scene's cube pose; start_region: (lo [2], hi [2]) m, cube starts.
        self.t = 0
        self._rng = np.random.default_rng(0)
        self._eps = np.zeros(noise.NUM_NOISE)
        self.goal = np.zeros(3)
        self.cube_start = np.zeros(3)
        self.max_lift = 0.0
        self.nan = False

    def _apply_action(self, action: np.ndarray) -> None:
        d, ids = self.data, self.ids
        d.ctrl[self._hand_act] = action[HAND]
        d.mocap_pos[ids.mocap] = action[WRIST_POS]
        d.mocap_quat[ids.mocap] = rot6d_to_quat(action[WRIST_ROT6D], xp=np)

    def reset(self, seed: int, cube_pos: np.ndarray | None = None,
              start: np.ndarray | None = None) -> None:
        """A new episode.

        Args:
            seed: seeds the episode's numpy Generator (cube start when not given, noise).
            cube_pos: [3] m, the cube's start position; None = uniform in the start region at
                the scene's resting height.
            start: [25] the start action; None = cfg's (or the scene's) start action.
        """
        m, d, ids = self.model, self.data, self.ids
        self._rng = np.random.default_rng(seed)
        if cube_pos is None:
            xy = self._rng.uniform(self.start_region[0], self.start_region[1])
            cube_pos = np.concatenate([xy, self.cube_rest[2:3]])
        action = self._start if start is None else np.asarray(start, float)
        if action.shape != (25,) or not np.all(np.isfinite(action)):
            raise ValueError(f"start action has shape {action.shape} or non-finite values; "
                             "expected a finite [25]")
        mujoco.mj_resetData(m, d)
        d.qpos[self._hand_qadr] = action[HAND]
        for dip, pip, eq in ids.dip:
            if eq >= 0:
                c = m.eq_data[eq, :5]
                p = d.qpos[pip]
                d.qpos[dip] = c[0] + c[1] * p + c[2] * p**2 + c[3] * p**3 + c[4] * p**4
        d.qpos[ids.palm_qadr:ids.palm_qadr + 3] = action[WRIST_POS]
        d.qpos[ids.palm_qadr + 3:ids.palm_qadr + 7] = rot6d_to_quat(action[WRIST_ROT6D], xp=np)
        d.qpos[ids.cube_qadr:ids.cube_qadr + 3] = cube_pos
        d.qpos[ids.cube_qadr + 3:ids.cube_qadr + 7] = self.cube_rest[OBJ_QUAT]
        self._apply_action(action)
        mujoco.mj_forward(m, d)
        self.goal = (np.asarray(self.cfg.goal_pos, float) if self.cfg.goal_pos is not None
                     else d.site_xpos[ids.goal_site].copy())
        self.cube_start = np.asarray(cube_pos, float).copy()
        self.t, self.max_lift, self.nan = 0, 0.0, False
        self._eps = noise.draw_numpy(self._rng)

    def step(self, action: np.ndarray) -> None:
        """Hold ``action`` [25] for cfg.ctrl_dt seconds (cfg.substeps physics steps)."""
        action = np.asarray(action, float)
        if action.shape != (25,):
            raise ValueError(f"action has shape {action.shape}; expected [25]")
        self._apply_action(action)
        mujoco.mj_step(self.model, self.data, nstep=self.cfg.substeps)
        d = self.data
        # C MuJoCo resets the state itself when the accelerations blow up (a warning, no NaN
        # left behind); MJX propagates the NaN. Both count as NaN.
        bad = d.warning[int(mujoco.mjtWarning.mjWARN_BADQACC)].number > 0
        if bad or not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            self.nan = True
        z = d.qpos[self.ids.cube_qadr + 2]
        if np.isfinite(z):
            self.max_lift = max(self.max_lift, float(z - self.cube_start[2]))
        self.t += 1
        self._eps = noise.draw_numpy(self._rng)

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        """Clean measurements: (robot_state [25], object_pose [7]), see dexjax.sim.task."""
        q, ids = self.data.qpos, self.ids
        palm = q[ids.palm_qadr:ids.palm_qadr + 7]
        robot = np.concatenate([q[self._hand_qadr], palm[:3], quat_to_rot6d(palm[3:], xp=np)])
        return robot, q[ids.cube_qadr:ids.cube_qadr + 7].copy()

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        """Noisy measurements (robot_state [25], object_pose [7]) at scale cfg.noise_scale times
        ``noise_mask`` per component; the draw is fixed for a step and new every step."""
        robot, obj = self.measure()
        scale = self.cfg.noise_scale * self.noise_mask
        return noise.apply_noise(np, robot, obj, self._eps, scale)

    def metrics(self) -> dict[str, float | bool]:
        """S.FINAL_DIST (m, cube to goal), S.LIFTED, S.SUCCESS and S.NAN of the episode so far."""
        cube = self.data.qpos[self.ids.cube_qadr:self.ids.cube_qadr + 3]
        dist = float(np.linalg.norm(cube - self.goal))
        lifted = self.max_lift > self.cfg.lift_height
        success = bool(dist < self.cfg.success_threshold and lifted and not self.nan)
        return {S.FINAL_DIST: dist, S.LIFTED: bool(lifted), S.SUCCESS: success, S.NAN: self.nan}

    def replay(self, actions: np.ndarray, seed: int = 0, cube_pos: np.ndarray | None = None,
               start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
        """Reset, then replay actions [T, 25] open loop.

        Returns:
            (robot_state [T, 25], object_pose [T, 7]) clean measurements before each action
            (what a policy sees when it picks that action), and the episode's final metrics
            (``measure()`` then gives the final state).
        """
        self.reset(seed, cube_pos=cube_pos, start=start)
        actions = np.asarray(actions, float)
        robot = np.zeros((len(actions), 25))
        obj = np.zeros((len(actions), 7))
        for i, a in enumerate(actions):
            robot[i], obj[i] = self.measure()
            self.step(a)
        return robot, obj, self.metrics()
