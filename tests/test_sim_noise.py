"""Observation noise (dexjax.sim.noise): numpy and jax agree, rotations stay rotations, and the
statistics match the paper's sigmas (closed forms, scipy as the rotation reference)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dexjax.sim import noise
from dexjax.spaces import (
    axis_angle_to_matrix,
    axis_angle_to_quat,
    quat_mul,
    quat_to_matrix,
    rot6d_to_matrix,
)


def _clean(rng):
    r = Rotation.random(random_state=rng)
    robot = np.concatenate([rng.uniform(-1, 1, 16), rng.uniform(-0.3, 0.3, 3),
                            r.as_matrix()[:, 0], r.as_matrix()[:, 1]])
    q = Rotation.random(random_state=rng).as_quat()  # x, y, z, w
    obj = np.concatenate([rng.uniform(-0.3, 0.3, 3), [q[3], q[0], q[1], q[2]]])
    return robot, obj


def test_rotvec_helpers_match_scipy():
    rng = np.random.default_rng(0)
    w = rng.normal(0, 1.0, (50, 3))
    w[0] = 0.0
    w[1] = 1e-7
    ref = Rotation.from_rotvec(w)
    np.testing.assert_allclose(axis_angle_to_matrix(w, xp=np), ref.as_matrix(), atol=1e-12)
    q = axis_angle_to_quat(w, xp=np)
    xyzw = ref.as_quat()
    ref_q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], 1)
    np.testing.assert_allclose(q * np.sign(q[:, :1] + 1e-30), ref_q * np.sign(ref_q[:, :1] + 1e-30),
                               atol=1e-12)
    p, r = Rotation.random(5, random_state=1), Rotation.random(5, random_state=2)
    pq, rq = (np.roll(x.as_quat(), 1, axis=1) for x in (p, r))
    prod = np.roll((p * r).as_quat(), 1, axis=1)
    got = quat_mul(pq, rq, xp=np)
    np.testing.assert_allclose(np.abs(np.sum(got * prod, 1)), 1.0, atol=1e-12)


def test_numpy_and_jax_give_the_same_noisy_observation():
    rng = np.random.default_rng(1)
    robot, obj = _clean(rng)
    eps = rng.standard_normal(noise.NUM_NOISE)
    a = noise.apply_noise(np, robot, obj, eps, 1.7)
    with jax.enable_x64(True):
        b = noise.apply_noise(jnp, jnp.asarray(robot), jnp.asarray(obj), jnp.asarray(eps), 1.7)
        for x, y in zip(a, b):
            np.testing.assert_allclose(x, np.asarray(y), atol=1e-12)


def test_scale_zero_is_clean_and_rotations_stay_valid():
    rng = np.random.default_rng(2)
    robot, obj = _clean(rng)
    eps = rng.standard_normal(noise.NUM_NOISE)
    r0, o0 = noise.apply_noise(np, robot, obj, eps, 0.0)
    np.testing.assert_allclose(r0, robot, atol=1e-15)
    np.testing.assert_allclose(o0, obj, atol=1e-15)
    r, o = noise.apply_noise(np, robot, obj, eps * 50, 1.0)  # large: still rotations
    c0, c1 = r[19:22], r[22:25]
    assert abs(np.linalg.norm(c0) - 1) < 1e-12 and abs(np.linalg.norm(c1) - 1) < 1e-12
    assert abs(c0 @ c1) < 1e-12
    assert abs(np.linalg.norm(o[3:]) - 1) < 1e-12


def test_statistics_match_the_paper_sigmas():
    """Per-axis sigmas 2 deg, 5 mm, 1 deg (times the scale); the rotation angle of the noise
    follows sigma * chi(3), whose mean is sigma * 2 sqrt(2 / pi)."""
    rng = np.random.default_rng(3)
    robot, obj = _clean(rng)
    n, scale = 2000, 2.0
    eps = rng.standard_normal((n, noise.NUM_NOISE))
    out = [noise.apply_noise(np, robot, obj, e, scale) for e in eps]
    rs = np.stack([o[0] for o in out])
    os_ = np.stack([o[1] for o in out])
    tol = 4 / math.sqrt(2 * n)  # relative standard error of a sample std, 4 sigma
    np.testing.assert_allclose((rs[:, :16] - robot[:16]).std(0) / (scale * math.radians(2)), 1,
                               atol=tol)
    np.testing.assert_allclose((rs[:, 16:19] - robot[16:19]).std(0) / (scale * 0.005), 1,
                               atol=tol)
    np.testing.assert_allclose((os_[:, :3] - obj[:3]).std(0) / (scale * 0.005), 1, atol=tol)
    r_clean = np.asarray(rot6d_to_matrix(jnp.asarray(robot[19:25])))
    r_noisy = np.asarray(rot6d_to_matrix(jnp.asarray(rs[:, 19:25])))
    ang_w = Rotation.from_matrix(r_noisy @ r_clean.T).magnitude()
    q_clean = np.asarray(quat_to_matrix(jnp.asarray(obj[3:])))
    q_noisy = np.asarray(quat_to_matrix(jnp.asarray(os_[:, 3:])))
    ang_o = Rotation.from_matrix(q_noisy @ q_clean.T).magnitude()
    expect = scale * math.radians(1) * 2 * math.sqrt(2 / math.pi)
    for ang in (ang_w, ang_o):
        assert abs(ang.mean() / expect - 1) < 0.05


def test_sigmas_validated():
    with pytest.raises(ValueError, match="NoiseSigmas.pos"):
        noise.NoiseSigmas(pos=-1.0)
