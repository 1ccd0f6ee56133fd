"""Training the chunk VAE: a jit-compiled AdamW step, validation in physical units, metrics log,
progress bar, checkpoints and resumption.

Shape letters: V validation windows, B batch, N chunk length, A = 25, D latent.

Two entry points share one update step:
- ``make_train(cfg, train_cfg) -> train(key, data) -> (params, metrics)``: the whole run as one
  pure function (a ``lax.scan`` over steps), PureJaxRL style, so seeds can be ``jax.vmap``ped
  (``jax.jit(jax.vmap(train, in_axes=(0, None)))(keys, data)``) and later sharded.
- ``train_vae(cfg, train_cfg, prior, out_dir)``: the same steps in jitted blocks with a progress
  bar, a JSON-lines metrics log, validation and checkpoints; resumes from the last checkpoint.

Batches are drawn with replacement: step s uses the key fold_in(run_key, s), so a run resumed at
any checkpoint sees exactly the batches of an uninterrupted one. An "epoch" is W / B steps.
The data and its batches: dexjax.train.vae_data; checkpoints: dexjax.train.vae_checkpoint.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import optax

from dexjax import schema as S
from dexjax.models.vae import ChunkVAE, VAEConfig, init_params, kl_divergence, vae_loss
from dexjax.progress import progress
from dexjax.results import ResultsDir, folder_lock, write_csv
from dexjax.spaces import loss_weights
from dexjax.train.checkpoint import Checkpointer, config_differences
from dexjax.train.metrics import MetricsLog, action_errors
from dexjax.train.schedule import warmup_cosine
from dexjax.train.vae_checkpoint import (
    STOPPED_EARLY,
    TrainState,
    restore_state,
    run_config,
    save_state,
    saved_run_config,
    stopped_early_at,
)
from dexjax.train.vae_config import TrainConfig
from dexjax.train.vae_data import VAEData, chunks_at, make_data, sample_batch


def make_optimizer(train_cfg: TrainConfig) -> optax.GradientTransformation:
    """Global-norm clipping, then AdamW on a linear warm-up + cosine decay schedule."""
    schedule = warmup_cosine(train_cfg.lr, train_cfg.warmup_steps, train_cfg.steps,
                             train_cfg.end_lr_frac)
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
        metrics = {**metrics, S.GRAD_NORM: optax.tree.norm(grads)}
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics

    return update


_VAL_ERRORS = {"joint_rad": S.VAL_JOINT_RAD, "wrist_mm": S.VAL_WRIST_MM,
               "wrist_dist_mm": S.VAL_WRIST_DIST_MM, "rot_deg": S.VAL_ROT_DEG}
"""The validation column of each error of dexjax.train.metrics.action_errors."""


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
    return {
        S.VAL_RECON: jnp.mean((tau - tau_hat) ** 2),
        S.VAL_HIDDEN: jnp.mean((h - h_hat) ** 2),
        S.VAL_KL: jnp.mean(kl_divergence(mean, logvar)),
        **{col: jnp.mean(errs[k]) for k, col in _VAL_ERRORS.items()},
    }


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


def stopped_improving(history: Sequence[float], patience: int, rel_tol: float = 1e-3) -> bool:
    """True when none of the last ``patience`` values of ``history`` (the held-out
    reconstruction at each validation pass, in order) is below (1 - rel_tol) x the best value
    before them; False for patience 0 or a history of at most ``patience`` values."""
    if patience <= 0 or len(history) <= patience:
        return False
    best = min(history[:-patience])
    return all(v >= best * (1.0 - rel_tol) for v in history[-patience:])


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
            interrupted runs and tests. None = train to ``train_cfg.steps``, or, with
            ``train_cfg.patience``, until the held-out reconstruction stops improving
            (``stopped_improving``): then the run is finished at that step (summary.json says
            ``stopped_early``) and a rerun trains no further.
        show_progress: tqdm bar on/off (None: only on a terminal).

    Returns:
        (params, metrics): the parameters at the last step, and the last validation scalars plus
        ``step`` and ``train_seconds`` (of this call; a run finished before returns its
        summary.json, which keeps the time of the run that trained).

    Raises:
        ValueError: ``out_dir`` holds a checkpoint of another config, or a corrupt one.
        FloatingPointError: the loss of a block became non-finite (its state is not saved).
        dexjax.results.FolderBusy: another process trains into ``out_dir``.
    """
    with folder_lock(out_dir):  # one writer per folder
        rd = ResultsDir(out_dir)
        config = run_config(cfg, train_cfg)
        ckpt = Checkpointer(rd.checkpoint_dir, max_to_keep=train_cfg.keep_checkpoints)
        resumed = ckpt.latest_step()
        if resumed is not None:
            _, meta = ckpt.read_meta(resumed)
            diff = config_differences(saved_run_config(meta), config)
            if diff:
                raise ValueError(
                    f"{out_dir} holds a VAE run with another config ({'; '.join(diff)}); use a new "
                    "--out folder or the same settings to resume"
                )
        data = make_data(prior, cfg.chunk_len, train_cfg.stride, train_cfg.max_val_windows,
                         cfg.chunk_frame, train_cfg.anchor_jitter)
        state = init_state(cfg, train_cfg, jax.random.PRNGKey(train_cfg.seed))
        if resumed is not None:
            state = restore_state(ckpt, resumed, state, data, out_dir, prior)
        else:
            rd.write_config(
                {**config, "prior": str(prior) if isinstance(prior, (str, Path)) else None},
                study="vae_train",
            )
        log = MetricsLog(rd.path / "metrics.jsonl", resume_step=resumed)
        end = train_cfg.steps if stop_after is None else min(stop_after, train_cfg.steps)
        stopped = resumed is not None and resumed == stopped_early_at(out_dir)
        step = int(state.step)
        end = step if stopped else end
        t0 = time.perf_counter()
        val: dict = {}
        bar = progress(
            end, initial=step, desc="vae", disable=None if show_progress is None else not show_progress
        )
        with bar:
            while step < end:
                nxt = min(end, (step // train_cfg.log_every + 1) * train_cfg.log_every)
                state, block = _run_block(cfg, train_cfg, state, data, nxt - step)
                if not math.isfinite(float(block[S.LOSS])):
                    raise FloatingPointError(
                        f"the training loss is {float(block[S.LOSS])} at step {nxt} (mean of steps "
                        f"{step + 1}..{nxt}); expected finite. That state is not saved; the "
                        f"checkpoints in {rd.checkpoint_dir} stay at steps {ckpt.all_steps()} (lower "
                        f"TrainConfig.lr = {train_cfg.lr:g}?)")
                step = nxt
                row = {
                    S.STEP: step,
                    **{k: float(v) for k, v in block.items()},
                    S.TIME_S: time.perf_counter() - t0,
                }
                if step % train_cfg.eval_every == 0 or step == end:
                    val = {k: float(v) for k, v in _evaluate_jit(state.params, cfg, data).items()}
                    row.update(val)
                    save_state(ckpt, state, data, config)
                log.write(row)
                stopped = S.VAL_RECON in row and stopped_improving(
                    [r[S.VAL_RECON] for r in log.rows() if S.VAL_RECON in r], train_cfg.patience)
                bar.update(nxt - bar.n)
                bar.set_postfix(
                    loss=f"{row[S.LOSS]:.4f}",
                    **({"val_rad": f"{val[S.VAL_JOINT_RAD]:.4f}"} if val else {}),
                )
                if stopped:
                    break
        if not val:
            val = {k: float(v) for k, v in _evaluate_jit(state.params, cfg, data).items()}
        metrics = {S.STEP: step, "train_seconds": time.perf_counter() - t0, **val,
                   **({STOPPED_EARLY: True} if stopped else {})}
        summary = rd.path / "summary.json"
        if resumed is not None and (resumed >= train_cfg.steps or resumed == step and stopped) \
                and summary.exists():
            # finished before: the summary (its train_seconds) stays that of the run that trained
            return state.params, json.loads(summary.read_text())
        if step >= train_cfg.steps or stopped:
            write_csv(rd.table_path(S.VAE_METRICS_TABLE.name), log.rows())
            rd.write_summary(metrics)
        return state.params, metrics
