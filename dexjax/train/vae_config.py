"""The optimisation settings of one VAE training run.

``TrainConfig`` is saved with every VAE checkpoint (dexjax.train.vae_checkpoint) and compared on
resume, so its field names are an on-disk format.
"""

from __future__ import annotations

import dataclasses
import math

from dexjax.configs import check_positive_ints
from dexjax.spaces import Tolerances


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation of the VAE.

    Attributes:
        steps: optimiser steps in the whole run.
        batch_size: windows per step.
        lr: peak learning rate of the warm-up + cosine schedule.
        warmup_steps: linear warm-up of the learning rate from 0.
        end_lr_frac: final learning rate as a fraction of ``lr``.
        weight_decay: AdamW decoupled weight decay.
        grad_clip: clip gradients to this global norm.
        stride: frames between window starts (1 = every window).
        seed: seed of initialisation and batch sampling.
        log_every: steps per jitted block (one metrics line, one progress-bar update).
        eval_every: steps between validation passes and checkpoints (a multiple of log_every).
        max_val_windows: validation windows used (evenly spaced over all of them).
        keep_checkpoints: how many checkpoints to keep.
        tolerances: the task's tolerances that weigh the reconstruction error per group of
            dimensions (dexjax.spaces.Tolerances; None = the paper's plain normalised MSE).
            The policies' tolerances are kept. A trade-off measured on the default quickstart
            (same prior, size, steps; 20 demos; latent policy evaluated on 128 C episodes, clean
            / noisy): a tighter wrist-rotation tolerance in the VAE alone lets the decoder
            express the demos better, as rotation errors compound over consecutive plans
            (dexjax.evaluate.cover replay: rot_rad 2 deg lifted 85%, within 3 cm 70%; 1.5 deg
            100% / 100%; 1 deg 95% / 95%, and 100% / 100% for seed 1), but the latent policy on
            it lifts less (2 deg: 76% / 74%; 1.5 deg: 56% / 57%; 1 deg: 42% / 52%). 2 deg is
            kept.
        patience: stop when this many validation passes in a row (one every ``eval_every``
            steps) bring no held-out reconstruction 0.1% below the best before them; the run
            is then finished (0 = train all ``steps``).
        anchor_jitter_mm, anchor_jitter_deg: std of a random move (per axis, mm) and turn (per
            rotation-vector axis, deg) of each training chunk's anchor (chunk_frame "anchor"
            only; 0 = none), drawn afresh every step; the chunk statistics include it. A decoder
            trained so can express chunks that start away from their anchor and lead back, which
            is what a plan made on a drifted or noisy sensed pose needs.
    """

    steps: int = 2000
    batch_size: int = 256
    lr: float = 2e-3
    warmup_steps: int = 100
    end_lr_frac: float = 0.05
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    stride: int = 1
    seed: int = 0
    log_every: int = 100
    eval_every: int = 500
    max_val_windows: int = 4096
    keep_checkpoints: int = 2
    tolerances: Tolerances | None = Tolerances()
    anchor_jitter_mm: float = 0.0
    anchor_jitter_deg: float = 0.0
    patience: int = 0

    @property
    def anchor_jitter(self) -> tuple[float, float]:
        """(position sigma m, rotation sigma rad) of the anchor jitter."""
        return self.anchor_jitter_mm / 1000.0, math.radians(self.anchor_jitter_deg)

    def __post_init__(self):
        check_positive_ints(
            self, "steps", "batch_size", "stride", "log_every", "eval_every", "max_val_windows",
            "keep_checkpoints",
        )
        if not isinstance(self.patience, int) or isinstance(self.patience, bool) \
                or self.patience < 0:
            raise ValueError(f"TrainConfig.patience must be an int >= 0, got {self.patience!r}")
        if not isinstance(self.warmup_steps, int) or not 0 <= self.warmup_steps < self.steps:
            raise ValueError(
                f"TrainConfig.warmup_steps must be an int in [0, steps={self.steps}), "
                f"got {self.warmup_steps!r}"
            )
        if self.eval_every % self.log_every:
            raise ValueError(
                f"TrainConfig.eval_every={self.eval_every} must be a multiple of "
                f"log_every={self.log_every}"
            )
        for name in ("lr", "weight_decay", "grad_clip", "end_lr_frac", "anchor_jitter_mm",
                     "anchor_jitter_deg"):
            v = getattr(self, name)
            if not (0.0 <= v < float("inf")):
                raise ValueError(f"TrainConfig.{name} must be finite and >= 0, got {v!r}")
        if self.lr == 0.0 or self.grad_clip == 0.0:
            raise ValueError("TrainConfig.lr and grad_clip must be > 0")
