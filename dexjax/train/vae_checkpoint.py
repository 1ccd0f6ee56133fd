"""The VAE's checkpoints: the TrainState a run saves, saving and resuming a run, and the
TrainedVAE a finished run loads as.

A VAE checkpoint holds items ``params``, ``opt_state`` and ``extra`` (step, key and the
normalisation: chunk mean/std and state mean/std [A]); its meta holds kind "vae" and the run's
configs (``vae``: VAEConfig, ``train``: TrainConfig). Step = optimiser steps done.
"""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dexjax import schema as S
from dexjax.configs import from_dict, to_dict
from dexjax.models.vae import VAEConfig, init_params
from dexjax.results import ResultsDir
from dexjax.train.checkpoint import Checkpointer, config_differences, open_run
from dexjax.train.vae_config import TrainConfig
from dexjax.train.vae_data import VAEData


@struct.dataclass
class TrainState:
    """Everything that changes during training (one pytree, checkpointed whole): step (int32,
    optimiser steps done), params, opt_state and key (the run's key: step s draws its batch with
    fold_in(key, s))."""

    step: jax.Array
    params: Any
    opt_state: Any
    key: jax.Array


def run_config(cfg: VAEConfig, train_cfg: TrainConfig) -> dict:
    """The configs a checkpoint's meta keeps (and a resume compares)."""
    return {"vae": to_dict(cfg), "train": to_dict(train_cfg)}


def saved_run_config(meta: dict) -> dict:
    """The run config a checkpoint's ``meta`` keeps, rebuilt through the configs, so a
    checkpoint saved before a config field existed compares as that field's default."""
    saved = meta.get("config", {})
    if not {"vae", "train"} <= set(saved):
        return saved
    return run_config(from_dict(VAEConfig, saved["vae"]), from_dict(TrainConfig, saved["train"]))


def _extra(state: TrainState, data: VAEData) -> dict:
    """What a checkpoint keeps beside params and optimiser: step, key and the normalisation."""
    return {"step": state.step, "key": state.key, "mean": data.mean, "std": data.std,
            "state_mean": data.state_mean, "state_std": data.state_std}


def save_state(ckpt: Checkpointer, state: TrainState, data: VAEData, config: dict) -> None:
    """Checkpoint ``state`` (and ``data``'s normalisation) at its step."""
    ckpt.save(
        int(state.step),
        {"params": state.params, "opt_state": state.opt_state, "extra": _extra(state, data)},
        {"kind": "vae", "config": config},
    )


def restore_state(ckpt: Checkpointer, step: int, fresh: TrainState, data: VAEData,
                  out_dir: str | Path, prior: Any) -> TrainState:
    """The TrainState of checkpoint ``step``; ``fresh`` (``init_state``'s) gives the structure,
    shapes and dtypes. Raises ValueError when the checkpoint was trained on another prior than
    ``data``'s (``out_dir`` and ``prior`` name them in the message)."""
    items, _ = ckpt.restore(
        {
            "params": fresh.params,
            "opt_state": fresh.opt_state,
            "extra": _extra(fresh, data),
        },
        step=step,
    )
    _check_same_prior(items["extra"], data, out_dir, prior)
    return TrainState(
        step=jnp.asarray(items["extra"]["step"], jnp.int32),
        params=items["params"],
        opt_state=items["opt_state"],
        key=jnp.asarray(items["extra"]["key"]),
    )


def _check_same_prior(saved: dict, data: VAEData, out_dir, prior) -> None:
    """Refuse to resume on another prior: the checkpoint keeps the normalisation it was trained
    with (chunk and state mean/std [A]), which any change of the prior's frames changes."""
    names = ("mean", "std", "state_mean", "state_std")
    if all(np.allclose(np.asarray(saved[k]), np.asarray(getattr(data, k)), rtol=1e-6, atol=1e-7)
           for k in names):
        return
    recorded = ResultsDir(out_dir).path / "config.json"
    was = json.loads(recorded.read_text()).get("prior") if recorded.exists() else None
    raise ValueError(f"{out_dir} holds a VAE run trained on another prior (the prior given now, "
                     f"{prior if isinstance(prior, (str, Path)) else 'in memory'}, has other "
                     f"statistics than the checkpoint's; it was trained on {was or 'an unrecorded'}"
                     " prior); resume with that prior or use a new --out folder")


STOPPED_EARLY = "stopped_early"
"""summary.json's key of a run that ``TrainConfig.patience`` ended before its last step."""


def stopped_early_at(out_dir: str | Path) -> int | None:
    """The step at which ``out_dir``'s run stopped improving (its summary.json), or None."""
    path = ResultsDir(out_dir).path / "summary.json"
    summary = json.loads(path.read_text()) if path.exists() else {}
    return int(summary[S.STEP]) if summary.get(STOPPED_EARLY) else None


def vae_finished(out_dir: str | Path, cfg: VAEConfig, train_cfg: TrainConfig) -> bool:
    """True when ``out_dir`` holds the final checkpoint (step ``train_cfg.steps``, or the step
    at which ``train_cfg.patience`` stopped it: summary.json's ``stopped_early``) of exactly
    this config: training it again would do nothing, so its prior is not needed."""
    ckpt_dir = ResultsDir(out_dir).checkpoint_dir
    if not Path(ckpt_dir).is_dir():
        return False
    ckpt = Checkpointer(ckpt_dir, max_to_keep=train_cfg.keep_checkpoints)
    step = ckpt.latest_step()
    if step is None or (step < train_cfg.steps and step != stopped_early_at(out_dir)):
        return False
    _, meta = ckpt.read_meta(step)
    return not config_differences(saved_run_config(meta), run_config(cfg, train_cfg))


class TrainedVAE(NamedTuple):
    """A trained VAE: cfg, params, the chunk normalisation mean/std [A] (in cfg.chunk_frame) and
    the prior's state mean/std [A] (which normalise a policy's state inputs)."""

    cfg: VAEConfig
    params: Any
    mean: jax.Array
    std: jax.Array
    state_mean: jax.Array
    state_std: jax.Array


def load_vae(path: str | Path, step: int | None = None) -> TrainedVAE:
    """The TrainedVAE of a results folder.

    Args:
        path: a results folder of ``train_vae`` or its checkpoints/ folder.
        step: which checkpoint (default: the latest).
    """
    ckpt, step, meta = open_run(path, "vae", step)
    cfg = from_dict(VAEConfig, meta["config"]["vae"])
    target = jax.eval_shape(partial(init_params, cfg), jax.random.PRNGKey(0))
    items, _ = ckpt.restore({"params": target, "extra": None}, step=step)
    extra = items["extra"]
    if "state_mean" not in extra:
        raise ValueError(f"{ckpt.directory}: a VAE checkpoint of an older dexjax (no state "
                         "statistics); train it again with this version")
    return TrainedVAE(cfg, items["params"],
                      *(jnp.asarray(extra[k]) for k in ("mean", "std", "state_mean", "state_std")))
