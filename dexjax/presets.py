"""The quickstart's settings: one dataclass holding every stage's config, and its named scale
presets ("tiny", "default", "paper"). dexjax.pipeline runs them; the studies in experiments/
start from them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from dexjax.configs import get_path, replace_paths
from dexjax.data.generator import GeneratorConfig
from dexjax.evaluate.backends import EvalConfig
from dexjax.models.policy import ACT_SIZES, PolicyConfig
from dexjax.models.vae import VAEConfig
from dexjax.retarget.prior import PriorBuildConfig
from dexjax.sim.demos import DemosConfig
from dexjax.train.policy_config import ACT_RECIPE, PolicyTrainConfig
from dexjax.train.vae_config import TrainConfig

HEADS = ("latent", "direct")

METHODS = ("default", "paper")
"""The method words (``apply_method``): "default" is dexjax's pipeline as configured, "paper"
sets everything the paper states (``PAPER_SETTINGS``)."""

PAPER_SETTINGS: dict[str, Any] = {
    # the wrist in world coordinates, for the VAE and both heads (the paper's chunks)
    "vae.chunk_frame": "absolute",
    "policy_train.policy.chunk_frame": "absolute",
    # the policy sees the sensed states, no estimate; no anchor, hence no anchor offset
    "policy_train.policy.state_source": "sensed",
    "policy_train.policy.anchor_offset": False,
    # the object as its 7-D pose
    "policy_train.policy.object_input": "pose",
    # plain MSE losses (no per-dimension tolerance weights), for the VAE and the policy
    "vae_train.tolerances": None,
    "policy_train.tolerances": None,
    # ACT's sizes (dexjax.models.policy.PolicyConfig.paper) and ACT's recipe, epochs in ACT's
    # unit (one random window per demo); no schedule, no weight average, no noise in training
    **{f"policy_train.policy.{k}": v for k, v in ACT_SIZES.items()},
    **{f"policy_train.{k}": v for k, v in ACT_RECIPE.items()},
    "policy_train.lr_schedule": "constant",
    "policy_train.ema_decay": 0.0,
    "policy_train.obs_noise": 0.0,
    # z learnt through the decoder alone: no latent term, no noise on z (lambda = 0)
    "policy_train.latent_reg": 0.0,
    "policy_train.latent_noise": 0.0,
    # Algorithm 1 as written: each chunk executed as planned, no cross-fade
    "eval.blend": "none",
}
"""Every setting the "paper" method makes, by dotted QuickstartConfig field (FACTS.md 1 and 4)."""


def method_settings(method: str) -> dict[str, Any]:
    """The fields the method word ``method`` sets (``{}`` for "default"); ValueError naming it
    and the known words otherwise."""
    if method not in METHODS:
        raise ValueError(f"method is {method!r}; expected one of {METHODS}")
    return dict(PAPER_SETTINGS) if method == "paper" else {}


def apply_method(cfg: QuickstartConfig, method: str) -> QuickstartConfig:
    """``cfg`` under the method word ``method`` (``method_settings``), recorded in its
    ``method`` field."""
    return replace_paths(cfg, {**method_settings(method), "method": method})


def check_method_flags(cfg: QuickstartConfig, given: list[str], method: str,
                       prefix: str = "") -> None:
    """ValueError in one line when a flag the user set (``given``: dotted fields, e.g. from
    dexjax.configs.given_fields) names a field that ``method`` sets, with both values."""
    settings = method_settings(method)
    for path in given:
        if path in settings and get_path(cfg, path) != settings[path]:
            raise ValueError(f"--{prefix}{path.replace('_', '-')} {get_path(cfg, path)!r} "
                             f"conflicts with --method {method}, which sets it to "
                             f"{settings[path]!r}")


@dataclasses.dataclass(frozen=True)
class QuickstartConfig:
    """Every setting of one end-to-end run (saved as the run's config.json).

    Attributes:
        scale: the preset it started from (informational).
        method: the method word it runs under (``METHODS``; set by ``apply_method``).
        seeds: the policies' training seeds (each head trains one policy per seed, together).
        prior: how the prior is built.
        vae, vae_train: the VAE and its optimisation.
        demos: the demo dataset.
        policy_train: the behaviour-cloning run (its head is set per policy).
        eval: the closed-loop evaluation (noise replaced by each of ``noise_levels``).
        noise_levels: factors on the paper's observation noise to evaluate.
        real_sequence: a [T, 21, 3] .npy of real keypoints (wrist frame) to retarget and report
            ("" = skip).
        workspace_from_scene: centre the prior's workspace (dexjax.data.workspace) on the scene's
            start palm pose, so the VAE's prior covers the poses the robot works in.
    """

    scale: str = "default"
    method: str = "default"
    seeds: tuple[int, ...] = (0, 1, 2)
    prior: PriorBuildConfig = PriorBuildConfig()
    vae: VAEConfig = VAEConfig()
    vae_train: TrainConfig = TrainConfig()
    demos: DemosConfig = DemosConfig()
    policy_train: PolicyTrainConfig = PolicyTrainConfig()
    eval: EvalConfig = EvalConfig()
    noise_levels: tuple[float, ...] = (0.0, 1.0)
    real_sequence: str = ""
    workspace_from_scene: bool = True

    def __post_init__(self):
        if self.scale not in SCALES:
            raise ValueError(f"scale is {self.scale!r}; expected one of {SCALES}")
        if self.method not in METHODS:
            raise ValueError(f"method is {self.method!r}; expected one of {METHODS}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or min(self.seeds) < 0:
            raise ValueError(f"seeds is {self.seeds}; expected distinct ints >= 0")
        if not self.noise_levels or not all(math.isfinite(n) and n >= 0
                                            for n in self.noise_levels):
            raise ValueError(f"noise_levels is {self.noise_levels}; expected finite factors "
                             ">= 0")
        if self.vae.chunk_len != self.policy_train.policy.chunk_len:
            raise ValueError(f"vae.chunk_len = {self.vae.chunk_len} but policy chunk_len = "
                             f"{self.policy_train.policy.chunk_len}: the policy decodes VAE chunks")
        if self.vae.chunk_frame != self.policy_train.policy.chunk_frame:
            raise ValueError(f"vae.chunk_frame = {self.vae.chunk_frame!r} but policy chunk_frame "
                             f"= {self.policy_train.policy.chunk_frame!r}: both heads work on the "
                             "VAE's chunks")
        if self.vae.latent_dim != self.policy_train.policy.latent_dim:
            raise ValueError(f"vae.latent_dim = {self.vae.latent_dim} but policy latent_dim = "
                             f"{self.policy_train.policy.latent_dim}")


@dataclasses.dataclass(frozen=True)
class ScalePreset:
    """The sizes that differ between the quickstart's scales (everything else is the dataclass
    defaults).

    Attributes:
        prior_sequences: generator sequences of the prior (150 frames each).
        vae_steps: VAE optimiser steps. vae_hidden: VAE LSTM (and MLP) width.
        vae_batch: VAE windows per step.
        vae_patience: validation passes (five per run) without a better held-out
            reconstruction after which the VAE's training stops (0: all vae_steps).
        demos: simulated demos made (then validated).
        epochs: policy training epochs. batch: policy windows per step.
        checkpoint_every: epochs between the policies' checkpoints (and at the end): an
            interrupted policy stage resumes from the last one.
        episodes: closed-loop episodes per head and noise level.
        width: the policy's token width E (feed-forward 4 E).
        backend: the evaluation's simulator ("c" or "mjx").
    """

    prior_sequences: int
    vae_steps: int
    vae_hidden: int
    vae_batch: int
    vae_patience: int
    demos: int
    epochs: int
    batch: int
    checkpoint_every: int
    episodes: int
    width: int
    backend: str


PRESETS: dict[str, ScalePreset] = {
    "tiny": ScalePreset(prior_sequences=24, vae_steps=300, vae_hidden=64, vae_batch=256,
                        vae_patience=0, demos=6, epochs=20, batch=64, checkpoint_every=10,
                        episodes=8, width=64, backend="c"),
    # three training seeds per head within 15 minutes of a 2-core CPU: 20 epochs (one seed
    # took 60) and 10 episodes per seed and noise level (30 per condition; one seed had 32);
    # docs/results.md, "The quickstart on three seeds"
    "default": ScalePreset(prior_sequences=200, vae_steps=3000, vae_hidden=64, vae_batch=256,
                           vae_patience=0, demos=20, epochs=20, batch=128, checkpoint_every=5,
                           episodes=10, width=128, backend="c"),
    # the VAE trained until 2 validations in a row (every 6,000 steps) bring no better held-out
    # reconstruction, at most 30,000 steps
    "paper": ScalePreset(prior_sequences=20000, vae_steps=30000, vae_hidden=256, vae_batch=2048,
                         vae_patience=2, demos=20, epochs=1200, batch=256, checkpoint_every=50,
                         episodes=256, width=256, backend="mjx"),
}
"""The quickstart's scales (``quickstart_config``): "tiny" a smoke run, "default" a 2-core CPU,
"paper" the paper's sizes on one GPU."""


SCALES = tuple(PRESETS)

EMA_DECAY = 0.99
"""The presets' fix of the latent head's swing: both heads are evaluated (and checkpointed) as
an exponential moving average of their weights (PolicyTrainConfig.ema_decay). Chosen from the
candidates measured in docs/results.md ("The swing in dexjax's unit"): over dexjax's epochs
28-60 it cut the latent head's mean jump between evaluations from 1.5 to 0.5 cm; the other
candidates stay options (experiments/candidates.py). The paper method sets 0."""


def quickstart_config(scale: str = "default", **changes) -> QuickstartConfig:
    """The preset of ``scale`` (``PRESETS``; see the module docstring), with top-level
    ``changes``. Every preset's latent head predicts the anchor offset, and both heads are
    evaluated as the moving average of their weights (EMA_DECAY)."""
    if scale not in SCALES:
        raise ValueError(f"scale is {scale!r}; expected one of {SCALES}")
    p = PRESETS[scale]
    base = QuickstartConfig()
    pol = PolicyConfig(d_model=p.width, ff=4 * p.width, anchor_offset=True)
    cfg = dataclasses.replace(
        base,
        scale=scale,
        prior=dataclasses.replace(base.prior, gen=dataclasses.replace(
            GeneratorConfig(), num_sequences=p.prior_sequences)),
        vae=dataclasses.replace(base.vae, hidden=p.vae_hidden, mlp=(p.vae_hidden,)),
        vae_train=dataclasses.replace(base.vae_train, steps=p.vae_steps, batch_size=p.vae_batch,
                                      eval_every=max(100, p.vae_steps // 5) // 100 * 100,
                                      patience=p.vae_patience,
                                      log_every=100),
        demos=dataclasses.replace(base.demos, num=p.demos),
        policy_train=dataclasses.replace(base.policy_train, policy=pol, epochs=p.epochs,
                                         ema_decay=EMA_DECAY,
                                         batch_size=p.batch, checkpoint_every=p.checkpoint_every,
                                         eval_every=p.epochs // 2 if scale == "tiny" else 0),
        eval=dataclasses.replace(base.eval, episodes=p.episodes, keep_rollouts=4,
                                 backend=p.backend),
    )
    return dataclasses.replace(cfg, **changes)
