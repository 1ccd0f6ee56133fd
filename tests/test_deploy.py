"""Franka kinematics and IK against analytic cases, finite differences and round trips; the
fixed-rate clock against a fake clock."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dexjax.deploy import franka
from dexjax.deploy.interface import FixedRate


def test_flange_at_zero_pose_is_the_published_one():
    """At q = 0 the links stack up: x = a7 = 0.088 m, z = d1 + d3 + d5 - d_flange = 0.926 m, and
    the flange's z axis points down."""
    with jax.enable_x64(True):
        t = np.asarray(franka.flange_pose(jnp.zeros(7)))
    np.testing.assert_allclose(t[:3, 3], [0.088, 0.0, 0.926], atol=1e-12)
    np.testing.assert_allclose(t[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)


def test_jacobian_matches_finite_differences():
    with jax.enable_x64(True):
        q = jnp.asarray(franka.Q_NEUTRAL) + 0.1
        mount = franka.ArmMount()
        jac = np.asarray(franka.arm_jacobian(q, mount))
        eps = 1e-6
        fd = np.stack([(np.asarray(franka.palm_pose(q.at[i].add(eps), mount)[:3, 3])
                        - np.asarray(franka.palm_pose(q.at[i].add(-eps), mount)[:3, 3])) / (2 * eps)
                       for i in range(7)], axis=1)
    np.testing.assert_allclose(jac, fd, atol=1e-8)


def test_ik_round_trip_on_reachable_poses():
    """Targets made by FK of random in-limit joint angles near the neutral pose are reached to
    0.1 mm and 0.01 rad from a warm start at the neutral pose."""
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(franka.LOWER), np.asarray(franka.UPPER)
    qs = np.clip(np.asarray(franka.Q_NEUTRAL) + rng.uniform(-0.4, 0.4, (32, 7)), lo, hi)
    mount = franka.ArmMount()
    targets = jax.vmap(lambda q: franka.palm_pose(q, mount))(jnp.asarray(qs, jnp.float32))
    q0 = jnp.asarray(franka.Q_NEUTRAL, jnp.float32)
    res = jax.jit(jax.vmap(lambda t: franka.solve_arm_ik(t, q0, mount)))(targets)
    reached = jax.vmap(lambda q: franka.palm_pose(q, mount))(res.x)
    pos_err = np.linalg.norm(np.asarray(reached[:, :3, 3] - targets[:, :3, 3]), axis=-1)
    assert np.max(pos_err) < 1e-4
    rot_err = np.asarray(jnp.linalg.norm(reached[:, :3, :3] - targets[:, :3, :3], axis=(-1, -2)))
    assert np.max(rot_err) < 1e-2
    assert np.all(np.asarray(res.x) >= lo - 1e-6) and np.all(np.asarray(res.x) <= hi + 1e-6)


def test_unreachable_target_stays_in_limits_and_reports_residual():
    far = jnp.eye(4).at[:3, 3].set(jnp.asarray([2.0, 0.0, 0.5]))
    res = franka.solve_arm_ik(far, jnp.asarray(franka.Q_NEUTRAL, jnp.float32))
    assert float(jnp.linalg.norm(res.residual[:3])) > 0.5  # 2 m away: about 1 m short
    assert np.all(np.asarray(res.x) <= np.asarray(franka.UPPER) + 1e-6)


def test_mount_validation():
    with pytest.raises(ValueError, match="flange_to_palm"):
        franka.ArmMount(flange_to_palm=((2, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1)))


def test_fixed_rate_sleeps_to_the_period_and_counts_overruns():
    now = [0.0]
    slept = []
    clock = lambda: now[0]  # noqa: E731

    def sleep(dt):
        slept.append(dt)
        now[0] += dt

    rate = FixedRate(10.0, clock=clock, sleep=sleep)
    rate.wait()  # starts the clock
    now[0] += 0.03
    rate.wait()
    assert slept == [pytest.approx(0.07)]
    now[0] += 0.25  # a step that took 2.5 periods
    rate.wait()
    assert rate.overruns == 1
    with pytest.raises(ValueError, match="positive"):
        FixedRate(0.0)


def _reachable_mount(start_action: np.ndarray) -> franka.ArmMount:
    """An arm base placed so the palm's start pose is the flange pose at the neutral joints."""
    from dexjax.deploy.loop import action_to_palm_transform

    with jax.enable_x64(True):
        flange = np.asarray(franka.flange_pose(jnp.asarray(franka.Q_NEUTRAL)))
    palm = action_to_palm_transform(start_action)
    return franka.ArmMount(world_to_base=tuple(map(tuple, palm @ np.linalg.inv(flange))))


def test_deploy_loop_on_the_simulated_robot_tracks_the_commanded_wrist():
    """A hand-made plan (the start pose, the wrist moving 2 cm a chunk) runs through Algorithm 1
    in real-robot mode, arm IK and the simulated robot: every arm command's FK puts the palm where
    the action asked (an independent check of IK + mount), with no IK failure."""
    from dexjax.deploy.interface import FixedRate
    from dexjax.deploy.loop import DeployConfig, SimRobot, run_policy_on_robot
    from dexjax.models.policy import PolicyConfig
    from dexjax.sim.cenv import CEnv
    from dexjax.sim.task import EnvConfig

    env = CEnv(EnvConfig(noise_scale=0.0))
    env.reset(seed=0)
    start = np.asarray(env.measure()[0], np.float32)
    mount = _reachable_mount(start)
    pcfg = PolicyConfig(past_len=2, shift=1, chunk_len=4, execute=2)
    plans = []

    def plan(buffer, obj, pad):
        tau = np.repeat(buffer[-1][None], pcfg.chunk_len, axis=0).copy()
        tau[:, 17] += 0.02 / pcfg.execute  # wrist y moves 2 cm over a plan
        plans.append(tau)
        return tau

    robot = SimRobot(env, mount)
    now = [0.0]
    rate = FixedRate(30.0, clock=lambda: now[0], sleep=lambda dt: now.__setitem__(0, now[0] + dt))
    cfg = DeployConfig(num_steps=6, mount=mount)
    out = run_policy_on_robot(pcfg, plan, robot, cfg, start, rate=rate)
    assert out["ik_failures"] == 0 and out["overruns"] == 0
    assert len(robot.commands) == 6
    for (hand_q, arm_q), action in zip(robot.commands, out["actions"]):
        with jax.enable_x64(True):
            t = np.asarray(franka.palm_pose(jnp.asarray(arm_q, jnp.float64), mount))
        np.testing.assert_allclose(t[:3, 3], action[16:19], atol=1e-3)
        np.testing.assert_allclose(hand_q, action[:16])
    # real-robot mode: the state fed back is the command
    np.testing.assert_allclose(out["states"], out["actions"])
