"""The policy's optimiser: the run's step count, its learning rate (constant or the shared
warm-up + cosine schedule), AdamW with gradient clipping, and the EMA of the params."""

from __future__ import annotations

from typing import Any

import jax
import optax

from dexjax.train.policy_config import PolicyTrainConfig, steps_per_epoch
from dexjax.train.policy_data import PolicyData
from dexjax.train.schedule import warmup_cosine


def run_steps(cfg: PolicyTrainConfig, data: PolicyData) -> int:
    """Optimiser steps of the whole run: epochs x steps_per_epoch."""
    return cfg.epochs * steps_per_epoch(cfg, data.num_windows, data.num_demos)


def learning_rate(cfg: PolicyTrainConfig, total_steps: int | None = None) -> float | optax.Schedule:
    """``cfg.lr`` (constant) or the cosine schedule step -> lr over ``total_steps`` (the run's,
    ``run_steps``; needed by "cosine" only)."""
    if cfg.lr_schedule == "constant":
        return cfg.lr
    if total_steps is None:
        raise ValueError("PolicyTrainConfig.lr_schedule 'cosine' needs the run's total_steps "
                         "(run_steps); None given")
    return warmup_cosine(cfg.lr, cfg.warmup_steps, total_steps, cfg.end_lr_frac)


def make_optimizer(cfg: PolicyTrainConfig,
                   total_steps: int | None = None) -> optax.GradientTransformation:
    """Global-norm clipping, then AdamW at ``learning_rate(cfg, total_steps)``."""
    return optax.chain(
        optax.clip_by_global_norm(cfg.grad_clip),
        optax.adamw(learning_rate(cfg, total_steps), weight_decay=cfg.weight_decay),
    )


def ema_update(ema: Any, params: Any, decay: float) -> Any:
    """decay x ema + (1 - decay) x params, leaf by leaf (no bias correction: the EMA starts at
    the initial params, not at zeros); None stays None (no EMA)."""
    if ema is None:
        return None
    return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, ema, params)
