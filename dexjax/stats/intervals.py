"""Intervals: the episode bootstrap, Wilson rates, the two-level (seed, episode) bootstrap and
its paired comparisons (the package docstring, dexjax.stats, says why two levels)."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
import scipy.stats

from dexjax import schema as S

Interval = tuple[float, float, float]
"""(estimate, low, high)."""
_NAN3: Interval = (math.nan, math.nan, math.nan)


def _check_level(confidence: float, n_resamples: int) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence={confidence}: expected a level in (0, 1)")
    if n_resamples < 1:
        raise ValueError(f"n_resamples={n_resamples}: expected >= 1")


def _quantiles(theta: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(np.asarray(theta, np.float64), [alpha, 1.0 - alpha])
    return float(low), float(high)


def _mean(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis=axis)


# ------------------------------------------------------------------ one level (episodes)


def bootstrap_interval(
    samples: np.ndarray | Sequence[np.ndarray],
    statistic: Callable[..., np.ndarray] = _mean,
    *,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: int = 0,
    batch: int | None = None,
) -> tuple[float, float]:
    """Percentile-bootstrap interval of ``statistic`` over one sample or several independent ones,
    exactly as ``scipy.stats.bootstrap(..., method="percentile")``: indices from
    ``default_rng(seed).integers(0, n, (batch, n))`` per sample and batch, then the linear
    quantiles at (1 - confidence) / 2 and its complement (same seed and batch: same numbers).

    Args:
      samples: one sample [n] or a tuple of independent samples ([n_a], [n_b], ...), each
        resampled on its own (scipy's ``paired=False``).
      statistic: ``f(*resampled, axis=-1) -> [n_resamples]``; default the mean.
      confidence: in (0, 1). n_resamples: >= 1. seed: of ``numpy.random.default_rng``.
      batch: resamples drawn at a time (memory); None draws all at once.

    Returns:
      (low, high); samples of size 1 give (statistic, statistic).

    Raises:
      ValueError: an empty sample, a non-finite value, or a bad ``confidence`` / ``n_resamples``.
    """
    if isinstance(samples, np.ndarray) and samples.ndim == 1:
        samples = (samples,)
    data = tuple(np.asarray(s, dtype=np.float64) for s in samples)
    _check_level(confidence, n_resamples)
    for i, s in enumerate(data):
        if s.ndim != 1 or s.size == 0:
            raise ValueError(f"sample {i} has shape {s.shape}: expected a non-empty 1-D sample")
        if not np.all(np.isfinite(s)):
            raise ValueError(f"sample {i} holds non-finite values: drop or flag them first "
                             "(summarise counts them in n_nan)")
    if all(s.size == 1 for s in data):
        value = float(statistic(*data, axis=-1))
        return value, value
    rng = np.random.default_rng(seed)
    step = batch or n_resamples
    theta = []
    for k in range(0, n_resamples, step):
        size = min(step, n_resamples - k)
        resampled = [s[rng.integers(0, s.size, (size, s.size))] for s in data]
        theta.append(np.asarray(statistic(*resampled, axis=-1), dtype=np.float64))
    return _quantiles(np.concatenate(theta), confidence)


def relative_reduction(a: np.ndarray, b: np.ndarray, *, confidence: float = 0.95,
                       n_resamples: int = 2000, seed: int = 0) -> dict[str, float]:
    """1 - mean(a) / mean(b) of two UNPAIRED samples (a [n_a], b [n_b] finite, mean(b) != 0),
    with the interval of resampling each independently (``bootstrap_interval``). For episodes
    paired across heads use ``paired_reduction``.

    Returns:
      {"reduction", ci_lo, ci_hi} (fractions; 0.83: a's mean is 83 % lower).
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if b.size == 0 or np.mean(b) == 0.0:
        raise ValueError(f"relative_reduction: b (n={b.size}) must be non-empty with a non-zero "
                         "mean")
    lo, hi = bootstrap_interval((a, b), _reduction, confidence=confidence,
                                n_resamples=n_resamples, seed=seed)
    return {"reduction": float(_reduction(a, b)), S.CI_LO: lo, S.CI_HI: hi}


def summarise(values: np.ndarray, bad: np.ndarray, *, confidence: float = 0.95,
              n_resamples: int = 2000, seed: int = 0) -> dict[str, float | int]:
    """The summary of one group's values [n] (float64, bools 0/1), those marked ``bad`` [n] bool
    (NaN episode, missing or non-finite value) left out: {n, n_nan, mean, std (ddof 1; NaN for
    n < 2), ci_lo, ci_hi} (dexjax.schema N ... CI_HI, ``bootstrap_interval``); mean and interval
    NaN when nothing is left."""
    good = np.asarray(values, np.float64)[~np.asarray(bad, bool)]
    out: dict[str, float | int] = {S.N: int(good.size), S.N_NAN: int(np.sum(bad))}
    if not good.size:
        return {**out, S.MEAN: math.nan, S.STD: math.nan, S.CI_LO: math.nan, S.CI_HI: math.nan}
    lo, hi = bootstrap_interval(good, confidence=confidence, n_resamples=n_resamples, seed=seed)
    std = float(good.std(ddof=1)) if good.size > 1 else math.nan
    return {**out, S.MEAN: float(good.mean()), S.STD: std, S.CI_LO: lo, S.CI_HI: hi}


# ------------------------------------------------------------------ rates


def wilson(k: int, n: int, confidence: float = 0.95) -> Interval:
    """(k / n, low, high): Wilson's score interval of a binomial proportion, k successes of n
    trials (no continuity correction; scipy's ``binomtest(k, n).proportion_ci("wilson")``).
    n = 0 gives NaNs."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence={confidence}: expected a level in (0, 1)")
    if not (0 <= k <= n and int(k) == k and int(n) == n):
        raise ValueError(f"wilson: k={k}, n={n}: expected integers with 0 <= k <= n")
    if n == 0:
        return _NAN3
    z = float(scipy.stats.norm.ppf(0.5 + confidence / 2.0))
    p, z2 = k / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return p, max(0.0, centre - half), min(1.0, centre + half)


def rate(values: Sequence[bool], nan_flags: Sequence[bool],
         confidence: float = 0.95) -> dict[str, float | int]:
    """A rate over episodes [n] (bool values, e.g. success) where a NaN episode (``nan_flags``
    [n] bool) is a FAILURE: {"rate", "lo", "hi" (``wilson``, fractions), "n" (episodes, NaN ones
    included), "nan" (NaN episodes)}."""
    v, f = np.asarray(values, bool).reshape(-1), np.asarray(nan_flags, bool).reshape(-1)
    if v.shape != f.shape:
        raise ValueError(f"rate: {v.size} values and {f.size} NaN flags: expected one per episode")
    r, lo, hi = wilson(int(np.sum(v & ~f)), int(v.size), confidence)
    return {"rate": r, "lo": lo, "hi": hi, "n": int(v.size), "nan": int(f.sum())}


# ------------------------------------------------------------------ two levels (seeds, episodes)


def _two_level(samples: Sequence[Sequence[np.ndarray]], statistic: Callable[..., np.ndarray],
               n_resamples: int, confidence: float, seed: int) -> Interval:
    """The two-level bootstrap of ``statistic(*pooled, axis=-1)`` over aligned samples: each a
    list of S non-empty 1-D arrays, seed s of every sample of the same length (pairs are resampled
    jointly)."""
    _check_level(confidence, n_resamples)
    sizes = np.array([g.size for g in samples[0]])
    pooled = [np.concatenate(s) for s in samples]
    estimate = float(statistic(*pooled, axis=-1))
    if pooled[0].size == 1:
        return estimate, estimate, estimate
    rng = np.random.default_rng(seed)
    offsets, n_seeds = np.concatenate([[0], np.cumsum(sizes)[:-1]]), sizes.size
    drawn = rng.integers(0, n_seeds, (n_resamples, n_seeds))
    if np.all(sizes == sizes[0]):  # one array [n_resamples, S * K], in batches of ~4M indices
        k, theta = int(sizes[0]), []
        step = max(1, 2 ** 22 // (n_seeds * k))
        for b in range(0, n_resamples, step):
            d = drawn[b: b + step]
            idx = (offsets[d][..., None] + rng.integers(0, k, (*d.shape, k))).reshape(len(d), -1)
            theta.append(np.asarray(statistic(*(p[idx] for p in pooled), axis=-1), np.float64))
        theta = np.concatenate(theta)
    else:  # ragged: the pooled size differs between resamples
        u = rng.random((n_resamples, n_seeds, int(sizes.max())))
        theta = np.array([statistic(*(p[idx] for p in pooled), axis=-1) for idx in (
            np.concatenate([offsets[s] + (u[b, j, : sizes[s]] * sizes[s]).astype(np.int64)
                            for j, s in enumerate(drawn[b])]) for b in range(n_resamples))])
    return (estimate, *_quantiles(theta, confidence))


def _seed_groups(groups: Iterable[Any], name: str) -> list[np.ndarray]:
    out = []
    for i, g in enumerate(groups):
        g = np.asarray(g, np.float64)
        if g.ndim != 1:
            raise ValueError(f"{name}: seed {i} has shape {g.shape}: expected [S, K] or a list "
                             "of 1-D arrays (one per training seed)")
        out.append(g)
    return out


def seed_bootstrap(groups: Sequence[Sequence[float]],
                   statistic: Callable[..., np.ndarray] = np.mean, n_resamples: int = 2000,
                   confidence: float = 0.95, seed: int = 0) -> Interval:
    """(estimate, low, high) of ``statistic`` by the two-level bootstrap (dexjax.stats' docstring).

    Args:
      groups: one 1-D array of finite values per training seed ([S, K] or ragged); an empty seed
        (every episode NaN, left out by the caller) is left out.
      statistic: ``f(x, axis=-1)`` of the pooled episodes (np.mean, np.median, ...).

    Returns:
      estimate = statistic of all episodes pooled; NaNs when no episode is left.

    Raises:
      ValueError: a non-finite value (leave NaN episodes out first) or a group not 1-D.
    """
    gs = [g for g in _seed_groups(groups, "seed_bootstrap") if g.size]
    if any(not np.all(np.isfinite(g)) for g in gs):
        raise ValueError("seed_bootstrap: a group holds NaN or infinite values; leave NaN "
                         "episodes out first")
    return _two_level([gs], statistic, n_resamples, confidence, seed) if gs else _NAN3


def finite_pairs(*samples: Sequence[Sequence[float]]) -> tuple[list[list[np.ndarray]], int]:
    """Aligned samples ([S, K] or ragged, seed s of every sample the same length), each seed kept
    to the positions where every sample is finite; seeds left with none dropped.

    Returns:
      ([kept groups of each sample], number of pairs left out).
    """
    seeds = [_seed_groups(s, "finite_pairs") for s in samples]
    if len({len(s) for s in seeds}) != 1:
        raise ValueError(f"finite_pairs: {[len(s) for s in seeds]} seeds: expected the same")
    kept: list[list[np.ndarray]] = [[] for _ in samples]
    left_out = 0
    for i, members in enumerate(zip(*seeds)):
        if len({m.size for m in members}) != 1:
            raise ValueError(f"finite_pairs: seed {i} has {[m.size for m in members]} episodes: "
                             "expected pairs (equal numbers)")
        ok = np.logical_and.reduce([np.isfinite(m) for m in members])
        left_out += int(np.sum(~ok))
        if ok.any():
            for k, m in zip(kept, members):
                k.append(m[ok])
    return kept, left_out


def _reduction(a: np.ndarray, b: np.ndarray, axis: int = -1) -> np.ndarray:
    return 1.0 - np.mean(a, axis=axis) / np.mean(b, axis=axis)


def paired_reduction(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]],
                     n_resamples: int = 2000, confidence: float = 0.95, seed: int = 0) -> Interval:
    """(1 - mean(a) / mean(b), low, high) over (seed, episode) pairs, resampled jointly by the
    two-level bootstrap; a [S, K] and b [S, K] (or ragged, pairwise equal lengths), e.g. final
    distances (m) of the latent head (a) and the direct one (b) on the same episodes. A pair with
    a NaN member is left out (``finite_pairs`` counts them). NaNs when no pair is left."""
    (ga, gb), _ = finite_pairs(a, b)
    if not ga:
        return _NAN3
    if np.sum(np.concatenate(gb)) == 0.0:
        raise ValueError("paired_reduction: mean(b) is 0: the reduction is undefined")
    return _two_level([ga, gb], _reduction, n_resamples, confidence, seed)


def paired_difference(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]],
                      n_resamples: int = 2000, confidence: float = 0.95, seed: int = 0) -> Interval:
    """(mean(a - b), low, high) over (seed, episode) pairs, as ``paired_reduction`` (a, b [S, K]
    or ragged, in their unit). E.g. the noise-induced increase of one head (a noisy, b clean), or
    the difference of two heads' increases (a = noisy_l - clean_l, b = noisy_d - clean_d)."""
    (ga, gb), _ = finite_pairs(a, b)
    return seed_bootstrap([x - y for x, y in zip(ga, gb)], np.mean, n_resamples, confidence, seed)
