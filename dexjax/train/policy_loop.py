"""Training the policy by behaviour cloning: the optimiser, the epoch, the whole run as a pure
function, and the checkpointed epoch-by-epoch driver.

Shape letters: W training windows, B batch.

The whole run is a pure function: ``make_train(cfg, data, decode)(key)`` (vmap it over seeds);
``fit`` runs the same epochs one by one with orbax checkpoints (resume) and an ``eval_fn`` hook
every ``eval_every`` epochs; ``train_policy`` does everything from a demos folder and a VAE
checkpoint. The data and its windows: dexjax.train.policy_data; the loss:
dexjax.train.policy_loss; checkpoints: dexjax.train.policy_checkpoint.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from dexjax import schema as S
from dexjax.models.policy import PolicyConfig, init_policy
from dexjax.results import ResultsDir
from dexjax.sim.demos import load_demos
from dexjax.spaces import loss_weights
from dexjax.train.checkpoint import Checkpointer
from dexjax.train.policy_checkpoint import TrainedPolicy, TrainState, restore_state, save_policy
from dexjax.train.policy_config import PolicyTrainConfig
from dexjax.train.policy_data import (
    Normalizer,
    PolicyData,
    gather_batch,
    make_normalizer,
    make_policy_data,
)
from dexjax.train.policy_loss import Decoder, make_decoder, policy_loss
from dexjax.train.vae_checkpoint import load_vae


def make_optimizer(cfg: PolicyTrainConfig) -> optax.GradientTransformation:
    return optax.chain(
        optax.clip_by_global_norm(cfg.grad_clip), optax.adamw(cfg.lr, weight_decay=cfg.weight_decay)
    )


def init_state(cfg: PolicyTrainConfig, key: jax.Array) -> TrainState:
    params = init_policy(cfg.policy, key)
    return TrainState(
        params=params,
        opt_state=make_optimizer(cfg).init(params),
        step=jnp.zeros((), jnp.int32),
        epoch=jnp.zeros((), jnp.int32),
    )


def make_epoch(
    cfg: PolicyTrainConfig, decode: Decoder | None
) -> Callable[[TrainState, PolicyData, jax.Array], tuple[TrainState, dict]]:
    """epoch(state, data, key) -> (state, mean metrics): one shuffled pass over the windows
    (W // B steps of B windows; the remainder is dropped, differently each epoch). Pure."""
    opt = make_optimizer(cfg)
    grad_fn = jax.value_and_grad(policy_loss, has_aux=True)

    def epoch(state: TrainState, data: PolicyData, key: jax.Array):
        weights = loss_weights(data.norm.action_std, cfg.tolerances)
        w = data.frame.shape[0]
        bsz = min(cfg.batch_size, w)
        steps = w // bsz
        k_perm, k_steps = jax.random.split(key)
        order = jax.random.permutation(k_perm, w)[: steps * bsz].reshape(steps, bsz)

        def one_step(st, xs):
            widx, k = xs
            batch = gather_batch(data, cfg.policy, widx, jax.random.fold_in(k, 1), cfg.obs_noise)
            (_, metrics), grads = grad_fn(st.params, cfg, decode, batch, k, True, weights)
            updates, opt_state = opt.update(grads, st.opt_state, st.params)
            st = st.replace(
                params=optax.apply_updates(st.params, updates),
                opt_state=opt_state,
                step=st.step + 1,
            )
            return st, metrics

        state, metrics = jax.lax.scan(one_step, state, (order, jax.random.split(k_steps, steps)))
        state = state.replace(epoch=state.epoch + 1)
        return state, jax.tree.map(jnp.mean, metrics)

    return epoch


def epoch_key(run_key: jax.Array, epoch) -> jax.Array:
    """The key of epoch ``epoch`` (0-based): the same in ``make_train`` and in ``fit``/resume."""
    return jax.random.fold_in(run_key, epoch)


@struct.dataclass
class TrainResult:
    """state: the final TrainState; losses: [epochs] mean training loss per epoch;
    snapshots: params after every ``eval_every`` epochs, stacked on a leading axis [S, ...]
    (S = epochs // eval_every; None when eval_every is 0)."""

    state: TrainState
    losses: jax.Array
    snapshots: Any


def make_train(
    cfg: PolicyTrainConfig, data: PolicyData, decode: Decoder | None
) -> Callable[[jax.Array], TrainResult]:
    """The whole run as one pure function of a key: ``jax.jit(jax.vmap(make_train(...)))(keys)``
    trains several seeds at once. Epoch e uses ``epoch_key(run_key, e)`` like ``fit``."""
    epoch = make_epoch(cfg, decode)
    every = cfg.eval_every
    blocks, rest = (cfg.epochs // every, cfg.epochs % every) if every else (0, cfg.epochs)

    def run_epochs(state, run_key, length):
        def body(st, _):
            st, m = epoch(st, data, epoch_key(run_key, st.epoch))
            return st, m[S.LOSS]

        return jax.lax.scan(body, state, None, length=length)

    def train(key: jax.Array) -> TrainResult:
        k_init, k_run = jax.random.split(key)
        state = init_state(cfg, k_init)
        losses, snapshots = [], None
        if blocks:

            def block(st, _):
                st, ls = run_epochs(st, k_run, every)
                return st, (ls, st.params)

            state, (ls, snapshots) = jax.lax.scan(block, state, None, length=blocks)
            losses.append(ls.reshape(-1))
        if rest:
            state, ls = run_epochs(state, k_run, rest)
            losses.append(ls)
        return TrainResult(state=state, losses=jnp.concatenate(losses), snapshots=snapshots)

    return train


def _check_vae_matches(cfg: PolicyConfig, vae_cfg) -> None:
    if cfg.head != "latent":
        return
    if vae_cfg is None:
        raise ValueError("the latent head needs a VAE (vae_cfg=None given)")
    if (vae_cfg.latent_dim, vae_cfg.chunk_len) != (cfg.latent_dim, cfg.chunk_len):
        raise ValueError(
            f"VAE (latent_dim={vae_cfg.latent_dim}, chunk_len={vae_cfg.chunk_len}) does not match "
            f"the policy (latent_dim={cfg.latent_dim}, chunk_len={cfg.chunk_len})"
        )


@dataclasses.dataclass
class FitResult:
    """params: final policy params; losses: [epochs] training loss per epoch; evals: the rows
    eval_fn returned ({"epoch": e, **row}); policy: the TrainedPolicy (for evaluation)."""

    params: Any
    losses: list[float]
    evals: list[dict]
    policy: TrainedPolicy


def fit(
    cfg: PolicyTrainConfig,
    data: PolicyData,
    norm: Normalizer,
    vae_cfg=None,
    vae_params=None,
    ckpt_dir: str | Path | None = None,
    eval_fn: Callable[[TrainedPolicy, int], dict] | None = None,
    log: Callable[[str], None] | None = print,
) -> FitResult:
    """Train epoch by epoch (the epochs of ``make_train``, same keys from ``cfg.seed``).

    Args:
        vae_cfg, vae_params: the frozen VAE (latent head; ignored by the direct head).
        ckpt_dir: orbax checkpoints every ``checkpoint_every`` epochs and at the end; a folder that
            already holds a checkpoint of this config resumes from it.
        eval_fn: called as eval_fn(policy_so_far, epochs_done) every ``eval_every`` epochs; returns
            a dict of scalars (e.g. an aggregate of ``evaluate.evaluate_c``), kept in ``evals``.
        log: progress lines (None = quiet).
    """
    _check_vae_matches(cfg.policy, vae_cfg)
    if cfg.policy.head == "direct":
        vae_cfg, vae_params = None, None
    decode = make_decoder(vae_cfg, vae_params, cfg.policy, norm)
    epoch = jax.jit(make_epoch(cfg, decode))
    k_init, k_run = jax.random.split(jax.random.PRNGKey(cfg.seed))
    state = init_state(cfg, k_init)
    losses: list[float] = []
    evals: list[dict] = []
    if ckpt_dir is not None and Checkpointer(ckpt_dir).latest_step() is not None:
        state, losses, evals = restore_state(ckpt_dir, cfg, state)
        if log:
            log(f"resumed from {ckpt_dir} at epoch {int(state.epoch)}")
    snapshot = lambda st: TrainedPolicy(cfg, st.params, norm, vae_cfg, vae_params)
    t0 = time.perf_counter()
    while int(state.epoch) < cfg.epochs:
        state, metrics = epoch(state, data, epoch_key(k_run, state.epoch))
        e = int(state.epoch)
        losses.append(float(metrics[S.LOSS]))
        if cfg.eval_every and e % cfg.eval_every == 0 and eval_fn is not None:
            evals.append({S.EPOCH: e, **eval_fn(snapshot(state), e)})
        if log and (e == 1 or e % max(1, cfg.epochs // 10) == 0 or e == cfg.epochs):
            log(f"epoch {e}/{cfg.epochs} loss {losses[-1]:.4f} ({time.perf_counter() - t0:.1f} s)")
        ckpt_now = e == cfg.epochs or (cfg.checkpoint_every and e % cfg.checkpoint_every == 0)
        if ckpt_dir is not None and ckpt_now:
            save_policy(ckpt_dir, state, norm, cfg, vae_cfg, vae_params, losses, evals)
    return FitResult(params=state.params, losses=losses, evals=evals, policy=snapshot(state))


def train_policy(
    cfg: PolicyTrainConfig,
    demos,
    vae: str | Path | tuple | None,
    out_dir=None,
    eval_fn: Callable[[TrainedPolicy, int], dict] | None = None,
    log: Callable[[str], None] | None = print,
) -> FitResult:
    """Everything from a demos folder (or list of Demo) and a VAE checkpoint.

    Args:
        demos: a demos folder (``dexjax.sim.demos.load_demos``) or a list of Demo.
        vae: a VAE results/checkpoint folder, or its ``dexjax.train.vae_checkpoint.TrainedVAE``.
            The direct head still uses the VAE's chunk frame and statistics, so both heads see
            the same inputs and targets.
        out_dir: a results folder: config.json, checkpoints/, tables/policy_loss.csv (+ evals).
    """
    if isinstance(demos, (str, Path)):
        demos, _ = load_demos(demos)
    if vae is None:
        raise ValueError("train_policy needs a VAE (its mean/std normalise the data)")
    if isinstance(vae, (str, Path)):
        vae = load_vae(vae)
    vae_cfg, vae_params = vae.cfg, vae.params
    if vae_cfg.chunk_frame != cfg.policy.chunk_frame:
        raise ValueError(f"the VAE's chunk_frame is {vae_cfg.chunk_frame!r} and the policy's "
                         f"{cfg.policy.chunk_frame!r}; expected the same (the VAE's statistics "
                         "normalise both heads' chunks)")
    norm = make_normalizer(vae.mean, vae.std, vae.state_mean, vae.state_std, demos)
    data = make_policy_data(demos, norm)
    ckpt_dir = None
    rd = None
    if out_dir is not None:
        rd = ResultsDir(out_dir)
        rd.write_config(cfg, study="policy")
        ckpt_dir = rd.checkpoint_dir
    result = fit(cfg, data, norm, vae_cfg, vae_params, ckpt_dir=ckpt_dir, eval_fn=eval_fn, log=log)
    if rd is not None:
        rd.write_table(S.POLICY_LOSS_TABLE.name,
                       [{S.EPOCH: i + 1, S.LOSS: v} for i, v in enumerate(result.losses)])
        if result.evals:
            rd.write_table(S.POLICY_EVALS_TABLE.name, result.evals)
    return result


def trained_from_result(
    cfg: PolicyTrainConfig,
    result: TrainResult,
    norm: Normalizer,
    vae_cfg=None,
    vae_params=None,
    snapshot: int | None = None,
    seed_index: int | None = None,
) -> TrainedPolicy:
    """A TrainedPolicy from ``make_train``'s output: the final params or snapshot ``snapshot``,
    of seed ``seed_index`` when the result was vmapped over seeds."""
    params = (
        result.state.params
        if snapshot is None
        else jax.tree.map(
            lambda x: x[:, snapshot] if seed_index is not None else x[snapshot], result.snapshots
        )
    )
    if seed_index is not None:
        params = jax.tree.map(lambda x: x[seed_index], params)
    if cfg.policy.head == "direct":
        vae_cfg, vae_params = None, None
    return TrainedPolicy(cfg, params, norm, vae_cfg, vae_params)
