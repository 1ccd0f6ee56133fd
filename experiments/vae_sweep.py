"""VAE sweep over latent dimension D x chunk length N (the paper's Fig.: the knee near D = 20,
N = 15). One table row per config and seed, and a heatmap of the validation errors.

Seeds of one (D, N) train together in one compiled program (``jax.vmap`` of
``dexjax.train.vae_loop.make_train``); different (D, N) are separate compiled runs. With several
visible devices the seeds of a config are spread over them (``dexjax.parallel.map_sharded``).

    python experiments/vae_sweep.py --prior runs/prior --out runs/vae_sweep
    python experiments/vae_sweep.py --prior runs/prior --out runs/s --latent-dims 5 20 \
        --chunk-lens 10 15 --seeds 0 1 2 --train.steps 300
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from dexjax import schema as S
from dexjax.configs import add_dataclass_args, dataclass_from_args
from dexjax.models.vae import VAEConfig
from dexjax.parallel import map_sharded
from dexjax.results import ResultsDir
from dexjax.train.vae_config import TrainConfig
from dexjax.train.vae_data import VAEData, make_data
from dexjax.train.vae_loop import make_train


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """The D x N sweep.

    Attributes:
        prior: the prior folder (``dexjax prior build``).
        out: the results folder.
        latent_dims: D values (rows of the heatmap).
        chunk_lens: N values in frames (columns).
        seeds: training seeds; all seeds of one (D, N) run in one vmapped program.
        vae: the base model config (latent_dim and chunk_len are replaced per cell).
        train: the training config of every cell.
    """

    prior: str = "runs/prior"
    out: str = "runs/vae_sweep"
    latent_dims: tuple[int, ...] = (2, 5, 10, 20, 40)
    chunk_lens: tuple[int, ...] = (5, 10, 15, 20, 30)
    seeds: tuple[int, ...] = (0,)
    vae: VAEConfig = VAEConfig()
    train: TrainConfig = TrainConfig(steps=1000, log_every=100, eval_every=500)

    def __post_init__(self):
        for name in ("latent_dims", "chunk_lens", "seeds"):
            v = getattr(self, name)
            if not isinstance(v, tuple) or not v or len(set(v)) != len(v):
                raise ValueError(
                    f"SweepConfig.{name} must be a non-empty tuple of distinct values, got {v!r}"
                )
        if min(self.latent_dims) < 1 or min(self.chunk_lens) < 1:
            raise ValueError("SweepConfig: latent_dims and chunk_lens must be >= 1")

    def cells(self) -> list[VAEConfig]:
        """The model config of every (D, N), N-major (configs of one N share their windows)."""
        return [
            dataclasses.replace(self.vae, latent_dim=d, chunk_len=n)
            for n in self.chunk_lens
            for d in self.latent_dims
        ]


def train_seeds(
    cfg: VAEConfig, train_cfg: TrainConfig, data: VAEData, seeds: tuple[int, ...]
) -> tuple[dict, dict[str, float]]:
    """Train every seed of one config in one compiled program.

    Returns:
        (metrics, timing): metrics with a leading seed axis (numpy), and compile_s / train_s.
    """
    train = make_train(cfg, train_cfg)
    keys = jax.numpy.stack([jax.random.PRNGKey(s) for s in seeds])
    # The seeds are spread over every visible device (one device: a plain jit(vmap)).
    timings: dict = {}
    _, metrics = map_sharded(lambda d, key: train(key, d), (np.asarray(keys),), shared_args=(data,),
                             timings=timings)
    return metrics, {S.COMPILE_S: timings["compile_s"], S.TRAIN_S: timings["run_s"]}


def rows_of(
    cfg: VAEConfig, seeds: tuple[int, ...], metrics: dict, timing: dict, num_train_windows: int
) -> list[dict[str, Any]]:
    """One table row per seed (dexjax.schema.SWEEP_TABLE)."""
    rows = []
    for i, seed in enumerate(seeds):
        row = {
            S.LATENT_DIM: cfg.latent_dim,
            S.CHUNK_LEN: cfg.chunk_len,
            S.SEED: seed,
            S.COMPRESSION: cfg.latent_dim / (cfg.chunk_len * cfg.action_dim),
            S.TRAIN_WINDOWS: num_train_windows,
            **{S.VAE_METRICS_TABLE.column(k): float(v[i]) for k, v in metrics["val"].items()},
            S.FINAL_TRAIN_LOSS: float(np.mean(metrics["train"][S.LOSS][i, -10:])),
            S.SEEDS_IN_PROGRAM: len(seeds),
            S.COMPILE_S: timing[S.COMPILE_S],
            S.TRAIN_S: timing[S.TRAIN_S],
            S.TRAIN_S_PER_SEED: timing[S.TRAIN_S] / len(seeds),
        }
        rows.append(row)
    return rows


def plot_heatmaps(
    rows: list[dict],
    path: str | Path,
    metrics: tuple[str, ...] = (S.VAL_JOINT_RAD, S.VAL_WRIST_MM, S.VAL_KL),
) -> Path:
    """Heatmaps (latent dim x chunk length) of seed-mean validation metrics, values written in."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ds = sorted({r[S.LATENT_DIM] for r in rows})
    ns = sorted({r[S.CHUNK_LEN] for r in rows})
    labels = {
        S.VAL_JOINT_RAD: "joint error (rad)",
        S.VAL_WRIST_MM: "wrist position error (mm)",
        S.VAL_KL: "KL (nats / chunk)",
        S.VAL_ROT_DEG: "wrist rotation error (deg)",
    }
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.6 * len(metrics), 3.8), squeeze=False)
    for ax, m in zip(axes[0], metrics):
        grid = np.full((len(ds), len(ns)), np.nan)
        for i, d in enumerate(ds):
            for j, n in enumerate(ns):
                vals = [r[m] for r in rows if r[S.LATENT_DIM] == d and r[S.CHUNK_LEN] == n]
                if vals:
                    grid[i, j] = np.mean(vals)
        im = ax.imshow(
            grid, origin="lower", cmap="viridis_r" if m != S.VAL_KL else "viridis", aspect="auto"
        )
        for i in range(len(ds)):
            for j in range(len(ns)):
                ax.text(
                    j,
                    i,
                    f"{grid[i, j]:.3g}",
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="w" if np.isfinite(grid[i, j]) and grid[i, j] > np.nanmean(grid) else "k",
                )
        ax.set_xticks(range(len(ns)), [str(n) for n in ns])
        ax.set_yticks(range(len(ds)), [str(d) for d in ds])
        ax.set(
            xlabel="chunk length N (frames, 30 fps)", ylabel="latent dim D", title=labels.get(m, m)
        )
        fig.colorbar(im, ax=ax)
    fig.suptitle("VAE validation reconstruction (mean over seeds)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_sweep(cfg: SweepConfig, show: bool = True) -> ResultsDir:
    """Train every cell and seed; write config, tables/sweep.csv, figures/heatmap.png, summary."""
    rd = ResultsDir(cfg.out)
    rd.write_config(cfg, study="vae_sweep")
    rows: list[dict] = []
    data_by_n: dict[int, VAEData] = {}
    t0 = time.perf_counter()
    for cell in cfg.cells():
        if cell.chunk_len not in data_by_n:
            data_by_n = {
                cell.chunk_len: make_data(
                    cfg.prior, cell.chunk_len, cfg.train.stride, cfg.train.max_val_windows
                )
            }
        data = data_by_n[cell.chunk_len]
        metrics, timing = train_seeds(cell, cfg.train, data, cfg.seeds)
        new = rows_of(cell, cfg.seeds, metrics, timing, int(data.train_starts.shape[0]))
        rows.extend(new)
        rd.write_table(S.SWEEP_TABLE.name, rows)  # after every cell, so a long sweep can be watched
        if show:
            r = new[0]
            print(
                f"D={cell.latent_dim:3d} N={cell.chunk_len:3d}: joint {r[S.VAL_JOINT_RAD]:.4f} "
                f"rad  wrist {r[S.VAL_WRIST_MM]:.2f} mm  KL {r[S.VAL_KL]:.2f}  "
                f"train {timing[S.TRAIN_S]:.1f}s compile {timing[S.COMPILE_S]:.1f}s",
                flush=True,
            )
    plot_heatmaps(rows, rd.figure_path("heatmap"))
    best = min(rows, key=lambda r: r[S.VAL_JOINT_RAD])
    rd.write_summary(
        {
            "cells": len(cfg.cells()),
            "seeds": len(cfg.seeds),
            "total_s": time.perf_counter() - t0,
            "best_joint_rad": best[S.VAL_JOINT_RAD],
            "best_cell": [best[S.LATENT_DIM], best[S.CHUNK_LEN]],
        }
    )
    return rd


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_dataclass_args(p, SweepConfig)
    cfg = dataclass_from_args(SweepConfig(), p.parse_args(argv))
    rd = run_sweep(cfg)
    print(f"wrote {rd.path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
