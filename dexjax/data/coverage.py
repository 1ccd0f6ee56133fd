"""Coverage of the motion prior: how far query hand poses lie from the nearest prior frame.

The measure is the Euclidean (L2) distance over the 16 hand joint angles (radians; the first 16
columns of a 25-D frame, dexjax.spaces), from each query frame to its nearest frame of the
reference set, summarised by the median and the 95th percentile over the queries.

Reference set: the hand joints of the TRAIN split frames of the prior. Query sets:

* held-out: the frames of the VAL split. This is the baseline. Consecutive frames of one sequence
  are near-duplicates (30 fps), so a train frame's nearest neighbour is almost always its own
  neighbour in time and would give a distance near 0 that says nothing. The split is by sequence
  (dexjax.data.windows), so val frames come from sequences the reference does not contain: their
  distances are what a new motion of the same sources scores.
* demos: the frames' ``actions[:, :16]`` of the task demos (passed validation only). The goal
  figure is ``demo_nn_rad_median <= 1.25 * prior_nn_rad_median`` ("ratio" <= 1.25).

This module takes plain arrays; loading the demos (dexjax.sim) is left to the caller
(dexjax.commands.prior), since dexjax.data must not import dexjax.sim.

Cost: exact brute force in JAX, Q x R x 16 multiply-adds. The prior can have 3 M frames, so the
queries are capped (``max_queries``, a seeded sample without replacement, the same cap for both
query sets) and the reference can be (``max_reference``, default all). 4096 queries against
3 M reference frames is about 4e11 flops: measured 7 s for 4096 x 300 k on 2 shared CPU cores
(so about 70 s for 3 M frames on the CPU; a GPU does it in far less).

Shape letters: Q queries, R reference frames, D = 16 joints (any D for ``nearest_distances``).
"""

from __future__ import annotations

import functools
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dexjax.data.windows import TRAIN, VAL, PriorDataset

NUM_JOINTS = 16
"""Hand joints compared: columns 0:16 of a frame / action (radians)."""

GOAL_RATIO = 1.25
"""The goal: demo_nn_rad_median <= GOAL_RATIO * prior_nn_rad_median."""


def check_joints(x, name: str, dim: int | None = NUM_JOINTS, allow_empty: bool = False
                 ) -> np.ndarray:
    """``x`` as a float32 [N, dim] array, or ValueError naming ``name`` (shape, NaN / inf).

    Args:
        x: array-like [N, dim].
        name: what to call it in errors ("queries", "demo_joints", ...).
        dim: expected number of columns (None: any >= 1).
        allow_empty: accept N = 0.
    """
    a = np.asarray(x)
    if a.ndim != 2 or (dim is not None and a.shape[1] != dim) or a.shape[1] < 1:
        want = f"[N, {dim}]" if dim is not None else "[N, D]"
        extra = (" hand joint angles (rad); pass frames[:, :16] / actions[:, :16]"
                 if dim == NUM_JOINTS else "")
        raise ValueError(f"{name} has shape {a.shape}; expected {want}{extra}")
    if not allow_empty and a.shape[0] == 0:
        raise ValueError(f"{name} has 0 rows; expected at least one frame")
    if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
        raise ValueError(f"{name} has dtype {a.dtype}; expected real numbers")
    a = a.astype(np.float32)
    bad = ~np.all(np.isfinite(a), axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise ValueError(f"{name} has NaN or infinite values in {len(rows)} rows (first "
                         f"{rows[:5].tolist()}); expected finite values")
    return a


@functools.partial(jax.jit, static_argnames=("ref_chunk",))
def _nearest_chunk(q: jnp.ndarray, ref: jnp.ndarray, ref_sq: jnp.ndarray,
                   ref_chunk: int) -> jnp.ndarray:
    """Exact nearest distances of one query chunk.

    q [qc, D]; ref [nb * ref_chunk, D] (zero-padded); ref_sq [nb * ref_chunk] = |r|^2, +inf on
    padding rows. Returns [qc] float32: |q - r*| for the r* minimising the expanded distance.
    """
    d = ref.shape[1]
    blocks = ref.reshape(-1, ref_chunk, d)
    sq_blocks = ref_sq.reshape(-1, ref_chunk)
    q_sq = jnp.sum(q * q, axis=1)

    def body(carry, blk):
        best, best_idx, b = carry
        r, r_sq = blk
        qr = jnp.matmul(q, r.T, precision=jax.lax.Precision.HIGHEST)  # no TF32 on GPUs
        d2 = q_sq[:, None] - 2.0 * qr + r_sq[None, :]
        j = jnp.argmin(d2, axis=1)
        m = jnp.take_along_axis(d2, j[:, None], axis=1)[:, 0]
        better = m < best
        return (jnp.where(better, m, best), jnp.where(better, b * ref_chunk + j, best_idx),
                b + 1), None

    init = (jnp.full(q.shape[0], jnp.inf, q.dtype), jnp.zeros(q.shape[0], jnp.int32),
            jnp.int32(0))
    (_, idx, _), _ = jax.lax.scan(body, init, (blocks, sq_blocks))
    # The expansion loses digits for near neighbours; the winner's distance is recomputed from
    # plain differences (the choice among near ties may differ by float32 rounding only).
    return jnp.sqrt(jnp.sum((q - ref[idx]) ** 2, axis=1))


def nearest_distances(queries, reference, query_chunk: int = 1024,
                      ref_chunk: int = 16384) -> np.ndarray:
    """Distance from each query to its nearest reference row (exact, brute force, JAX).

    The reference is tiled in chunks of ``ref_chunk`` rows and scanned with a running minimum of
    |q|^2 - 2 q.r + |r|^2 (float32, highest matmul precision); the winning row's distance is then
    recomputed from the plain difference, so near-zero distances are exact to float32. Both sets
    are centred on the reference mean first (distances do not change; the expansion loses fewer
    digits). Query chunks of ``query_chunk`` rows are compiled once and reused; a
    query_chunk x ref_chunk float32 tile (64 MiB at the defaults) is the largest temporary.

    Args:
        queries: [Q, D] (any units; the prior's hand joints are rad). Q may be 0.
        reference: [R, D], R >= 1.
        query_chunk: queries per compiled call (>= 1).
        ref_chunk: reference rows per scan step (>= 1).

    Returns:
        [Q] float32 distances, in the units of the inputs.
    """
    if not (isinstance(query_chunk, (int, np.integer)) and query_chunk >= 1
            and isinstance(ref_chunk, (int, np.integer)) and ref_chunk >= 1):
        raise ValueError(f"query_chunk = {query_chunk!r}, ref_chunk = {ref_chunk!r}; expected "
                         "ints >= 1")
    ref = check_joints(reference, "reference", dim=None)
    q = check_joints(queries, "queries", dim=ref.shape[1], allow_empty=True)
    if len(q) == 0:
        return np.zeros(0, np.float32)
    center = ref.astype(np.float64).mean(axis=0)
    ref = (ref - center).astype(np.float32)
    q = (q - center).astype(np.float32)
    r_n = len(ref)
    ref_chunk = int(min(ref_chunk, r_n))
    query_chunk = int(min(query_chunk, len(q)))
    pad_r = -r_n % ref_chunk
    ref_sq = np.concatenate([np.sum(ref.astype(np.float64) ** 2, axis=1),
                             np.full(pad_r, np.inf)]).astype(np.float32)
    ref = np.concatenate([ref, np.zeros((pad_r, ref.shape[1]), np.float32)])
    ref_dev, ref_sq_dev = jnp.asarray(ref), jnp.asarray(ref_sq)
    out = []
    for i in range(0, len(q), query_chunk):
        qi = q[i:i + query_chunk]
        n = len(qi)
        if n < query_chunk:  # pad the last chunk: one compiled shape for all chunks
            qi = np.concatenate([qi, np.zeros((query_chunk - n, qi.shape[1]), np.float32)])
        out.append(np.asarray(_nearest_chunk(jnp.asarray(qi), ref_dev, ref_sq_dev,
                                             ref_chunk))[:n])
    return np.concatenate(out).astype(np.float32)


def sample_rows(n: int, cap: int | None, seed: int) -> np.ndarray:
    """Indices [min(n, cap)] int64, increasing: all rows when n <= cap (or cap is None), else a
    seeded sample without replacement."""
    if cap is not None and cap < 1:
        raise ValueError(f"cap is {cap}; expected >= 1 or None")
    if cap is None or n <= cap:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=cap, replace=False))


def split_frames(prior: PriorDataset, which: int) -> np.ndarray:
    """Frame indices [F'] int64 of the sequences of one split (TRAIN = 0 or VAL = 1)."""
    ids = np.flatnonzero(np.asarray(prior.split) == which)
    offsets = np.asarray(prior.seq_offsets, np.int64)
    if len(ids) == 0:
        return np.zeros(0, np.int64)
    return np.concatenate([np.arange(offsets[s], offsets[s + 1]) for s in ids])


def _stats(d: np.ndarray) -> tuple[float, float]:
    return float(np.median(d)), float(np.percentile(d, 95))


def coverage_report(prior: PriorDataset, demo_joints: np.ndarray | None = None,
                    max_queries: int | None = 4096, max_reference: int | None = None,
                    seed: int = 0, query_chunk: int = 1024,
                    ref_chunk: int = 16384) -> dict[str, Any]:
    """Nearest-prior-frame distances (16 hand joints, rad) of held-out prior frames and demos.

    See the module docstring for why held-out = the VAL split and reference = the TRAIN split.

    Args:
        prior: the prior; frames [F, 25], the first 16 columns rad.
        demo_joints: [T, 16] hand joint angles (rad) of all demo frames (``actions[:, :16]`` of
            the passed demos, concatenated), or None.
        max_queries: cap on the query frames of each set (seeded sample without replacement,
            the same cap for both sets); None = all.
        max_reference: cap on the train frames used as reference; None = all.
        seed: seed of the samples (queries: seed; demos: seed + 1; reference: seed + 2).
        query_chunk, ref_chunk: see ``nearest_distances``.

    Returns:
        A JSON-ready dict:
            prior_nn_rad_median, prior_nn_rad_p95: of the held-out (val) frames; None when the
                prior has no val sequence;
            demo_nn_rad_median, demo_nn_rad_p95: of the demo frames (only with demo_joints);
            ratio: demo_nn_rad_median / prior_nn_rad_median (only with demo_joints; None when
                the prior median is None or 0);
            goal_ratio: 1.25, and meets_goal: ratio <= goal_ratio (only with demo_joints);
            queries: {"prior": val frames used, "demo": demo frames used};
            query_frames: {"prior": val frames available, "demo": demo frames given};
            reference_frames: train frames used; train_frames: train frames available;
            max_queries, max_reference, seed, joints (16), units ("rad"), metric, seconds.
    """
    t0 = time.time()
    if max_queries is not None and max_queries < 1:
        raise ValueError(f"max_queries is {max_queries}; expected >= 1 or None")
    if max_reference is not None and max_reference < 1:
        raise ValueError(f"max_reference is {max_reference}; expected >= 1 or None")
    demo = None if demo_joints is None else check_joints(demo_joints, "demo_joints")
    frames = np.asarray(prior.frames)
    train_idx = split_frames(prior, TRAIN)
    val_idx = split_frames(prior, VAL)
    if len(train_idx) == 0:
        raise ValueError("prior has no train frames; coverage needs a train split as reference")
    ref_idx = train_idx[sample_rows(len(train_idx), max_reference, seed + 2)]
    reference = check_joints(frames[ref_idx, :NUM_JOINTS], "prior train frames")
    rep: dict[str, Any] = {
        "metric": "L2 over the 16 hand joints to the nearest train-split frame",
        "units": "rad", "joints": NUM_JOINTS,
        "max_queries": max_queries, "max_reference": max_reference, "seed": seed,
        "train_frames": int(len(train_idx)), "reference_frames": int(len(ref_idx)),
        "prior_nn_rad_median": None, "prior_nn_rad_p95": None,
        "queries": {"prior": 0}, "query_frames": {"prior": int(len(val_idx))},
    }
    if len(val_idx):
        q_idx = val_idx[sample_rows(len(val_idx), max_queries, seed)]
        d = nearest_distances(check_joints(frames[q_idx, :NUM_JOINTS], "prior val frames"),
                              reference, query_chunk, ref_chunk)
        rep["prior_nn_rad_median"], rep["prior_nn_rad_p95"] = _stats(d)
        rep["queries"]["prior"] = int(len(q_idx))
    if demo is not None:
        demo_q = demo[sample_rows(len(demo), max_queries, seed + 1)]
        d = nearest_distances(demo_q, reference, query_chunk, ref_chunk)
        rep["demo_nn_rad_median"], rep["demo_nn_rad_p95"] = _stats(d)
        rep["queries"]["demo"] = int(len(demo_q))
        rep["query_frames"]["demo"] = int(len(demo))
        base = rep["prior_nn_rad_median"]
        rep["ratio"] = (rep["demo_nn_rad_median"] / base) if base else None
        rep["goal_ratio"] = GOAL_RATIO
        rep["meets_goal"] = None if rep["ratio"] is None else bool(rep["ratio"] <= GOAL_RATIO)
    rep["seconds"] = round(time.time() - t0, 2)
    return rep
