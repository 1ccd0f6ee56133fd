"""Group a table's rows and summarise one column: means with seeded percentile-bootstrap intervals.

A row whose value is NaN, infinite or missing, or whose flag column (``nan`` in episode tables:
the episode went NaN) is true, is never averaged in: it is counted in ``n_nan`` and left out of
``mean`` and the interval. Each group is summarised by ``dexjax.stats.summarise`` (the one
implementation of the episode bootstrap, ``bootstrap_interval``, every group seeded with
``seed``). A generic summary of one column: a bool column's mean leaves flagged rows out, where
the aggregate tables' success_rate counts a NaN episode as a failure (``dexjax.stats.rate``), and
its interval is the episode bootstrap, not the seed-level one (``dexjax.stats.seed_bootstrap``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from dexjax import schema as S
from dexjax.analysis.results import require, where
from dexjax.stats import summarise

SUMMARY_COLUMNS = (S.N, S.N_NAN, S.MEAN, S.STD, S.CI_LO, S.CI_HI)
"""The columns ``aggregate`` adds after the group keys."""


def _numbers(values: pd.Series, name: str, table: pd.DataFrame) -> np.ndarray:
    """A column as float64 [rows]: bools 0/1, missing cells (None, "", NaN) NaN; ValueError naming
    the first cell that is not a number."""
    out = np.empty(len(values))
    for i, v in enumerate(values.tolist()):
        try:
            out[i] = math.nan if v is None or (isinstance(v, str) and v == "") else float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{where(table)}: column {name!r} row {i} holds {v!r}, expected a "
                             "number, a bool or an empty cell") from None
    return out


def _truthy(flags: pd.Series) -> np.ndarray:
    """A flag column as bool [rows]: True, 1, or the strings "1"/"true"/"yes"; NaN is False."""
    def one(f: Any) -> bool:
        if isinstance(f, str):
            return f.strip().lower() in ("1", "true", "yes")
        return bool(f) and not (isinstance(f, float) and math.isnan(f))

    return np.asarray([one(f) for f in flags.tolist()], bool)


def _sort_key(key: tuple) -> tuple:
    return tuple((0, v) if isinstance(v, (int, float, np.number)) and not isinstance(v, bool)
                 else (1, str(v)) for v in key)


def aggregate(
    rows: pd.DataFrame | Iterable[Mapping[str, Any]],
    by: str | Sequence[str],
    value: str,
    *,
    flag: str | None = S.NAN,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: int = 0,
) -> pd.DataFrame:
    """Mean and bootstrap interval of ``value`` for each group of rows with equal ``by`` keys.

    Args:
      rows: a DataFrame (e.g. ``Results.table("episodes")``) or dict rows.
      by: the grouping column(s), e.g. ``("head", "noise")``; ``()`` for one group.
      value: the column to summarise (bools count as 0/1, so ``success`` gives a success rate).
      flag: a column whose true value marks a row as failed (NaN episode); ignored when absent.
      confidence, n_resamples, seed: for the bootstrap.

    Returns:
      One row per group sorted by its keys (numbers before strings): the keys, then
      ``SUMMARY_COLUMNS``: n (rows averaged), n_nan (rows left out), mean, std (ddof 1; NaN for
      n < 2), ci_lo, ci_hi (NaN when n = 0).

    Raises:
      KeyError: ``value`` or a ``by`` column is missing (naming it and the columns there are).
      ValueError: no rows, or a ``value`` cell that is not a number.
    """
    by = (by,) if isinstance(by, str) else tuple(by)
    table = rows if isinstance(rows, pd.DataFrame) else pd.DataFrame(list(rows))
    if len(table) == 0:
        raise ValueError(f"aggregate: {where(table)} has no rows to summarise")
    require(table, value, *by)
    values = _numbers(table[value], value, table)
    bad = ~np.isfinite(values)
    if flag is not None and flag in table.columns:
        bad |= _truthy(table[flag])
    if by:
        groups = table.groupby(list(by), sort=False, dropna=False).indices
        groups = {k if isinstance(k, tuple) else (k,): idx for k, idx in groups.items()}
    else:
        groups = {(): np.arange(len(table))}
    try:
        keys = sorted(groups, key=_sort_key)
    except TypeError:
        keys = list(groups)
    out = [{**dict(zip(by, key)), **summarise(values[groups[key]], bad[groups[key]],
                                              confidence=confidence, n_resamples=n_resamples,
                                              seed=seed)}
           for key in keys]
    summary = pd.DataFrame(out, columns=[*by, *SUMMARY_COLUMNS])
    summary.attrs.update(name=f"{table.attrs.get('name', 'table')}:{value} by {list(by)}",
                         sources=table.attrs.get("sources", ()))
    return summary
