"""The chunk VAE model: config validation, shapes, KL against independent references, jit = eager,
the frozen decoder, and a tiny trained model that reconstructs. Also holds the smooth test prior
used by the other VAE tests (``write_smooth_prior``)."""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import norm

from dexjax.models.vae import (
    LSTM,
    ChunkVAE,
    VAEConfig,
    decode_fn,
    encode_fn,
    init_params,
    kl_divergence,
    kl_weight,
    reconstruct,
    vae_loss,
)

TINY = VAEConfig(latent_dim=4, chunk_len=6, hidden=32, mlp=(32,), gamma=1e-3)


def smooth_trajectory(rng: np.random.Generator, t: int, synergies: int = 3) -> np.ndarray:
    """A smooth random [T, 25] action trajectory with low-dimensional structure, like hand
    synergies: a few slow random sines, mixed by one fixed matrix into the 16 joints (rad), the
    wrist position (m) and a rotation vector (turned into rot6d)."""
    mix = np.random.default_rng(1234).normal(size=(synergies, 22)) / np.sqrt(synergies)
    time = np.arange(t)[:, None]
    w = rng.uniform(0.05, 0.2, (2, synergies))
    phase = rng.uniform(0, 2 * np.pi, (2, synergies))
    s = (np.sin(w[0] * time + phase[0]) + 0.5 * np.sin(w[1] * time + phase[1])) / 1.5
    x = s @ mix
    hand = 0.7 + 0.6 * np.tanh(x[:, :16])
    pos = np.array([0.0, 0.0, 0.2]) + 0.1 * x[:, 16:19]
    rot = Rotation.from_rotvec(0.5 * x[:, 19:22]).as_matrix()
    rot6d = np.concatenate([rot[:, :, 0], rot[:, :, 1]], axis=-1)
    return np.concatenate([hand, pos, rot6d], axis=-1).astype(np.float32)


def write_smooth_prior(
    path, num_seq: int = 12, length: int = 120, seed: int = 0, val_every: int = 4
):
    """Write a PriorDataset folder of smooth random sequences; every ``val_every``-th is val."""
    from dexjax.data.windows import compute_stats, save_prior

    rng = np.random.default_rng(seed)
    lengths = [length + int(rng.integers(-length // 4, length // 4 + 1)) for _ in range(num_seq)]
    seqs = [smooth_trajectory(rng, n) for n in lengths]
    frames = np.concatenate(seqs)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    split = np.array([1 if i % val_every == val_every - 1 else 0 for i in range(num_seq)], np.int8)
    train_frames = np.concatenate([s for s, sp in zip(seqs, split) if sp == 0])
    mean, std = compute_stats(train_frames)
    info = {
        "sources": ["test-smooth-sines"],
        "fps": 30,
        "num_sequences": num_seq,
        "num_frames": len(frames),
    }
    return save_prior(path, frames, offsets, split, mean, std, info)


@pytest.fixture(scope="module")
def tiny_params():
    return jax.jit(init_params, static_argnums=0)(TINY, jax.random.PRNGKey(0))


@pytest.mark.parametrize("constant_input", [False, True])
def test_lstm_equals_flax_rnn(constant_input):
    """The hoisted-projection LSTM against flax's own nn.RNN(OptimizedLSTMCell): the same
    parameter tree and values from the same init key, and the same outputs and final carry (with
    a constant input fed at every step as flax's broadcast sequence, as the decoder does)."""
    hidden, steps, n_in, b = 16, 7, 5, 3
    k_init, k_x, k_c = jax.random.split(jax.random.PRNGKey(3), 3)
    x = jax.random.normal(k_x, (b, n_in) if constant_input else (b, steps, n_in))
    seq = jnp.broadcast_to(x[:, None], (b, steps, n_in)) if constant_input else x
    carry = tuple(jax.random.normal(k, (b, hidden)) for k in jax.random.split(k_c))
    flax_rnn = nn.RNN(nn.OptimizedLSTMCell(hidden), return_carry=True)
    ref_params = flax_rnn.init(k_init, seq, initial_carry=carry)
    ours = LSTM(hidden)
    params = ours.init(k_init, x, steps, carry)
    assert jax.tree.structure(params) == jax.tree.structure(ref_params)
    for a, r in zip(jax.tree.leaves(params), jax.tree.leaves(ref_params)):
        np.testing.assert_array_equal(a, r)
    (c_ref, h_ref), out_ref = flax_rnn.apply(ref_params, seq, initial_carry=carry)
    (c, h), out = ours.apply(params, x, steps, carry)
    np.testing.assert_allclose(out, out_ref, atol=1e-6)
    np.testing.assert_allclose(c, c_ref, atol=1e-6)
    np.testing.assert_allclose(h, h_ref, atol=1e-6)


def test_config_validation():
    with pytest.raises(ValueError, match="latent_dim"):
        VAEConfig(latent_dim=0)
    with pytest.raises(ValueError, match="mlp"):
        VAEConfig(mlp=[64])
    with pytest.raises(ValueError, match="gamma"):
        VAEConfig(gamma=-1.0)
    with pytest.raises(ValueError, match="kl_warmup"):
        VAEConfig(kl_warmup=-3)
    assert hash(VAEConfig()) == hash(VAEConfig())


def test_shapes(tiny_params):
    tau = jax.random.normal(jax.random.PRNGKey(1), (3, TINY.chunk_len, 25))
    mean, logvar, h = jax.jit(encode_fn(tiny_params, TINY))(tau)
    assert mean.shape == logvar.shape == (3, TINY.latent_dim) and h.shape == (3, TINY.hidden)
    assert jnp.all(jnp.abs(h) < 1)
    assert jax.jit(decode_fn(tiny_params, TINY))(mean).shape == (3, TINY.chunk_len, 25)
    out = jax.jit(ChunkVAE(TINY).apply)({"params": tiny_params}, tau, jax.random.PRNGKey(2))
    assert out["tau_hat"].shape == tau.shape and out["h_hat"].shape == h.shape


def test_kl_closed_form_and_monte_carlo():
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(5, 3))
    logvar = rng.normal(scale=0.5, size=(5, 3))
    got = np.asarray(kl_divergence(jnp.asarray(mean), jnp.asarray(logvar)))
    # closed form written per dimension as log(s_p / s_q) + (s_q^2 + mu^2) / (2 s_p^2) - 1/2
    s = np.exp(0.5 * logvar)
    ref = np.sum(np.log(1.0 / s) + (s**2 + mean**2) / 2.0 - 0.5, axis=-1)
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    # Monte Carlo: E_q[log q(z) - log p(z)] with scipy densities
    z = mean[None] + s[None] * rng.normal(size=(200_000, 5, 3))
    mc = np.mean(np.sum(norm.logpdf(z, mean, s) - norm.logpdf(z), axis=-1), axis=0)
    np.testing.assert_allclose(got, mc, atol=0.03)


def test_kl_warmup():
    cfg = dataclasses.replace(TINY, gamma=0.5, kl_warmup=10)
    np.testing.assert_allclose(
        [float(kl_weight(cfg, s)) for s in (0, 5, 10, 20)], [0.0, 0.25, 0.5, 0.5]
    )
    assert float(kl_weight(TINY, 0)) == pytest.approx(TINY.gamma)


def test_loss_terms_match_manual(tiny_params):
    tau = jax.random.normal(jax.random.PRNGKey(3), (4, TINY.chunk_len, 25))
    key = jax.random.PRNGKey(4)
    loss, m = jax.jit(vae_loss, static_argnums=1)(tiny_params, TINY, tau, key)
    out = jax.jit(ChunkVAE(TINY).apply)({"params": tiny_params}, tau, key)
    t, th = np.asarray(tau), np.asarray(out["tau_hat"])
    recon = np.sum((t - th) ** 2) / t.size
    hidden = np.mean((np.asarray(out["h"]) - np.asarray(out["h_hat"])) ** 2)
    mu, lv = np.asarray(out["mean"]), np.asarray(out["logvar"])
    kl = np.mean(0.5 * np.sum(np.exp(lv) + mu**2 - 1 - lv, -1))
    np.testing.assert_allclose(float(loss), recon + hidden + TINY.gamma * kl, rtol=1e-5)
    np.testing.assert_allclose(float(m["recon"]), recon, rtol=1e-5)


def test_jit_equals_eager(tiny_params):
    tau = jax.random.normal(jax.random.PRNGKey(5), (4, TINY.chunk_len, 25))
    key = jax.random.PRNGKey(6)
    eager, _ = vae_loss(tiny_params, TINY, tau, key, 3)
    jitted, _ = jax.jit(vae_loss, static_argnums=1)(tiny_params, TINY, tau, key, 3)
    np.testing.assert_allclose(float(eager), float(jitted), rtol=1e-6)


def test_decoder_gradient_matches_finite_differences(tiny_params):
    dec = jax.jit(decode_fn(tiny_params, TINY))
    z = jax.random.normal(jax.random.PRNGKey(7), (1, TINY.latent_dim))
    with jax.enable_x64(True):
        p64 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), tiny_params)
        f = jax.jit(lambda z: jnp.sum(decode_fn(p64, TINY)(z) ** 2))
        z64 = jnp.asarray(z, jnp.float64)
        g = np.asarray(jax.grad(f)(z64))
        eps = 1e-6
        fd = np.array(
            [
                (f(z64.at[0, i].add(eps)) - f(z64.at[0, i].add(-eps))) / (2 * eps)
                for i in range(TINY.latent_dim)
            ]
        )
    np.testing.assert_allclose(g[0], fd, rtol=1e-5, atol=1e-8)
    assert dec(z).shape == (1, TINY.chunk_len, 25)


@pytest.mark.parametrize("bad", [(2, 5, 25), (2, 6, 24), (6, 25)])
def test_shape_check(bad):
    from dexjax.models.vae import check_chunk_shape

    with pytest.raises(ValueError, match=r"\[B, 6, 25\]"):
        check_chunk_shape(jnp.zeros(bad), TINY)


def test_trained_tiny_model_reconstructs(tmp_path):
    """make_train on smooth chunks: the loss falls and decode(encode mean) is close to the input.

    In the "absolute" chunk frame (the paper's), where the chunks of the smooth prior have the
    low-dimensional synergy structure a 4-D latent can hold; the threshold was set for it."""
    from dexjax.train.vae_config import TrainConfig
    from dexjax.train.vae_data import chunks_at, make_data
    from dexjax.train.vae_loop import make_train

    cfg = dataclasses.replace(TINY, chunk_frame="absolute")
    write_smooth_prior(tmp_path / "prior")
    data = make_data(tmp_path / "prior", cfg.chunk_len, chunk_frame=cfg.chunk_frame)
    tcfg = TrainConfig(
        steps=300, batch_size=64, lr=5e-3, warmup_steps=20, log_every=100, eval_every=100
    )
    params, metrics = jax.jit(make_train(cfg, tcfg))(jax.random.PRNGKey(0), data)
    loss = np.asarray(metrics["train"]["loss"])
    assert loss[-20:].mean() < 0.3 * loss[:5].mean()
    # the normalised chunks the VAE is trained and validated on (data.frames are physical)
    tau = chunks_at(data, data.val_starts[:64], cfg)
    err = float(jnp.mean((reconstruct(params, cfg, tau) - tau) ** 2))
    assert err < 0.25 * float(jnp.mean((tau - tau.mean((0, 1))) ** 2))
    assert float(metrics["val"]["val_recon"]) < 0.25
