"""Training the policy by behaviour cloning: the optimiser, the epoch, the whole run as a pure
function, and the checkpointed epoch-by-epoch driver.

Shape letters: W training windows, B batch.

One function trains: ``make_epochs(cfg, decode)(state, data, run_key, length)``, ``length``
epochs in one ``lax.scan``. Built on it:
- ``make_train(cfg, data, decode)(key)``: the whole run as one pure function (jit + vmap it over
  keys, e.g. a sweep on a GPU);
- ``fit_seeds``: several seeds at once, their states stacked and every epoch one call of the
  vmapped ``make_epochs``, with orbax checkpoints per seed (resume) and per-seed ``eval_fn`` hooks
  every ``eval_every`` epochs (``fit``: one seed); ``train_policies`` / ``train_policy`` do
  everything from a demos folder and a VAE checkpoint, and are what the quickstart, the CLI and
  the studies call. The data and its windows: dexjax.train.policy_data; the loss:
dexjax.train.policy_loss; checkpoints: dexjax.train.policy_checkpoint.
"""

from __future__ import annotations

import dataclasses
import functools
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


def make_epochs(
    cfg: PolicyTrainConfig, decode: Decoder | None
) -> Callable[[TrainState, PolicyData, jax.Array, int], tuple[TrainState, jax.Array]]:
    """epochs(state, data, run_key, length) -> (state, losses [length]): ``length`` epochs in one
    ``lax.scan`` (``length`` static), epoch e keyed ``epoch_key(run_key, e)`` whatever the
    blocks, so any split of a run into blocks gives the same run. Pure."""
    epoch = make_epoch(cfg, decode)

    def epochs(state, data, run_key, length):
        def body(st, _):
            st, m = epoch(st, data, epoch_key(run_key, st.epoch))
            return st, m[S.LOSS]

        return jax.lax.scan(body, state, None, length=length)

    return epochs


def make_train(
    cfg: PolicyTrainConfig, data: PolicyData, decode: Decoder | None
) -> Callable[[jax.Array], TrainResult]:
    """The whole run as one pure function of a key: ``jax.jit(jax.vmap(make_train(...)))(keys)``
    trains several seeds at once; the epochs of ``make_epochs``, keyed as in ``fit_seeds``."""
    epochs = make_epochs(cfg, decode)
    every = cfg.eval_every
    blocks, rest = (cfg.epochs // every, cfg.epochs % every) if every else (0, cfg.epochs)

    def train(key: jax.Array) -> TrainResult:
        k_init, k_run = jax.random.split(key)
        state = init_state(cfg, k_init)
        losses, snapshots = [], None
        if blocks:

            def block(st, _):
                st, ls = epochs(st, data, k_run, every)
                return st, (ls, st.params)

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
    """params: final policy params; losses: [epochs] training loss per epoch; evals: the rows
    eval_fn returned ({"epoch": e, **row}); policy: the TrainedPolicy (for evaluation)."""

    params: Any
    losses: list[float]
    evals: list[dict]
    policy: TrainedPolicy


def seed_config(cfg: PolicyTrainConfig, seed: int) -> PolicyTrainConfig:
    """``cfg`` with ``seed``: the config a seed's checkpoints record."""
    return dataclasses.replace(cfg, seed=int(seed))


def _stack(trees: Sequence[Any]) -> Any:
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _unstack(tree: Any, i: int) -> Any:
    return jax.tree.map(lambda x: x[i], tree)


def _stacked_epochs(epochs: Callable, num_seeds: int) -> Callable:
    """``epochs`` (make_epochs') on states stacked over ``num_seeds`` seeds, jitted:
    (states, data, run_keys [S, 2], length) -> (states, losses [S, length]). One seed runs
    ``epochs`` itself on the seed's state: the program of a one-seed run (the quickstart) is
    then the one it was before seeds were stacked, and so are its numbers (a vmap of one turns
    the matmuls into batched ones, whose float rounding differs: the quickstart's direct policy
    then ended 4.8 / 5.3 cm from the goal instead of 4.7 / 5.2)."""
    if num_seeds > 1:
        return jax.jit(jax.vmap(epochs, in_axes=(0, None, 0, None)), static_argnums=3)
    one = jax.jit(epochs, static_argnums=3)

    def run(states, data, run_keys, length):
        state, losses = one(_unstack(states, 0), data, run_keys[0], length)
        return jax.tree.map(lambda x: x[None], (state, losses))

    return run


def _resume(ckpt_dirs, cfgs, fresh, log):
    """The stacked states, losses and evals to resume ``fit_seeds`` from: every seed at the
    latest epoch all of them have a checkpoint of (a run stopped while it saved the seeds one
    after the other leaves some one checkpoint ahead); (fresh, [], []) without checkpoints."""
    latest = [Checkpointer(d).latest_step() if d is not None else None for d in ckpt_dirs]
    if all(e is None for e in latest):
        return fresh, [[] for _ in cfgs], [[] for _ in cfgs]
    if any(e is None for e in latest):
        raise ValueError(f"checkpoints {dict(zip(map(str, ckpt_dirs), latest))}: some seeds of "
                         "this run have checkpoints and some none; expected all or none (move "
                         "the folders without one away, or train those seeds apart)")
    epoch = min(latest)
    parts = [restore_state(d, c, _unstack(fresh, i), epoch)
             for i, (d, c) in enumerate(zip(ckpt_dirs, cfgs))]
    if log:
        log(f"resumed {len(cfgs)} seed(s) from their checkpoints at epoch {epoch}")
    return _stack([p[0] for p in parts]), [p[1] for p in parts], [p[2] for p in parts]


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

    Returns:
        one FitResult per seed, in the order of ``seeds``.

    Raises:
        ValueError: repeated seeds, a list whose length is not the number of seeds, or some
            seeds with checkpoints and others without.
    """
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds {seeds}: expected at least one, all distinct")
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
    run = _stacked_epochs(make_epochs(cfg, decode), len(seeds))
    keys = jnp.stack([jnp.stack(jax.random.split(jax.random.PRNGKey(s))) for s in seeds])
    k_init, k_run = keys[:, 0], keys[:, 1]
    fresh = jax.vmap(functools.partial(init_state, cfg))(k_init)
    state, losses, evals = _resume(ckpt_dirs, cfgs, fresh, log)
    snapshot = lambda st, i: TrainedPolicy(cfgs[i], _unstack(st.params, i), norm, vae_cfg,
                                           vae_params)
    t0 = time.perf_counter()
    while (e := int(state.epoch[0])) < cfg.epochs:
        state, ls = run(state, data, k_run, 1)
        e += 1
        for i in range(len(seeds)):
            losses[i].append(float(ls[i, 0]))
            if cfg.eval_every and e % cfg.eval_every == 0 and eval_fns[i] is not None:
                evals[i].append({S.EPOCH: e, **eval_fns[i](snapshot(state, i), e)})
        if log and (e == 1 or e % max(1, cfg.epochs // 10) == 0 or e == cfg.epochs):
            shown = " ".join(f"{ls_i[-1]:.4f}" for ls_i in losses)
            log(f"epoch {e}/{cfg.epochs} loss {shown} ({time.perf_counter() - t0:.1f} s)")
        if e == cfg.epochs or (cfg.checkpoint_every and e % cfg.checkpoint_every == 0):
            for i, d in enumerate(ckpt_dirs):
                if d is not None:
                    save_policy(d, _unstack(state, i), norm, cfgs[i], vae_cfg, vae_params,
                                losses[i], evals[i])
    return [FitResult(params=_unstack(state.params, i), losses=losses[i], evals=evals[i],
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
            tables/policy_loss.csv (+ evals); None: none.
        eval_fns: per seed, ``fit_seeds``'s hook.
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
    out_dirs = list(out_dirs) if out_dirs is not None else [None] * len(seeds)
    if len(out_dirs) != len(seeds):
        raise ValueError(f"out_dirs has {len(out_dirs)} entries for {len(seeds)} seeds; "
                         "expected one per seed")
    rds = [None if d is None else ResultsDir(d) for d in out_dirs]
    for rd, seed in zip(rds, seeds):
        if rd is not None:
            rd.write_config(seed_config(cfg, seed), study="policy")
    results = fit_seeds(cfg, data, norm, vae_cfg, vae_params, seeds,
                        [None if rd is None else rd.checkpoint_dir for rd in rds], eval_fns, log)
    for rd, result in zip(rds, results):
        if rd is not None:
            rd.write_table(S.POLICY_LOSS_TABLE.name,
                           [{S.EPOCH: i + 1, S.LOSS: v} for i, v in enumerate(result.losses)])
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
