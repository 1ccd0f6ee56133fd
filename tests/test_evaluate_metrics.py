"""Episode rows and their aggregates against numpy, scipy's Wilson interval and a bootstrap
written in the test; the schema's round trip through the results writer and pandas. (The
bootstraps themselves: tests/test_stats.py.)"""

import math

import numpy as np
import pandas as pd
import pytest
import scipy.stats

from dexjax import schema as S
from dexjax.evaluate.metrics import aggregate, episode_rows, format_table
from dexjax.stats import paired_reduction


def test_rows_and_aggregate_report_nan_episodes_apart():
    metrics = {
        S.FINAL_DIST: np.array([0.1, 0.2, np.nan, 0.4, 0.3]),
        S.SUCCESS: np.array([True, False, True, False, True]),
        S.LIFTED: np.array([True, True, False, False, True]),
        S.NAN: np.array([False, False, True, True, False]),
    }
    rows = episode_rows(metrics, "latent", seed=7, head="latent")
    assert [r["episode"] for r in rows] == [0, 1, 2, 3, 4]
    assert rows[3]["nan"] and math.isnan(rows[3]["final_dist_m"]) and rows[2]["success"] is False
    assert rows[0]["head"] == "latent" and rows[0]["seed"] == 7
    more = episode_rows({k: v[:2] for k, v in metrics.items()}, "direct", seed=7)
    agg = aggregate(rows + more, resamples=2000)
    a, b = agg
    assert (a["config"], a["episodes"], a["nan_episodes"]) == ("latent", 5, 2)
    assert a["final_dist_m"] == pytest.approx(np.mean([0.1, 0.2, 0.3]))
    # episodes 2 and 3 went NaN: failures in both rates (2 of 5 succeed, 3 of 5 lifted)
    assert a["success_rate"] == pytest.approx(2 / 5) and a["lifted_rate"] == pytest.approx(3 / 5)
    assert a["final_dist_m_lo"] <= a["final_dist_m"] <= a["final_dist_m_hi"]
    assert (b["config"], b["episodes"], b["nan_episodes"]) == ("direct", 2, 0)
    assert "latent" in format_table(agg, ["config", "episodes", "final_dist_m"])


def test_paired_reduction_of_independent_heads():
    """The study's reduction (paired, one seed) on independent samples, a NaN pair left out."""
    rng = np.random.default_rng(0)
    ours, base = rng.normal(0.02, 0.005, 300), rng.normal(0.1, 0.02, 300)
    red, lo, hi = paired_reduction([ours], [np.append(base[:-1], np.nan)], n_resamples=4000)
    assert red == pytest.approx(1 - ours[:-1].mean() / base[:-1].mean())
    assert lo < red < hi and 0.75 < lo and hi < 0.85


def _bootstrap_mean_interval(x, resamples, seed, level=0.95):
    """The percentile bootstrap of the mean, written out: resample indices from
    default_rng(seed).integers(0, n, (resamples, n)), then the linear quantiles."""
    x = np.asarray(x, float)
    idx = np.random.default_rng(seed).integers(0, x.size, (resamples, x.size))
    return tuple(np.quantile(x[idx].mean(axis=1), [(1 - level) / 2, 1 - (1 - level) / 2]))


@pytest.fixture()
def written(tmp_path):
    """Episode rows of two heads (one NaN episode) written through the results writer."""
    from dexjax.results import ResultsDir

    rng = np.random.default_rng(3)
    rows = []
    for head, scale in (("latent", 0.02), ("direct", 0.08)):
        dist = rng.exponential(scale, 9)
        nan = np.zeros(9, bool)
        nan[4] = head == "direct"
        rows += episode_rows({S.FINAL_DIST: dist, S.SUCCESS: dist < 0.03, S.LIFTED: dist < 0.1,
                              S.NAN: nan}, head, seed=2, head=head, noise=1.0, backend="c")
    path = ResultsDir(tmp_path).write_table(S.EPISODES_TABLE.name, rows)
    return rows, path


def test_schema_round_trip_through_the_writer_and_pandas(written):
    """The writer's table read back with plain pandas: the schema's columns in its order, each
    with the unit the schema gives it, values as written (NaN episode: empty distance)."""
    rows, path = written
    from dexjax.analysis.results import _EXACT_FLOATS

    df = pd.read_csv(path, **_EXACT_FLOATS)  # floats exactly as written, on pandas 2 and 3
    assert list(df.columns) == [*S.EPISODE_COLUMNS, S.HEAD, S.NOISE, S.BACKEND]
    units = {c: S.EPISODES_TABLE.column(c).unit for c in df.columns}
    assert units == {"config": "", "seed": "", "episode": "", "final_dist_m": "m",
                     "success": "bool", "lifted": "bool", "nan": "bool", "head": "",
                     "noise": "x sigma", "backend": ""}
    np.testing.assert_array_equal(df["final_dist_m"], [r["final_dist_m"] for r in rows])
    assert df["success"].dtype == bool and df["nan"].tolist() == [r["nan"] for r in rows]
    assert df["final_dist_m"].isna().sum() == 1 and df["head"].tolist()[::9] == ["latent", "direct"]


def test_aggregates_equal_numpy_and_a_bootstrap_written_here(written):
    """aggregate (the studies' tables) and dexjax.analysis.aggregate (pandas, on the table read
    back) against numpy means over the finite episodes and the bootstrap above, same seed; the
    table's success rate over all 9 episodes (NaN: failure) with scipy's Wilson interval, the
    column summary's over the non-NaN ones with the bootstrap."""
    from dexjax.analysis import aggregate as frame_aggregate
    from dexjax.analysis import load_results

    rows, path = written
    agg = {r["config"]: r for r in aggregate(rows, resamples=500, seed=6)}
    ep = load_results(path.parent.parent).table(S.EPISODES_TABLE.name)
    dist = frame_aggregate(ep, S.HEAD, S.FINAL_DIST, n_resamples=500, seed=6).set_index(S.HEAD)
    succ = frame_aggregate(ep, S.HEAD, S.SUCCESS, n_resamples=500, seed=6).set_index(S.HEAD)
    for head in ("latent", "direct"):
        mine = [r for r in rows if r["head"] == head and not r["nan"]]
        d = np.array([r["final_dist_m"] for r in mine])
        s = np.array([r["success"] for r in mine], float)
        want_d = (d.mean(), *_bootstrap_mean_interval(d, 500, 6))
        want_s = (s.mean(), *_bootstrap_mean_interval(s, 500, 6))  # the column summary's
        k = sum(r["success"] for r in rows if r["head"] == head)  # a NaN episode: a failure
        wilson = scipy.stats.binomtest(k, 9).proportion_ci(method="wilson")
        a = agg[head]
        np.testing.assert_allclose([a["final_dist_m"], a["final_dist_m_lo"], a["final_dist_m_hi"]],
                                   want_d, rtol=1e-12)
        np.testing.assert_allclose([a["success_rate"], a["success_rate_lo"],
                                    a["success_rate_hi"]], [k / 9, wilson.low, wilson.high],
                                   rtol=1e-12)
        np.testing.assert_allclose(dist.loc[head, ["mean", "ci_lo", "ci_hi"]], want_d, rtol=1e-12)
        np.testing.assert_allclose(succ.loc[head, ["mean", "ci_lo", "ci_hi"]], want_s, rtol=1e-12)
        assert a["nan_episodes"] == dist.loc[head, "n_nan"] == (head == "direct")
        assert a["episodes"] == 9 and dist.loc[head, "n"] == len(mine)
