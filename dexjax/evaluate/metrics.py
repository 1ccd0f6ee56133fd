"""Result rows of closed-loop evaluations and their aggregates.

One row per episode (``episode_rows``): the columns ``dexjax.schema.EPISODE_COLUMNS`` (config,
seed, episode, final_dist_m, success, lifted, nan), plus the condition columns the caller adds
(e.g. head, noise, epoch, train_seed). ``aggregate`` groups rows and reports, per group: episodes,
nan_episodes, the mean final_dist_m over the episodes that did not go NaN with its interval (over
training seeds when the group has several), and success_rate / lifted_rate over all episodes, a
NaN episode counting as a failure, with Wilson intervals (``dexjax.schema.AGGREGATE_COLUMNS``).
Every interval and rate comes from ``dexjax.stats``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from dexjax import schema as S
from dexjax.stats import seed_level_aggregate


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


def aggregate(
    rows: Iterable[Mapping[str, Any]],
    by: Sequence[str] = (S.CONFIG,),
    level: float = 0.95,
    resamples: int = 10_000,
    seed: int = 0,
) -> list[dict]:
    """One dict per group of ``by`` values (in order of first appearance): by..., then
    dexjax.schema.AGGREGATE_COLUMNS (episodes, nan_episodes, final_dist_m (+ _lo, _hi),
    success_rate (+ _lo, _hi), lifted_rate (+ _lo, _hi)), then the means of
    dexjax.schema.MOTION_COLUMNS when every row of the group has them
    (``dexjax.stats.seed_level_aggregate``: final distance over the non-NaN episodes with the
    seed-level interval when the group holds several train_seeds, else the episode bootstrap;
    rates with NaN as failure and Wilson intervals; every group's bootstrap seeded with ``seed``).

    Raises:
      KeyError: a row lacks a ``by`` column or an episode column (naming it).
    """
    return seed_level_aggregate(rows, by, means=S.MOTION_COLUMNS, confidence=level,
                                n_resamples=resamples, seed=seed)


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
