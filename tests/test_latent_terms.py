"""The latent head's two options that tie z to the frozen VAE's posterior (latent_reg,
latent_noise): the loss against a numpy evaluation of its formula, the noise absent from
evaluation and centred in training, no effect on the direct head, and the refusals."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_policy_train import POLICY, VAE, setup  # noqa: F401  (the module's fixture)

from dexjax.models.policy import ACTPolicy
from dexjax.models.vae import decode_fn, encode_fn
from dexjax.train.policy_config import PolicyTrainConfig
from dexjax.train.policy_data import gather_batch
from dexjax.train.policy_loop import init_state, make_train
from dexjax.train.policy_loss import make_decoder, make_posterior, policy_loss


@functools.cache
def _loss_fn(cfg, train, posterior):
    """The jitted loss of cfg (one compile per setting), as f(params, vparams, batch, key)."""
    return jax.jit(lambda p, vp, b, k: policy_loss(
        p, cfg, make_decoder(VAE, vp), b, k, train,
        posterior=make_posterior(VAE, vp) if posterior else None))


def _loss(cfg, params, vparams, batch, key=0, train=False, posterior=True):
    return _loss_fn(cfg, train, posterior)(params, vparams, batch, jax.random.PRNGKey(key))


def _batch_and_params(setup, cfg):
    _, vparams, _, data = setup
    return (gather_batch(data, cfg.policy, jnp.arange(8)),
            init_state(cfg, jax.random.PRNGKey(0)).params, vparams)


def test_latent_reg_adds_lambda_times_the_posterior_distance(setup):
    """loss = mse + lambda * mean over rows and dims of ((z - mu) / sigma)^2, z the policy's
    output and (mu, sigma) the encoder's posterior of the target chunk (numpy)."""
    lam = 0.3
    cfg = PolicyTrainConfig(policy=POLICY, latent_reg=lam)
    batch, params, vparams = _batch_and_params(setup, cfg)
    loss, metrics = _loss(cfg, params, vparams, batch)
    z, _ = jax.jit(ACTPolicy(POLICY).apply)({"params": params}, batch.states,
                                            batch.object_pose, batch.state_pad)
    mu, logvar, _ = jax.jit(encode_fn(vparams, VAE))(batch.target)
    tau = np.asarray(jax.jit(decode_fn(vparams, VAE))(z))
    z, mu, sigma = (np.asarray(x, np.float64) for x in (z, mu, np.exp(0.5 * np.asarray(logvar))))
    mse = np.mean((tau - np.asarray(batch.target)) ** 2)
    reg = np.mean(((z - mu) / sigma) ** 2)
    assert float(metrics["z_reg"]) == pytest.approx(reg, rel=1e-4)
    assert float(loss) == pytest.approx(mse + lam * reg, rel=1e-4)
    # lambda 0 is the paper's loss: the term is measured, not added
    plain, m0 = _loss(dataclasses.replace(cfg, latent_reg=0.0), params, vparams, batch)
    assert float(plain) == pytest.approx(mse, rel=1e-5)


def test_latent_reg_gradient_pulls_z_to_the_posterior_mean(setup):
    """Training on the latent term alone (a tiny lambda on the MSE would not matter: lambda
    large) brings z closer to mu in posterior stds."""
    _, vparams, _, data = setup
    cfg = PolicyTrainConfig(policy=POLICY, epochs=30, batch_size=8, lr=1e-3, latent_reg=100.0)
    batch, params, _ = _batch_and_params(setup, cfg)
    res = jax.jit(make_train(cfg, data, make_decoder(VAE, vparams),
                             make_posterior(VAE, vparams)))(jax.random.PRNGKey(0))
    before = float(_loss(cfg, params, vparams, batch)[1]["z_reg"])
    after = float(_loss(cfg, res.state.params, vparams, batch)[1]["z_reg"])
    assert after < 0.5 * before


def test_latent_noise_only_in_training_and_centred(setup):
    """latent_noise: evaluation (train=False) decodes z as is; in training the loss of z plus
    s sigma eps averages, over draws, to about the loss at z plus a positive curvature term
    (the decoder is smooth): it is above the noise-free loss and shrinks with s."""
    cfg = PolicyTrainConfig(policy=dataclasses.replace(POLICY, dropout=0.0), latent_noise=0.5)
    batch, params, vparams = _batch_and_params(setup, cfg)
    off = dataclasses.replace(cfg, latent_noise=0.0)
    assert float(_loss(cfg, params, vparams, batch)[0]) == float(
        _loss(off, params, vparams, batch)[0])
    base = float(_loss(off, params, vparams, batch, train=True)[0])
    draws = lambda c: np.mean([float(_loss(c, params, vparams, batch, k, True)[0])
                               for k in range(40)])
    big, small = draws(cfg), draws(dataclasses.replace(cfg, latent_noise=0.05))
    assert big > small > base * (1 - 1e-6)
    assert small - base < 0.05 * (big - base)  # ~ s^2: (0.05 / 0.5)^2 = 1%


def test_latent_terms_leave_the_direct_head_alone(setup):
    direct = dataclasses.replace(POLICY, head="direct")
    cfg = PolicyTrainConfig(policy=direct, latent_reg=1.0, latent_noise=1.0)
    batch, params, vparams = _batch_and_params(setup, cfg)
    f = lambda c: float(jax.jit(lambda p: policy_loss(p, c, None, batch, jax.random.PRNGKey(0),
                                                       True))(params)[0])
    assert f(cfg) == f(dataclasses.replace(cfg, latent_reg=0.0, latent_noise=0.0))


def test_latent_terms_need_the_encoder_and_valid_values(setup):
    cfg = PolicyTrainConfig(policy=POLICY, latent_reg=1.0)
    batch, params, vparams = _batch_and_params(setup, cfg)
    with pytest.raises(ValueError, match="latent_reg = 1.0 .* need the VAE's encoder"):
        _loss(cfg, params, vparams, batch, posterior=False)
    for name, bad in (("latent_reg", -1.0), ("latent_noise", float("nan"))):
        with pytest.raises(ValueError, match=f"PolicyTrainConfig.{name} must be finite and >= 0"):
            PolicyTrainConfig(**{name: bad})
