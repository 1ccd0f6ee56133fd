"""Dynamic Time Warping: the alignment of demonstrations in phase and speed (FACTS.md 1).

``dtw(a, b)`` finds the monotone path through the T_a x T_b grid, from (0, 0) to
(T_a - 1, T_b - 1) with steps (1, 0), (0, 1) and (1, 1), that minimises the sum of Euclidean
distances ||a_i - b_j|| over the cells it visits. The dynamic programme is filled one
anti-diagonal at a time (vectorised numpy: T_a + T_b - 1 steps of array operations).

A Sakoe-Chiba band of half-width ``band`` frames allows only cells with
|i - j * (T_a - 1) / (T_b - 1)| <= band (the diagonal of a non-square grid).

``align_to_reference`` warps every demo onto the time base of a reference demo. The default
reference is the medoid: the demo whose summed *length-normalised* DTW cost, cost / (T_a + T_b),
to all the others is smallest (a real, typical demo, not an average of misaligned ones; a raw
summed cost grows with the path length and so favours short demos).

A warped demo is not a mean of the frames along the DTW path (a path's long horizontal and
vertical runs make such a mean hold still and then jump). Instead ``time_map`` turns the path
into a smooth, strictly increasing map tau: reference frame j -> fractional demo time tau_j,
with tau_0 = 0 and tau_{T_ref-1} = T_demo - 1, and the demo is linearly interpolated at tau
(``resample_at``). The map's steps are limited so that no aligned frame-to-frame change of any
channel is larger than the largest raw frame-to-frame change of that channel over all demos
(see ``time_map`` for the bound and when it cannot be met).

Shape letters: T_a, T_b frames, D features, K path length, C channels of a warped sequence.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def _as_2d(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] < 1:
        raise ValueError(f"{name} has shape {x.shape}; expected [T, D] with T >= 1")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} has NaN or infinite values; DTW needs finite features")
    return x


def band_mask(ta: int, tb: int, band: int | None) -> np.ndarray:
    """[T_a, T_b] bool: cells allowed by a Sakoe-Chiba band (None: all cells).

    A cell (i, j) is allowed when its distance from the straight diagonal between (0, 0) and
    (T_a - 1, T_b - 1), measured in frames of the longer series, is at most ``band``. The band is
    widened to at least ceil(longer / shorter) frames so that a monotone path always exists.
    """
    if band is None:
        return np.ones((ta, tb), bool)
    if band < 0:
        raise ValueError(f"band is {band}; expected a half-width >= 0 frames or None")
    long_, short = max(ta - 1, tb - 1), max(min(ta - 1, tb - 1), 1)
    width = max(float(band), float(np.ceil(long_ / short)))
    u = np.arange(ta)[:, None] / max(ta - 1, 1)
    v = np.arange(tb)[None, :] / max(tb - 1, 1)
    return np.abs(u - v) * long_ <= width + 1e-9


def accumulated_cost(cost: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """The DTW cumulative cost table.

    Args:
        cost: [T_a, T_b] local costs.
        mask: optional [T_a, T_b] bool of allowed cells.

    Returns:
        [T_a, T_b] table; acc[i, j] = cost of the best path from (0, 0) to (i, j) (inf if none).
    """
    ta, tb = cost.shape
    c = np.where(mask, cost, np.inf) if mask is not None else cost
    acc = np.full((ta + 1, tb + 1), np.inf)  # padded: acc[i + 1, j + 1] is cell (i, j)
    acc[0, 0] = 0.0
    for k in range(ta + tb - 1):  # anti-diagonal i + j = k
        i = np.arange(max(0, k - tb + 1), min(k, ta - 1) + 1)
        j = k - i
        best = np.minimum(np.minimum(acc[i, j], acc[i, j + 1]), acc[i + 1, j])
        acc[i + 1, j + 1] = c[i, j] + best
    return acc[1:, 1:]


def backtrack(acc: np.ndarray) -> np.ndarray:
    """The optimal path [K, 2] (i, j), from (0, 0) to the last cell, from a cumulative table."""
    i, j = acc.shape[0] - 1, acc.shape[1] - 1
    path = [(i, j)]
    while i > 0 or j > 0:
        cands = []
        if i > 0 and j > 0:
            cands.append((acc[i - 1, j - 1], i - 1, j - 1))
        if i > 0:
            cands.append((acc[i - 1, j], i - 1, j))
        if j > 0:
            cands.append((acc[i, j - 1], i, j - 1))
        _, i, j = min(cands, key=lambda c: c[0])
        path.append((i, j))
    return np.asarray(path[::-1], dtype=np.int64)


def dtw(a: np.ndarray, b: np.ndarray, band: int | None = None) -> tuple[float, np.ndarray]:
    """DTW between two series.

    Args:
        a: [T_a, D] (or [T_a]) features.
        b: [T_b, D] (or [T_b]) features.
        band: Sakoe-Chiba half-width in frames, or None for no constraint.

    Returns:
        (cost, path): the summed Euclidean distance along the best path, and the path [K, 2]
        of (index into a, index into b) pairs.
    """
    a, b = _as_2d(a, "a"), _as_2d(b, "b")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"a has {a.shape[1]} features and b has {b.shape[1]}; expected equal")
    cost = np.sqrt(np.maximum(
        np.sum(a * a, 1)[:, None] + np.sum(b * b, 1)[None, :] - 2.0 * a @ b.T, 0.0))
    mask = band_mask(len(a), len(b), band)
    acc = accumulated_cost(cost, mask)
    if not np.isfinite(acc[-1, -1]):
        raise ValueError(f"no path within band={band} for lengths {len(a)} and {len(b)}")
    return float(acc[-1, -1]), backtrack(acc)


