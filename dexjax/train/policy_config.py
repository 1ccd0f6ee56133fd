"""The settings of one behaviour-cloning run of the ACT-style policy (step 2 of the method), and
the arithmetic of its epochs.

``PolicyTrainConfig`` is saved with every policy checkpoint (dexjax.train.policy_checkpoint) and
compared on resume, so its field names are an on-disk format.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from dexjax import schema as S
from dexjax.configs import check_positive_ints
from dexjax.models.policy import ACT_SIZES, PolicyConfig
from dexjax.spaces import Tolerances

EPOCH_UNITS: tuple[str, ...] = ("windows", "act")
"""What one epoch is: "windows" = one shuffled pass over every window of every demo (the
remainder of W / B dropped); "act" = one window per demo at a uniformly random anchor frame
(ACT's EpisodicDataset), shuffled, in batches of B with the last, partial batch kept (ACT's
DataLoader keeps it: drop_last=False)."""

LR_SCHEDULES: tuple[str, ...] = ("constant", "cosine")
"""The learning rate over the run: "constant" = lr; "cosine" = a linear warm-up from 0 over
warmup_steps, then a cosine decay to end_lr_frac x lr at the run's last step (the VAE's
schedule, dexjax.train.schedule.warmup_cosine)."""


@dataclasses.dataclass(frozen=True)
class PolicyTrainConfig:
    """One behaviour-cloning run.

    Attributes:
        policy: the network and chunking.
        epochs: epochs of the run (``epoch_unit``'s).
        batch_size: windows per step (capped at the windows of an epoch).
        lr: AdamW learning rate (the peak of the cosine schedule).
        weight_decay: AdamW weight decay.
        grad_clip: global gradient-norm clip.
        loss_on_padding: count padded target frames (held first/last action) in the loss.
        eval_every: epochs between calls of ``fit``'s eval_fn and between ``make_train``'s
            parameter snapshots (0 = never).
        checkpoint_every: epochs between checkpoints in ``fit`` (0 = only at the end).
        seed: the run's seed (``fit`` / ``train_policy``; ``make_train`` takes a key).
        tolerances: the task's tolerances weighing the loss per group of dimensions
            (dexjax.spaces.Tolerances, as the VAE's; None = plain normalised MSE).
        obs_noise: factor on the paper's observation noise applied to the training windows'
            states, object pose and anchor (``gather_batch``; 0 = the clean demos).
        epoch_unit: what one epoch is (EPOCH_UNITS): "windows" = every window of every demo once
            (W // B steps), "act" = one random window per demo (ceil(demos / B) steps, the last
            batch partial: its padded rows are masked out of the loss).
        lr_schedule: "constant" or "cosine" (LR_SCHEDULES): linear warm-up, then cosine decay
            to end_lr_frac x lr at step epochs x steps_per_epoch. A cosine run cannot be
            continued with more epochs (its schedule would change).
        warmup_steps: optimiser steps of the cosine schedule's linear warm-up from 0.
        end_lr_frac: the cosine schedule's final learning rate as a fraction of ``lr`` (the
            VAE's name for it); 0.1 keeps the last epochs learning a little.
        ema_decay: d of an exponential moving average of the params, updated after every step
            (ema = d ema + (1 - d) params, started at the initial params, so no bias
            correction); 0 = off. When on, the EMA params are the policy that is evaluated,
            snapshotted, returned and loaded (``load_policy``); the raw params and the optimiser
            state are still checkpointed, so a resumed run is the uninterrupted one.
        latent_reg: lambda of the latent head's term lambda x mean_d ((z - mu) / sigma)^2, with
            (mu, sigma) the frozen VAE encoder's posterior of the target chunk
            (dexjax.train.policy_loss; 0 = the paper; the direct head has no z).
        latent_noise: s, the latent head decodes z + s x sigma x N(0, 1) in training (sigma the
            posterior std of the target chunk; 0 = off; not in evaluation).
    """

    policy: PolicyConfig = PolicyConfig()
    epochs: int = 100
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    loss_on_padding: bool = True
    eval_every: int = 0
    checkpoint_every: int = 0
    seed: int = 0
    tolerances: Tolerances | None = Tolerances()
    obs_noise: float = 0.0
    epoch_unit: str = "windows"
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    end_lr_frac: float = 0.1
    ema_decay: float = 0.0
    latent_reg: float = 0.0
    latent_noise: float = 0.0

    def __post_init__(self):
        if not isinstance(self.policy, PolicyConfig):
            raise ValueError(
                f"PolicyTrainConfig.policy must be a PolicyConfig, got {self.policy!r}"
            )
        check_positive_ints(self, "epochs", "batch_size")
        for name in ("eval_every", "checkpoint_every", "seed", "warmup_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"PolicyTrainConfig.{name} must be an int >= 0, got {v!r}")
        for name, known in (("epoch_unit", EPOCH_UNITS), ("lr_schedule", LR_SCHEDULES)):
            if getattr(self, name) not in known:
                raise ValueError(f"PolicyTrainConfig.{name} is {getattr(self, name)!r}; expected "
                                 f"one of {known}")
        for name in ("obs_noise", "latent_reg", "latent_noise"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"PolicyTrainConfig.{name} must be finite and >= 0, got {v!r}")
        for name in ("lr", "weight_decay", "grad_clip"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0) or (name == "lr" and v == 0):
                raise ValueError(f"PolicyTrainConfig.{name} must be finite and > 0, got {v!r}")
        if not 0.0 <= self.end_lr_frac <= 1.0:
            raise ValueError(f"PolicyTrainConfig.end_lr_frac must be in [0, 1], got "
                             f"{self.end_lr_frac!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"PolicyTrainConfig.ema_decay must be in [0, 1), got "
                             f"{self.ema_decay!r}")


ACT_RECIPE = {"lr": 1e-5, "weight_decay": 1e-4, "batch_size": 8, "epoch_unit": "act"}
"""ACT's optimisation (FACTS.md 4): AdamW lr, weight decay, batch, and its epoch unit."""


def act_recipe(cfg: PolicyTrainConfig) -> PolicyTrainConfig:
    """``cfg`` with ACT's recipe (FACTS.md 4; LeRobot's ACT): AdamW lr 1e-5, weight decay 1e-4,
    batch 8, "act" epochs (one window per demo), and the policy's sizes of
    ``PolicyConfig.paper`` (E 512, 8 heads, 4 encoder and 1 decoder layers, ff 3200, dropout
    0.1; its other fields kept). Everything else (epochs, schedule, EMA, ...) is ``cfg``'s."""
    return dataclasses.replace(cfg, **ACT_RECIPE,
                               policy=dataclasses.replace(cfg.policy, **ACT_SIZES))


def batch_rows(cfg: PolicyTrainConfig, num_windows: int, num_demos: int) -> int:
    """B, the rows of every step's batch: batch_size capped at the windows of one epoch
    (num_windows for "windows", num_demos for "act")."""
    return min(cfg.batch_size, num_demos if cfg.epoch_unit == "act" else num_windows)


def steps_per_epoch(cfg: PolicyTrainConfig, num_windows: int, num_demos: int) -> int:
    """Optimiser steps of one epoch: W // B for "windows" (the remainder dropped), ceil(demos / B)
    for "act" (the last batch partial)."""
    b = batch_rows(cfg, num_windows, num_demos)
    return math.ceil(num_demos / b) if cfg.epoch_unit == "act" else num_windows // b


def samples_per_epoch(cfg: PolicyTrainConfig, num_windows: int, num_demos: int) -> int:
    """Training windows seen in one epoch: steps x B for "windows", one per demo for "act"."""
    if cfg.epoch_unit == "act":
        return num_demos
    return steps_per_epoch(cfg, num_windows, num_demos) * batch_rows(cfg, num_windows, num_demos)


def progress_columns(cfg: PolicyTrainConfig, epoch: int, num_windows: int,
                     num_demos: int) -> dict:
    """The row columns that say how far training had gone after ``epoch`` epochs:
    {S.EPOCH_UNIT, S.STEPS (optimiser steps), S.SAMPLES (windows seen)}."""
    return {
        S.EPOCH_UNIT: cfg.epoch_unit,
        S.STEPS: int(epoch) * steps_per_epoch(cfg, num_windows, num_demos),
        S.SAMPLES: int(epoch) * samples_per_epoch(cfg, num_windows, num_demos),
    }
