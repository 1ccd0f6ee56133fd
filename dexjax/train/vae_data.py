"""The VAE's training data: the prior's frames on the device, its windows as start indices, the
chunk normalisation, and batches of normalised chunks.

Shape letters: F frames of the prior, W train windows, V validation windows, B batch, N chunk
length, A = 25.

Batches are drawn with replacement (``sample_batch``); a window is N + 1 frames, the anchor and
the chunk (dexjax.data.windows.gather_chunks).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dexjax.data import windows
from dexjax.models.vae import VAEConfig


@struct.dataclass
class VAEData:
    """The prior on the device: frames once, windows as start indices (never materialised).

    A window is N + 1 frames: frame 0 is the anchor, frames 1 .. N the chunk
    (dexjax.data.windows.gather_chunks), in the VAE's chunk_frame.

    Attributes:
        frames: [F, A] frames of all sequences, concatenated, physical units.
        train_starts: [W] int32 first frame of each training window.
        val_starts: [V] int32 first frame of each validation window.
        mean: [A] normalisation mean of the chunks (physical units, in the chunk frame).
        std: [A] normalisation std of the chunks.
        state_mean, state_std: [A] mean and std of the prior's frames (absolute robot states),
            which normalise a policy's state inputs.
    """

    frames: jax.Array
    train_starts: jax.Array
    val_starts: jax.Array
    mean: jax.Array
    std: jax.Array
    state_mean: jax.Array
    state_std: jax.Array


def make_data(prior: Any, chunk_len: int, stride: int = 1, max_val_windows: int = 4096,
              chunk_frame: str = "anchor", jitter: tuple[float, float] = (0.0, 0.0)) -> VAEData:
    """Chunks of ``chunk_len`` frames (and their anchors) of a PriorDataset, split by sequence
    (its ``split``), with the chunks' normalisation in ``chunk_frame``.

    Args:
        prior: a ``dexjax.data.windows.PriorDataset`` (or its folder).
        chunk_len: N.
        stride: frames between training window starts.
        max_val_windows: at most this many validation windows (stride 1, evenly subsampled).
        chunk_frame: dexjax.spaces.CHUNK_FRAMES.
        jitter: the training anchor jitter (TrainConfig.anchor_jitter), included in the chunk
            statistics ("anchor" frame only).

    Raises:
        ValueError: a frame with a NaN or infinite value; no training or no validation window of
            N + 1 frames.
    """
    if isinstance(prior, (str, Path)):
        prior = windows.load_prior(prior)
    windows.check_finite_frames(prior.frames)
    split = np.asarray(prior.split)
    train_ids = np.flatnonzero(split == 0)
    val_ids = np.flatnonzero(split == 1)
    train = np.asarray(windows.window_starts(prior.seq_offsets, train_ids, chunk_len + 1, stride))
    val = np.asarray(windows.window_starts(prior.seq_offsets, val_ids, chunk_len + 1, 1))
    for name, starts, ids in (("training", train, train_ids), ("validation", val, val_ids)):
        if len(starts) == 0:
            raise ValueError(
                f"the prior has no {name} window of N + 1 = {chunk_len + 1} frames ({len(ids)} "
                f"{name} sequences); use a shorter chunk_len or a prior with more/longer sequences"
            )
    if len(val) > max_val_windows:
        val = val[np.linspace(0, len(val) - 1, max_val_windows).round().astype(np.int64)]
    frames = np.asarray(prior.frames, np.float32)
    mean, std = windows.chunk_stats(frames, train, chunk_len, chunk_frame,
                                    jitter=jitter if chunk_frame == "anchor" else (0.0, 0.0))
    return VAEData(
        frames=jnp.asarray(frames, jnp.float32),
        train_starts=jnp.asarray(train, jnp.int32),
        val_starts=jnp.asarray(val, jnp.int32),
        mean=jnp.asarray(mean),
        std=jnp.asarray(std),
        state_mean=jnp.asarray(prior.mean, jnp.float32),
        state_std=jnp.asarray(prior.std, jnp.float32),
    )


def chunks_at(data: VAEData, starts: jax.Array, cfg: VAEConfig,
              jitter: tuple[float, float] = (0.0, 0.0), eps: jax.Array | None = None) -> jax.Array:
    """[B, N, A] normalised chunks (in cfg.chunk_frame) of the windows at ``starts`` [B]; with
    ``eps`` [B, 6], anchors jittered by ``jitter`` (dexjax.data.windows.gather_chunks)."""
    tau = windows.gather_chunks(data.frames, starts, cfg.chunk_len, cfg.chunk_frame, jitter, eps)
    return (tau - data.mean) / data.std


def sample_batch(data: VAEData, key: jax.Array, batch_size: int, cfg: VAEConfig,
                 jitter: tuple[float, float] = (0.0, 0.0)) -> jax.Array:
    """[batch_size, N, A] normalised training chunks drawn with replacement; a nonzero ``jitter``
    (position sigma m, rotation sigma rad) moves each anchor by a fresh draw."""
    idx = jax.random.randint(key, (batch_size,), 0, data.train_starts.shape[0])
    use = any(jitter) and cfg.chunk_frame == "anchor"
    eps = jax.random.normal(jax.random.fold_in(key, 1), (batch_size, 6)) if use else None
    return chunks_at(data, data.train_starts[idx], cfg, jitter, eps)
