"""Study-level statistics over episode rows (dexjax.schema columns): the aggregate table's
columns per group (``seed_level_aggregate``), epochs to accuracy, and ``study_summary``, the
summary of one method's noise-robustness study (the dict structure in its docstring)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from dexjax import schema as S
from dexjax.stats.intervals import (
    finite_pairs,
    paired_difference,
    paired_reduction,
    rate,
    seed_bootstrap,
    summarise,
)

# ------------------------------------------------------------------ learning speed


def epochs_to_accuracy(curves: Mapping[str, Sequence[tuple[int, int, int, float]]],
                       tolerance: float = 0.1,
                       ratio_of: tuple[str, str] = ("latent", "direct")) -> dict[str, Any]:
    """For each head, the first evaluated epoch whose error is within ``tolerance`` of the best
    error ANY head reaches (error <= best * (1 + tolerance)).

    Args:
      curves: {head: [(epoch, steps, samples, error), ...]}: error the seed-mean final distance
        (m) at that epoch (NaN points are skipped).
      ratio_of: (numerator head, denominator head) of "ratio".

    Returns:
      {head: {epoch, steps, samples} or None (never), "ratio": epoch of ratio_of[0] / epoch of
      ratio_of[1], None if either never gets there}.
    """
    if not tolerance >= 0:
        raise ValueError(f"epochs_to_accuracy: tolerance={tolerance}: expected >= 0")
    if "ratio" in curves or not set(ratio_of) <= set(curves):
        raise ValueError(f"epochs_to_accuracy: heads {list(curves)}: expected {list(ratio_of)} "
                         "among them (and none called 'ratio')")
    errors = [p[3] for pts in curves.values() for p in pts if math.isfinite(p[3])]
    threshold = min(errors) * (1.0 + tolerance) if errors else -math.inf
    out: dict[str, Any] = {}
    for head, pts in curves.items():
        hit = next((p for p in sorted(pts) if math.isfinite(p[3]) and p[3] <= threshold), None)
        out[head] = None if hit is None else dict(zip((S.EPOCH, S.STEPS, S.SAMPLES),
                                                      map(int, hit[:3])))
    num, den = (out[h] for h in ratio_of)
    out["ratio"] = None if num is None or den is None else num[S.EPOCH] / den[S.EPOCH]
    return out


# ------------------------------------------------------------------ tables


def _value(v: Any) -> float:
    """A cell as a float (bools 0/1); a missing cell (None, "") is NaN."""
    return math.nan if v is None or v == "" else float(v)


def _distances(rows: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """FINAL_DIST [n] m, NaN for a NaN-flagged episode or a missing / non-finite cell."""
    d = np.asarray([_value(r[S.FINAL_DIST]) for r in rows], np.float64)
    return np.where(np.asarray([bool(r[S.NAN]) for r in rows]) | ~np.isfinite(d), np.nan, d)


def seed_level_aggregate(rows: Iterable[Mapping[str, Any]], by: Sequence[str],
                         means: Sequence[str] = (), confidence: float = 0.95,
                         n_resamples: int = 2000, seed: int = 0) -> list[dict]:
    """One dict per group of ``by`` values (order of first appearance): by..., then
    dexjax.schema.AGGREGATE_COLUMNS: episodes, nan_episodes, final_dist_m (m, the mean over the
    episodes that did not go NaN) with _lo/_hi (the two-level ``seed_bootstrap`` when every row
    has a train_seed and the group has more than one; else the episode ``bootstrap_interval``),
    success_rate and lifted_rate over ALL episodes, a NaN one a failure, with ``wilson``
    intervals; then the mean (non-NaN episodes) of each of ``means`` that every row of the group
    has. Every group's bootstrap seeded with ``seed``.

    Raises:
      KeyError: a row lacks a ``by`` column or an episode column (naming it).
    """
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in rows:
        S.require(list(r), *by, S.NAN, *(col for col, _ in S.AGGREGATED), where="an episode row")
        groups.setdefault(tuple(r[k] for k in by), []).append(r)
    out = []
    for key, members in groups.items():
        dist, flags = _distances(members), np.asarray([bool(r[S.NAN]) for r in members])
        seeds = [r.get(S.TRAIN_SEED) for r in members]
        if all(S.TRAIN_SEED in r for r in members) and len(set(seeds)) > 1:
            groups_d = [dist[[t == s for t in seeds]] for s in dict.fromkeys(seeds)]
            m, lo, hi = seed_bootstrap([g[np.isfinite(g)] for g in groups_d], np.mean,
                                       n_resamples, confidence, seed)
        else:
            g = summarise(dist, ~np.isfinite(dist), confidence=confidence,
                          n_resamples=n_resamples, seed=seed)
            m, lo, hi = g[S.MEAN], g[S.CI_LO], g[S.CI_HI]
        row = {**dict(zip(by, key)), S.EPISODES: len(members),
               S.NAN_EPISODES: int(np.sum(~np.isfinite(dist))),
               S.FINAL_DIST: m, S.FINAL_DIST_LO: lo, S.FINAL_DIST_HI: hi}
        for col, name in S.AGGREGATED[1:]:
            v = np.asarray([_value(r[col]) for r in members])
            got = rate(np.isfinite(v) & (v != 0), flags, confidence)
            row.update(zip((name, *S.interval(name)), (got["rate"], got["lo"], got["hi"])))
        for col in means:
            if all(col in r for r in members):
                v = np.asarray([_value(r[col]) for r in members])
                good = v[~flags & np.isfinite(v)]
                row[col] = float(good.mean()) if good.size else math.nan
        out.append(row)
    return out


# ------------------------------------------------------------------ the summary of one study

STUDY_COLUMNS = (S.HEAD, S.TRAIN_SEED, S.EPOCH, S.NOISE, S.EPISODE, S.FINAL_DIST, S.NAN,
                 S.SUCCESS, S.LIFTED, S.STEPS, S.SAMPLES)
"""The columns every row given to ``study_summary`` has."""

Cell = dict[tuple, Mapping[str, Any]]
"""The rows of one (head, noise, epoch), by (train_seed, episode)."""


def _cells(rows: Iterable[Mapping[str, Any]], heads: Sequence[str],
           columns: Sequence[str]) -> dict[tuple, Cell]:
    """{(head, noise, epoch): Cell}; ValueError naming the row and what is wrong with it."""
    rows, cells = list(rows), {}
    if len(heads) != 2 or heads[0] == heads[1]:
        raise ValueError(f"study_summary: heads={heads}: expected two different heads")
    if not rows:
        raise ValueError("study_summary: no rows")
    for i, r in enumerate(rows):
        missing = [c for c in columns if c not in r]
        if missing:
            raise ValueError(f"study_summary: row {i} has no column(s) {missing}; it has "
                             f"{list(r)}")
        if r[S.HEAD] not in heads:
            raise ValueError(f"study_summary: row {i} has {S.HEAD} {r[S.HEAD]!r}: expected one "
                             f"of {list(heads)}")
        cell = cells.setdefault((r[S.HEAD], float(r[S.NOISE]), int(r[S.EPOCH])), {})
        key = (r[S.TRAIN_SEED], int(r[S.EPISODE]))
        if key in cell:
            raise ValueError(f"study_summary: row {i} repeats {S.HEAD} {r[S.HEAD]!r}, "
                             f"{S.NOISE} {r[S.NOISE]}, {S.EPOCH} {r[S.EPOCH]}, ({S.TRAIN_SEED}, "
                             f"{S.EPISODE}) {key}: expected one row each")
        cell[key] = r
    methods = sorted({str(r[S.METHOD]) for r in rows if S.METHOD in r})
    if len(methods) > 1:
        raise ValueError(f"study_summary: rows of {S.METHOD}s {methods}: expected one method's")
    _check_paired(cells, heads, sorted({k[1] for k in cells}), sorted({k[2] for k in cells}))
    return cells


def _check_paired(cells: dict[tuple, Cell], heads: Sequence[str], noises: list[float],
                  epochs: list[int]) -> None:
    """ValueError unless every head has every (noise, epoch) with the same (train_seed, episode)
    pairs as the first head, and at every noise level the same ones as at the lowest."""
    for h in heads:
        for n in noises:
            for e in epochs:
                if (h, n, e) not in cells:
                    raise ValueError(f"study_summary: {S.HEAD} {h!r} has no rows at {S.NOISE} "
                                     f"{n:g} {S.EPOCH} {e}: expected every head at every "
                                     "(noise, epoch) of the study")
    for (h, n, e), cell in cells.items():
        for h0, n0, what in ((heads[0], n, f"{S.HEAD} {heads[0]!r}"),
                             (h, noises[0], f"{S.NOISE} {noises[0]:g}")):
            other = set(cells[(h0, n0, e)])
            if set(cell) != other:
                odd = sorted(set(cell) ^ other)[:3]
                raise ValueError(f"study_summary: unpaired: {S.HEAD} {h!r} at {S.NOISE} {n:g} "
                                 f"{S.EPOCH} {e} has other ({S.TRAIN_SEED}, {S.EPISODE}) pairs "
                                 f"than {what}, e.g. {odd}: expected the same episodes")


def _by_seed(cell: Cell) -> list[np.ndarray]:
    """FINAL_DIST per training seed (m; NaN for a NaN episode), in (seed, episode) order: the
    same order for every paired cell."""
    keys = sorted(cell)
    seeds = dict.fromkeys(k[0] for k in keys)
    return [_distances([cell[k] for k in keys if k[0] == s]) for s in seeds]


def _entry(estimate: tuple[float, float, float], *samples: list[np.ndarray]) -> dict[str, Any]:
    (kept, *_), left_out = finite_pairs(*samples)
    return {"mean": estimate[0], "lo": estimate[1], "hi": estimate[2], "seeds": len(kept),
            "episodes": int(sum(g.size for g in kept)), "left_out": left_out}


def _single(cell: Cell, col: str, where: str) -> int:
    values = sorted({int(r[col]) for r in cell.values()})
    if len(values) != 1:
        raise ValueError(f"study_summary: {where} has {col} {values} across seeds: expected one")
    return values[0]


def study_summary(rows: Iterable[Mapping[str, Any]], heads: tuple[str, str] = ("latent", "direct"),
                  n_resamples: int = 2000, seed: int = 0) -> dict[str, Any]:
    """The statistics of one method's study: episode rows (``STUDY_COLUMNS``) of two heads, each
    evaluated at every (noise, epoch) on the same (train_seed, episode) pairs.

    Every interval is 95 %, every bootstrap two-level over seeds (seeded with ``seed``). With
    n = f"noise{level:g}", e = str(epoch) and entry = {"mean", "lo", "hi", "seeds", "episodes"
    (pairs used), "left_out" (pairs with a NaN member)}:

      "reduction": {n: {e: entry}}: 1 - mean(heads[0]) / mean(heads[1]) of final distances,
          paired (``paired_reduction``), at every evaluated epoch;
      "noise_increase": {head: {e: entry}, f"{heads[0]}_minus_{heads[1]}": {e: entry}}: final
          distance (m) at the highest noise level minus at the lowest (noise 0), paired per
          episode, and the difference of the two heads' increases (pairs of pairs); {} with one
          noise level;
      "epochs_to_accuracy": {n: ``epochs_to_accuracy`` of the seed-mean final distance (mean of
          the seeds' means over their non-NaN episodes)};
      "ci": "seed-level two-level bootstrap, N seeds";
      "nan_episodes": {head: {n: NaN episodes over every epoch}};
      "rates": {head: {n: {e: {success: ``rate``, lifted: ``rate`` (NaN = failure, Wilson),
          final_dist_m: entry (``seed_bootstrap`` of the non-NaN episodes)}}}}
          (dexjax.schema SUCCESS, LIFTED, FINAL_DIST);
      "stability": {head: {n: ``stability`` over the evaluated epochs}}.

    Raises:
      ValueError: no rows, a row without a column of ``STUDY_COLUMNS``, a head not in ``heads``,
        a repeated row, rows of several methods, a missing (head, noise, epoch), unpaired heads or
        noise levels, or steps / samples that differ between seeds of one epoch (each naming it).
    """
    cells = _cells(rows, heads, STUDY_COLUMNS)
    noises, epochs = sorted({k[1] for k in cells}), sorted({k[2] for k in cells})
    dist = {k: _by_seed(c) for k, c in cells.items()}
    boot = {"n_resamples": n_resamples, "seed": seed}
    name = {n: f"noise{n:g}" for n in noises}
    out: dict[str, Any] = {"reduction": _reductions(dist, heads, name, epochs, boot)}
    increase: dict[str, Any] = {}
    if len(noises) > 1:
        inc = {(h, e): [a - b for a, b in zip(dist[h, noises[-1], e], dist[h, noises[0], e])]
               for h in heads for e in epochs}
        for h in heads:
            increase[h] = {str(e): _entry(paired_difference(dist[h, noises[-1], e],
                                                            dist[h, noises[0], e], **boot),
                                          dist[h, noises[-1], e], dist[h, noises[0], e])
                           for e in epochs}
        increase[f"{heads[0]}_minus_{heads[1]}"] = {str(e): _entry(
            paired_difference(inc[heads[0], e], inc[heads[1], e], **boot),
            inc[heads[0], e], inc[heads[1], e]) for e in epochs}
    out["noise_increase"] = increase
    out["epochs_to_accuracy"] = {}
    for n in noises:
        curves = {h: [(e, _single(cells[h, n, e], S.STEPS, f"{h!r} {S.EPOCH} {e}"),
                       _single(cells[h, n, e], S.SAMPLES, f"{h!r} {S.EPOCH} {e}"),
                       _seed_mean(dist[h, n, e])) for e in epochs] for h in heads}
        out["epochs_to_accuracy"][name[n]] = epochs_to_accuracy(curves, ratio_of=heads)
    n_seeds = len({k[0] for c in cells.values() for k in c})
    out["ci"] = f"seed-level two-level bootstrap, {n_seeds} seeds"
    out["nan_episodes"] = {h: {name[n]: sum(int(bool(r[S.NAN])) for e in epochs
                                            for r in cells[h, n, e].values()) for n in noises}
                           for h in heads}
    out["rates"] = {h: {name[n]: {str(e): _rates(cells[h, n, e], dist[h, n, e], boot)
                                  for e in epochs} for n in noises} for h in heads}
    out["stability"] = {h: {name[n]: stability([dist[h, n, e] for e in epochs],
                                               [_successes(cells[h, n, e]) for e in epochs])
                            for n in noises} for h in heads}
    return out


def _successes(cell: Cell) -> list[np.ndarray]:
    """SUCCESS per training seed (0/1; a NaN episode 0), in the order of ``_by_seed``."""
    keys = sorted(cell)
    seeds = dict.fromkeys(k[0] for k in keys)
    return [np.asarray([float(bool(cell[k][S.SUCCESS]) and not bool(cell[k][S.NAN]))
                        for k in keys if k[0] == s]) for s in seeds]


def stability(dist: Sequence[list[np.ndarray]], success: Sequence[list[np.ndarray]]
              ) -> dict[str, float]:
    """How much one head's result swings between consecutive evaluations.

    Args:
      dist: per evaluated epoch (in order), per training seed, the final distances (m; NaN for a
        NaN episode, left out of the seed's mean).
      success: the same for success (0/1, a NaN episode 0).

    Returns:
      final_dist_jump (m) and success_jump (fraction): the mean over seeds and consecutive
      epoch pairs of |seed mean at e+1 - seed mean at e|; worst_after_best: the largest ratio of
      the seed-mean final distance (mean of the seeds' means) at an epoch after the one where it
      is lowest to that lowest value (1.0 when the best is the last evaluation; NaN with fewer
      than two epochs).
    """
    means = np.asarray([[np.nanmean(g) if np.isfinite(g).any() else np.nan for g in e]
                        for e in dist])  # [E, S]
    wins = np.asarray([[g.mean() if g.size else np.nan for g in e] for e in success])
    if means.shape[0] < 2:
        return {"final_dist_jump": math.nan, "success_jump": math.nan,
                "worst_after_best": math.nan}
    curve = np.nanmean(means, axis=1)
    best = int(np.nanargmin(curve))
    return {"final_dist_jump": float(np.nanmean(np.abs(np.diff(means, axis=0)))),
            "success_jump": float(np.nanmean(np.abs(np.diff(wins, axis=0)))),
            "worst_after_best": float(np.nanmax(curve[best:]) / curve[best])}


def _reductions(dist: dict[tuple, list[np.ndarray]], heads: tuple[str, str],
                name: dict[float, str], epochs: list[int], boot: dict) -> dict[str, Any]:
    return {name[n]: {str(e): _entry(
        paired_reduction(dist[heads[0], n, e], dist[heads[1], n, e], **boot),
        dist[heads[0], n, e], dist[heads[1], n, e]) for e in epochs} for n in name}


def _seed_mean(groups: list[np.ndarray]) -> float:
    means = [float(np.mean(g[np.isfinite(g)])) for g in groups if np.isfinite(g).any()]
    return float(np.mean(means)) if means else math.nan


def _rates(cell: Cell, dist: list[np.ndarray], boot: dict) -> dict[str, Any]:
    rows = list(cell.values())
    flags = [bool(r[S.NAN]) for r in rows]
    kept = [g[np.isfinite(g)] for g in dist]
    return {S.SUCCESS: rate([bool(r[S.SUCCESS]) for r in rows], flags),
            S.LIFTED: rate([bool(r[S.LIFTED]) for r in rows], flags),
            S.FINAL_DIST: _entry(seed_bootstrap(kept, **boot), dist)}
