"""The quickstart's settings: one dataclass holding every stage's config, and its named scale
presets ("tiny", "default", "paper"). dexjax.pipeline runs them; the studies in experiments/
start from them.
"""

from __future__ import annotations

import dataclasses

from dexjax.data.generator import GeneratorConfig
from dexjax.evaluate.backends import EvalConfig
from dexjax.models.policy import PolicyConfig
from dexjax.models.vae import VAEConfig
from dexjax.retarget.prior import PriorBuildConfig
from dexjax.sim.demos import DemosConfig
from dexjax.train.policy_config import PolicyTrainConfig
from dexjax.train.vae_config import TrainConfig

HEADS = ("latent", "direct")


@dataclasses.dataclass(frozen=True)
class QuickstartConfig:
    """Every setting of one end-to-end run (saved as the run's config.json).

    Attributes:
        scale: the preset it started from (informational).
        seed: the run's seed.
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
    seed: int = 0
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
        demos: simulated demos made (then validated).
        epochs: policy training epochs. batch: policy windows per step.
        episodes: closed-loop episodes per head and noise level.
        width: the policy's token width E (feed-forward 4 E).
        backend: the evaluation's simulator ("c" or "mjx").
    """

    prior_sequences: int
    vae_steps: int
    vae_hidden: int
    vae_batch: int
    demos: int
    epochs: int
    batch: int
    episodes: int
    width: int
    backend: str


PRESETS: dict[str, ScalePreset] = {
    "tiny": ScalePreset(prior_sequences=24, vae_steps=300, vae_hidden=64, vae_batch=256, demos=6,
                        epochs=20, batch=64, episodes=8, width=64, backend="c"),
    "default": ScalePreset(prior_sequences=200, vae_steps=3000, vae_hidden=64, vae_batch=256,
                           demos=20, epochs=60, batch=128, episodes=32, width=128, backend="c"),
    "paper": ScalePreset(prior_sequences=20000, vae_steps=30000, vae_hidden=256, vae_batch=2048,
                         demos=20, epochs=1200, batch=256, episodes=256, width=256,
                         backend="mjx"),
}
"""The quickstart's scales (``quickstart_config``): "tiny" a smoke run, "default" a 2-core CPU,
"paper" the paper's sizes on one GPU."""


SCALES = tuple(PRESETS)


def quickstart_config(scale: str = "default", **changes) -> QuickstartConfig:
    """The preset of ``scale`` (``PRESETS``; see the module docstring), with top-level
    ``changes``. Every preset's latent head predicts the anchor offset."""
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
                                      log_every=100),
        demos=dataclasses.replace(base.demos, num=p.demos),
        policy_train=dataclasses.replace(base.policy_train, policy=pol, epochs=p.epochs,
                                         batch_size=p.batch,
                                         eval_every=p.epochs // 2 if scale == "tiny" else 0),
        eval=dataclasses.replace(base.eval, episodes=p.episodes, keep_rollouts=4,
                                 backend=p.backend),
    )
    return dataclasses.replace(cfg, **changes)
