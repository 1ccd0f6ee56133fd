"""Policy diagnostics: the chunk errors on an analytic pair and against numpy/scipy for policies
whose plans are known, the latent distance on analytic cases, the decoder's wrist Jacobian against
central differences, the parameter sensitivity's zero and linearity, and the row of a tiny trained
latent and direct policy."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_policy_train import A_MEAN, A_STD, POLICY, S_MEAN, S_STD, VAE, make_demos

from dexjax import schema as S
from dexjax.models.vae import decode_fn, encode_fn, init_params
from dexjax.spaces import Tolerances
from dexjax.train import policy_diagnostics as D
from dexjax.train.policy_checkpoint import TrainedPolicy
from dexjax.train.policy_config import PolicyTrainConfig
from dexjax.train.policy_data import (
    Batch,
    Normalizer,
    gather_batch,
    make_normalizer,
    make_policy_data,
)
from dexjax.train.policy_loop import fit, init_state
from dexjax.train.vae_checkpoint import TrainedVAE


@pytest.fixture(scope="module")
def setup():
    demos = make_demos()  # 34 windows: batches of 8 leave a last batch of 2 plus filler
    vparams = init_params(VAE, jax.random.PRNGKey(1))
    norm = make_normalizer(np.full(25, A_MEAN), np.full(25, A_STD), np.full(25, S_MEAN),
                           np.full(25, S_STD), demos)
    vae = TrainedVAE(VAE, vparams, jnp.full(25, A_MEAN), jnp.full(25, A_STD),
                     jnp.full(25, S_MEAN), jnp.full(25, S_STD))
    return vae, norm, make_policy_data(demos, norm), make_policy_data(make_demos((9,), 1), norm)


def policy_of(setup, **changes) -> TrainedPolicy:
    """An untrained policy of POLICY with ``changes`` (a latent head keeps the fixture's VAE)."""
    vae, norm = setup[0], setup[1]
    cfg = PolicyTrainConfig(policy=dataclasses.replace(POLICY, **changes.pop("policy", {})),
                            **changes)
    params = init_state(cfg, jax.random.PRNGKey(0)).params
    if cfg.policy.head == "direct":
        return TrainedPolicy(cfg, params, norm)
    return TrainedPolicy(cfg, params, norm, VAE, vae.params)


def _rot6d(rot):
    m = Rotation.as_matrix(rot)
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def test_chunk_terms_on_an_analytic_pair():
    """joints off by 0.1 rad, the wrist by (3, 4, 0) mm and turned 10 deg about z: 0.1 rad, 5 mm,
    10 deg; the loss is the tolerance-weighted squared error (unit normalisation)."""
    rng = np.random.default_rng(0)
    base = Rotation.from_rotvec(rng.normal(size=(2, 3, 3)))
    target = np.concatenate([rng.normal(size=(2, 3, 16)), rng.normal(size=(2, 3, 3)),
                             _rot6d(base)], axis=-1)
    plan = target.copy()
    plan[..., :16] += 0.1 * np.sign(rng.normal(size=(2, 3, 16)))
    plan[..., 16:19] += [0.003, 0.004, 0.0]
    plan[..., 19:25] = _rot6d(Rotation.from_euler("z", 10, degrees=True) * base)
    one = jnp.ones(25)
    norm = Normalizer(0 * one, one, 0 * one, one, jnp.zeros(10), jnp.ones(10))
    batch = Batch(None, None, None, jnp.asarray(target, jnp.float32), jnp.zeros((2, 3), bool))
    cfg = PolicyTrainConfig(policy=POLICY)
    out = D.chunk_terms(cfg, norm, batch, jnp.asarray(plan, jnp.float32))
    np.testing.assert_allclose(out[S.BC_JOINT_RAD], 0.1, rtol=1e-5)
    np.testing.assert_allclose(out[S.BC_WRIST_MM], 5.0, rtol=1e-4)
    np.testing.assert_allclose(out[S.BC_ROT_DEG], 10.0, rtol=1e-3)
    tol = Tolerances()
    c = 1.0 / np.concatenate([np.full(16, tol.joint_rad), np.full(3, tol.wrist_m),
                              np.full(6, tol.rot_rad)]) ** 2
    ref = np.mean(c / c.mean() * (plan - target) ** 2, axis=-1)
    np.testing.assert_allclose(out[S.BC_LOSS], ref, rtol=1e-4)


def constant_policy(setup, bias, **changes) -> TrainedPolicy:
    """policy_of with its head's kernel zeroed and its bias set: a policy whose every prediction
    is ``bias`` (z of the latent head; every frame of the direct head's chunk)."""
    pol = policy_of(setup, **changes)
    name = "latent_head" if pol.vae_config is not None else "action_head"
    head = {"kernel": jnp.zeros_like(pol.params[name]["kernel"]), "bias": jnp.asarray(bias)}
    return dataclasses.replace(pol, params={**pol.params, name: head})


def _targets(data, pc):
    b = jax.jit(gather_batch, static_argnums=1)(data, pc, jnp.arange(data.num_windows))
    return b, np.asarray(b.target, np.float64) * A_STD + A_MEAN


@pytest.mark.parametrize("head", ["latent", "direct"])
def test_bc_error_against_numpy(setup, head):
    """Over all 34 windows in batches of 8, a policy that plans one known chunk everywhere
    (the decoded z0, or a constant direct chunk): the errors computed in numpy/scipy, averaged
    over windows and frames with training's frame weights (all frames; only the unpadded ones
    with loss_on_padding off), and the loss as training's formula gives it."""
    rng = np.random.default_rng(4)
    data = setup[2]
    if head == "latent":
        z0 = rng.normal(size=(1, VAE.latent_dim)).astype(np.float32)
        pol = constant_policy(setup, z0[0])
        plan = np.asarray(jax.jit(pol.decode)(jnp.asarray(z0)), np.float64)
    else:
        a0 = rng.normal(size=25).astype(np.float32)
        pol = constant_policy(setup, a0, policy={"head": "direct"}, loss_on_padding=False)
        plan = np.broadcast_to(a0, (1, POLICY.chunk_len, 25)).astype(np.float64)
    b, target = _targets(data, pol.cfg.policy)
    norm_plan = plan.copy()
    plan = plan * A_STD + A_MEAN
    got = D.bc_error(pol, data, batch=8)
    w = np.ones(target.shape[:2]) if pol.cfg.loss_on_padding else ~np.asarray(b.target_pad)
    mean = lambda x: np.sum(x * w) / np.sum(w)
    d = plan - target
    gs = plan.copy()  # the plan's rot6d made orthonormal (Gram-Schmidt) before its angle
    a1 = gs[..., 19:22] / np.linalg.norm(gs[..., 19:22], axis=-1, keepdims=True)
    a2 = gs[..., 22:25] - np.sum(a1 * gs[..., 22:25], -1, keepdims=True) * a1
    gs[..., 19:22], gs[..., 22:25] = a1, a2 / np.linalg.norm(a2, axis=-1, keepdims=True)
    rot = lambda x: Rotation.from_matrix(np.stack(
        [x[..., 19:22], x[..., 22:25], np.cross(x[..., 19:22], x[..., 22:25])], -1
    ).reshape(-1, 3, 3))
    gs = np.broadcast_to(gs, target.shape)
    angle = np.degrees((rot(target).inv() * rot(gs)).magnitude()).reshape(w.shape)
    assert got[S.BC_JOINT_RAD] == pytest.approx(mean(np.mean(np.abs(d[..., :16]), -1)), rel=1e-4)
    assert got[S.BC_WRIST_MM] == pytest.approx(mean(1e3 * np.linalg.norm(d[..., 16:19], axis=-1)),
                                               rel=1e-4)
    assert got[S.BC_ROT_DEG] == pytest.approx(mean(angle), rel=1e-3)
    tol = Tolerances()
    c = 1.0 / np.concatenate([np.full(16, tol.joint_rad), np.full(3, tol.wrist_m),
                              np.full(6, tol.rot_rad)]) ** 2  # (std / tol)^2, std the same
    norm_target = np.asarray(b.target, np.float64)
    loss = np.mean(c / c.mean() * (norm_plan - norm_target) ** 2, axis=-1)
    assert got[S.BC_LOSS] == pytest.approx(mean(loss), rel=1e-4)


def test_latent_distance_analytic():
    rng = np.random.default_rng(0)
    mu = jnp.asarray(rng.normal(size=(3, 5)), jnp.float32)
    sigma = jnp.asarray(rng.uniform(0.01, 2.0, size=(3, 5)), jnp.float32)
    dist, beyond = D.latent_distance(mu, mu, sigma)
    np.testing.assert_array_equal(dist, 0.0)
    np.testing.assert_array_equal(beyond, 0.0)
    dist, beyond = D.latent_distance(mu + sigma, mu, sigma)
    np.testing.assert_allclose(dist, 1.0, rtol=1e-5)
    np.testing.assert_array_equal(beyond, 0.0)
    dist, beyond = D.latent_distance(mu.at[:, 2].add(-4 * sigma[:, 2]), mu, sigma)
    np.testing.assert_allclose(dist, 4 / math.sqrt(5), rtol=1e-5)
    np.testing.assert_allclose(beyond, 1 / 5)


def _central_jacobian(decode, pred, d, h=1e-2):
    """[B, N, 3, D] mm per unit z by central differences of the decoded wrist position."""
    decode = jax.jit(decode)
    cols = []
    for i in range(d):
        step = jnp.zeros_like(pred).at[:, i].set(h)
        diff = np.asarray(decode(pred + step), np.float64) - np.asarray(decode(pred - step))
        cols.append(1e3 * A_STD * diff[..., 16:19] / (2 * h))
    return np.stack(cols, -1)


@pytest.mark.parametrize("offset", [False, True])
def test_wrist_jacobian_against_central_differences(setup, offset):
    """(with the anchor offset held fixed where the policy predicts one)"""
    pol = policy_of(setup, policy={"anchor_offset": offset})
    pc = pol.cfg.policy
    pred = jax.random.normal(jax.random.PRNGKey(2), (4, pc.latent_output_dim))
    jac = D.wrist_jacobian(pol.decode, pred, pc.latent_dim, pol.norm.action_std)
    assert jac.shape == (4, pc.chunk_len, 3, pc.latent_dim)
    np.testing.assert_allclose(jac, _central_jacobian(pol.decode, pred, pc.latent_dim),
                               rtol=2e-3, atol=1e-3 * float(jnp.abs(jac).max()))


def test_latent_diagnostics_against_numpy(setup):
    """A policy predicting z0 everywhere: the distance to the encoder's posterior of each target,
    the floor decode(mu), and the decoder's wrist sensitivity at z0 from central differences."""
    vae, _, data, _ = setup
    z0 = np.random.default_rng(5).normal(size=(1, VAE.latent_dim)).astype(np.float32)
    pol = constant_policy(setup, z0[0])
    got = D.latent_diagnostics(pol, vae, data, batch=8)
    b, target = _targets(data, pol.cfg.policy)
    mu, logvar, _ = jax.jit(encode_fn(vae.params, VAE))(b.target)
    sigma = np.exp(0.5 * np.asarray(logvar, np.float64))
    u = (z0 - np.asarray(mu)) / sigma
    assert got[S.Z_DIST_SIGMA] == pytest.approx(np.mean(np.sqrt(np.mean(u**2, 1))), rel=1e-4)
    assert got[S.Z_BEYOND_3SIGMA] == pytest.approx(np.mean(np.abs(u) > 3))
    assert got[S.Z_NORM] == pytest.approx(np.linalg.norm(z0), rel=1e-5)
    assert got[S.MU_NORM] == pytest.approx(np.mean(np.linalg.norm(mu, axis=-1)), rel=1e-5)
    assert got[S.POSTERIOR_STD] == pytest.approx(sigma.mean(), rel=1e-5)
    floor = np.asarray(jax.jit(decode_fn(vae.params, VAE))(mu), np.float64) * A_STD + A_MEAN
    wrist = 1e3 * np.linalg.norm(floor[..., 16:19] - target[..., 16:19], axis=-1)
    assert got[S.FLOOR_WRIST_MM] == pytest.approx(wrist.mean(), rel=1e-4)
    fd = _central_jacobian(pol.decode, jnp.asarray(z0), VAE.latent_dim)[0]  # [N, 3, D]
    per_z = np.sqrt(np.mean(np.sum(fd**2, axis=(1, 2))) / VAE.latent_dim)
    per_sigma = np.sqrt(np.mean(np.sum((fd * sigma.mean(0)) ** 2, axis=(1, 2))))
    assert got[S.DECODER_MM_PER_Z] == pytest.approx(per_z, rel=2e-3)
    assert got[S.DECODER_MM_PER_SIGMA] == pytest.approx(per_sigma, rel=2e-3)


@pytest.mark.parametrize("head", ["latent", "direct"])
def test_parameter_sensitivity_zero_and_linear(setup, head):
    data = setup[2]
    pol = policy_of(setup, policy={"head": head})
    key = jax.random.PRNGKey(3)
    sens = lambda eps: D.parameter_sensitivity(pol, data, key, eps, draws=2, batch=8)[
        S.PARAM_SENS_MM]
    assert sens(0.0) == 0.0
    small, double, ten = sens(1e-4), sens(2e-4), sens(1e-3)
    assert small > 0
    assert double / small == pytest.approx(2.0, rel=0.02)
    assert ten / small == pytest.approx(10.0, rel=0.05)


def test_bad_input(setup):
    vae, _, data, _ = setup
    direct = policy_of(setup, policy={"head": "direct"})
    with pytest.raises(ValueError, match="direct head"):
        D.latent_diagnostics(direct, vae, data)
    latent = policy_of(setup)
    other = vae._replace(params=init_params(VAE, jax.random.PRNGKey(9)))
    with pytest.raises(ValueError, match="params differ"):
        D.latent_diagnostics(latent, other, data)
    with pytest.raises(ValueError, match="another Normalizer"):
        wider = data.norm.replace(action_std=data.norm.action_std * 2)
        D.bc_error(latent, data.replace(norm=wider))
    with pytest.raises(ValueError, match="eps is -0.1"):
        D.parameter_sensitivity(latent, data, jax.random.PRNGKey(0), eps=-0.1)
    with pytest.raises(ValueError, match="batch is 0"):
        D.bc_error(latent, data, batch=0)


def test_diagnostics_row_of_trained_policies(setup):
    vae, norm, data, held = setup
    rows = {}
    for head in ("latent", "direct"):
        cfg = PolicyTrainConfig(policy=dataclasses.replace(POLICY, head=head), epochs=1,
                                batch_size=16, lr=3e-3)
        pol = fit(cfg, data, norm, VAE, vae.params, log=None).policy
        rows[head] = D.diagnostics_row(pol, vae, data, held, jax.random.PRNGKey(0), draws=2,
                                       batch=8)
    latent_only = {cols[c] for cols in (S.TRAIN_DIAGNOSTIC, S.HELDOUT_DIAGNOSTIC)
                   for c in S.LATENT_DIAGNOSTICS}
    assert len(set(S.DIAGNOSTIC_COLUMNS)) == len(S.DIAGNOSTIC_COLUMNS)
    for head, row in rows.items():
        assert list(row) == list(S.DIAGNOSTIC_COLUMNS)
        for col, v in row.items():
            if head == "direct" and col in latent_only:
                assert math.isnan(v), col
            else:
                assert math.isfinite(v), (head, col)
        assert row[S.TRAIN_DIAGNOSTIC[S.NUM_WINDOWS]] == data.num_windows
        assert row[S.HELDOUT_DIAGNOSTIC[S.NUM_WINDOWS]] == held.num_windows
        assert row[S.PARAM_EPS] == 1e-3
