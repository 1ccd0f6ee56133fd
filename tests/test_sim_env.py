"""The MJX task (dexjax.sim.env) against its C MuJoCo twin (dexjax.sim.cenv).

MJX compiles slowly on a CPU: one module-scoped, vmapped reset + rollout program over 2 worlds
and a few steps serves every default test. The full-demo replay comparison is marked slow.

Tolerance of the short replay: the first steps of the scripted grasp move the hand through free
space with the cube resting on the table; MJX (float32) and C MuJoCo (float64) integrate the
same equations, so the hand and cube agree to float32 round-off accumulated over 96 physics
steps, far below 1 mm (we allow 0.5 mm on positions and 5 mrad on joints).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dexjax import schema as S
from dexjax.sim import env as E
from dexjax.sim.cenv import CEnv
from dexjax.sim.scripted import scripted_grasp

STEPS = 12
CUBES = np.array([[0.01, -0.01, 0.05], [-0.02, 0.02, 0.05]])


@pytest.fixture(scope="module")
def compiled():
    cfg = E.EnvConfig(noise_scale=1.0)
    m = E.make_mjx_model(cfg)

    def run(key, cube_pos, actions):
        s0 = E.reset(m, cfg, key, cube_pos=cube_pos, start=actions[0])
        s, (robot, obj) = E.rollout(m, cfg, s0, actions)
        return s0, s, robot, obj, E.observe(s), E.episode_metrics(cfg, s)

    fn = jax.jit(jax.vmap(run))
    actions = np.stack([np.asarray(scripted_grasp(c), np.float32)[:STEPS] for c in CUBES])
    keys = jax.random.split(jax.random.PRNGKey(0), len(CUBES))
    out = jax.device_get(fn(keys, jnp.asarray(CUBES, jnp.float32), jnp.asarray(actions)))
    return cfg, m, actions, out


def test_mjx_matches_c_on_replayed_actions(compiled):
    cfg, _, actions, (s0, s, robot, obj, _, metrics) = compiled
    env = CEnv(cfg)
    for b in range(len(CUBES)):
        r_c, o_c, m_c = env.replay(actions[b], cube_pos=CUBES[b], start=actions[b][0])
        final_c = env.measure()
        np.testing.assert_allclose(obj[b][:, :3], o_c[:, :3], atol=5e-4)
        np.testing.assert_allclose(robot[b][:, 16:19], r_c[:, 16:19], atol=5e-4)
        np.testing.assert_allclose(robot[b][:, :16], r_c[:, :16], atol=5e-3)
        np.testing.assert_allclose(np.asarray(s.data.qpos[b][27:30]), final_c[1][:3], atol=5e-4)
        assert bool(metrics[S.LIFTED][b]) == m_c[S.LIFTED]
        assert float(metrics[S.FINAL_DIST][b]) == pytest.approx(m_c[S.FINAL_DIST], abs=5e-4)
        assert not bool(metrics[S.NAN][b])


def test_reset_state(compiled):
    cfg, _, actions, (s0, *_rest) = compiled
    env = CEnv(cfg)
    for b in range(len(CUBES)):
        env.reset(0, cube_pos=CUBES[b], start=actions[b][0])
        r_c, o_c = env.measure()
        qpos = np.asarray(s0.data.qpos[b])
        np.testing.assert_allclose(qpos, env.data.qpos, atol=1e-6)
        np.testing.assert_allclose(s0.goal[b], env.goal, atol=1e-6)
        assert int(s0.t[b]) == 0


def test_observation_noise(compiled):
    """observe() = measure() plus noise of the paper's size, different per world."""
    cfg, _, _, (_, s, robot, obj, (noisy_r, noisy_o), _) = compiled
    clean_r = np.asarray(jax.vmap(E.measure)(s)[0])
    diff = noisy_r - clean_r
    assert np.all(np.abs(diff[:, :16]) < np.radians(2) * 6)
    assert np.all(np.abs(diff[:, :16]) > 0)
    assert not np.allclose(diff[0], diff[1])
    q = noisy_o[:, 3:]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)


def test_bad_action_shape():
    with pytest.raises(ValueError, match="action has shape"):
        E.step(None, E.EnvConfig(), None, jnp.zeros(24))


def replay_demos_both_backends(directory):
    """Final cube positions [n, 3] of every demo of a dataset replayed open loop in MJX (one
    vmapped program) and in C MuJoCo, from each demo's first action and recorded cube start."""
    from dexjax.sim.demos import load_demos, task_config

    demos, index = load_demos(directory, include_failed=True)
    cfg = task_config(index)
    m = E.make_mjx_model(cfg)
    acts = jnp.asarray(np.stack([d.actions for d in demos]), jnp.float32)
    cubes = jnp.asarray(np.stack([d.object_pose[0, :3] for d in demos]), jnp.float32)

    def run(key, cube, a):
        s = E.reset(m, cfg, key, cube_pos=cube, start=a[0])
        s, _ = E.rollout(m, cfg, s, a)
        return s.data.qpos[s.ids.cube_qadr:s.ids.cube_qadr + 3], E.episode_metrics(cfg, s)

    keys = jax.random.split(jax.random.PRNGKey(0), len(demos))
    final_mjx, met_mjx = jax.device_get(jax.jit(jax.vmap(run))(keys, cubes, acts))
    env = CEnv(cfg)
    final_c, met_c = [], []
    for d in demos:
        _, _, mc = env.replay(d.actions, cube_pos=d.object_pose[0, :3], start=d.actions[0])
        final_c.append(env.measure()[1][:3])
        met_c.append(mc)
    return np.asarray(final_mjx), met_mjx, np.stack(final_c), met_c


MJX_C_TOL = 0.02
"""m, accepted distance between the MJX and C MuJoCo final cube positions of a replayed demo.

Why 2 cm: the replay is contact-rich (fingers hooked under the handle, lift, carry, set down,
fingers sliding out), and the two backends differ in float precision (32 vs 64 bit) and in their
collision code (MJX's capsule/box routines and contact caps vs C MuJoCo's), so their trajectories
separate at every contact event; the same demo replayed in C MuJoCo ends within validate_tol =
3 cm of its recording. A backend difference below 2 cm is thus smaller than the spread the
validation already accepts and below the task's 5 cm success threshold, so a policy evaluated in
MJX is scored as it would be in C MuJoCo."""


@pytest.mark.slow
def test_mjx_and_c_replays_of_demos_end_together(tmp_path):
    from dexjax.retarget import retarget_batch
    from dexjax.sim.demos import DemosConfig, make_demos

    make_demos(DemosConfig(num=3), tmp_path, retarget_batch)
    f_mjx, met_mjx, f_c, met_c = replay_demos_both_backends(tmp_path)
    dist = np.linalg.norm(f_mjx - f_c, axis=1)
    print("MJX vs C final cube distance (mm):", np.round(dist * 1000, 2))
    assert np.all(dist < MJX_C_TOL)
    assert np.all(np.asarray(met_mjx[S.LIFTED])) and all(m[S.LIFTED] for m in met_c)
