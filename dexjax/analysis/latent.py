"""Latent analysis of a trained chunk VAE: sliding-window encoding, PCA of the latent path, a
smoothness measure, and the paper's chained reconstruction.

Shape letters: T frames, N chunk length, W = T - N + 1 windows (stride 1), D latent, A = 25, K
principal components.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dexjax.data.containers import Trajectory, load
from dexjax.data.resample import resample_actions
from dexjax.data.windows import gather_chunks, gather_windows
from dexjax.models.vae import VAEConfig, decode_fn, encode_fn
from dexjax.results import ResultsDir, savefig
from dexjax.spaces import chunk_to_world
from dexjax.train.metrics import action_errors
from dexjax.train.vae_checkpoint import load_vae


def _windows(x: jax.Array, n: int) -> jax.Array:
    """All windows of n frames at stride 1: x [T, A] -> [W, n, A]."""
    if x.ndim != 2 or x.shape[0] < n:
        raise ValueError(f"sequence has shape {x.shape}; expected [T, A] with T >= N = {n}")
    return gather_windows(x, jnp.arange(x.shape[0] - n + 1), n)


def sequence_chunks(cfg: VAEConfig, actions: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Every chunk (stride 1) of a sequence of actions [T, A] (physical, world) in the VAE's
    chunk_frame, each anchored on the frame before it (the first on the first frame itself):
    (chunks [W, N, A] physical, in their frame; anchors [W, A]), W = T - N + 1."""
    padded = jnp.concatenate([actions[:1], actions], axis=0)
    starts = jnp.arange(actions.shape[0] - cfg.chunk_len + 1)
    return gather_chunks(padded, starts, cfg.chunk_len, cfg.chunk_frame), padded[starts]


def sliding_latents(params: Any, cfg: VAEConfig, x: jax.Array) -> jax.Array:
    """Posterior means of every chunk: x [W, N, A] normalised chunks -> [W, D]."""
    mean, _, _ = encode_fn(params, cfg)(x)
    return mean


def chained_reconstruction(
    reconstruct_fn: Callable[[jax.Array], jax.Array], x: jax.Array, n: int
) -> jax.Array:
    """The paper's chained reconstruction of a whole sequence.

    Every window of n frames (stride 1) is reconstructed; the output takes all n frames of the
    first window's reconstruction, then the last frame of each following window's.

    Args:
        reconstruct_fn: windows [W, n, A] -> reconstructions [W, n, A].
        x: [T, A] sequence (T >= n).
        n: window length N.

    Returns:
        [T, A] the chained reconstruction.
    """
    rec = reconstruct_fn(_windows(jnp.asarray(x), n))
    return jnp.concatenate([rec[0], rec[1:, -1]], axis=0)


def vae_reconstruct_fn(params: Any, cfg: VAEConfig) -> Callable[[jax.Array], jax.Array]:
    """windows [W, N, A] -> decode(encode mean) [W, N, A], normalised units."""
    enc, dec = encode_fn(params, cfg), decode_fn(params, cfg)
    return jax.jit(lambda tau: dec(enc(tau)[0]))


@dataclasses.dataclass(frozen=True)
class PCAResult:
    """PCA of a point cloud or path.

    Attributes:
        mean: [D] the centre.
        components: [K, D] unit principal directions, by decreasing variance.
        explained_variance_ratio: [K] share of the total variance along each direction.
        scores: [T, K] the centred points projected on the directions.
    """

    mean: np.ndarray
    components: np.ndarray
    explained_variance_ratio: np.ndarray
    scores: np.ndarray


def pca(x: np.ndarray, k: int | None = None) -> PCAResult:
    """PCA of x [T, D] by SVD of the centred data; k components (default min(T, D))."""
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or len(x) < 2:
        raise ValueError(f"pca: expected [T, D] with T >= 2, got shape {x.shape}")
    k = min(x.shape) if k is None else k
    if not 1 <= k <= min(x.shape):
        raise ValueError(f"pca: k = {k}; expected 1..{min(x.shape)} for data of shape {x.shape}")
    mean = x.mean(0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    var = s**2
    ratio = var / var.sum() if var.sum() > 0 else np.zeros_like(var)
    return PCAResult(mean, vt[:k], ratio[:k], (x - mean) @ vt[:k].T)


def roughness(path: np.ndarray) -> float:
    """Smoothness measure of a path [T, D]: mean squared step over the mean squared deviation.

        r = mean_t ||x_{t+1} - x_t||^2 / mean_t ||x_t - mean(x)||^2

    Scale-free: ~2 for white noise, ~w^2 for a sine of w rad/frame; lower is smoother.
    """
    path = np.asarray(path, np.float64)
    if path.ndim != 2 or len(path) < 2:
        raise ValueError(f"roughness: expected [T, D] with T >= 2, got shape {path.shape}")
    spread = np.mean(np.sum((path - path.mean(0)) ** 2, axis=-1))
    step = np.mean(np.sum(np.diff(path, axis=0) ** 2, axis=-1))
    return float(step / spread) if spread > 0 else float("nan")


def plot_latent_analysis(
    path: str | Path,
    actions: np.ndarray,
    chained: np.ndarray,
    latents: np.ndarray,
    title: str = "",
    joints: tuple[int, ...] = (0, 4, 7, 10),
) -> Path:
    """Figure: latent path in its first two PCs (coloured by time), explained variance, and a few
    joint angles of the input against the chained reconstruction.

    Args:
        path: the PNG to write.
        actions, chained: [T, A] physical units.
        latents: [W, D] sliding-window latents.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = pca(latents, k=min(latents.shape[1], latents.shape[0], 10))
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    sc = ax[0].scatter(
        res.scores[:, 0],
        res.scores[:, 1] if res.scores.shape[1] > 1 else np.zeros(len(res.scores)),
        c=np.arange(len(res.scores)),
        s=6,
        cmap="viridis",
    )
    ax[0].plot(
        res.scores[:, 0],
        res.scores[:, 1] if res.scores.shape[1] > 1 else np.zeros(len(res.scores)),
        lw=0.5,
        c="0.6",
    )
    fig.colorbar(sc, ax=ax[0], label="window start (frame)")
    ax[0].set(
        xlabel="PC 1", ylabel="PC 2", title=f"latent path (roughness {roughness(latents):.3f})"
    )
    ax[1].bar(np.arange(1, len(res.explained_variance_ratio) + 1), res.explained_variance_ratio)
    ax[1].set(xlabel="component", ylabel="explained variance ratio", title="PCA of the latents")
    t = np.arange(len(actions))
    for j in joints:
        (line,) = ax[2].plot(t, actions[:, j], lw=1, label=f"joint {j}")
        ax[2].plot(t, chained[:, j], lw=1, ls="--", c=line.get_color())
    ax[2].set(
        xlabel="frame", ylabel="rad", title="input (solid) vs chained reconstruction (dashed)"
    )
    ax[2].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = savefig(fig, path, dpi=110)
    plt.close(fig)
    return path


def analyze_actions(
    params: Any, cfg: VAEConfig, mean: np.ndarray, std: np.ndarray, actions: np.ndarray
) -> dict[str, Any]:
    """Sliding latents and chained reconstruction of one sequence of physical actions [T, A]
    (chunks in the VAE's chunk_frame, anchored on the true previous frame: ``sequence_chunks``).

    Returns a dict: latents [W, D], chained [T, A] (physical units), errors (per-frame [T] arrays
    of ``action_errors``), and the scalars joint_rad, wrist_mm, rot_deg (means over frames),
    roughness of the latent path, and pca_ratio (explained variance ratios).
    """
    chunks, anchors = sequence_chunks(cfg, jnp.asarray(actions, jnp.float32))
    x = (chunks - mean) / std
    latents = np.asarray(sliding_latents(params, cfg, x))
    rec = chunk_to_world(vae_reconstruct_fn(params, cfg)(x) * std + mean, anchors, cfg.chunk_frame)
    chained = np.asarray(chained_reconstruction(lambda _: rec, actions, cfg.chunk_len))
    errs = {k: np.asarray(v) for k, v in action_errors(jnp.asarray(actions), chained).items()}
    return dict(
        latents=latents,
        chained=chained,
        errors=errs,
        joint_rad=float(errs["joint_rad"].mean()),
        wrist_mm=float(errs["wrist_mm"].mean()),
        rot_deg=float(errs["rot_deg"].mean()),
        roughness=roughness(latents),
        pca_ratio=pca(latents).explained_variance_ratio.tolist(),
    )


def analyze_trajectory(
    vae_dir: str | Path, trajectory: str | Path, out_dir: str | Path, hand_only: bool = False
) -> dict[str, Any]:
    """``dexjax vae analyze``: chained reconstruction + latent figure of one Trajectory file.

    The trajectory is resampled to 30 fps if needed. With ``hand_only`` (a sequence without wrist
    motion) only the joint error is reported. Writes figures/latent.png and summary.json.
    """
    cfg, params, mean, std, _, _ = load_vae(vae_dir)
    traj = load(trajectory, expect=Trajectory)
    actions = np.asarray(traj.actions, np.float32)
    if abs(traj.fps - 30.0) > 1e-6:
        actions = np.asarray(resample_actions(actions, traj.fps, 30.0), np.float32)
    if np.isnan(actions).any():
        raise ValueError(f"{trajectory}: {int(np.isnan(actions).any(-1).sum())} frames hold NaN")
    res = analyze_actions(params, cfg, mean, std, actions)
    rd = ResultsDir(out_dir)
    fig = plot_latent_analysis(
        rd.figure_path("latent"),
        actions,
        res["chained"],
        res["latents"],
        title=f"{Path(trajectory).name}: chained reconstruction {res['joint_rad']:.4f} rad",
    )
    summary = {
        "trajectory": str(trajectory),
        "frames": len(actions),
        "vae": str(vae_dir),
        "joint_rad": res["joint_rad"],
        "roughness": res["roughness"],
        "pca_ratio_top3": res["pca_ratio"][:3],
        "figure": str(fig),
    }
    if not hand_only:
        summary.update(wrist_mm=res["wrist_mm"], rot_deg=res["rot_deg"])
    rd.write_summary(summary)
    return summary
