"""Training the chunk VAE: a jit-compiled AdamW step, validation in physical units, metrics log,
progress bar, orbax checkpoints and resumption.

Shape letters: F frames of the prior, W train windows, V validation windows, B batch, N chunk
length, A = 25, D latent.

Two entry points share one update step:
- ``make_train(cfg, train_cfg) -> train(key, data) -> (params, metrics)``: the whole run as one
  pure function (a ``lax.scan`` over steps), PureJaxRL style, so seeds can be ``jax.vmap``ped
  (``jax.jit(jax.vmap(train, in_axes=(0, None)))(keys, data)``) and later sharded.
- ``train_vae(cfg, train_cfg, prior, out_dir)``: the same steps in jitted blocks with a progress
  bar, a JSON-lines metrics log, validation and checkpoints; resumes from the last checkpoint.

Batches are drawn with replacement: step s uses the key fold_in(run_key, s), so a run resumed at
any checkpoint sees exactly the batches of an uninterrupted one. An "epoch" is W / B steps.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from dexjax.configs import from_dict, to_dict
from dexjax.models.vae import ChunkVAE, VAEConfig, init_params, kl_divergence, vae_loss
from dexjax.results import ResultsDir, write_csv
from dexjax.spaces import Tolerances, loss_weights
from dexjax.train.checkpoint import Checkpointer, config_differences
from dexjax.train.metrics import MetricsLog, action_errors, progress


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

    @property
    def anchor_jitter(self) -> tuple[float, float]:
        """(position sigma m, rotation sigma rad) of the anchor jitter."""
        return self.anchor_jitter_mm / 1000.0, math.radians(self.anchor_jitter_deg)

    def __post_init__(self):
        for name in (
            "steps",
            "batch_size",
            "stride",
            "log_every",
            "eval_every",
            "max_val_windows",
            "keep_checkpoints",
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"TrainConfig.{name} must be a positive int, got {v!r}")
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


@struct.dataclass
class VAEData:
    """The prior on the device: frames once, windows as start indices (never materialised).

    A window is N + 1 frames: frame 0 is the anchor, frames 1 .. N the chunk
    (dexjax.data.windows.gather_chunks), in the VAE's chunk_frame.

    Attributes:
        frames: [F, A] frames of all sequences, concatenated, physical units.
        train_starts: [W] int32 first frame of each training window.
        val_starts: [V] int32 first frame of each validation window.
        mean: [A] normalisation mean of the chunks (physical units, in the chunk frame).
        std: [A] normalisation std of the chunks.
        state_mean, state_std: [A] mean and std of the prior's frames (absolute robot states),
            which normalise a policy's state inputs.
    """

    frames: jax.Array
    train_starts: jax.Array
    val_starts: jax.Array
    mean: jax.Array
    std: jax.Array
    state_mean: jax.Array
    state_std: jax.Array


@struct.dataclass
class TrainState:
    """Everything that changes during training (one pytree, checkpointed whole)."""

    step: jax.Array
    params: Any
    opt_state: Any
    key: jax.Array


def make_data(prior: Any, chunk_len: int, stride: int = 1, max_val_windows: int = 4096,
              chunk_frame: str = "anchor", jitter: tuple[float, float] = (0.0, 0.0)) -> VAEData:
    """Chunks of ``chunk_len`` frames (and their anchors) of a PriorDataset, split by sequence
    (its ``split``), with the chunks' normalisation in ``chunk_frame``.

    Args:
        prior: a ``dexjax.data.windows.PriorDataset`` (or its folder).
        chunk_len: N.
        stride: frames between training window starts.
        max_val_windows: at most this many validation windows (stride 1, evenly subsampled).
        chunk_frame: dexjax.spaces.CHUNK_FRAMES.
        jitter: the training anchor jitter (TrainConfig.anchor_jitter), included in the chunk
            statistics ("anchor" frame only).

    Raises:
        ValueError: a frame with a NaN or infinite value; no training or no validation window of
            N + 1 frames.
    """
    from dexjax.data import windows

    if isinstance(prior, (str, Path)):
        prior = windows.load_prior(prior)
    windows.check_finite_frames(prior.frames)
    split = np.asarray(prior.split)
    train_ids = np.flatnonzero(split == 0)
    val_ids = np.flatnonzero(split == 1)
    train = np.asarray(windows.window_starts(prior.seq_offsets, train_ids, chunk_len + 1, stride))
    val = np.asarray(windows.window_starts(prior.seq_offsets, val_ids, chunk_len + 1, 1))
    for name, starts, ids in (("training", train, train_ids), ("validation", val, val_ids)):
        if len(starts) == 0:
            raise ValueError(
                f"the prior has no {name} window of N + 1 = {chunk_len + 1} frames ({len(ids)} "
                f"{name} sequences); use a shorter chunk_len or a prior with more/longer sequences"
            )
    if len(val) > max_val_windows:
        val = val[np.linspace(0, len(val) - 1, max_val_windows).round().astype(np.int64)]
    frames = np.asarray(prior.frames, np.float32)
    mean, std = windows.chunk_stats(frames, train, chunk_len, chunk_frame,
                                    jitter=jitter if chunk_frame == "anchor" else (0.0, 0.0))
    return VAEData(
        frames=jnp.asarray(frames, jnp.float32),
        train_starts=jnp.asarray(train, jnp.int32),
        val_starts=jnp.asarray(val, jnp.int32),
        mean=jnp.asarray(mean),
        std=jnp.asarray(std),
        state_mean=jnp.asarray(prior.mean, jnp.float32),
        state_std=jnp.asarray(prior.std, jnp.float32),
    )


def make_optimizer(train_cfg: TrainConfig) -> optax.GradientTransformation:
    """Global-norm clipping, then AdamW on a linear warm-up + cosine decay schedule."""
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=train_cfg.lr,
        warmup_steps=train_cfg.warmup_steps,
        decay_steps=train_cfg.steps,
        end_value=train_cfg.lr * train_cfg.end_lr_frac,
    )
    return optax.chain(
        optax.clip_by_global_norm(train_cfg.grad_clip),
        optax.adamw(schedule, weight_decay=train_cfg.weight_decay),
    )


@partial(jax.jit, static_argnums=(0, 1))
def init_state(cfg: VAEConfig, train_cfg: TrainConfig, key: jax.Array) -> TrainState:
    """Fresh parameters and optimiser state; ``key`` seeds initialisation and batch sampling."""
    k_init, k_run = jax.random.split(key)
    params = init_params(cfg, k_init)
    opt_state = make_optimizer(train_cfg).init(params)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=opt_state, key=k_run)


def chunks_at(data: VAEData, starts: jax.Array, cfg: VAEConfig,
              jitter: tuple[float, float] = (0.0, 0.0), eps: jax.Array | None = None) -> jax.Array:
    """[B, N, A] normalised chunks (in cfg.chunk_frame) of the windows at ``starts`` [B]; with
    ``eps`` [B, 6], anchors jittered by ``jitter`` (dexjax.data.windows.gather_chunks)."""
    from dexjax.data.windows import gather_chunks

    tau = gather_chunks(data.frames, starts, cfg.chunk_len, cfg.chunk_frame, jitter, eps)
    return (tau - data.mean) / data.std


def sample_batch(data: VAEData, key: jax.Array, batch_size: int, cfg: VAEConfig,
                 jitter: tuple[float, float] = (0.0, 0.0)) -> jax.Array:
    """[batch_size, N, A] normalised training chunks drawn with replacement; a nonzero ``jitter``
    (position sigma m, rotation sigma rad) moves each anchor by a fresh draw."""
    idx = jax.random.randint(key, (batch_size,), 0, data.train_starts.shape[0])
    use = any(jitter) and cfg.chunk_frame == "anchor"
    eps = jax.random.normal(jax.random.fold_in(key, 1), (batch_size, 6)) if use else None
    return chunks_at(data, data.train_starts[idx], cfg, jitter, eps)


def make_update(
    cfg: VAEConfig, train_cfg: TrainConfig
) -> Callable[[TrainState, VAEData], tuple[TrainState, dict]]:
    """One optimiser step ``update(state, data) -> (state, metrics)`` (pure; jit or scan it)."""
    tx = make_optimizer(train_cfg)
    grad_fn = jax.grad(vae_loss, has_aux=True)

    def update(state: TrainState, data: VAEData) -> tuple[TrainState, dict]:
        k_batch, k_sample = jax.random.split(jax.random.fold_in(state.key, state.step))
        tau = sample_batch(data, k_batch, train_cfg.batch_size, cfg, train_cfg.anchor_jitter)
        weights = loss_weights(data.std, train_cfg.tolerances)
        grads, metrics = grad_fn(state.params, cfg, tau, k_sample, state.step, weights)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {**metrics, "grad_norm": optax.tree.norm(grads)}
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics

    return update


def evaluate(params: Any, cfg: VAEConfig, data: VAEData) -> dict[str, jax.Array]:
    """Validation on all of ``data.val_starts`` with z = the posterior mean.

    Returns scalars: val_recon (MSE per element, normalised), val_hidden, val_kl (nats/chunk),
    val_joint_rad (mean |error| over the 16 joints, rad), val_wrist_mm (mean |error| per wrist
    coordinate, mm), val_wrist_dist_mm (Euclidean, mm), val_rot_deg (wrist rotation, degrees).
    """
    tau = chunks_at(data, data.val_starts, cfg)
    model = ChunkVAE(cfg)
    mean, logvar, h = model.apply({"params": params}, tau, method=ChunkVAE.encode)
    h_hat, tau_hat = model.apply({"params": params}, mean, method=ChunkVAE.decode_hidden)
    errs = action_errors(tau * data.std + data.mean, tau_hat * data.std + data.mean)
    out = dict(
        val_recon=jnp.mean((tau - tau_hat) ** 2),
        val_hidden=jnp.mean((h - h_hat) ** 2),
        val_kl=jnp.mean(kl_divergence(mean, logvar)),
    )
    out.update({f"val_{k}": jnp.mean(v) for k, v in errs.items()})
    return out


def make_train(
    cfg: VAEConfig, train_cfg: TrainConfig
) -> Callable[[jax.Array, VAEData], tuple[Any, dict]]:
    """The whole run as one pure function ``train(key, data) -> (params, metrics)``.

    metrics: ``train`` = dict of per-step [steps] arrays (loss, recon, hidden, kl, ...), ``val`` =
    the validation scalars of ``evaluate`` after the last step. vmap over keys for seeds.
    """
    update = make_update(cfg, train_cfg)

    def train(key: jax.Array, data: VAEData) -> tuple[Any, dict]:
        state = init_state(cfg, train_cfg, key)
        state, hist = jax.lax.scan(lambda s, _: update(s, data), state, None, train_cfg.steps)
        return state.params, {"train": hist, "val": evaluate(state.params, cfg, data)}

    return train


@partial(jax.jit, static_argnums=(0, 1, 4))
def _run_block(cfg, train_cfg, state, data, length):
    """``length`` update steps in one compiled scan; returns (state, block-mean metrics)."""
    update = make_update(cfg, train_cfg)
    state, hist = jax.lax.scan(lambda s, _: update(s, data), state, None, length)
    return state, jax.tree.map(jnp.mean, hist)


_evaluate_jit = jax.jit(evaluate, static_argnums=1)


def _run_config(cfg: VAEConfig, train_cfg: TrainConfig) -> dict:
    return {"vae": to_dict(cfg), "train": to_dict(train_cfg)}


def _extra(state: TrainState, data: VAEData) -> dict:
    """What a checkpoint keeps beside params and optimiser: step, key and the normalisation."""
    return {"step": state.step, "key": state.key, "mean": data.mean, "std": data.std,
            "state_mean": data.state_mean, "state_std": data.state_std}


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


def _save(ckpt: Checkpointer, state: TrainState, data: VAEData, config: dict) -> None:
    ckpt.save(
        int(state.step),
        {"params": state.params, "opt_state": state.opt_state, "extra": _extra(state, data)},
        {"kind": "vae", "config": config},
    )


def vae_finished(out_dir: str | Path, cfg: VAEConfig, train_cfg: TrainConfig) -> bool:
    """True when ``out_dir`` holds the final checkpoint (step ``train_cfg.steps``) of exactly
    this config: training it again would do nothing, so its prior is not needed."""
    ckpt_dir = ResultsDir(out_dir).checkpoint_dir
    if not Path(ckpt_dir).is_dir():
        return False
    ckpt = Checkpointer(ckpt_dir, max_to_keep=train_cfg.keep_checkpoints)
    step = ckpt.latest_step()
    if step is None or step < train_cfg.steps:
        return False
    _, meta = ckpt.read_meta(step)
    return not config_differences(meta.get("config", {}), _run_config(cfg, train_cfg))


def train_vae(
    cfg: VAEConfig,
    train_cfg: TrainConfig,
    prior: Any,
    out_dir: str | Path,
    *,
    stop_after: int | None = None,
    show_progress: bool | None = None,
) -> tuple[Any, dict]:
    """Train (or resume training) the VAE on a prior; write a results folder.

    ``out_dir``: config.json, metrics.jsonl (one line per block of ``log_every`` steps, with
    validation every ``eval_every``), checkpoints/ (orbax), and at the end tables/metrics.csv and
    summary.json. If ``out_dir`` holds checkpoints of this config, training resumes from the last.

    Args:
        cfg, train_cfg: the model and optimisation configs.
        prior: a PriorDataset or its folder (``dexjax prior build``).
        out_dir: the results folder.
        stop_after: stop (after checkpointing) once this many steps are done in total; for
            interrupted runs and tests. None = train to ``train_cfg.steps``.
        show_progress: tqdm bar on/off (None: only on a terminal).

    Returns:
        (params, metrics): the parameters at the last step, and the last validation scalars plus
        ``step`` and ``train_seconds`` (of this call).

    Raises:
        ValueError: ``out_dir`` holds a checkpoint of another config, or a corrupt one.
        FloatingPointError: the loss of a block became non-finite (its state is not saved).
    """
    rd = ResultsDir(out_dir)
    config = _run_config(cfg, train_cfg)
    ckpt = Checkpointer(rd.checkpoint_dir, max_to_keep=train_cfg.keep_checkpoints)
    resumed = ckpt.latest_step()
    if resumed is not None:
        _, meta = ckpt.read_meta(resumed)
        diff = config_differences(meta.get("config", {}), config)
        if diff:
            raise ValueError(
                f"{out_dir} holds a VAE run with another config ({'; '.join(diff)}); use a new "
                "--out folder or the same settings to resume"
            )
    data = make_data(prior, cfg.chunk_len, train_cfg.stride, train_cfg.max_val_windows,
                     cfg.chunk_frame, train_cfg.anchor_jitter)
    state = init_state(cfg, train_cfg, jax.random.PRNGKey(train_cfg.seed))
    if resumed is not None:
        items, _ = ckpt.restore(
            {
                "params": state.params,
                "opt_state": state.opt_state,
                "extra": _extra(state, data),
            },
            step=resumed,
        )
        _check_same_prior(items["extra"], data, out_dir, prior)
        state = TrainState(
            step=jnp.asarray(items["extra"]["step"], jnp.int32),
            params=items["params"],
            opt_state=items["opt_state"],
            key=jnp.asarray(items["extra"]["key"]),
        )
    else:
        rd.write_config(
            {**config, "prior": str(prior) if isinstance(prior, (str, Path)) else None},
            study="vae_train",
        )
    log = MetricsLog(rd.path / "metrics.jsonl", resume_step=resumed)
    end = train_cfg.steps if stop_after is None else min(stop_after, train_cfg.steps)
    step = int(state.step)
    t0 = time.perf_counter()
    val: dict = {}
    bar = progress(
        end, initial=step, desc="vae", disable=None if show_progress is None else not show_progress
    )
    with bar:
        while step < end:
            nxt = min(end, (step // train_cfg.log_every + 1) * train_cfg.log_every)
            state, block = _run_block(cfg, train_cfg, state, data, nxt - step)
            if not math.isfinite(float(block["loss"])):
                raise FloatingPointError(
                    f"the training loss is {float(block['loss'])} at step {nxt} (mean of steps "
                    f"{step + 1}..{nxt}); expected finite. That state is not saved; the "
                    f"checkpoints in {rd.checkpoint_dir} stay at steps {ckpt.all_steps()} (lower "
                    f"TrainConfig.lr = {train_cfg.lr:g}?)")
            step = nxt
            row = {
                "step": step,
                **{k: float(v) for k, v in block.items()},
                "time_s": time.perf_counter() - t0,
            }
            if step % train_cfg.eval_every == 0 or step == end:
                val = {k: float(v) for k, v in _evaluate_jit(state.params, cfg, data).items()}
                row.update(val)
                _save(ckpt, state, data, config)
            log.write(row)
            bar.update(nxt - bar.n)
            bar.set_postfix(
                loss=f"{row['loss']:.4f}",
                **({"val_rad": f"{val['val_joint_rad']:.4f}"} if val else {}),
            )
    if not val:
        val = {k: float(v) for k, v in _evaluate_jit(state.params, cfg, data).items()}
    metrics = {"step": step, "train_seconds": time.perf_counter() - t0, **val}
    if step >= train_cfg.steps:
        write_csv(rd.table_path("metrics"), log.rows())
        rd.write_summary(metrics)
    return state.params, metrics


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
    path = Path(path)
    ckpt = Checkpointer(path / "checkpoints" if (path / "checkpoints").is_dir() else path)
    step, meta = ckpt.read_meta(step)
    if meta.get("kind") != "vae" or "vae" not in meta.get("config", {}):
        raise ValueError(f"{ckpt.directory}: not a VAE checkpoint (kind={meta.get('kind')!r})")
    cfg = from_dict(VAEConfig, meta["config"]["vae"])
    target = jax.eval_shape(partial(init_params, cfg), jax.random.PRNGKey(0))
    items, _ = ckpt.restore({"params": target, "extra": None}, step=step)
    extra = items["extra"]
    if "state_mean" not in extra:
        raise ValueError(f"{ckpt.directory}: a VAE checkpoint of an older dexjax (no state "
                         "statistics); train it again with this version")
    return TrainedVAE(cfg, items["params"],
                      *(jnp.asarray(extra[k]) for k in ("mean", "std", "state_mean", "state_std")))
