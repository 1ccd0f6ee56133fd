"""Running a trained policy on a robot: Algorithm 1 in real-robot mode at a fixed rate.

The loop is dexjax.evaluate.rollout.rollout_python, the same code that evaluates on C MuJoCo,
over ``RobotEnv``: an adapter that turns each 25-D action into a hand command plus arm joint
targets (the wrist pose through Franka IK, warm-started from the previous solution), paces the
steps at the control rate and reads the object pose from the robot's tracker. The commanded actions
are fed back as the robot state (the Faive hand has no joint encoders; FACTS.md 1).

``SimRobot`` implements dexjax.deploy.interface.Robot on the C MuJoCo task, so a deployment can be
dry-run end to end (IK, pacing, commands) before it touches hardware.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from dexjax import spaces
from dexjax.deploy import franka
from dexjax.deploy.interface import FixedRate, Robot
from dexjax.evaluate.rollout import DEFAULT_BLEND, check_blend, rollout_python


@dataclasses.dataclass(frozen=True)
class DeployConfig:
    """Attributes:
        rate_hz: control rate (the demos' 30 fps).
        num_steps: steps to run.
        mount: where the palm sits on the flange and the arm base in the world.
        max_ik_error_m: an IK solution farther than this from the wrist target is not sent; the
            previous arm command is held and the step is counted in ``ik_failures``.
        blend: how a plan's actions meet the previous plan's (dexjax.evaluate.EvalConfig.blend;
            deploy as the policy was evaluated).
    """

    rate_hz: float = 30.0
    num_steps: int = 300
    mount: franka.ArmMount = franka.ArmMount()
    max_ik_error_m: float = 0.005
    blend: str = DEFAULT_BLEND

    def __post_init__(self):
        check_blend(self.blend, "DeployConfig.blend")
        if not self.rate_hz > 0 or self.num_steps < 1 or not self.max_ik_error_m > 0:
            raise ValueError(f"DeployConfig: rate_hz {self.rate_hz}, num_steps {self.num_steps}, "
                             f"max_ik_error_m {self.max_ik_error_m}; expected all > 0")


def action_to_palm_transform(action: np.ndarray) -> np.ndarray:
    """25-D action -> the palm's world transform [4, 4] (rotation from rot6d, position in m)."""
    _, pos, rot = spaces.split_action(jnp.asarray(action))
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = np.asarray(rot), np.asarray(pos)
    return t


class RobotEnv:
    """An env with ``step(action)`` / ``observe()`` (the interface rollout_python drives) over a
    ``Robot``. Tracks the last command as the robot state (real-robot mode)."""

    def __init__(self, robot: Robot, cfg: DeployConfig, first_action: np.ndarray,
                 q_arm0: np.ndarray = np.asarray(franka.Q_NEUTRAL), rate: FixedRate | None = None):
        self.robot, self.cfg = robot, cfg
        self.rate = FixedRate(cfg.rate_hz) if rate is None else rate
        self.q_arm = np.asarray(q_arm0, np.float32)
        self.last_action = np.asarray(first_action, np.float32)
        self.ik_failures = 0
        self._ik = jax.jit(lambda tgt, q0: franka.solve_arm_ik(tgt, q0, cfg.mount))

    def step(self, action: np.ndarray) -> None:
        action = np.asarray(action, np.float32)
        target = jnp.asarray(action_to_palm_transform(action), jnp.float32)
        res = self._ik(target, jnp.asarray(self.q_arm))
        err = float(jnp.linalg.norm(res.residual[:3]))
        if np.isfinite(err) and err <= self.cfg.max_ik_error_m:
            self.q_arm = np.asarray(res.x)
        else:
            self.ik_failures += 1
        self.rate.wait()
        self.robot.command(action[spaces.HAND], self.q_arm)
        self.last_action = action

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        return self.last_action, np.asarray(self.robot.object_pose(), np.float32)


def run_policy_on_robot(policy_cfg, plan_fn: Callable, robot: Robot, cfg: DeployConfig,
                        first_action: np.ndarray, **env_kw) -> dict:
    """Run Algorithm 1 on ``robot`` for cfg.num_steps steps; always closes the robot.

    Returns rollout_python's arrays plus ``ik_failures`` and ``overruns`` (steps that missed
    their deadline)."""
    env = RobotEnv(robot, cfg, first_action, **env_kw)
    try:
        out = rollout_python(policy_cfg, plan_fn, env, cfg.num_steps, real_robot=True,
                             blend=cfg.blend)
    finally:
        robot.close()
    return {**out, "ik_failures": env.ik_failures, "overruns": env.rate.overruns}


class SimRobot:
    """``Robot`` on the C MuJoCo task: arm joint targets go through Franka FK to the palm pose
    the simulated floating wrist follows; hand targets go to the hand actuators."""

    def __init__(self, env, mount: franka.ArmMount = franka.ArmMount()):
        self.env, self.mount = env, mount
        self._fk = jax.jit(lambda q: franka.palm_pose(q, mount))
        self.commands: list[tuple[np.ndarray, np.ndarray]] = []

    def command(self, hand_q: np.ndarray, arm_q: np.ndarray) -> None:
        t = np.asarray(self._fk(jnp.asarray(arm_q, jnp.float32)))
        action = spaces.make_action(np.asarray(hand_q, float), t[:3, 3], t[:3, :3], xp=np)
        self.commands.append((np.asarray(hand_q), np.asarray(arm_q)))
        self.env.step(action)

    def object_pose(self) -> np.ndarray:
        return np.asarray(self.env.observe()[1])

    def close(self) -> None:
        pass
