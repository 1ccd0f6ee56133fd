"""Chunks in the hand's own frame (dexjax.spaces.to_anchor_frame and friends) and the loss
weights in tolerances: round trips, rigid-motion invariance (of the relative chunk and of the
VAE's code), an analytic case, and the weights' physical meaning."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dexjax import spaces
from dexjax.models.vae import VAEConfig, encode_fn, init_params


def random_chunk(rng: np.random.Generator, n: int = 15) -> np.ndarray:
    """[n, 25] actions: random joints, a wandering wrist (m) and random rotations (rot6d)."""
    q = rng.uniform(-1, 1.5, (n, 16))
    pos = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0) + rng.uniform(-0.3, 0.3, 3)
    rot = Rotation.random(n, random_state=int(rng.integers(1 << 30))).as_matrix()
    return np.concatenate([q, pos, rot[:, :, 0], rot[:, :, 1]], axis=1).astype(np.float32)


def rigid(chunk: np.ndarray, r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The chunk's wrist poses moved by x -> r x + t (scipy/numpy, independent of dexjax)."""
    rot = np.stack([chunk[:, 19:22], chunk[:, 22:25], np.cross(chunk[:, 19:22], chunk[:, 22:25])],
                   axis=-1)
    new = r @ rot
    pos = chunk[:, 16:19] @ r.T + t
    return np.concatenate([chunk[:, :16], pos, new[:, :, 0], new[:, :, 1]], axis=1)


def test_round_trip_and_anchor_at_identity():
    rng = np.random.default_rng(0)
    chunk, anchor = random_chunk(rng), random_chunk(rng, 1)[0]
    rel = spaces.to_anchor_frame(jnp.asarray(chunk), jnp.asarray(anchor))
    back = spaces.from_anchor_frame(rel, jnp.asarray(anchor))
    np.testing.assert_allclose(np.asarray(back), chunk, atol=2e-6)
    np.testing.assert_array_equal(np.asarray(rel[:, :16]), chunk[:, :16])  # joints untouched
    # the anchor itself, in its own frame, is the identity pose at the origin
    own = np.asarray(spaces.to_anchor_frame(jnp.asarray(anchor), jnp.asarray(anchor)))
    np.testing.assert_allclose(own[16:], [0, 0, 0, 1, 0, 0, 0, 1, 0], atol=2e-6)


def test_analytic_case():
    """An anchor at p = (1, 2, 3) turned 90 deg about z (its x axis is world +y): a wrist 1 m
    along world +y of it, with the same orientation, is at (1, 0, 0) and the identity in the
    anchor's frame."""
    r_a = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    anchor = np.concatenate([np.zeros(16), [1, 2, 3], r_a[:, 0], r_a[:, 1]])
    act = anchor.copy()
    act[16:19] = [1, 3, 3]  # 1 m along world +y = the anchor's own +x
    rel = np.asarray(spaces.to_anchor_frame(jnp.asarray(act), jnp.asarray(anchor)))
    np.testing.assert_allclose(rel[16:19], [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(rel[19:25], [1, 0, 0, 0, 1, 0], atol=1e-6)


def test_rigid_motion_gives_the_same_relative_chunk_and_code():
    rng = np.random.default_rng(1)
    cfg = VAEConfig(latent_dim=4, chunk_len=15, hidden=16, mlp=(16,))
    params = init_params(cfg, jax.random.PRNGKey(0))
    enc = jax.jit(encode_fn(params, cfg))
    for _ in range(3):
        window = random_chunk(rng, 16)  # anchor + chunk
        r = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
        t = rng.uniform(-1, 1, 3)
        moved = rigid(window, r, t).astype(np.float32)
        rel = spaces.chunk_in_frame(jnp.asarray(window[1:]), jnp.asarray(window[0]), "anchor")
        rel_m = spaces.chunk_in_frame(jnp.asarray(moved[1:]), jnp.asarray(moved[0]), "anchor")
        np.testing.assert_allclose(np.asarray(rel_m), np.asarray(rel), atol=2e-5)
        z = enc(rel[None])[0]
        z_m = enc(rel_m[None])[0]
        np.testing.assert_allclose(np.asarray(z_m), np.asarray(z), atol=1e-4)
        # the absolute representation is not invariant: the moved chunk has another code
        z_abs = enc(jnp.asarray(window[1:])[None])[0]
        z_abs_m = enc(jnp.asarray(moved[1:])[None])[0]
        assert float(jnp.max(jnp.abs(z_abs - z_abs_m))) > 1e-3


def test_batched_chunks_with_one_anchor_each():
    rng = np.random.default_rng(2)
    chunks = np.stack([random_chunk(rng, 5) for _ in range(4)])
    anchors = np.stack([random_chunk(rng, 1)[0] for _ in range(4)])
    batched = np.asarray(spaces.to_anchor_frame(jnp.asarray(chunks), jnp.asarray(anchors)))
    for i in range(4):
        one = spaces.to_anchor_frame(jnp.asarray(chunks[i]), jnp.asarray(anchors[i]))
        np.testing.assert_allclose(batched[i], np.asarray(one), atol=1e-6)
    np.testing.assert_array_equal(
        np.asarray(spaces.chunk_in_frame(jnp.asarray(chunks), jnp.asarray(anchors), "absolute")),
        chunks)
    with pytest.raises(ValueError, match="chunk_frame"):
        spaces.chunk_in_frame(jnp.asarray(chunks), jnp.asarray(anchors), "world")
    with pytest.raises(ValueError, match="anchor"):
        spaces.to_anchor_frame(jnp.asarray(chunks), jnp.zeros((4, 24)))


def test_loss_weights_measure_errors_in_tolerances():
    """With weights (std / tol)^2 (mean 1), a normalised error of one tolerance in any group
    costs the same: 1 cm of wrist = 2 x 5 mm tolerance costs what 0.08 rad of joint does."""
    std = np.concatenate([np.full(16, 0.4), np.full(3, 0.02), np.full(6, 0.1)]).astype(np.float32)
    tol = spaces.Tolerances(joint_rad=0.04, wrist_m=0.005, rot_rad=0.035)
    w = np.asarray(spaces.loss_weights(jnp.asarray(std), tol))
    assert w.mean() == pytest.approx(1.0, rel=1e-6)
    cost = lambda dim, err_phys: w[dim] * (err_phys / std[dim]) ** 2
    assert cost(16, 0.01) == pytest.approx(cost(0, 0.08), rel=1e-5)
    assert cost(20, 0.07) == pytest.approx(cost(3, 0.08), rel=1e-5)
    np.testing.assert_array_equal(np.asarray(spaces.loss_weights(jnp.asarray(std), None)),
                                  np.ones(25))
    with pytest.raises(ValueError, match="wrist_m"):
        spaces.Tolerances(wrist_m=0.0)


def test_perturb_wrist_moves_and_turns_by_the_draw():
    """The jittered pose against scipy: wrist at p + sigma_p eps_p, rotation exp(sigma_r eps_r) R
    (world frame, left), joints untouched; zero sigmas give the pose back."""
    rng = np.random.default_rng(3)
    pose = random_chunk(rng, 4)
    eps = rng.standard_normal((4, 6)).astype(np.float32)
    out = np.asarray(spaces.perturb_wrist(jnp.asarray(pose), jnp.asarray(eps), 0.01, 0.05))
    np.testing.assert_array_equal(out[:, :16], pose[:, :16])
    np.testing.assert_allclose(out[:, 16:19], pose[:, 16:19] + 0.01 * eps[:, :3], atol=1e-6)
    r0 = np.stack([pose[:, 19:22], pose[:, 22:25], np.cross(pose[:, 19:22], pose[:, 22:25])], -1)
    want = Rotation.from_rotvec(0.05 * eps[:, 3:6]).as_matrix() @ r0
    np.testing.assert_allclose(out[:, 19:22], want[:, :, 0], atol=2e-6)
    np.testing.assert_allclose(out[:, 22:25], want[:, :, 1], atol=2e-6)
    same = np.asarray(spaces.perturb_wrist(jnp.asarray(pose), jnp.asarray(eps), 0.0, 0.0))
    np.testing.assert_allclose(same, pose, atol=2e-6)


def test_anchor_jitter_widens_the_wrist_statistics_only():
    """Chunks of a wrist that stays put, relative to a jittered anchor: the relative position's
    std becomes the jitter's sigma (isotropic, so whatever the anchor's rotation), from the std
    floor without jitter; the joints' statistics do not change."""
    from dexjax.data.windows import chunk_stats

    rng = np.random.default_rng(4)
    frames = np.concatenate([random_chunk(rng, 40) for _ in range(50)]).astype(np.float32)
    frames[:, 16:19] = 0.1  # the wrist stays put
    starts = np.concatenate([np.arange(0, 24) + 40 * s for s in range(50)])
    m0, s0 = chunk_stats(frames, starts, 15, "anchor")
    m1, s1 = chunk_stats(frames, starts, 15, "anchor", jitter=(0.02, 0.0))
    np.testing.assert_allclose(m1[:16], m0[:16], atol=1e-6)
    np.testing.assert_allclose(s1[:16], s0[:16], atol=1e-6)
    np.testing.assert_allclose(s0[16:19], 1e-2)  # zero spread, clipped at the floor
    np.testing.assert_allclose(s1[16:19], 0.02, rtol=0.1)


def _with_rotation(state: np.ndarray, rot: np.ndarray) -> np.ndarray:
    return np.concatenate([state[..., :19], rot[..., :, 0], rot[..., :, 1]], axis=-1)


def test_estimate_states_is_the_sensed_state_under_a_steady_offset():
    """No noise, a constant tracking offset (joints, position, and a rotation R_off on the right):
    commanded + mean offset gives the sensed states back (analytic case)."""
    rng = np.random.default_rng(5)
    commanded = random_chunk(rng, 10).astype(np.float64)
    r_off = Rotation.from_rotvec([0.02, -0.05, 0.03]).as_matrix()
    r_cmd = np.stack([commanded[:, 19:22], commanded[:, 22:25],
                      np.cross(commanded[:, 19:22], commanded[:, 22:25])], -1)
    sensed = _with_rotation(commanded, r_cmd @ r_off)
    sensed[:, :19] += rng.normal(0, 0.01, 19)  # the same offset in every frame
    est = np.asarray(spaces.estimate_states(jnp.asarray(sensed, jnp.float32),
                                            jnp.asarray(commanded, jnp.float32)))
    np.testing.assert_allclose(est, sensed, atol=2e-5)


def test_estimate_states_averages_the_noise_down():
    """Sensed = commanded + i.i.d. noise (5 mm per axis, 1 deg per axis, as the paper's): the
    estimate's error is about sigma / sqrt(L), far below the sensed state's."""
    rng = np.random.default_rng(6)
    L, trials = 10, 400
    commanded = np.stack([random_chunk(rng, L) for _ in range(trials)]).astype(np.float64)
    r_cmd = np.stack([commanded[..., 19:22], commanded[..., 22:25],
                      np.cross(commanded[..., 19:22], commanded[..., 22:25])], -1)
    noise_rot = Rotation.from_rotvec(rng.normal(0, np.radians(1.0), (trials * L, 3))).as_matrix()
    sensed = _with_rotation(commanded, noise_rot.reshape(trials, L, 3, 3) @ r_cmd)
    sensed[..., 16:19] += rng.normal(0, 0.005, (trials, L, 3))
    est = np.asarray(spaces.estimate_states(jnp.asarray(sensed, jnp.float32),
                                            jnp.asarray(commanded, jnp.float32)))
    pos_err = est[..., 16:19] - commanded[..., 16:19]
    assert abs(pos_err[:, -1].std() - 0.005 / np.sqrt(L)) < 0.0005
    r_est = np.stack([est[..., 19:22], est[..., 22:25], np.cross(est[..., 19:22], est[..., 22:25])],
                     -1)
    ang = Rotation.from_matrix((np.swapaxes(r_cmd, -1, -2) @ r_est)[:, -1]).magnitude()
    ang_sensed = Rotation.from_matrix((np.swapaxes(r_cmd, -1, -2) @ np.stack(
        [sensed[..., 19:22], sensed[..., 22:25], np.cross(sensed[..., 19:22], sensed[..., 22:25])],
        -1))[:, -1]).magnitude()
    assert np.median(ang) < 0.45 * np.median(ang_sensed)


def test_plan_states_names_a_bad_source():
    x = jnp.zeros((10, 25))
    with pytest.raises(ValueError, match="state_source is 'noisy'"):
        spaces.plan_states(x, x, "noisy")


def test_offset_chunk_starts_the_chunk_from_the_offset_pose():
    """Against scipy: the wrist (p, R) becomes (p_O + R_O p, R_O R) with p_O = 1 cm x offset[:3]
    and R_O = exp(3 deg x offset[3:6]); joints untouched; a zero offset changes nothing."""
    rng = np.random.default_rng(5)
    chunks = np.stack([random_chunk(rng, 6) for _ in range(3)])
    offset = rng.standard_normal((3, 6)).astype(np.float32)
    out = np.asarray(spaces.offset_chunk(jnp.asarray(chunks), jnp.asarray(offset)))
    unit_m, unit_rad = spaces.OFFSET_UNITS
    for i in range(3):
        r_o = Rotation.from_rotvec(unit_rad * offset[i, 3:6]).as_matrix()
        want = rigid(chunks[i], r_o, unit_m * offset[i, :3])
        np.testing.assert_allclose(out[i], want, atol=3e-6)
    zero = spaces.offset_chunk(jnp.asarray(chunks), jnp.zeros((3, 6)))
    np.testing.assert_allclose(np.asarray(zero), chunks, atol=2e-6)
    with pytest.raises(ValueError, match="offset"):
        spaces.offset_chunk(jnp.asarray(chunks), jnp.zeros((3, 5)))
