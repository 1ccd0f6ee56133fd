"""Diagnostics of a trained policy on every window of a set of demos: why its plans do what they do.

The question they answer: the latent head's closed-loop success swings from epoch to epoch while
its behaviour-cloning loss moves smoothly. Is that because the decoded plans are hypersensitive to
the policy's parameters (a small parameter change moves where the decoded plans put the wrist)?
The numbers, each keyed by its dexjax.schema column (POLICY_DIAGNOSTICS):

- ``bc_error`` (both heads): the planned chunk against its target chunk in physical units (joints
  rad, wrist position mm, wrist rotation deg) and the normalised loss as training computes it.
- ``latent_diagnostics`` (latent head): where the predicted z lies in the frozen encoder's
  posterior N(mu, sigma^2) of the target chunk, the floor decode(mu), and how many millimetres the
  decoded wrist moves per unit of z (and per posterior std) at the predicted z.
- ``parameter_sensitivity`` (both heads): how far the executed wrist positions of the plan move
  when the params get a small random relative perturbation.
- ``diagnostics_row``: all of them for the training and the held-out demos (DIAGNOSTIC_COLUMNS).

Every window of ``data`` (data.frame: one per demo frame) is seen as in training's gather_batch,
without observation noise, and the network runs with train=False (no dropout, no style latent),
in fixed batches of ``batch`` windows (the last one filled up with window 0, whose copies are
dropped). Per-frame errors are averaged over windows and chunk frames with the frame weights of
training (policy_loss.frame_errors: padded target frames count unless
PolicyTrainConfig.loss_on_padding is off): sum(x * w) / sum(w) over the whole set, which is
training's loss over one batch of all windows. Errors are measured in the chunk frame; both chunks
share one anchor, so distances and angles are the same in the world.

Shape letters: W windows, B batch, N chunk length, H executed actions, D latent, A = 25.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from dexjax import schema as S
from dexjax.models.policy import ACTPolicy, execute_slice, predict_chunk
from dexjax.models.vae import decode_fn, encode_fn
from dexjax.spaces import WRIST_POS, loss_weights
from dexjax.train.metrics import action_errors
from dexjax.train.policy_checkpoint import TrainedPolicy
from dexjax.train.policy_config import PolicyTrainConfig
from dexjax.train.policy_data import Batch, Normalizer, PolicyData, gather_batch
from dexjax.train.policy_loss import Decoder, frame_errors, make_decoder
from dexjax.train.vae_checkpoint import TrainedVAE

BATCH = 256
"""Windows per fixed batch (bounds memory: the latent diagnostics hold D chunks per window)."""

DRAWS = 4
"""Parameter perturbations ``parameter_sensitivity`` averages over."""

_WEIGHT = "frame_weight"
_FLOOR = {S.BC_LOSS: S.FLOOR_LOSS, S.BC_JOINT_RAD: S.FLOOR_JOINT_RAD,
          S.BC_WRIST_MM: S.FLOOR_WRIST_MM, S.BC_ROT_DEG: S.FLOOR_ROT_DEG}
"""The floor column of each behaviour-cloning error (decode(mu) in place of the plan)."""


# ------------------------------------------------------------------ pure pieces


def chunk_terms(cfg: PolicyTrainConfig, norm: Normalizer, batch: Batch,
                tau: jax.Array) -> dict[str, jax.Array]:
    """The errors of planned chunks tau [B, N, A] (normalised, in the chunk frame) against
    batch.target, per frame [B, N]: BC_LOSS (training's weighted squared error, normalised),
    BC_JOINT_RAD (mean |error| over the joints, rad), BC_WRIST_MM (Euclidean, mm), BC_ROT_DEG
    (geodesic, deg; dexjax.train.metrics.action_errors), and the frame weight training gives
    each frame (key ``frame_weight``)."""
    err, w = frame_errors(cfg, tau, batch, loss_weights(norm.action_std, cfg.tolerances))
    e = action_errors(norm.actions_back(batch.target), norm.actions_back(tau))
    return {_WEIGHT: w, S.BC_LOSS: err, S.BC_JOINT_RAD: e["joint_rad"],
            S.BC_WRIST_MM: e["wrist_dist_mm"], S.BC_ROT_DEG: e["rot_deg"]}


def latent_distance(z: jax.Array, mu: jax.Array, sigma: jax.Array) -> tuple[jax.Array, jax.Array]:
    """z, mu, sigma [B, D] -> (the RMS over dims of (z - mu) / sigma [B], in posterior stds;
    the fraction of dims where |z - mu| > 3 sigma [B])."""
    u = (z - mu) / sigma
    return jnp.sqrt(jnp.mean(u**2, axis=-1)), jnp.mean(jnp.abs(u) > 3.0, axis=-1)


def wrist_jacobian(decode: Decoder, pred: jax.Array, latent_dim: int,
                   action_std: jax.Array) -> jax.Array:
    """d(decoded wrist position)/dz at the latent head's prediction, exactly (one forward-mode
    product per latent dim).

    Args:
        decode: the policy's decoder, prediction [B, D (+ 6)] -> normalised chunk [B, N, A].
        pred: [B, D] or [B, D + 6] (z, then the anchor offset, held fixed).
        action_std: [A] the chunk normalisation std (physical units per normalised unit).
    Returns:
        [B, N, 3, D] mm of wrist position (chunk frame) per unit of z.
    """
    z, rest = pred[:, :latent_dim], pred[:, latent_dim:]
    f = lambda zz: decode(jnp.concatenate([zz, rest], axis=-1))
    column = lambda e: jax.jvp(f, (z,), (jnp.broadcast_to(e, z.shape),))[1]
    cols = jax.vmap(column)(jnp.eye(latent_dim, dtype=z.dtype))  # [D, B, N, A]
    return jnp.moveaxis(1e3 * cols[..., WRIST_POS] * action_std[WRIST_POS], 0, -1)


def perturb(params, key: jax.Array, eps: float):
    """params * (1 + eps * N(0, 1)), one independent draw per entry of every leaf."""
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(tree, [p * (1.0 + eps * jax.random.normal(k, p.shape, p.dtype))
                                     for p, k in zip(leaves, keys)])


# ------------------------------------------------------------------ one batch (jitted)
# The kernels take a gathered Batch of fixed size, so sets of demos of other lengths share their
# compiles, and the part of the config they read (``_kernel_cfg``), so policies that differ only
# in training settings (epochs, lr, seed) share them too.

_gather = jax.jit(gather_batch, static_argnames=("cfg",))


def _kernel_cfg(cfg: PolicyTrainConfig) -> PolicyTrainConfig:
    """The fields of ``cfg`` the diagnostics read (network, loss weights, padding), the rest at
    their defaults."""
    return PolicyTrainConfig(policy=cfg.policy, loss_on_padding=cfg.loss_on_padding,
                             tolerances=cfg.tolerances)


@functools.partial(jax.jit, static_argnames=("cfg", "vae_cfg"))
def _bc_batch(cfg, vae_cfg, params, dec_params, norm: Normalizer, b: Batch):
    decode = make_decoder(vae_cfg, dec_params, cfg.policy, norm)
    tau = predict_chunk(cfg.policy, params, decode, b.states, b.object_pose, b.state_pad)
    return chunk_terms(cfg, norm, b, tau)


@functools.partial(jax.jit, static_argnames=("cfg", "vae_cfg"))
def _latent_batch(cfg, vae_cfg, params, vae_params, norm: Normalizer, b: Batch):
    pc = cfg.policy
    pred, _ = ACTPolicy(pc).apply({"params": params}, b.states, b.object_pose, b.state_pad)
    z = pred[:, : pc.latent_dim]
    mu, logvar, _ = encode_fn(vae_params, vae_cfg)(b.target)
    sigma = jnp.exp(0.5 * logvar)
    dist, beyond = latent_distance(z, mu, sigma)
    floor = chunk_terms(cfg, norm, b, decode_fn(vae_params, vae_cfg)(mu))
    jac = wrist_jacobian(make_decoder(vae_cfg, vae_params, pc, norm), pred, pc.latent_dim,
                         norm.action_std)
    return {
        **{_FLOOR.get(k, k): v for k, v in floor.items()},
        S.Z_DIST_SIGMA: dist, S.Z_BEYOND_3SIGMA: beyond,
        S.Z_NORM: jnp.linalg.norm(z, axis=-1), S.MU_NORM: jnp.linalg.norm(mu, axis=-1),
        "sigma": sigma,  # [B, D]
        "col_sq": jnp.mean(jnp.sum(jac**2, axis=2), axis=1),  # [B, D] frame mean of |column|^2
    }


@functools.partial(jax.jit, static_argnames=("cfg", "vae_cfg"))
def _move_batch(cfg, vae_cfg, stacked, dec_params, norm: Normalizer, b: Batch):
    """stacked: params with a leading axis [1 + K]: the policy's, then K perturbed -> the mean
    executed wrist move [B] (mm) of the K plans from the first."""
    pc = cfg.policy
    decode = make_decoder(vae_cfg, dec_params, pc, norm)
    plan = lambda p: predict_chunk(pc, p, decode, b.states, b.object_pose, b.state_pad)
    pos = norm.actions_back(jax.vmap(plan)(stacked))[:, :, execute_slice(pc), WRIST_POS]
    return {S.PARAM_SENS_MM: 1e3 * jnp.mean(jnp.linalg.norm(pos[1:] - pos[0], axis=-1),
                                            axis=(0, 2))}


# ------------------------------------------------------------------ over all windows


def _over_windows(kernel: Callable, cfg: PolicyTrainConfig, vae_cfg, params, dec_params,
                  data: PolicyData, batch: int) -> dict[str, np.ndarray]:
    """kernel(cfg, vae_cfg, params, dec_params, norm, Batch [B]) -> dict of [B, ...] arrays, on
    every window of ``data`` in fixed batches of ``batch`` -> dict of [W, ...] numpy arrays (the
    last batch filled up with window 0, whose copies are dropped)."""
    cfg, w = _kernel_cfg(cfg), data.num_windows
    outs = []
    for start in range(0, w, batch):
        widx = np.arange(start, start + batch)
        b = _gather(data, cfg.policy, jnp.asarray(np.where(widx < w, widx, 0), jnp.int32))
        outs.append(jax.device_get(kernel(cfg, vae_cfg, params, dec_params, data.norm, b)))
    return {k: np.concatenate([o[k] for o in outs])[:w] for k in outs[0]}


def _frame_means(out: dict[str, np.ndarray], keys) -> dict[str, float]:
    """sum(x * w) / sum(w) over windows and frames for each key ([W, N] arrays)."""
    w = out[_WEIGHT].astype(np.float64)
    total = max(float(w.sum()), 1.0)
    return {k: float(np.sum(out[k] * w) / total) for k in keys}


def _check_batch(batch: int) -> None:
    if not isinstance(batch, int) or isinstance(batch, bool) or batch < 1:
        raise ValueError(f"batch is {batch!r}; expected an int >= 1 (windows per batch)")


def _check_data(policy: TrainedPolicy, data: PolicyData) -> None:
    """The windows must be normalised as the policy was trained (make_policy_data(demos,
    policy.norm))."""
    for f in dataclasses.fields(Normalizer):
        a, b = np.asarray(getattr(policy.norm, f.name)), np.asarray(getattr(data.norm, f.name))
        if a.shape != b.shape or not np.allclose(a, b, rtol=1e-6, atol=1e-7):
            raise ValueError(f"data: normalised with another Normalizer than the policy's "
                             f"({f.name} differs); expected make_policy_data(demos, policy.norm)")


def _check_vae(policy: TrainedPolicy, vae: TrainedVAE | None) -> None:
    """``vae`` must be the VAE the latent policy's frozen decoder came from."""
    if policy.vae_config is None:
        raise ValueError("the policy has no VAE decoder (the direct head); the latent "
                         "diagnostics need a latent-head policy")
    if vae is None or vae.cfg != policy.vae_config:
        raise ValueError(f"vae: expected the VAE of the policy's decoder ({policy.vae_config}), "
                         f"got {None if vae is None else vae.cfg}")
    same = lambda a, b: np.allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    if not (same(vae.mean, policy.norm.action_mean) and same(vae.std, policy.norm.action_std)):
        raise ValueError("vae: its chunk mean/std differ from the policy's action normalisation; "
                         "expected the VAE the policy was trained with")
    mine, theirs = jax.tree.leaves(policy.decoder_params), jax.tree.leaves(vae.params)
    if len(mine) != len(theirs) or not all(same(a, b) for a, b in zip(mine, theirs)):
        raise ValueError("vae: its params differ from the policy's frozen decoder's; expected "
                         "the VAE the policy was trained with")


def bc_error(policy: TrainedPolicy, data: PolicyData, batch: int = BATCH) -> dict[str, float]:
    """The behaviour-cloning error of the planned chunk on every window of ``data`` (either head).

    Returns floats keyed BC_JOINT_RAD (rad), BC_WRIST_MM (mm, Euclidean), BC_ROT_DEG (deg,
    geodesic between the rot6d -> matrix of plan and target) and BC_LOSS (normalised: training's
    tolerance-weighted loss, policy_loss with train=False, over all windows at once); each
    averaged over windows and chunk frames with training's frame weights (module docstring).
    """
    _check_batch(batch)
    _check_data(policy, data)
    out = _over_windows(_bc_batch, policy.cfg, policy.vae_config, policy.params,
                        policy.decoder_params, data, batch)
    return _frame_means(out, (S.BC_JOINT_RAD, S.BC_WRIST_MM, S.BC_ROT_DEG, S.BC_LOSS))


def latent_diagnostics(policy: TrainedPolicy, vae: TrainedVAE, data: PolicyData,
                       batch: int = BATCH) -> dict[str, float]:
    """Where the latent head's z lies, and how the frozen decoder moves the wrist around it.

    For each window the frozen encoder's posterior (mu, sigma [D]) of the TARGET chunk (as the
    policy is trained on it: normalised, in the VAE's chunk frame) is set against the predicted z
    (the first D numbers of the prediction; an anchor offset after them is held fixed).

    Returns floats keyed (S.LATENT_DIAGNOSTICS):
        Z_DIST_SIGMA: mean over windows of sqrt(mean_d ((z_d - mu_d) / sigma_d)^2);
        Z_BEYOND_3SIGMA: fraction of (window, dim) with |z - mu| > 3 sigma;
        Z_NORM, MU_NORM: mean ||z||, ||mu||; POSTERIOR_STD: mean sigma over windows and dims;
        FLOOR_*: bc_error's numbers for decode(mu) (the VAE's plain decoder, no offset);
        DECODER_MM_PER_Z: mean over windows of sqrt(mean_n ||J_n||_F^2 / D), J_n [3, D] the
            Jacobian of frame n's decoded wrist position (mm) w.r.t. z at the predicted z: the
            RMS over frames and random unit directions of the wrist's move per unit z (all N
            frames: it is the decoder's property, not a comparison with the target);
        DECODER_MM_PER_SIGMA: the same with J's columns scaled by the set's mean posterior std
            sigma_bar [D] and not divided by D: sqrt(mean_n ||J_n diag(sigma_bar)||_F^2), the
            move for a step of sigma_bar_d in every dim (random signs), i.e. for a z_dist_sigma
            of 1.
    """
    _check_batch(batch)
    _check_data(policy, data)
    _check_vae(policy, vae)
    out = _over_windows(_latent_batch, policy.cfg, vae.cfg, policy.params, vae.params, data,
                        batch)
    sigma_bar = out["sigma"].mean(axis=0)  # [D]
    col_sq = out["col_sq"].astype(np.float64)  # [W, D]
    return {
        **{k: float(np.mean(out[k])) for k in (S.Z_DIST_SIGMA, S.Z_BEYOND_3SIGMA, S.Z_NORM,
                                                S.MU_NORM)},
        S.POSTERIOR_STD: float(np.mean(out["sigma"])),
        **_frame_means(out, _FLOOR.values()),
        S.DECODER_MM_PER_Z: float(np.mean(np.sqrt(col_sq.mean(axis=-1)))),
        S.DECODER_MM_PER_SIGMA: float(np.mean(np.sqrt(col_sq @ sigma_bar.astype(np.float64)**2))),
    }


def parameter_sensitivity(policy: TrainedPolicy, data: PolicyData, key: jax.Array,
                          eps: float = 1e-3, draws: int = DRAWS,
                          batch: int = BATCH) -> dict[str, float]:
    """How far the executed part of the plan moves when the policy's params move (either head).

    ``draws`` perturbations params * (1 + eps * N(0, 1)) (``perturb``, keys split from ``key``;
    the latent head's VAE decoder stays frozen); for each window the Euclidean move (mm) of the
    wrist position of each executed action (execute_slice: Algorithm 1's H actions) between the
    plan of the perturbed and of the policy's params. Returns {PARAM_SENS_MM: the mean over
    windows, executed frames and draws}; 0 for eps = 0, and about linear in eps for small eps.
    """
    _check_batch(batch)
    _check_data(policy, data)
    if not (math.isfinite(eps) and eps >= 0):
        raise ValueError(f"eps is {eps!r}; expected a finite relative size >= 0")
    if not isinstance(draws, int) or isinstance(draws, bool) or draws < 1:
        raise ValueError(f"draws is {draws!r}; expected an int >= 1")
    trees = [policy.params] + [perturb(policy.params, k, eps)
                               for k in jax.random.split(key, draws)]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *trees)
    out = _over_windows(_move_batch, policy.cfg, policy.vae_config, stacked,
                        policy.decoder_params, data, batch)
    return {S.PARAM_SENS_MM: float(np.mean(out[S.PARAM_SENS_MM]))}


def set_diagnostics(policy: TrainedPolicy, vae: TrainedVAE | None, data: PolicyData,
                    key: jax.Array, eps: float = 1e-3, draws: int = DRAWS,
                    batch: int = BATCH) -> dict[str, float]:
    """Every diagnostic of one set of demos, keyed by S.POLICY_DIAGNOSTICS; the latent-only ones
    (S.LATENT_DIAGNOSTICS) NaN for a direct-head policy (``vae`` is then not used)."""
    latent = (latent_diagnostics(policy, vae, data, batch) if policy.vae_config is not None
              else dict.fromkeys(S.LATENT_DIAGNOSTICS, math.nan))
    out = {S.NUM_WINDOWS: data.num_windows, **bc_error(policy, data, batch), **latent,
           **parameter_sensitivity(policy, data, key, eps, draws, batch)}
    return {c: out[c] for c in S.POLICY_DIAGNOSTICS}


def diagnostics_row(policy: TrainedPolicy, vae: TrainedVAE | None, train_data: PolicyData,
                    heldout_data: PolicyData, key: jax.Array, eps: float = 1e-3,
                    draws: int = DRAWS, batch: int = BATCH) -> dict[str, float]:
    """One row keyed by S.DIAGNOSTIC_COLUMNS: PARAM_EPS, then ``set_diagnostics`` of the training
    demos (S.TRAIN_DIAGNOSTIC columns) and of held-out demos (S.HELDOUT_DIAGNOSTIC), both data
    sets normalised with policy.norm; both sets see the same parameter perturbations (``key``).
    The caller adds the row's conditions (head, epoch, seed)."""
    row = {S.PARAM_EPS: float(eps)}
    for cols, data in ((S.TRAIN_DIAGNOSTIC, train_data), (S.HELDOUT_DIAGNOSTIC, heldout_data)):
        values = set_diagnostics(policy, vae, data, key, eps, draws, batch)
        row.update({cols[c]: v for c, v in values.items()})
    return row
