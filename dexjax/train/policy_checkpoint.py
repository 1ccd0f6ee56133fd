"""The policy's checkpoints: the TrainState a run saves, the TrainedPolicy it loads as, and
resuming a run from its latest checkpoint.

A policy checkpoint is self-contained: items ``params``, ``opt_state``, ``extra`` (step, epoch and
the Normalizer), with ``ema_decay`` > 0 ``ema`` (the averaged params, the policy ``load_policy``
gives) and, for the latent head, ``vae_params`` (the frozen decoder's); its meta holds
kind "policy", the configs (``train``: PolicyTrainConfig, ``vae``: VAEConfig or None), the losses
per epoch and the eval rows. Step = epochs done.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dexjax.configs import from_dict, to_dict
from dexjax.models.policy import init_policy
from dexjax.models.vae import VAEConfig
from dexjax.train.checkpoint import Checkpointer, config_differences, open_run
from dexjax.train.policy_config import PolicyTrainConfig
from dexjax.train.policy_data import Normalizer
from dexjax.train.policy_loss import Decoder, make_decoder


@struct.dataclass
class TrainState:
    """Everything that changes during training: params, optimiser state, optimiser steps and
    epochs done (int32 scalars), and the EMA of the params (None when ema_decay is 0); saved
    whole by ``save_policy``."""

    params: Any
    opt_state: Any
    step: jax.Array
    epoch: jax.Array
    ema: Any = None

    @property
    def policy_params(self) -> Any:
        """The params to evaluate: the EMA when there is one, else the params."""
        return self.params if self.ema is None else self.ema


@dataclasses.dataclass(frozen=True)
class TrainedPolicy:
    """A policy ready for evaluation: config, params (the EMA ones when cfg.ema_decay > 0),
    normalisation and the frozen decoder.

    decoder_params/vae_config are None for the direct head. (fit_seeds' ``eval_stacked`` gets
    one whose params carry a leading seed axis [S, ...].)"""

    cfg: PolicyTrainConfig
    params: Any
    norm: Normalizer
    vae_config: Any = None
    decoder_params: Any = None

    @property
    def decode(self) -> Decoder | None:
        return make_decoder(self.vae_config, self.decoder_params, self.cfg.policy, self.norm)


def _meta(cfg: PolicyTrainConfig, vae_cfg, losses: list[float], evals: list[dict]) -> dict:
    return {
        "kind": "policy",
        "config": {"train": to_dict(cfg), "vae": None if vae_cfg is None else to_dict(vae_cfg)},
        "losses": [float(x) for x in losses],
        "evals": evals,
    }


def save_policy(
    directory: str | Path,
    state: TrainState,
    norm: Normalizer,
    cfg: PolicyTrainConfig,
    vae_cfg=None,
    vae_params=None,
    losses=(),
    evals=(),
) -> None:
    """Write a self-contained checkpoint (policy, optimiser, its EMA, normalisation, the VAE
    decoder's params and config) at step = epochs done."""
    items = {
        "params": state.params,
        "opt_state": state.opt_state,
        "extra": {"step": state.step, "epoch": state.epoch, "norm": norm},
    }
    if state.ema is not None:
        items["ema"] = state.ema
    if vae_params is not None:
        items["vae_params"] = vae_params
    Checkpointer(directory).save(
        int(state.epoch), items, _meta(cfg, vae_cfg, list(losses), list(evals))
    )


def _norm_from(tree) -> Normalizer:
    return Normalizer(
        **{
            k: jnp.asarray(tree[k])
            for k in ("action_mean", "action_std", "state_mean", "state_std", "object_mean",
                  "object_std")
        }
    )


def load_policy(path: str | Path, step: int | None = None) -> TrainedPolicy:
    """Read a checkpoint of ``fit``/``train_policy`` (its folder, or a results folder holding
    checkpoints/); its params are the EMA ones when the run kept an EMA (ema_decay > 0). Raises
    ValueError on a non-policy or mismatched checkpoint."""
    ckpt, step, meta = open_run(path, "policy", step)
    cfg = from_dict(PolicyTrainConfig, meta["config"]["train"])
    target = jax.eval_shape(functools.partial(init_policy, cfg.policy), jax.random.PRNGKey(0))
    params_item = "ema" if cfg.ema_decay > 0 else "params"
    names = {params_item: target, "extra": None}
    vae_cfg = None
    if meta["config"].get("vae") is not None:
        vae_cfg = from_dict(VAEConfig, meta["config"]["vae"])
        names["vae_params"] = None
    items, _ = ckpt.restore(names, step=step)
    return TrainedPolicy(
        cfg=cfg,
        params=items[params_item],
        norm=_norm_from(items["extra"]["norm"]),
        vae_config=vae_cfg,
        decoder_params=items.get("vae_params"),
    )


def restore_state(ckpt_dir: str | Path, cfg: PolicyTrainConfig, fresh: TrainState,
                  epoch: int | None = None) -> tuple[TrainState, list[float], list[dict]]:
    """(state, losses, evals) of the checkpoint of ``epoch`` (None: the latest) in ``ckpt_dir``,
    which must be of ``cfg`` (up to ``epochs`` with a constant lr: more epochs continue the
    run; a cosine schedule's horizon is its epochs); ``fresh`` (``init_state``'s) gives the
    structure, shapes and dtypes of params, optimiser state and EMA. A checkpoint saved before a
    config field existed compares as that field's default."""
    ckpt, epoch, meta = open_run(ckpt_dir, "policy", epoch)
    saved = to_dict(from_dict(PolicyTrainConfig, meta["config"]["train"]))
    diff = config_differences(saved, to_dict(cfg))
    if cfg.lr_schedule == "constant":  # more epochs = continue training
        diff = [d for d in diff if not d.startswith("epochs:")]
    if diff:
        raise ValueError(f"{ckpt_dir}: checkpoint config differs from the requested one: {diff}")
    names = {"params": fresh.params, "opt_state": fresh.opt_state, "extra": None}
    if fresh.ema is not None:
        names["ema"] = fresh.ema
    items, _ = ckpt.restore(names, step=epoch)
    extra = items["extra"]
    state = TrainState(
        params=items["params"],
        opt_state=items["opt_state"],
        step=jnp.asarray(extra["step"], jnp.int32),
        epoch=jnp.asarray(extra["epoch"], jnp.int32),
        ema=items.get("ema"),
    )
    return state, list(meta.get("losses", [])), list(meta.get("evals", []))
