"""The settings of one behaviour-cloning run of the ACT-style policy (step 2 of the method).

``PolicyTrainConfig`` is saved with every policy checkpoint (dexjax.train.policy_checkpoint) and
compared on resume, so its field names are an on-disk format.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dexjax.configs import check_positive_ints
from dexjax.models.policy import PolicyConfig
from dexjax.spaces import Tolerances


@dataclasses.dataclass(frozen=True)
class PolicyTrainConfig:
    """One behaviour-cloning run.

    Attributes:
        policy: the network and chunking.
        epochs: passes over all windows.
        batch_size: windows per step (capped at the number of windows).
        lr: AdamW learning rate (constant).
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

    def __post_init__(self):
        if not isinstance(self.policy, PolicyConfig):
            raise ValueError(
                f"PolicyTrainConfig.policy must be a PolicyConfig, got {self.policy!r}"
            )
        check_positive_ints(self, "epochs", "batch_size")
        for name in ("eval_every", "checkpoint_every", "seed"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"PolicyTrainConfig.{name} must be an int >= 0, got {v!r}")
        if not (np.isfinite(self.obs_noise) and self.obs_noise >= 0):
            raise ValueError(f"PolicyTrainConfig.obs_noise must be finite and >= 0, got "
                             f"{self.obs_noise!r}")
        for name in ("lr", "weight_decay", "grad_clip"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0) or (name == "lr" and v == 0):
                raise ValueError(f"PolicyTrainConfig.{name} must be finite and > 0, got {v!r}")
