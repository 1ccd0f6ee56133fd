"""Behaviour cloning of the ACT-style policy on task demos (step 2 of the method).

Shape letters: F frames of all demos concatenated, W training windows, B batch, L past states,
N chunk length, D latent, A = 25 action dims.

Windows (the convention of dexjax.models.policy, shared with dexjax.evaluate.rollout): a window is
anchored at a demo frame t (every t = 0 .. T-1 of every demo).
    input:  robot_state[t-L+1 .. t] [L, A] and object_pose[t] [7]; frames before the demo's first
            are the first state repeated, flagged in ``state_pad`` (True = padding);
    target: actions[t-L+n .. t-L+n+N-1] [N, A]; frames outside the demo are the first / last
            action repeated (holding still), flagged in ``target_pad``; in the policy's
            chunk_frame: for "anchor", relative to robot_state[t-L+n] (the state sensed just
            before the chunk's first action, buffer index n - 1: where the closed loop takes
            the same anchor, dexjax.evaluate.make_plan_fn), clipped into the demo like the
            states.
``Demo.robot_state[t]`` is the state measured before the action of frame t is commanded (as
dexjax.sim.demos records it), so robot_state[t] follows actions[t-1]: the L states are those
reached by actions[t-L .. t-1], and the chunk is that action window shifted by n. Its entries
tau[L-n .. L-n+H-1] (0-based; the paper's tau[L-n+k], k = 1..H) are then actions[t .. t+H-1],
which the closed loop executes after sensing frame t.

Chunks are normalised with the chunk mean/std the VAE was trained with, input states with the
prior's state mean/std (both saved with the VAE), the object pose with the demos' own mean/std
(std clipped at 1e-2); all saved with the checkpoint. Both heads see the same inputs and targets.

Loss: mean over batch, frames and dims of c_a (tau - chunk)^2 where chunk = decoder(pi(.)) for
the latent head (the frozen VAE decoder: gradients flow only into the policy) and pi(.) for the
direct head, c [A] the per-dimension weights of the task's tolerances (dexjax.spaces.
loss_weights, the same as the VAE's); padded target frames count unless ``loss_on_padding`` is
off; plus the style latent's KL * weight when that option is on.

The whole run is a pure function: ``make_train(cfg, data, decode)(key)`` (vmap it over seeds);
``fit`` runs the same epochs one by one with orbax checkpoints (resume) and an ``eval_fn`` hook
every ``eval_every`` epochs; ``train_policy`` does everything from a demos folder and a VAE
checkpoint.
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
import numpy as np
import optax
from flax import struct

from dexjax.configs import from_dict, to_dict
from dexjax.sim import noise
from dexjax.models.policy import ACTPolicy, PolicyConfig, chunk_from_prediction, init_policy
from dexjax.spaces import (ACTION_DIM, Tolerances, chunk_in_frame, loss_weights, object_features,
                           offset_chunk, plan_states)

STD_FLOOR = 1e-2
Decoder = Callable[[jax.Array], jax.Array]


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
        for name in ("epochs", "batch_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"PolicyTrainConfig.{name} must be a positive int, got {v!r}")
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


@struct.dataclass
class Normalizer:
    """Per-dimension statistics. action_mean/std [A]: chunks in their frame (the VAE's);
    state_mean/std [A]: robot states (the prior's frames); object_mean/std [10] of the object
    features (dexjax.spaces.object_features; the demos')."""

    action_mean: jax.Array
    action_std: jax.Array
    state_mean: jax.Array
    state_std: jax.Array
    object_mean: jax.Array
    object_std: jax.Array

    def states(self, x: jax.Array) -> jax.Array:
        return (x - self.state_mean) / self.state_std

    def chunks(self, tau: jax.Array) -> jax.Array:
        """Chunk in physical units (in its frame) -> normalised."""
        return (tau - self.action_mean) / self.action_std

    def object_pose(self, x: jax.Array) -> jax.Array:
        return (x - self.object_mean) / self.object_std

    def actions_back(self, tau: jax.Array) -> jax.Array:
        """Normalised chunk -> physical units."""
        return tau * self.action_std + self.action_mean


@struct.dataclass
class PolicyData:
    """All demo frames on the device plus the window positions (no materialised windows).

    states, actions: [F, A] physical units (world); object_pose: [F, 7] physical (world);
    frame: [W] int32 global index of each window's latest state t; first, last: [W] int32 global
    index of the first and last frame of that demo; norm: the Normalizer applied per batch."""

    norm: Normalizer
    states: jax.Array
    actions: jax.Array
    object_pose: jax.Array
    frame: jax.Array
    first: jax.Array
    last: jax.Array

    @property
    def num_windows(self) -> int:
        return int(self.frame.shape[0])


@struct.dataclass
class Batch:
    """states [B, L, A], state_pad [B, L] bool, object_pose [B, 10] (object features), target
    [B, N, A], target_pad [B, N] bool; all normalised."""

    states: jax.Array
    state_pad: jax.Array
    object_pose: jax.Array
    target: jax.Array
    target_pad: jax.Array


@struct.dataclass
class TrainState:
    params: Any
    opt_state: Any
    step: jax.Array
    epoch: jax.Array


def demo_object_features(demo) -> np.ndarray:
    """[T, 10] the policy's object input at every frame of a demo: object_features of the
    object pose and the robot state sensed with it."""
    return np.asarray(object_features(jnp.asarray(demo.object_pose, jnp.float32),
                                      jnp.asarray(demo.robot_state, jnp.float32)))


def make_normalizer(action_mean, action_std, state_mean, state_std, demos: Sequence) -> Normalizer:
    """The VAE's chunk and state statistics plus the object-pose mean/std of ``demos``."""
    obj = np.concatenate([demo_object_features(d) for d in demos]).astype(np.float64)
    if not np.all(np.isfinite(obj)):
        raise ValueError("demos: object_pose has NaN or infinite values")
    stats = []
    for name, mean, std in (("action", action_mean, action_std), ("state", state_mean, state_std)):
        mean, std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
        if mean.shape != (ACTION_DIM,) or std.shape != (ACTION_DIM,) or np.any(std <= 0):
            raise ValueError(
                f"{name} mean/std: expected [25] with std > 0, got {mean.shape}, {std.shape}"
            )
        stats += [jnp.asarray(mean), jnp.asarray(std)]
    return Normalizer(
        *stats,
        jnp.asarray(obj.mean(0), jnp.float32),
        jnp.asarray(np.maximum(obj.std(0), STD_FLOOR), jnp.float32),
    )


def make_policy_data(demos: Sequence, norm: Normalizer) -> PolicyData:
    """Concatenate the demos (normalised) and list the window anchors t = 0 .. T-1 of each."""
    if len(demos) == 0:
        raise ValueError("make_policy_data: no demos given")
    states, actions, obj, frame, first, last = [], [], [], [], [], []
    offset = 0
    for i, d in enumerate(demos):
        t = d.num_frames
        if t < 2:
            raise ValueError(f"demo {i} ({d.meta.get('name', '?')}) has {t} frames; expected >= 2")
        for name in ("actions", "robot_state", "object_pose"):
            if not np.all(np.isfinite(getattr(d, name))):
                raise ValueError(f"demo {i} ({d.meta.get('name', '?')}): {name} has NaN values")
        states.append(np.asarray(d.robot_state, np.float32))
        actions.append(np.asarray(d.actions, np.float32))
        obj.append(np.asarray(d.object_pose, np.float32))
        frame.append(offset + np.arange(t))
        first.append(np.full(t, offset))
        last.append(np.full(t, offset + t - 1))
        offset += t
    cat = lambda xs, dt=jnp.float32: jnp.asarray(np.concatenate(xs), dt)
    return PolicyData(
        norm=norm,
        states=cat(states),
        actions=cat(actions),
        object_pose=cat(obj),
        frame=cat(frame, jnp.int32),
        first=cat(first, jnp.int32),
        last=cat(last, jnp.int32),
    )


def window_indices(cfg: PolicyConfig, t, first, last):
    """Frame indices of one window anchored at t (ints or [B] arrays, broadcast on a last axis).

    Returns:
        (state_idx [..., L], state_pad [..., L], target_idx [..., N], target_pad [..., N]):
        indices clipped into [first, last], pads True where the raw index fell outside.
    """
    t, first, last = (jnp.asarray(x)[..., None] for x in (t, first, last))
    si = t - cfg.past_len + 1 + jnp.arange(cfg.past_len)
    ti = t - cfg.past_len + cfg.shift + jnp.arange(cfg.chunk_len)
    return (
        jnp.clip(si, first, last),
        si < first,
        jnp.clip(ti, first, last),
        (ti < first) | (ti > last),
    )


def gather_batch(data: PolicyData, cfg: PolicyConfig, widx: jax.Array,
                 key: jax.Array | None = None, obs_noise: float = 0.0) -> Batch:
    """The windows ``widx`` [B] (indices into data.frame) as a Batch; jit-able.

    With ``key`` and ``obs_noise`` > 0 the window is seen as the closed loop would see it under
    the evaluation's observation noise (dexjax.sim.noise, ``obs_noise`` x the paper's sigmas,
    one draw per state frame and its object pose): the input states, the object input and the
    anchor are noisy, and the target chunk is expressed relative to that noisy anchor, so that
    anchor (+) target is still the demo's world chunk. The states are then ``cfg.state_source``'s
    (dexjax.spaces.plan_states, with the demo's commanded actions), as at execution."""
    t = data.frame[widx]
    first = data.first[widx]
    si, spad, ti, tpad = window_indices(cfg, t, first, data.last[widx])
    states, obj = data.states[si], data.object_pose[si]  # [B, L, A], [B, L, 7]
    if key is not None and obs_noise > 0:
        eps = jax.random.normal(key, si.shape + (noise.NUM_NOISE,))
        noisy = lambda s, o, e: noise.apply_noise(jnp, s, o, e, obs_noise)
        states, obj = jax.vmap(jax.vmap(noisy))(states, obj, eps)
    # the action in force at each state is the one before it (the demo's start action at first)
    commanded = data.actions[jnp.maximum(si - 1, first[:, None])]
    states = plan_states(states, commanded, cfg.state_source)
    return Batch(
        states=data.norm.states(states),
        state_pad=spad,
        object_pose=data.norm.object_pose(object_features(obj[:, -1], states[:, -1])),
        target=data.norm.chunks(chunk_in_frame(data.actions[ti], states[:, cfg.anchor_index],
                                               cfg.chunk_frame)),
        target_pad=tpad,
    )


def policy_loss(
    params: Any,
    cfg: PolicyTrainConfig,
    decode: Decoder | None,
    batch: Batch,
    key: jax.Array,
    train: bool = True,
    weights: jax.Array | None = None,
) -> tuple[jax.Array, dict]:
    """The BC loss on one batch (see the module docstring); weights [A] on the squared error of
    each dimension (None = ones). Returns (loss, metrics)."""
    pc = cfg.policy
    k_drop, k_style = jax.random.split(key)
    pred, kl = ACTPolicy(pc).apply(
        {"params": params},
        batch.states,
        batch.object_pose,
        batch.state_pad,
        batch.target,
        train=train,
        rngs={"dropout": k_drop, "style": k_style},
    )
    tau = chunk_from_prediction(pc, pred, decode)
    c = jnp.ones(tau.shape[-1], tau.dtype) if weights is None else weights
    err = jnp.mean(c * (tau - batch.target) ** 2, axis=-1)  # [B, N]
    w = jnp.ones_like(err) if cfg.loss_on_padding else (~batch.target_pad).astype(err.dtype)
    mse = jnp.sum(err * w) / jnp.maximum(jnp.sum(w), 1.0)
    kl = jnp.mean(kl)
    loss = mse + (pc.style_kl_weight * kl if pc.style_latent else 0.0)
    return loss, {"loss": loss, "mse": mse, "kl": kl}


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
            return st, m["loss"]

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


# ----------------------------------------------------------------------------- checkpoints


@dataclasses.dataclass(frozen=True)
class TrainedPolicy:
    """A policy ready for evaluation: config, params, normalisation and the frozen decoder.

    decoder_params/vae_config are None for the direct head."""

    cfg: PolicyTrainConfig
    params: Any
    norm: Normalizer
    vae_config: Any = None
    decoder_params: Any = None

    @property
    def decode(self) -> Decoder | None:
        return make_decoder(self.vae_config, self.decoder_params, self.cfg.policy, self.norm)


def make_decoder(vae_cfg, vae_params, cfg: PolicyConfig | None = None,
                 norm: Normalizer | None = None) -> Decoder | None:
    """The latent head's prediction -> its chunk tau [B, N, A] (normalised), through the frozen
    VAE decoder; None without a VAE.

    Without ``cfg.uses_anchor_offset`` the prediction is z [B, D] and tau the decoded z. With it, the
    prediction is [B, D + 6]: z, then the anchor offset (dexjax.spaces.offset_chunk), applied in
    physical units (``norm``'s chunk statistics), so tau is decode(z) started from the offset."""
    if vae_cfg is None:
        return None
    from dexjax.models.vae import decode_fn

    decode_z = decode_fn(jax.lax.stop_gradient(vae_params), vae_cfg)
    if cfg is None or not cfg.uses_anchor_offset:
        return decode_z
    if norm is None:
        raise ValueError("make_decoder: the anchor offset needs the Normalizer (norm=None given)")

    def decode(pred: jax.Array) -> jax.Array:
        z, offset = pred[..., : cfg.latent_dim], pred[..., cfg.latent_dim:]
        return norm.chunks(offset_chunk(norm.actions_back(decode_z(z)), offset))

    return decode


def _checkpointer(directory: str | Path):
    from dexjax.train.checkpoint import Checkpointer

    return Checkpointer(directory)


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
    """Write a self-contained checkpoint (policy, optimiser, normalisation, the VAE decoder's
    params and config) at step = epochs done."""
    items = {
        "params": state.params,
        "opt_state": state.opt_state,
        "extra": {"step": state.step, "epoch": state.epoch, "norm": norm},
    }
    if vae_params is not None:
        items["vae_params"] = vae_params
    _checkpointer(directory).save(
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
    checkpoints/). Raises ValueError on a non-policy or mismatched checkpoint."""
    path = Path(path)
    ckpt = _checkpointer(path / "checkpoints" if (path / "checkpoints").is_dir() else path)
    step, meta = ckpt.read_meta(step)
    if meta.get("kind") != "policy":
        raise ValueError(f"{ckpt.directory}: not a policy checkpoint (kind={meta.get('kind')!r})")
    cfg = from_dict(PolicyTrainConfig, meta["config"]["train"])
    target = jax.eval_shape(functools.partial(init_policy, cfg.policy), jax.random.PRNGKey(0))
    names = {"params": target, "extra": None}
    vae_cfg = None
    if meta["config"].get("vae") is not None:
        from dexjax.models.vae import VAEConfig

        vae_cfg = from_dict(VAEConfig, meta["config"]["vae"])
        names["vae_params"] = None
    items, _ = ckpt.restore(names, step=step)
    return TrainedPolicy(
        cfg=cfg,
        params=items["params"],
        norm=_norm_from(items["extra"]["norm"]),
        vae_config=vae_cfg,
        decoder_params=items.get("vae_params"),
    )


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
    if ckpt_dir is not None and _checkpointer(ckpt_dir).latest_step() is not None:
        state, losses, evals = _resume(ckpt_dir, cfg, state)
        if log:
            log(f"resumed from {ckpt_dir} at epoch {int(state.epoch)}")
    snapshot = lambda st: TrainedPolicy(cfg, st.params, norm, vae_cfg, vae_params)
    t0 = time.perf_counter()
    while int(state.epoch) < cfg.epochs:
        state, metrics = epoch(state, data, epoch_key(k_run, state.epoch))
        e = int(state.epoch)
        losses.append(float(metrics["loss"]))
        if cfg.eval_every and e % cfg.eval_every == 0 and eval_fn is not None:
            evals.append({"epoch": e, **eval_fn(snapshot(state), e)})
        if log and (e == 1 or e % max(1, cfg.epochs // 10) == 0 or e == cfg.epochs):
            log(f"epoch {e}/{cfg.epochs} loss {losses[-1]:.4f} ({time.perf_counter() - t0:.1f} s)")
        ckpt_now = e == cfg.epochs or (cfg.checkpoint_every and e % cfg.checkpoint_every == 0)
        if ckpt_dir is not None and ckpt_now:
            save_policy(ckpt_dir, state, norm, cfg, vae_cfg, vae_params, losses, evals)
    return FitResult(params=state.params, losses=losses, evals=evals, policy=snapshot(state))


def _resume(ckpt_dir, cfg: PolicyTrainConfig, fresh: TrainState):
    from dexjax.train.checkpoint import config_differences

    ckpt = _checkpointer(ckpt_dir)
    _, meta = ckpt.read_meta()
    if meta.get("kind") != "policy":
        raise ValueError(f"{ckpt_dir}: not a policy checkpoint (kind={meta.get('kind')!r})")
    diff = config_differences(meta["config"]["train"], to_dict(cfg))
    diff = [d for d in diff if not d.startswith("epochs:")]  # more epochs = continue training
    if diff:
        raise ValueError(f"{ckpt_dir}: checkpoint config differs from the requested one: {diff}")
    items, _ = ckpt.restore({"params": fresh.params, "opt_state": fresh.opt_state, "extra": None})
    extra = items["extra"]
    state = TrainState(
        params=items["params"],
        opt_state=items["opt_state"],
        step=jnp.asarray(extra["step"], jnp.int32),
        epoch=jnp.asarray(extra["epoch"], jnp.int32),
    )
    return state, list(meta.get("losses", [])), list(meta.get("evals", []))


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
        vae: a VAE results/checkpoint folder, or its ``dexjax.train.vae.TrainedVAE``. The direct
            head still uses the VAE's chunk frame and statistics, so both heads see the same
            inputs and targets.
        out_dir: a results folder: config.json, checkpoints/, tables/policy_loss.csv (+ evals).
    """
    if isinstance(demos, (str, Path)):
        from dexjax.sim.demos import load_demos

        demos, _ = load_demos(demos)
    if vae is None:
        raise ValueError("train_policy needs a VAE (its mean/std normalise the data)")
    if isinstance(vae, (str, Path)):
        from dexjax.train.vae import load_vae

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
        from dexjax.results import ResultsDir

        rd = ResultsDir(out_dir)
        rd.write_config(cfg, study="policy")
        ckpt_dir = rd.checkpoint_dir
    result = fit(cfg, data, norm, vae_cfg, vae_params, ckpt_dir=ckpt_dir, eval_fn=eval_fn, log=log)
    if rd is not None:
        rd.write_table(
            "policy_loss", [{"epoch": i + 1, "loss": v} for i, v in enumerate(result.losses)]
        )
        if result.evals:
            rd.write_table("policy_evals", result.evals)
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
