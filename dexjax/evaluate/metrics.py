"""Result rows of closed-loop evaluations, their aggregates, and the seeded percentile bootstrap
behind every confidence interval dexjax reports.

One row per episode (``episode_rows``): the columns ``dexjax.schema.EPISODE_COLUMNS`` (config,
seed, episode, final_dist_m, success, lifted, nan), plus the condition columns the caller adds
(e.g. head, noise, epoch). ``aggregate`` groups rows and reports, per group: episodes,
nan_episodes (reported, never averaged in), then the mean over the finite episodes of
final_dist_m, success and lifted (as success_rate, lifted_rate), each with a percentile-bootstrap
interval (``dexjax.schema.AGGREGATE_COLUMNS``). An episode that went NaN counts as a failure in
nothing: it is left out of every mean and counted.

The bootstrap (``bootstrap_interval``) follows ``scipy.stats.bootstrap(..., method="percentile")``
exactly: resample indices drawn with ``numpy.random.default_rng(seed).integers(0, n, (batch, n))``
per sample and batch, the statistic over the last axis, then the linear-interpolation quantiles at
(1 - confidence) / 2 and 1 - (1 - confidence) / 2. With the same generator seed and batch size the
two give the same numbers. ``summarise`` is the one summary of a group (n, n_nan, mean, std and
the interval) that ``aggregate`` here and ``dexjax.analysis.stats.aggregate`` (pandas) both use.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from dexjax import schema as S


def _mean(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis=axis)


def bootstrap_interval(
    samples: np.ndarray | Sequence[np.ndarray],
    statistic: Callable[..., np.ndarray] = _mean,
    *,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: int = 0,
    batch: int | None = None,
) -> tuple[float, float]:
    """Percentile-bootstrap confidence interval of ``statistic`` over one sample or several.

    Args:
      samples: one sample [n] or a tuple of independent samples ([n_a], [n_b], ...), each
        resampled on its own (as scipy does with ``paired=False``).
      statistic: ``f(*resampled, axis=-1) -> [n_resamples]``; default the mean.
      confidence: the interval's level, in (0, 1).
      n_resamples: number of bootstrap resamples.
      seed: seeds ``numpy.random.default_rng``.
      batch: resamples drawn at a time (memory); None draws all at once.

    Returns:
      (low, high). A sample of size 1 gives the degenerate interval (statistic, statistic).

    Raises:
      ValueError: an empty sample, a non-finite value, or a bad ``confidence`` / ``n_resamples``.
    """
    if isinstance(samples, np.ndarray) and samples.ndim == 1:
        samples = (samples,)
    data = tuple(np.asarray(s, dtype=np.float64) for s in samples)
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence={confidence}: expected a level in (0, 1)")
    if n_resamples < 1:
        raise ValueError(f"n_resamples={n_resamples}: expected >= 1")
    for i, s in enumerate(data):
        if s.ndim != 1 or s.size == 0:
            raise ValueError(f"sample {i} has shape {s.shape}: expected a non-empty 1-D sample")
        if not np.all(np.isfinite(s)):
            raise ValueError(f"sample {i} holds non-finite values: drop or flag them first "
                             "(aggregate() counts them in n_nan)")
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
    theta_all = np.concatenate(theta)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(theta_all, [alpha, 1.0 - alpha])
    return float(low), float(high)


def relative_reduction(
    a: np.ndarray,
    b: np.ndarray,
    *,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: int = 0,
) -> dict[str, float]:
    """How much lower the mean of ``a`` is than the mean of ``b``: 1 - mean(a) / mean(b).

    E.g. final errors of the latent policy (a) against the direct one (b): 0.83 means 83 % lower.

    Args:
      a: [n_a] finite values; b: [n_b] finite values with a non-zero mean.

    Returns:
      {"reduction", "ci_lo", "ci_hi"} (fractions), the interval from resampling a and b
      independently (``bootstrap_interval``).
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if b.size == 0 or np.mean(b) == 0.0:
        raise ValueError(f"relative_reduction: b (n={b.size}) must be non-empty with a non-zero "
                         "mean")

    def stat(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
        return 1.0 - np.mean(x, axis=axis) / np.mean(y, axis=axis)

    lo, hi = bootstrap_interval((a, b), stat, confidence=confidence, n_resamples=n_resamples,
                                seed=seed)
    return {"reduction": float(stat(a, b)), S.CI_LO: lo, S.CI_HI: hi}


def summarise(values: np.ndarray, bad: np.ndarray, *, confidence: float = 0.95,
              n_resamples: int = 2000, seed: int = 0) -> dict[str, float | int]:
    """The summary of one group: the values not marked ``bad``, in their order.

    Args:
      values: [n] float64 (bools as 0/1).
      bad: [n] bool: left out (NaN episode, missing or non-finite value).
      confidence, n_resamples, seed: for ``bootstrap_interval``.

    Returns:
      {n, n_nan, mean, std (ddof 1; NaN for n < 2), ci_lo, ci_hi} (dexjax.schema N ... CI_HI);
      mean and interval NaN when nothing is left.
    """
    good = np.asarray(values, np.float64)[~np.asarray(bad, bool)]
    out: dict[str, float | int] = {S.N: int(good.size), S.N_NAN: int(np.sum(bad))}
    if not good.size:
        return {**out, S.MEAN: math.nan, S.STD: math.nan, S.CI_LO: math.nan, S.CI_HI: math.nan}
    lo, hi = bootstrap_interval(good, confidence=confidence, n_resamples=n_resamples, seed=seed)
    std = float(good.std(ddof=1)) if good.size > 1 else math.nan
    return {**out, S.MEAN: float(good.mean()), S.STD: std, S.CI_LO: lo, S.CI_HI: hi}


def episode_rows(
    metrics: Mapping[str, Any], config: str, seed: int, first_episode: int = 0, **extra: Any
) -> list[dict]:
    """Rows from per-episode metric arrays.

    Args:
        metrics: {S.FINAL_DIST: [K] m, S.SUCCESS: [K], S.LIFTED: [K], S.NAN: [K]} (the envs'
            episode_metrics, batched; or lists of the C env's dicts merged), and optionally the
            dexjax.schema.MOTION_COLUMNS [K] (mm; dexjax.evaluate.rollout.command_steps).
        config: a name for the condition (e.g. "latent/noise=1").
        seed: the evaluation seed.
        first_episode: index of the first episode.
        extra: constant columns added to every row (dexjax.schema.CONDITION_COLUMNS).

    Returns:
        K dicts with EPISODE_COLUMNS (+ extra); a NaN episode has final_dist_m = nan.
    """
    # the simulators' metric keys (dexjax.sim.env.episode_metrics, dexjax.sim.cenv.CEnv.metrics)
    dist = np.asarray(metrics[S.FINAL_DIST], float).reshape(-1)
    nan = np.asarray(metrics[S.NAN], bool).reshape(-1) | ~np.isfinite(dist)
    success = np.asarray(metrics[S.SUCCESS], bool).reshape(-1)
    lifted = np.asarray(metrics[S.LIFTED], bool).reshape(-1)
    motion = {c: np.asarray(metrics[c], float).reshape(-1) for c in S.MOTION_COLUMNS
              if c in metrics}
    return [
        {
            S.CONFIG: config,
            S.SEED: int(seed),
            S.EPISODE: first_episode + i,
            S.FINAL_DIST: float("nan") if nan[i] else float(dist[i]),
            S.SUCCESS: bool(success[i] and not nan[i]),
            S.LIFTED: bool(lifted[i]),
            S.NAN: bool(nan[i]),
            **{c: float(v[i]) for c, v in motion.items()},
            **extra,
        }
        for i in range(dist.shape[0])
    ]


def bootstrap_ci(
    x: Sequence[float], level: float = 0.95, resamples: int = 10_000, seed: int = 0, stat=np.mean
) -> tuple[float, float, float]:
    """(statistic, low, high): the statistic of x and its percentile-bootstrap interval
    (``bootstrap_interval``). Empty x gives nans; one value gives (x, x, x); NaN values raise
    (drop NaN episodes first)."""
    x = np.asarray(x, float).reshape(-1)
    if x.size == 0:
        return (math.nan, math.nan, math.nan)
    if not np.all(np.isfinite(x)):
        raise ValueError("bootstrap_ci: x has NaN or infinite values; drop NaN episodes first")
    lo, hi = bootstrap_interval(x, lambda v, axis=-1: stat(v, axis=axis), confidence=level,
                                n_resamples=resamples, seed=seed)
    return float(stat(x)), lo, hi


def reduction_ci(
    ours: Sequence[float],
    baseline: Sequence[float],
    level: float = 0.95,
    resamples: int = 10_000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Relative reduction 100 * (1 - mean(ours) / mean(baseline)) in %, and its bootstrap
    interval (the two samples resampled independently). NaN values are dropped."""
    a = np.asarray(ours, float)
    b = np.asarray(baseline, float)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if a.size == 0 or b.size == 0:
        return (math.nan, math.nan, math.nan)
    r = relative_reduction(a, b, confidence=level, n_resamples=resamples, seed=seed)
    return 100.0 * r["reduction"], 100.0 * r[S.CI_LO], 100.0 * r[S.CI_HI]


def _value(v: Any) -> float:
    """A cell as a float (bools 0/1); a missing cell (None, "") is NaN."""
    return math.nan if v is None or v == "" else float(v)


def aggregate(
    rows: Iterable[Mapping[str, Any]],
    by: Sequence[str] = (S.CONFIG,),
    level: float = 0.95,
    resamples: int = 10_000,
    seed: int = 0,
) -> list[dict]:
    """One dict per group of ``by`` values (in order of first appearance): by..., then
    dexjax.schema.AGGREGATE_COLUMNS (episodes, nan_episodes, final_dist_m (+ _lo, _hi),
    success_rate (+ _lo, _hi), lifted_rate (+ _lo, _hi)); means over the episodes that did not go
    NaN (``summarise`` per column, every group's bootstrap seeded with ``seed``); then the means
    of dexjax.schema.MOTION_COLUMNS when every row of the group has them.

    Raises:
      KeyError: a row lacks a ``by`` column or an episode column (naming it).
    """
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in rows:
        S.require(list(r), *by, S.NAN, *(col for col, _ in S.AGGREGATED), where="an episode row")
        groups.setdefault(tuple(r[k] for k in by), []).append(r)
    out = []
    for key, members in groups.items():
        flagged = np.asarray([bool(r[S.NAN]) for r in members])
        row = {**dict(zip(by, key)), S.EPISODES: len(members)}
        for col, name in S.AGGREGATED:
            values = np.asarray([_value(r[col]) for r in members])
            g = summarise(values, flagged | ~np.isfinite(values), confidence=level,
                          n_resamples=resamples, seed=seed)
            if col == S.FINAL_DIST:
                row[S.NAN_EPISODES] = g[S.N_NAN]
            lo, hi = S.interval(name)
            row[name], row[lo], row[hi] = g[S.MEAN], g[S.CI_LO], g[S.CI_HI]
        for col in S.MOTION_COLUMNS:
            if all(col in r for r in members):
                values = np.asarray([_value(r[col]) for r in members])
                good = values[~flagged & np.isfinite(values)]
                row[col] = float(good.mean()) if good.size else math.nan
        out.append(row)
    return out


def format_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None) -> str:
    """A plain-text table of aggregate rows (numbers to 4 significant digits)."""
    rows = list(rows)
    if not rows:
        return "(no rows)"
    columns = list(columns or rows[0].keys())
    cell = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)
    cells = [[cell(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    line = lambda vals: "  ".join(v.rjust(w) for v, w in zip(vals, widths))
    return "\n".join([line(columns), line(["-" * w for w in widths]), *map(line, cells)])
