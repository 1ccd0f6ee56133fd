"""The ACT-style policy network: config checks, shapes of both heads, the pad mask, the style
latent, and the latent head's chunk through a (random, tiny) VAE decoder."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dexjax.models.policy import ACTPolicy, PolicyConfig, StyleEncoder, init_policy, predict_chunk
from dexjax.models.vae import VAEConfig, decode_fn, init_params

TINY = PolicyConfig(
    past_len=4,
    shift=2,
    chunk_len=6,
    execute=2,
    latent_dim=5,
    d_model=16,
    heads=2,
    ff=32,
    enc_layers=1,
    dec_layers=1,
    dropout=0.0,
)


def inputs(b=3, seed=0, cfg=TINY):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    states = jax.random.normal(k1, (b, cfg.past_len, 25))
    obj = jax.random.normal(k2, (b, cfg.object_dim))
    return states, obj, jnp.zeros((b, cfg.past_len), bool)


@pytest.mark.parametrize(
    "bad,match",
    [
        (dict(head="mlp"), "head"),
        (dict(past_len=0), "past_len"),
        (dict(shift=-1), "shift"),
        (dict(execute=5), r"H < n \+ N - L"),
        (dict(d_model=15), "divisible"),
        (dict(dropout=1.0), "dropout"),
        (dict(shift=5), "shift n=5 > past_len"),
    ],
)
def test_config_errors(bad, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(TINY, **bad)


def test_paper_sizes():
    cfg = PolicyConfig.paper()
    assert (cfg.d_model, cfg.ff, cfg.heads, cfg.enc_layers, cfg.dec_layers) == (512, 3200, 8, 4, 1)
    assert cfg.execute < cfg.shift + cfg.chunk_len - cfg.past_len


@pytest.mark.parametrize("head", ["latent", "direct"])
def test_shapes(head):
    cfg = dataclasses.replace(TINY, head=head)
    params = init_policy(cfg, jax.random.PRNGKey(0))
    pred, kl = ACTPolicy(cfg).apply({"params": params}, *inputs())
    assert pred.shape == ((3, 5) if head == "latent" else (3, 6, 25))
    np.testing.assert_array_equal(np.asarray(kl), 0.0)
    with pytest.raises(ValueError, match="states"):
        ACTPolicy(cfg).apply({"params": params}, jnp.zeros((3, 5, 25)), *inputs()[1:])


def test_pad_mask_hides_padded_states():
    params = init_policy(TINY, jax.random.PRNGKey(0))
    states, obj, _ = inputs(b=1)
    pad = jnp.array([[True, True, False, False]])
    f = lambda s: ACTPolicy(TINY).apply({"params": params}, s, obj, pad)[0]
    base = f(states)
    np.testing.assert_allclose(
        np.asarray(f(states.at[0, :2].add(5.0))), np.asarray(base), atol=1e-5
    )
    assert not np.allclose(np.asarray(f(states.at[0, 3].add(5.0))), np.asarray(base), atol=1e-3)


def test_latent_chunk_is_the_decoded_latent():
    vcfg = VAEConfig(latent_dim=5, chunk_len=6, hidden=8, mlp=())
    vparams = init_params(vcfg, jax.random.PRNGKey(1))
    params = init_policy(TINY, jax.random.PRNGKey(0))
    decode = decode_fn(vparams, vcfg)
    tau = predict_chunk(TINY, params, decode, *inputs())
    z, _ = ACTPolicy(TINY).apply({"params": params}, *inputs())
    np.testing.assert_allclose(np.asarray(tau), np.asarray(decode(z)), atol=1e-6)
    with pytest.raises(ValueError, match="decoder"):
        predict_chunk(TINY, params, None, *inputs())
    wrong = decode_fn(
        init_params(dataclasses.replace(vcfg, chunk_len=7), jax.random.PRNGKey(1)),
        dataclasses.replace(vcfg, chunk_len=7),
    )
    with pytest.raises(ValueError, match="chunk_len"):
        predict_chunk(TINY, params, wrong, *inputs())


def test_style_latent_kl_and_inference():
    cfg = dataclasses.replace(TINY, head="direct", style_latent=True, style_dim=3)
    params = init_policy(cfg, jax.random.PRNGKey(0))
    states, obj, pad = inputs()
    target = jax.random.normal(jax.random.PRNGKey(5), (3, 6, 25))
    model = ACTPolicy(cfg)
    rngs = {"dropout": jax.random.PRNGKey(1), "style": jax.random.PRNGKey(2)}
    _, kl = model.apply({"params": params}, states, obj, pad, target, train=True, rngs=rngs)
    # closed form of KL(N(mean, exp(logvar)) || N(0, I)) from the style encoder's own outputs
    mean, logvar = StyleEncoder(cfg).apply({"params": params["style_encoder"]}, target, False)
    ref = 0.5 * np.sum(np.exp(logvar) - 1 - logvar + mean**2, -1)
    np.testing.assert_allclose(np.asarray(kl), ref, rtol=1e-5)
    # at inference the target is ignored (style latent = 0)
    a = model.apply({"params": params}, states, obj, pad, target)[0]
    b = model.apply({"params": params}, states, obj, pad, None)[0]
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
