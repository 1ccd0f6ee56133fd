"""Training the policy by behaviour cloning: the optimiser, the epoch, the whole run as a pure
function, and the checkpointed epoch-by-epoch driver.

Shape letters: W training windows, D demos, B batch, S seeds.

One function trains: ``make_epochs(cfg, decode)(state, data, run_key, length)``, ``length``
epochs in one ``lax.scan``. Built on it:
- ``make_train(cfg, data, decode)(key)``: the whole run as one pure function (jit + vmap it over
  keys, e.g. a sweep on a GPU);
- ``fit_seeds``: several seeds at once, their states stacked and every epoch one call of the
  vmapped ``make_epochs``, with orbax checkpoints per seed (resume) and per-seed ``eval_fn`` hooks
  (or one ``eval_stacked`` hook for all seeds) every ``eval_every`` epochs (``fit``: one seed);
  ``train_policies`` / ``train_policy`` do everything from a demos folder and a VAE checkpoint,
  and are what the quickstart, the CLI and the studies call.

The data and its windows: dexjax.train.policy_data; the loss: dexjax.train.policy_loss; the
optimiser, lr schedule and EMA: dexjax.train.policy_optim; the seed axis: dexjax.train.
policy_seeds; checkpoints: dexjax.train.policy_checkpoint; what an epoch is and its step counts:
dexjax.train.policy_config (epoch_unit, steps_per_epoch). With ``ema_decay`` > 0 the state
carries an EMA of the params (updated after every step); it is the policy that snapshots,
evaluations, results and ``load_policy`` give.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence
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
from dexjax.train.policy_checkpoint import TrainedPolicy, TrainState, save_policy
from dexjax.train.policy_config import PolicyTrainConfig, progress_columns
from dexjax.train.policy_data import (
    Normalizer,
    PolicyData,
    epoch_windows,
    gather_batch,
    make_normalizer,
    make_policy_data,
)
from dexjax.train.policy_loss import Decoder, Posterior, make_decoder, make_posterior, policy_loss
from dexjax.train.policy_optim import ema_update, make_optimizer, run_steps
from dexjax.train.policy_seeds import resume_seeds, stacked_epochs, stacked_rows, unstack
from dexjax.train.vae_checkpoint import load_vae


def init_state(cfg: PolicyTrainConfig, key: jax.Array,
               total_steps: int | None = None) -> TrainState:
    """Fresh params, optimiser state (``make_optimizer(cfg, total_steps)``'s) and, with
    ema_decay > 0, the EMA started at the params."""
    params = init_policy(cfg.policy, key)
    return TrainState(
        params=params,
        opt_state=make_optimizer(cfg, total_steps).init(params),
        step=jnp.zeros((), jnp.int32),
        epoch=jnp.zeros((), jnp.int32),
        ema=params if cfg.ema_decay > 0 else None,
    )


def make_epoch(
    cfg: PolicyTrainConfig, decode: Decoder | None, posterior: Posterior | None = None
) -> Callable[[TrainState, PolicyData, jax.Array], tuple[TrainState, dict]]:
    """epoch(state, data, key) -> (state, mean metrics): one epoch of ``cfg.epoch_unit``
    (``epoch_windows``: "windows" = W // B steps of B windows, the remainder dropped differently
    each epoch; "act" = one window per demo, the last batch's padded rows masked out and the
    metrics weighed by real rows), the EMA updated after every step; ``posterior``: the frozen
    encoder of the latent terms (dexjax.train.policy_loss.make_posterior). Pure."""
    grad_fn = jax.value_and_grad(policy_loss, has_aux=True)

    def epoch(state: TrainState, data: PolicyData, key: jax.Array):
        opt = make_optimizer(cfg, run_steps(cfg, data))
        weights = loss_weights(data.norm.action_std, cfg.tolerances)
        k_perm, k_steps = jax.random.split(key)
        order, valid = epoch_windows(cfg, data, k_perm)
        steps = order.shape[0]

        def one_step(st, xs):
            widx, ok, k = xs
            batch = gather_batch(data, cfg.policy, widx, jax.random.fold_in(k, 1), cfg.obs_noise)
            (_, metrics), grads = grad_fn(st.params, cfg, decode, batch, k, True, weights, ok,
                                            posterior)
            updates, opt_state = opt.update(grads, st.opt_state, st.params)
            params = optax.apply_updates(st.params, updates)
            st = st.replace(params=params, opt_state=opt_state, step=st.step + 1,
                            ema=ema_update(st.ema, params, cfg.ema_decay))
            return st, metrics

        xs = (order, valid, jax.random.split(k_steps, steps))
        state, metrics = jax.lax.scan(one_step, state, xs)
        state = state.replace(epoch=state.epoch + 1)
        if valid is None:
            return state, jax.tree.map(jnp.mean, metrics)
        rows = jnp.sum(valid, axis=1).astype(jnp.float32)
        return state, jax.tree.map(lambda m: jnp.sum(m * rows) / jnp.sum(rows), metrics)

    return epoch


def epoch_key(run_key: jax.Array, epoch) -> jax.Array:
    """The key of epoch ``epoch`` (0-based): the same in ``make_train`` and in ``fit``/resume."""
    return jax.random.fold_in(run_key, epoch)


@struct.dataclass
class TrainResult:
    """state: the final TrainState; losses: [epochs] mean training loss per epoch;
    snapshots: the policy's params (the EMA ones with ema_decay > 0) after every ``eval_every``
    epochs, stacked on a leading axis [K, ...] (K = epochs // eval_every; None when eval_every
    is 0)."""

    state: TrainState
    losses: jax.Array
    snapshots: Any


def make_epochs(
    cfg: PolicyTrainConfig, decode: Decoder | None, posterior: Posterior | None = None
) -> Callable[[TrainState, PolicyData, jax.Array, int], tuple[TrainState, jax.Array]]:
    """epochs(state, data, run_key, length) -> (state, losses [length]): ``length`` epochs in one
    ``lax.scan`` (``length`` static), epoch e keyed ``epoch_key(run_key, e)`` whatever the
    blocks, so any split of a run into blocks gives the same run. Pure."""
    epoch = make_epoch(cfg, decode, posterior)

    def epochs(state, data, run_key, length):
        def body(st, _):
            st, m = epoch(st, data, epoch_key(run_key, st.epoch))
            return st, m[S.LOSS]

        return jax.lax.scan(body, state, None, length=length)

    return epochs


def make_train(
    cfg: PolicyTrainConfig, data: PolicyData, decode: Decoder | None,
    posterior: Posterior | None = None,
) -> Callable[[jax.Array], TrainResult]:
    """The whole run as one pure function of a key: ``jax.jit(jax.vmap(make_train(...)))(keys)``
    trains several seeds at once; the epochs of ``make_epochs``, keyed as in ``fit_seeds``."""
    epochs = make_epochs(cfg, decode, posterior)
    every = cfg.eval_every
    blocks, rest = (cfg.epochs // every, cfg.epochs % every) if every else (0, cfg.epochs)

    def train(key: jax.Array) -> TrainResult:
        k_init, k_run = jax.random.split(key)
        state = init_state(cfg, k_init, run_steps(cfg, data))
        losses, snapshots = [], None
        if blocks:

            def block(st, _):
                st, ls = epochs(st, data, k_run, every)
                return st, (ls, st.policy_params)

            state, (ls, snapshots) = jax.lax.scan(block, state, None, length=blocks)
            losses.append(ls.reshape(-1))
        if rest:
            state, ls = epochs(state, data, k_run, rest)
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
    """params: the final params the optimiser holds; losses: [epochs] training loss per epoch;
    evals: the rows eval_fn returned ({"epoch": e, **row}); policy: the TrainedPolicy for
    evaluation (its params the EMA ones when ema_decay > 0, else ``params``)."""

    params: Any
    losses: list[float]
    evals: list[dict]
    policy: TrainedPolicy


def seed_config(cfg: PolicyTrainConfig, seed: int) -> PolicyTrainConfig:
    """``cfg`` with ``seed``: the config a seed's checkpoints record."""
    return dataclasses.replace(cfg, seed=int(seed))


def fit_seeds(
    cfg: PolicyTrainConfig,
    data: PolicyData,
    norm: Normalizer,
    vae_cfg=None,
    vae_params=None,
    seeds: Sequence[int] = (0,),
    ckpt_dirs: Sequence[str | Path | None] | None = None,
    eval_fns: Sequence[Callable[[TrainedPolicy, int], dict] | None] | None = None,
    log: Callable[[str], None] | None = print,
    eval_stacked: Callable[[TrainedPolicy, int], list[dict]] | None = None,
) -> list[FitResult]:
    """Train one run per seed, all at once: their states stacked on a leading seed axis and each
    epoch one call of the jitted, vmapped ``make_epochs`` (the epochs of ``make_train`` with key
    PRNGKey(seed); one seed: ``make_epochs`` unvmapped); per seed, ``seed_config(cfg, seed)`` is
    its config.

    Args:
        vae_cfg, vae_params: the frozen VAE (latent head; ignored by the direct head).
        seeds: the seeds (distinct).
        ckpt_dirs: per seed, a folder for orbax checkpoints every ``checkpoint_every`` epochs
            and at the end (None: none); folders that already hold checkpoints of these configs
            resume from them.
        eval_fns: per seed, called as eval_fn(policy_so_far, epochs_done) every ``eval_every``
            epochs; returns a dict of scalars (e.g. an aggregate of ``evaluate.evaluate_c``),
            kept in that seed's ``evals``.
        log: progress lines (None = quiet).
        eval_stacked: instead of eval_fns, one call for all seeds every ``eval_every`` epochs:
            eval_stacked(policy, epochs_done) with ONE TrainedPolicy whose params are stacked
            on a leading seed axis [S, ...] in the order of ``seeds`` (the EMA params with
            ema_decay > 0; its cfg is ``cfg``, whose seed is not the seeds'); it returns one
            dict of scalars per seed, in that order, kept in each seed's ``evals``.

    Returns:
        one FitResult per seed, in the order of ``seeds``.

    Raises:
        FloatingPointError: a seed's training loss became non-finite (nothing of that epoch
            is evaluated or saved).
        ValueError: repeated seeds, a list whose length is not the number of seeds, some seeds
            with checkpoints and others without, both eval_fns and eval_stacked, or an
            eval_stacked that returns other than one row per seed.
    """
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds {seeds}: expected at least one, all distinct")
    if eval_fns is not None and eval_stacked is not None:
        raise ValueError("fit_seeds: both eval_fns and eval_stacked given; expected one of them")
    ckpt_dirs = list(ckpt_dirs) if ckpt_dirs is not None else [None] * len(seeds)
    eval_fns = list(eval_fns) if eval_fns is not None else [None] * len(seeds)
    for name, items in (("ckpt_dirs", ckpt_dirs), ("eval_fns", eval_fns)):
        if len(items) != len(seeds):
            raise ValueError(f"{name} has {len(items)} entries for {len(seeds)} seeds; expected "
                             "one per seed")
    _check_vae_matches(cfg.policy, vae_cfg)
    if cfg.policy.head == "direct":
        vae_cfg, vae_params = None, None
    cfgs = [seed_config(cfg, s) for s in seeds]
    decode = make_decoder(vae_cfg, vae_params, cfg.policy, norm)
    run = stacked_epochs(make_epochs(cfg, decode, make_posterior(vae_cfg, vae_params)),
                         len(seeds))
    keys = jnp.stack([jnp.stack(jax.random.split(jax.random.PRNGKey(s))) for s in seeds])
    k_init, k_run = keys[:, 0], keys[:, 1]
    fresh = jax.vmap(functools.partial(init_state, cfg, total_steps=run_steps(cfg, data)))(k_init)
    state, losses, evals = resume_seeds(ckpt_dirs, cfgs, fresh, log)
    snapshot = lambda st, i: TrainedPolicy(cfgs[i], unstack(st.policy_params, i), norm,
                                           vae_cfg, vae_params)
    t0 = time.perf_counter()
    while (e := int(state.epoch[0])) < cfg.epochs:
        state, ls = run(state, data, k_run, 1)
        e += 1
        for i in range(len(seeds)):
            losses[i].append(float(ls[i, 0]))
        bad = {s: ls_i[-1] for s, ls_i in zip(seeds, losses) if not math.isfinite(ls_i[-1])}
        if bad:  # as the VAE's training: the diverged state is neither evaluated nor saved
            raise FloatingPointError(
                f"the training loss is {bad} (seed: loss) at epoch {e}; expected finite. That "
                f"state is not saved; the checkpoints stay at their last epoch (non-finite demos "
                f"or normalisation? lower lr = {cfg.lr:g}?)")
        if cfg.eval_every and e % cfg.eval_every == 0:
            rows = (stacked_rows(eval_stacked, TrainedPolicy(cfg, state.policy_params, norm,
                                                              vae_cfg, vae_params), e, len(seeds))
                    if eval_stacked is not None else
                    [None if f is None else f(snapshot(state, i), e)
                     for i, f in enumerate(eval_fns)])
            for ev, row in zip(evals, rows):
                if row is not None:
                    ev.append({S.EPOCH: e, **row})
        if log and (e == 1 or e % max(1, cfg.epochs // 10) == 0 or e == cfg.epochs):
            shown = " ".join(f"{ls_i[-1]:.4f}" for ls_i in losses)
            log(f"epoch {e}/{cfg.epochs} loss {shown} ({time.perf_counter() - t0:.1f} s)")
        if e == cfg.epochs or (cfg.checkpoint_every and e % cfg.checkpoint_every == 0):
            for i, d in enumerate(ckpt_dirs):
                if d is not None:
                    save_policy(d, unstack(state, i), norm, cfgs[i], vae_cfg, vae_params,
                                losses[i], evals[i])
    return [FitResult(params=unstack(state.params, i), losses=losses[i], evals=evals[i],
                      policy=snapshot(state, i)) for i in range(len(seeds))]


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
    """``fit_seeds`` for the one seed ``cfg.seed`` (ckpt_dir and eval_fn: that seed's)."""
    return fit_seeds(cfg, data, norm, vae_cfg, vae_params, (cfg.seed,), [ckpt_dir], [eval_fn],
                     log)[0]


def train_policies(
    cfg: PolicyTrainConfig,
    demos,
    vae: str | Path | tuple | None,
    seeds: Sequence[int],
    out_dirs: Sequence[str | Path | None] | None = None,
    eval_fns: Sequence[Callable[[TrainedPolicy, int], dict] | None] | None = None,
    log: Callable[[str], None] | None = print,
    eval_stacked: Callable[[TrainedPolicy, int], list[dict]] | None = None,
) -> list[FitResult]:
    """Everything from a demos folder (or list of Demo) and a VAE checkpoint, for several seeds
    trained together (``fit_seeds``).

    Args:
        demos: a demos folder (``dexjax.sim.demos.load_demos``) or a list of Demo.
        vae: a VAE results/checkpoint folder, or its ``dexjax.train.vae_checkpoint.TrainedVAE``.
            The direct head still uses the VAE's chunk frame and statistics, so both heads see
            the same inputs and targets.
        seeds: the training seeds.
        out_dirs: per seed, a results folder: config.json (``seed_config``), checkpoints/,
            tables/policy_loss.csv (epoch, loss, steps, samples; + evals); None: none.
        eval_fns, eval_stacked: ``fit_seeds``'s hooks (per seed, or one for all seeds).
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
    norm = make_normalizer(vae.mean, vae.std, vae.state_mean, vae.state_std, demos,
                           cfg.policy.object_input)
    data = make_policy_data(demos, norm)
    out_dirs = list(out_dirs) if out_dirs is not None else [None] * len(seeds)
    if len(out_dirs) != len(seeds):
        raise ValueError(f"out_dirs has {len(out_dirs)} entries for {len(seeds)} seeds; "
                         "expected one per seed")
    rds = [None if d is None else ResultsDir(d) for d in out_dirs]
    for rd, seed in zip(rds, seeds):
        if rd is not None:
            rd.write_config(seed_config(cfg, seed), study="policy")
    results = fit_seeds(cfg, data, norm, vae_cfg, vae_params, seeds,
                        [None if rd is None else rd.checkpoint_dir for rd in rds], eval_fns, log,
                        eval_stacked)
    progress = [progress_columns(cfg, e, data.num_windows, data.num_demos)
                for e in range(1, cfg.epochs + 1)]
    for rd, result in zip(rds, results):
        if rd is not None:
            rd.write_table(S.POLICY_LOSS_TABLE.name,
                           [{S.EPOCH: i + 1, S.LOSS: v, S.STEPS: p[S.STEPS],
                             S.SAMPLES: p[S.SAMPLES]}
                            for i, (v, p) in enumerate(zip(result.losses, progress))])
            if result.evals:
                rd.write_table(S.POLICY_EVALS_TABLE.name, result.evals)
    return results


def train_policy(
    cfg: PolicyTrainConfig,
    demos,
    vae: str | Path | tuple | None,
    out_dir=None,
    eval_fn: Callable[[TrainedPolicy, int], dict] | None = None,
    log: Callable[[str], None] | None = print,
) -> FitResult:
    """``train_policies`` for the one seed ``cfg.seed`` (out_dir, eval_fn: that seed's)."""
    return train_policies(cfg, demos, vae, (cfg.seed,), [out_dir], [eval_fn], log)[0]


def trained_from_result(
    cfg: PolicyTrainConfig,
    result: TrainResult,
    norm: Normalizer,
    vae_cfg=None,
    vae_params=None,
    snapshot: int | None = None,
    seed_index: int | None = None,
) -> TrainedPolicy:
    """A TrainedPolicy from ``make_train``'s output: the final policy params (the EMA ones with
    ema_decay > 0) or snapshot ``snapshot``, of seed ``seed_index`` when the result was vmapped
    over seeds."""
    params = (
        result.state.policy_params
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
