"""dexjax.analysis: results loading into pandas, config joins, the schema's names on reading
(old names mapped, unknown ones named), bootstrap (against scipy), aggregation, plots."""

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from dexjax import schema as S
from dexjax.analysis import (
    aggregate,
    bootstrap_interval,
    flatten_config,
    load_results,
    read_table,
    relative_reduction,
    require,
)
from dexjax.results import ResultsDir, write_csv

# ---------------------------------------------------------------- results folders


@pytest.fixture()
def tree(tmp_path):
    """A study folder with two sub-runs (and a nested one), written through ResultsDir."""
    root = ResultsDir(tmp_path / "study")
    root.write_config({"scale": "tiny", "vae": {"latent_dim": 8, "chunk_len": 5}}, study="qs")
    ev = ResultsDir(root.path / "eval")
    ev.write_config({"episodes": 4, "noise": 9.0}, study="eval")
    ev.write_table("episodes", [
        {"head": "latent", "noise": 1.0, "seed": 0, "final_dist_m": 0.01, "nan": False},
        {"head": "direct", "noise": 1.0, "seed": 0, "final_dist_m": float("nan"), "nan": True},
    ])
    sw = ResultsDir(root.path / "sweep")
    sw.write_config({"seeds": [0, 1], "vae": {"latent_dim": 99}}, study="sweep")
    sw.write_table("sweep", [{"latent_dim": 4, "chunk_len": 5, "seed": 0, "val_joint_rad": 0.1}])
    nested = ResultsDir(sw.path / "runs" / "d4")
    nested.write_table("sweep", [{"latent_dim": 4, "chunk_len": 10, "seed": 1,
                                  "val_joint_rad": 0.2}])
    (root.path / "eval" / "checkpoints" / "fake").mkdir(parents=True)
    (root.path / "eval" / "checkpoints" / "fake" / "config.json").write_text("{}")
    return root.path


def test_flatten_config():
    flat = flatten_config({"a": 1, "b": {"c": [1, [2, 3]], "d": {"e": "x"}}})
    assert flat == {"a": 1, "b.c": (1, (2, 3)), "b.d.e": "x"}


def test_load_results_finds_sub_runs_and_joins_configs(tree):
    res = load_results(tree)
    assert res.names == [".", "eval", "sweep", "sweep/runs/d4"]  # checkpoints/ not searched
    ep = res.table("episodes")
    assert isinstance(ep, pd.DataFrame) and len(ep) == 2
    row = ep.iloc[0]
    assert row["run"] == "eval"
    assert row["scale"] == "tiny" and row["vae.latent_dim"] == 8  # inherited from the parent
    assert row["study"] == "eval"  # own key wins
    assert row["noise"] == 1.0  # table column wins over the config key
    assert math.isnan(ep["final_dist_m"].iloc[1]) and ep["nan"].dtype == bool
    assert res.table("sweep")["run"].tolist() == ["sweep"]  # outermost only by default
    sweep = res.table("sweep", nested="all")
    assert sweep["run"].tolist() == ["sweep", "sweep/runs/d4"]
    assert sweep.iloc[1]["vae.latent_dim"] == 99 and sweep.iloc[1]["seeds"] == (0, 1)
    assert res.run("d4").name == "sweep/runs/d4"
    assert sweep["latent_dim"].dtype == np.int64 and sweep["chunk_len"].tolist() == [5, 10]


def test_load_results_several_roots(tree, tmp_path):
    other = ResultsDir(tmp_path / "noise_robustness")
    other.write_config({"epochs": [1, 2]}, study="noise")
    other.write_table("episodes", [{"head": "latent", "epoch": 1, "final_dist_m": 0.5}])
    res = load_results([tree, other.path])
    assert "study/eval" in res.names and "noise_robustness" in res.names
    assert len(res.table("episodes")) == 3
    assert [r.name for r in res.runs_with("episodes", ["epoch"])] == ["noise_robustness"]
    assert len(res.table("episodes", columns=["epoch"])) == 1


def test_clear_errors(tree, tmp_path):
    res = load_results(tree)
    with pytest.raises(FileNotFoundError, match="no run .* has a table 'nope'.*episodes"):
        res.table("nope")
    with pytest.raises(FileNotFoundError, match="run 'sweep' .* has no table 'episodes'"):
        res.run("sweep").table("episodes")
    with pytest.raises(KeyError, match=r"episodes.csv.*no column\(s\) \['success'\]"):
        require(res.table("episodes"), "success")
    with pytest.raises(KeyError, match="no run 'nothing'"):
        res.run("nothing")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_results(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no results run"):
        load_results(tmp_path / "empty")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_results(tmp_path / "bad")
    with pytest.raises(ValueError, match="column 'a' row 0 holds 'x'"):
        aggregate(pd.DataFrame({"a": ["x"]}), (), "a")


def test_old_column_names_are_renamed_and_unknown_ones_named(tmp_path):
    """A table written with the names used before the schema is read with today's names (the
    one RENAMES table); a column that is neither raises, naming it and the file; writing an old
    name through the results writer is refused."""
    path = write_csv(tmp_path / "tables" / "episodes.csv", [
        {"config": "latent", "noise_scale": 1.0, "final_distance_m": 0.02, "nan": False}])
    ep = read_table(path)
    assert list(ep.columns) == ["config", "noise", "final_dist_m", "nan"]
    assert ep["final_dist_m"].tolist() == [0.02] and ep["noise"].tolist() == [1.0]
    res = load_results(tmp_path)
    assert res.runs_with("episodes", ["noise"]) == res.runs  # the header is renamed too
    write_csv(path, [{"config": "latent", "final_distance_cm": 2.0}])
    with pytest.raises(S.SchemaError, match=r"'episodes' has no column 'final_distance_cm'.*"
                                            r"episodes\.csv"):
        read_table(path)
    write_csv(path, [{"final_dist_m": 0.1, "final_dist": 0.1}])
    with pytest.raises(S.SchemaError, match="both 'final_dist' and 'final_dist_m'"):
        read_table(path)
    with pytest.raises(S.SchemaError, match="'noise_scale' is an old name; write it as 'noise'"):
        ResultsDir(tmp_path).write_table("episodes", [{"noise_scale": 1.0}])
    mine = read_table(write_csv(tmp_path / "mine.csv", [{"anything": 1}]))  # not the schema's
    assert list(mine.columns) == ["anything"]


# ---------------------------------------------------------------- bootstrap against scipy


@pytest.mark.parametrize("n,confidence,batch", [(7, 0.95, None), (50, 0.9, None), (33, 0.95, 64)])
def test_bootstrap_ci_matches_scipy_percentile(n, confidence, batch):
    x = np.random.default_rng(n).lognormal(size=n)
    ours = bootstrap_interval(x, confidence=confidence, n_resamples=999, seed=3, batch=batch)
    ref = sps.bootstrap((x,), np.mean, confidence_level=confidence, n_resamples=999,
                        method="percentile", batch=batch, rng=np.random.default_rng(3),
                        vectorized=True).confidence_interval
    np.testing.assert_allclose(ours, (ref.low, ref.high), rtol=1e-12)


def test_bootstrap_ci_statistically_agrees_with_scipy_other_seed():
    x = np.random.default_rng(0).normal(1.0, 2.0, size=200)
    ours = bootstrap_interval(x, n_resamples=4000, seed=1)
    ref = sps.bootstrap((x,), np.mean, n_resamples=4000, method="percentile",
                        rng=np.random.default_rng(12345)).confidence_interval
    np.testing.assert_allclose(ours, (ref.low, ref.high), atol=0.05)
    # and the closed-form normal interval of the mean
    half = 1.96 * x.std(ddof=1) / math.sqrt(x.size)
    np.testing.assert_allclose(ours, (x.mean() - half, x.mean() + half), atol=0.06)


def test_relative_reduction_matches_scipy_two_sample():
    rng = np.random.default_rng(5)
    a, b = rng.uniform(0.0, 0.02, 30), rng.uniform(0.05, 0.15, 40)
    ours = relative_reduction(a, b, n_resamples=500, seed=9)

    def stat(x, y, axis=-1):
        return 1.0 - np.mean(x, axis=axis) / np.mean(y, axis=axis)

    ref = sps.bootstrap((a, b), stat, n_resamples=500, method="percentile",
                        rng=np.random.default_rng(9)).confidence_interval
    np.testing.assert_allclose((ours["ci_lo"], ours["ci_hi"]), (ref.low, ref.high), rtol=1e-12)
    assert ours["reduction"] == pytest.approx(1 - a.mean() / b.mean())


def test_bootstrap_ci_bad_input():
    with pytest.raises(ValueError, match="non-finite"):
        bootstrap_interval(np.array([1.0, np.nan]))
    with pytest.raises(ValueError, match="non-empty"):
        bootstrap_interval(np.array([]))
    with pytest.raises(ValueError, match="confidence=1.5"):
        bootstrap_interval(np.array([1.0, 2.0]), confidence=1.5)
    assert bootstrap_interval(np.array([2.5])) == (2.5, 2.5)


# ---------------------------------------------------------------- aggregation


def test_aggregate_flags_nan_and_never_averages_them():
    rows = [
        {"policy": "latent", "noise": 1.0, "d": 0.1, "nan": False},
        {"policy": "latent", "noise": 1.0, "d": 0.3, "nan": False},
        {"policy": "latent", "noise": 1.0, "d": 5.0, "nan": True},  # flagged: left out
        {"policy": "latent", "noise": 1.0, "d": float("nan"), "nan": False},  # NaN value
        {"policy": "latent", "noise": 1.0, "d": "", "nan": False},  # missing cell
        {"policy": "direct", "noise": 1.0, "d": float("inf"), "nan": False},
        {"policy": "direct", "noise": 0.0, "d": 0.2, "nan": False},
    ]
    agg = aggregate(rows, ("policy", "noise"), "d", n_resamples=200).to_dict("records")
    by = {(r["policy"], r["noise"]): r for r in agg}
    lat = by[("latent", 1.0)]
    assert (lat["n"], lat["n_nan"]) == (2, 3)
    assert lat["mean"] == pytest.approx(0.2)
    assert lat["std"] == pytest.approx(np.std([0.1, 0.3], ddof=1))
    assert 0.1 <= lat["ci_lo"] <= lat["mean"] <= lat["ci_hi"] <= 0.3
    d1 = by[("direct", 1.0)]
    assert (d1["n"], d1["n_nan"]) == (0, 1) and math.isnan(d1["mean"])
    d0 = by[("direct", 0.0)]
    assert d0["n"] == 1 and d0["ci_lo"] == d0["ci_hi"] == 0.2 and math.isnan(d0["std"])
    assert [(r["policy"], r["noise"]) for r in agg] == sorted(by)  # sorted by keys


def test_aggregate_ci_equals_bootstrap_ci_and_success_rate():
    rows = [{"g": 0, "success": bool(i % 3), "x": float(i)} for i in range(20)]
    (row,) = aggregate(rows, (), "success", n_resamples=300, seed=4).to_dict("records")
    assert row["mean"] == pytest.approx(np.mean([bool(i % 3) for i in range(20)]))
    (rx,) = aggregate(rows, "g", "x", n_resamples=300, seed=4).to_dict("records")
    assert (rx["ci_lo"], rx["ci_hi"]) == bootstrap_interval(np.arange(20.0), n_resamples=300,
                                                            seed=4)
    with pytest.raises(KeyError, match="no column"):
        aggregate(rows, "policy", "x")


# ---------------------------------------------------------------- plots (Agg backend)




def test_heatmap_grid_values(plt):
    from dexjax.analysis import plots

    rows = [{"latent_dim": d, "chunk_len": n, "seed": s, "val_joint_rad": d * 0.01 + n + s}
            for d in (4, 8) for n in (5, 15) for s in (0, 1)]
    rows.append({"latent_dim": 4, "chunk_len": 5, "seed": 2, "val_joint_rad": float("nan")})
    ax = plots.heatmap(rows)
    img = ax.images[0].get_array()
    assert img.shape == (2, 2)
    np.testing.assert_allclose(img[0, 0], 0.04 + 5 + 0.5)  # (D=4, N=5): mean over seeds 0, 1
    np.testing.assert_allclose(img[1, 1], 0.08 + 15 + 0.5)
    assert any("1 NaN" in t.get_text() for t in ax.texts)


def test_error_curves_bands_and_lines(plt):
    from dexjax.analysis import plots

    rng = np.random.default_rng(0)
    rows = [{"head": p, "noise": 1.0, "epoch": e, "final_dist_m": rng.uniform(),
             "nan": False} for p in ("latent", "direct") for e in (10, 20, 30) for _ in range(5)]
    rows[0]["nan"] = True
    ax = plots.error_vs_epochs(rows)
    assert len(ax.lines) == 2 and len(ax.collections) == 2
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("1 NaN left out" in s for s in labels)
    lat = aggregate([r for r in rows if r["head"] == "latent"], "epoch", "final_dist_m",
                    n_resamples=10)
    line = next(ln for ln in ax.lines if "latent" in ln.get_label())
    np.testing.assert_allclose(line.get_ydata(), lat["mean"])
    demos = [{"head": "latent", "num_demos": k, "final_dist_m": 1.0 / k} for k in (2, 5, 10)]
    ax2 = plots.error_vs_num_demos(demos)  # no noise column: dropped from the groups
    np.testing.assert_allclose(ax2.lines[0].get_ydata(), [0.5, 0.2, 0.1])


def test_comparison_bars_heights_and_error_bars(plt):
    from dexjax.analysis import plots

    agg = [{"head": h, "noise": n, "final_dist_m": d, "final_dist_m_lo": d - 0.01,
            "final_dist_m_hi": d + 0.02}
           for h, n, d in (("latent", 0.0, 0.05), ("direct", 1.0, 0.12))]
    ax = plots.comparison_bars(agg)
    np.testing.assert_allclose([p.get_height() for p in ax.patches], [5.0, 12.0])
    (lines,) = [c for c in ax.collections if len(c.get_segments())]
    spans = [seg[:, 1] for seg in lines.get_segments()]
    np.testing.assert_allclose([(s.min(), s.max()) for s in spans], [(4, 7), (11, 14)])
    with pytest.raises(KeyError, match="final_dist_m_hi"):
        plots.comparison_bars([{k: v for k, v in agg[0].items() if k != "final_dist_m_hi"}])


def test_other_plots_draw(plt):
    from dexjax.analysis import plots, retarget_view

    t = np.linspace(0, 1, 30)
    ax = plots.latent_pca_path(np.stack([np.cos(t), np.sin(t)], 1), np.zeros((5, 2)),
                               explained=(0.6, 0.3))
    assert "60%" in ax.get_xlabel()
    kp = np.random.default_rng(0).normal(size=(3, 21, 3)) * 0.05
    fig = retarget_view.retarget_overlays(kp, kp + 0.001, frames=[0, 2])
    assert len(fig.axes) == 2
    ax2 = retarget_view.retarget_overlay(kp[0], kp[1], plane="xy")
    assert len(ax2.lines) == 2 * 20 + 5  # 20 bones each, 5 fingertip links
    frames = {"success": np.zeros((3, 8, 10, 3), np.uint8),
              "failure": np.full((3, 8, 10, 3), 255, np.uint8)}
    fig2 = plots.frame_strip(frames, titles=["a", "b", "c"])
    assert len(fig2.axes) == 6
    ax3 = plots.training_curves([{"step": i, "loss": 1.0 / (i + 1), "kl": 0.1} for i in range(5)])
    assert len(ax3.lines) == 2
    with pytest.raises(ValueError, match="expected \\(21, 3\\)"):
        retarget_view.retarget_overlay(np.zeros((20, 3)), np.zeros((21, 3)))
    with pytest.raises(ValueError, match="same number of frames"):
        plots.frame_strip({"a": np.zeros((2, 4, 4, 3)), "b": np.zeros((3, 4, 4, 3))})
    with pytest.raises(KeyError, match="none of the columns"):
        plots.training_curves([{"step": 0, "foo": 1.0}])


def test_results_json_roundtrip_config_lists(tmp_path):
    rd = ResultsDir(tmp_path / "r")
    rd.write_config({"epochs": [1, 2, 3]}, study="x")
    assert json.loads((rd.path / "config.json").read_text())["epochs"] == [1, 2, 3]
    assert load_results(rd.path).run(".").flat_config["epochs"] == (1, 2, 3)


def test_results_folder_from_env_and_repo_root(tmp_path, monkeypatch):
    from dexjax.analysis import results_folder

    (tmp_path / "pyproject.toml").write_text("")
    (tmp_path / "results" / "quickstart").mkdir(parents=True)
    (tmp_path / "notebooks").mkdir()
    monkeypatch.chdir(tmp_path / "notebooks")  # Jupyter runs a notebook in its folder
    monkeypatch.delenv("DEXJAX_RESULTS", raising=False)
    assert results_folder() == [(tmp_path / "results" / "quickstart").resolve()]
    other = tmp_path / "other"
    other.mkdir()
    monkeypatch.setenv("DEXJAX_RESULTS", f"{other}:results/quickstart")
    assert results_folder() == [other.resolve(), (tmp_path / "results" / "quickstart").resolve()]
    monkeypatch.setenv("DEXJAX_RESULTS", "results/missing")
    with pytest.raises(FileNotFoundError, match="dexjax quickstart --out results/missing"):
        results_folder()


def test_nested_tables_are_not_counted_twice(tmp_path):
    ev = ResultsDir(tmp_path / "eval")
    rows = {h: [{"config": h, "final_dist_m": 0.1}] for h in ("latent", "direct")}
    for h, r in rows.items():
        ResultsDir(ev.path / f"{h}_noise1").write_table("episodes", r)
    ev.write_table("episodes", rows["latent"] + rows["direct"])  # the stage's concatenation
    res = load_results(tmp_path)
    assert res.table("episodes")["run"].tolist() == ["eval", "eval"]
    assert len(res.table("episodes", nested="all")) == 4
    with pytest.raises(ValueError, match="nested='x'"):
        res.runs_with("episodes", nested="x")
