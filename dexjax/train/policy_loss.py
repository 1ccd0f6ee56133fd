"""The behaviour-cloning loss of the policy, and the frozen VAE decoder of its latent head.

Shape letters: B batch, N chunk length, D latent, A = 25 action dims.

Loss: mean over batch, frames and dims of c_a (tau - chunk)^2 where chunk = decoder(pi(.)) for
the latent head (the frozen VAE decoder: gradients flow only into the policy) and pi(.) for the
direct head, c [A] the per-dimension weights of the task's tolerances (dexjax.spaces.
loss_weights, the same as the VAE's); padded target frames count unless ``loss_on_padding`` is
off; plus the style latent's KL * weight when that option is on. Rows flagged False in ``valid``
(the padding of a partial batch) count for nothing: the loss is that of the real rows alone.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from dexjax import schema as S
from dexjax.models.policy import ACTPolicy, PolicyConfig, chunk_from_prediction
from dexjax.models.vae import decode_fn
from dexjax.spaces import offset_chunk
from dexjax.train.policy_config import PolicyTrainConfig
from dexjax.train.policy_data import Batch, Normalizer

Decoder = Callable[[jax.Array], jax.Array]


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
) -> tuple[jax.Array, dict]:
    """The BC loss on one batch (see the module docstring); weights [A] on the squared error of
    each dimension (None = ones); valid [B] bool, the real rows (None = all). Returns
    (loss, metrics)."""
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
    err, w = frame_errors(cfg, chunk_from_prediction(pc, pred, decode), batch, weights)
    if valid is None:
        kl = jnp.mean(kl)
    else:
        rows = valid.astype(err.dtype)
        w = w * rows[:, None]
        kl = jnp.sum(kl * rows) / jnp.maximum(jnp.sum(rows), 1.0)
    mse = jnp.sum(err * w) / jnp.maximum(jnp.sum(w), 1.0)
    loss = mse + (pc.style_kl_weight * kl if pc.style_latent else 0.0)
    return loss, {S.LOSS: loss, "mse": mse, "kl": kl}
