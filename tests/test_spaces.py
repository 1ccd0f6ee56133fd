"""dexjax.spaces against independent references (scipy's Rotation) and round trips."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dexjax import spaces


@pytest.fixture(scope="module")
def rotations():
    return Rotation.random(1000, random_state=0)


def test_quat_to_matrix_matches_scipy(rotations):
    quat_wxyz = np.roll(rotations.as_quat(), 1, axis=-1)  # scipy is (x, y, z, w)
    with jax.enable_x64(True):
        got = spaces.quat_to_matrix(jnp.asarray(quat_wxyz))
    np.testing.assert_allclose(got, rotations.as_matrix(), atol=1e-12)


def test_matrix_to_quat_matches_scipy_up_to_sign(rotations):
    with jax.enable_x64(True):
        got = np.asarray(spaces.matrix_to_quat(jnp.asarray(rotations.as_matrix())))
    want = np.roll(rotations.as_quat(), 1, axis=-1)
    want = np.where(want[:, :1] < 0, -want, want)
    np.testing.assert_allclose(got, want, atol=1e-10)


def test_rot6d_round_trip(rotations):
    mats = jnp.asarray(rotations.as_matrix(), jnp.float32)
    back = spaces.rot6d_to_matrix(spaces.matrix_to_rot6d(mats))
    assert float(jnp.max(jnp.abs(back - mats))) < 1e-6
    quat = spaces.matrix_to_quat(mats)
    back6 = spaces.quat_to_rot6d(spaces.rot6d_to_quat(spaces.matrix_to_rot6d(mats)))
    assert float(jnp.max(jnp.abs(back6 - spaces.matrix_to_rot6d(mats)))) < 1e-6
    assert quat.shape == (1000, 4)


def test_rot6d_gram_schmidt_on_non_orthonormal_input():
    """A perturbed rot6d (as a network outputs) still maps to a proper rotation."""
    x = jax.random.normal(jax.random.PRNGKey(0), (256, 6))
    r = spaces.rot6d_to_matrix(x)
    eye = jnp.broadcast_to(jnp.eye(3), r.shape)
    np.testing.assert_allclose(jnp.swapaxes(r, -1, -2) @ r, eye, atol=1e-5)
    np.testing.assert_allclose(jnp.linalg.det(r), 1.0, atol=1e-5)


def test_axis_angle_matches_scipy():
    rv = np.random.default_rng(1).normal(size=(500, 3))
    rv[:5] *= 1e-9  # near zero: the series branch
    with jax.enable_x64(True):
        got = spaces.axis_angle_to_matrix(jnp.asarray(rv))
    np.testing.assert_allclose(got, Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)


def test_why_rot6d_quaternion_sign_flips_but_rot6d_is_continuous():
    """A continuous rotation path (a full turn about a tilted axis, 1 degree a step): the
    quaternions of the canonical (w >= 0) form jump by ~2 when the angle passes pi, while the
    rot6d path never moves more than the 1-degree step allows."""
    axis = np.array([1.0, 2.0, 3.0]) / np.linalg.norm([1.0, 2.0, 3.0])
    angles = np.deg2rad(np.arange(0, 360, 1.0))
    with jax.enable_x64(True):
        mats = spaces.axis_angle_to_matrix(jnp.asarray(angles[:, None] * axis))
        quat = np.asarray(spaces.matrix_to_quat(mats))
        r6 = np.asarray(spaces.matrix_to_rot6d(mats))
    q_jump = np.max(np.linalg.norm(np.diff(quat, axis=0), axis=-1))
    r6_jump = np.max(np.linalg.norm(np.diff(r6, axis=0), axis=-1))
    assert q_jump > 1.9  # a sign flip: q -> -q
    assert r6_jump < 2 * np.sqrt(2) * np.deg2rad(1.0) + 1e-9  # two columns, each moves <= 1 deg


def test_split_make_action_round_trip_and_shape_error():
    rot = jnp.asarray(Rotation.random(4, random_state=2).as_matrix(), jnp.float32)
    a = spaces.make_action(jnp.ones((4, 16)), jnp.zeros((4, 3)), rot)
    q, p, r = spaces.split_action(a)
    np.testing.assert_allclose(r, rot, atol=1e-6)
    with pytest.raises(ValueError, match=r"expected \[\.\.\., 25\]"):
        spaces.split_action(jnp.zeros((4, 24)))


def test_every_rotation_conversion_gives_the_same_with_numpy_and_jax(rotations):
    """One definition for both array modules: xp=numpy (float64 in, float64 out) equals
    xp=jax.numpy (x64) on the same inputs, and both match scipy where it has the conversion."""
    rng = np.random.default_rng(3)
    mats = rotations.as_matrix()
    quat = np.roll(rotations.as_quat(), 1, axis=-1)
    r6 = rng.normal(size=(1000, 6))  # not orthonormal: Gram-Schmidt in rot6d_to_matrix
    rv = rng.normal(size=(1000, 3))
    rv[:5] *= 1e-9
    cases = [
        (spaces.matrix_to_rot6d, (mats,)), (spaces.rot6d_to_matrix, (r6,)),
        (spaces.quat_to_matrix, (quat,)), (spaces.matrix_to_quat, (mats,)),
        (spaces.quat_to_rot6d, (quat,)), (spaces.rot6d_to_quat, (r6,)),
        (spaces.axis_angle_to_matrix, (rv,)), (spaces.axis_angle_to_quat, (rv,)),
        (spaces.quat_mul, (quat, quat[::-1])), (spaces.rotate_rot6d, (r6, mats)),
    ]
    with jax.enable_x64(True):
        for fn, args in cases:
            got_np = fn(*args, xp=np)
            assert isinstance(got_np, np.ndarray) and got_np.dtype == np.float64, fn.__name__
            got_jnp = np.asarray(fn(*map(jnp.asarray, args)))
            np.testing.assert_allclose(got_np, got_jnp, atol=1e-12, err_msg=fn.__name__)
    want = Rotation.from_rotvec(rv).as_quat(scalar_first=True)
    got = spaces.axis_angle_to_quat(rv, xp=np)
    np.testing.assert_allclose(got * np.sign(got[:, :1]), want * np.sign(want[:, :1]), atol=1e-12)
    prod = spaces.quat_mul(quat, quat[::-1], xp=np)
    want = (rotations * rotations[::-1]).as_quat(scalar_first=True)
    np.testing.assert_allclose(np.abs(np.sum(prod * want, axis=-1)), 1.0, atol=1e-12)
    turned = spaces.rotate_rot6d(spaces.matrix_to_rot6d(mats, xp=np), mats[::-1], xp=np)
    np.testing.assert_allclose(turned, spaces.matrix_to_rot6d(mats[::-1] @ mats, xp=np),
                               atol=1e-12)


def test_matrix_to_quat_nan_in_nan_out():
    rot = Rotation.random(3, random_state=4).as_matrix()
    rot[1, 2, 1] = np.nan
    for xp in (np, jnp):
        q = np.asarray(spaces.matrix_to_quat(xp.asarray(rot), xp=xp))
        assert np.all(np.isnan(q[1])) and np.all(np.isfinite(q[[0, 2]])), xp.__name__
