"""The behaviour-cloning loss of the policy, and the frozen VAE decoder of its latent head.

Shape letters: B batch, N chunk length, D latent, A = 25 action dims.

Loss: mean over batch, frames and dims of c_a (tau - chunk)^2 where chunk = decoder(pi(.)) for
the latent head (the frozen VAE decoder: gradients flow only into the policy) and pi(.) for the
direct head, c [A] the per-dimension weights of the task's tolerances (dexjax.spaces.
loss_weights, the same as the VAE's); padded target frames count unless ``loss_on_padding`` is
off; plus the style latent's KL * weight when that option is on. Rows flagged False in ``valid``
(the padding of a partial batch) count for nothing: the loss is that of the real rows alone.

Two options of the latent head tie its z to the frozen VAE's posterior of the target chunk,
(mu, sigma) = encoder(target) (``make_posterior``; both 0 = the paper):
- ``latent_reg`` lambda adds lambda x mean_d ((z - mu) / sigma)^2: z is pulled to the region the
  decoder was trained on, measured in posterior stds (the diagnostics' z_dist_sigma, squared);
- ``latent_noise`` s decodes z + s x sigma x eps (eps ~ N(0, I)) in training, so the loss asks
  every z within s posterior stds to give a good chunk: a flatter minimum in z, hence plans that
  move less when the parameters move (the swing of docs/results.md).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from dexjax import schema as S
from dexjax.models.policy import ACTPolicy, PolicyConfig, chunk_from_prediction
from dexjax.models.vae import decode_fn, encode_fn
from dexjax.spaces import offset_chunk
from dexjax.train.policy_config import PolicyTrainConfig
from dexjax.train.policy_data import Batch, Normalizer

Decoder = Callable[[jax.Array], jax.Array]
Posterior = Callable[[jax.Array], tuple[jax.Array, jax.Array]]


def make_decoder(vae_cfg, vae_params, cfg: PolicyConfig | None = None,
                 norm: Normalizer | None = None) -> Decoder | None:
    """The latent head's prediction -> its chunk tau [B, N, A] (normalised), through the frozen
    VAE decoder; None without a VAE.

    Without ``cfg.uses_anchor_offset`` the prediction is z [B, D] and tau the decoded z. With it, the
    prediction is [B, D + 6]: z, then the anchor offset (dexjax.spaces.offset_chunk), applied in
    physical units (``norm``'s chunk statistics), so tau is decode(z) started from the offset."""
    if vae_cfg is None:
        return None
    decode_z = decode_fn(jax.lax.stop_gradient(vae_params), vae_cfg)
    if cfg is None or not cfg.uses_anchor_offset:
        return decode_z
    if norm is None:
        raise ValueError("make_decoder: the anchor offset needs the Normalizer (norm=None given)")

    def decode(pred: jax.Array) -> jax.Array:
        z, offset = pred[..., : cfg.latent_dim], pred[..., cfg.latent_dim:]
        return norm.chunks(offset_chunk(norm.actions_back(decode_z(z)), offset))

    return decode


def make_posterior(vae_cfg, vae_params) -> Posterior | None:
    """The frozen encoder's posterior of a chunk: tau [B, N, A] (normalised, the VAE's frame) ->
    (mu [B, D], sigma [B, D]), no gradient into the VAE; None without a VAE."""
    if vae_cfg is None:
        return None
    encode = encode_fn(jax.lax.stop_gradient(vae_params), vae_cfg)

    def posterior(tau: jax.Array) -> tuple[jax.Array, jax.Array]:
        mu, logvar, _ = encode(tau)
        return mu, jnp.exp(0.5 * logvar)

    return posterior


def latent_terms(cfg: PolicyTrainConfig, pred: jax.Array, target: jax.Array,
                 posterior: Posterior | None, key: jax.Array,
                 train: bool) -> tuple[jax.Array, jax.Array]:
    """The latent head's prediction pred [B, D (+ 6)] -> (the prediction to decode: z plus
    ``latent_noise`` x sigma x N(0, 1) in training, the anchor offset untouched; the latent
    term per row [B], mean_d ((z - mu) / sigma)^2, with (mu, sigma) = posterior(target)).
    Both options off: (pred, zeros) without calling ``posterior``."""
    if not (cfg.latent_reg or cfg.latent_noise):
        return pred, jnp.zeros(pred.shape[:1], pred.dtype)
    if posterior is None:
        raise ValueError(f"latent_reg = {cfg.latent_reg} / latent_noise = {cfg.latent_noise} "
                         "need the VAE's encoder (posterior=None given)")
    d = cfg.policy.latent_dim
    mu, sigma = posterior(target)
    z = pred[:, :d]
    reg = jnp.mean(((z - mu) / sigma) ** 2, axis=-1)
    if train and cfg.latent_noise:
        z = z + cfg.latent_noise * sigma * jax.random.normal(key, z.shape, z.dtype)
    return jnp.concatenate([z, pred[:, d:]], axis=-1), reg


def masked_mean(x: jax.Array, valid: jax.Array | None) -> jax.Array:
    """The mean of per-row values x [B] over the rows flagged in valid [B] (None = all)."""
    if valid is None:
        return jnp.mean(x)
    rows = valid.astype(x.dtype)
    return jnp.sum(x * rows) / jnp.maximum(jnp.sum(rows), 1.0)


def frame_errors(cfg: PolicyTrainConfig, tau: jax.Array, batch: Batch,
                 weights: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """The loss's terms per chunk frame: (err [B, N], the weighted squared error of planned chunk
    tau [B, N, A] against batch.target, mean over dims with weights [A] (None = ones); w [B, N],
    the weight training gives each frame: 1, or 0 on padded target frames unless
    ``cfg.loss_on_padding``). The loss is sum(err * w) / sum(w)."""
    c = jnp.ones(tau.shape[-1], tau.dtype) if weights is None else weights
    err = jnp.mean(c * (tau - batch.target) ** 2, axis=-1)
    w = jnp.ones_like(err) if cfg.loss_on_padding else (~batch.target_pad).astype(err.dtype)
    return err, w


def policy_loss(
    params: Any,
    cfg: PolicyTrainConfig,
    decode: Decoder | None,
    batch: Batch,
    key: jax.Array,
    train: bool = True,
    weights: jax.Array | None = None,
    valid: jax.Array | None = None,
    posterior: Posterior | None = None,
) -> tuple[jax.Array, dict]:
    """The BC loss on one batch (see the module docstring); weights [A] on the squared error of
    each dimension (None = ones); valid [B] bool, the real rows (None = all); posterior: the
    frozen encoder (``make_posterior``), needed by the latent head's ``latent_reg`` and
    ``latent_noise``. Returns (loss, metrics): loss, mse, kl (the style latent's) and z_reg
    (the latent term before lambda; 0 for the direct head)."""
    pc = cfg.policy
    k_drop, k_style = jax.random.split(key)
    pred, kl = ACTPolicy(pc).apply(
        {"params": params},
        batch.states,
        batch.object_pose,
        batch.state_pad,
        batch.target,
        train=train,
        rngs={"dropout": k_drop, "style": k_style},
    )
    reg = jnp.zeros(pred.shape[:1], pred.dtype)
    if pc.head == "latent":
        pred, reg = latent_terms(cfg, pred, batch.target, posterior, jax.random.fold_in(key, 2),
                                 train)
    err, w = frame_errors(cfg, chunk_from_prediction(pc, pred, decode), batch, weights)
    if valid is not None:
        w = w * valid.astype(err.dtype)[:, None]
    kl, reg = masked_mean(kl, valid), masked_mean(reg, valid)
    mse = jnp.sum(err * w) / jnp.maximum(jnp.sum(w), 1.0)
    loss = mse + (pc.style_kl_weight * kl if pc.style_latent else 0.0) + cfg.latent_reg * reg
    return loss, {S.LOSS: loss, "mse": mse, "kl": kl, "z_reg": reg}
