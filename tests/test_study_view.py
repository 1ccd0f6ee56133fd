"""dexjax.analysis.study_view: every line and band drawn equals the number given (summary entries,
aggregate and diagnostics rows), distances in cm, the tables hold the summary's values."""

import math

import numpy as np
import pandas as pd
import pytest

from dexjax import schema as S




def entry(mean, lo, hi, left_out=0):
    return {"mean": mean, "lo": lo, "hi": hi, "seeds": 2, "episodes": 8 - left_out,
            "left_out": left_out}


SUMMARY = {
    "reduction": {"noise1": {"10": entry(0.25, 0.1, 0.4), "5": entry(-0.1, -0.3, 0.05, 2)},
                  "noise0": {"5": entry(0.05, -0.02, 0.1), "10": entry(0.2, 0.15, 0.3)}},
    "noise_increase": {"latent": {"5": entry(0.01, 0.0, 0.02), "10": entry(0.02, 0.01, 0.03)},
                       "direct": {"5": entry(0.03, 0.02, 0.05), "10": entry(0.04, 0.03, 0.06)},
                       "latent_minus_direct": {"5": entry(-0.02, -0.04, 0.0),
                                               "10": entry(-0.02, -0.03, -0.01)}},
    "epochs_to_accuracy": {"noise0": {"latent": {S.EPOCH: 5, S.STEPS: 10, S.SAMPLES: 75},
                                      "direct": {S.EPOCH: 10, S.STEPS: 20, S.SAMPLES: 150},
                                      "ratio": 0.5},
                           "noise1": {"latent": {S.EPOCH: 10, S.STEPS: 20, S.SAMPLES: 150},
                                      "direct": None, "ratio": None}},
    "rates": {"latent": {}, "direct": {}},
    "stability": {h: {"noise0": {"final_dist_jump": 0.01 * k, "success_jump": 0.1 * k,
                                 "worst_after_best": 1.0 + k},
                      "noise1": {"final_dist_jump": 0.02 * k, "success_jump": 0.2 * k,
                                 "worst_after_best": 2.0 + k}}
                  for k, h in enumerate(("latent", "direct"))},
}


def _band(ax, i):
    """[(x, low, high)] of the i-th band drawn (its polygon's extreme y at every x), x sorted."""
    v = ax.collections[i].get_paths()[0].vertices
    return [(x, v[v[:, 0] == x, 1].min(), v[v[:, 0] == x, 1].max()) for x in np.unique(v[:, 0])]


def _line(ax, label):
    return next(ln for ln in ax.lines if ln.get_label().startswith(label))


def test_reduction_curves_draw_the_summary_entries(plt):
    from dexjax.analysis import study_view

    ax = study_view.reduction_curves(SUMMARY, "act", "method paper")
    clean, noisy = _line(ax, "noise 0"), _line(ax, "noise 1")
    np.testing.assert_allclose(clean.get_xdata(), [5, 10])  # epochs in order, not as keyed
    np.testing.assert_allclose(clean.get_ydata(), [0.05, 0.2])
    np.testing.assert_allclose(noisy.get_ydata(), [-0.1, 0.25])
    np.testing.assert_allclose(_band(ax, 1), [(5.0, -0.3, 0.05), (10.0, 0.1, 0.4)])
    assert "2 NaN pairs left out" in noisy.get_label()
    assert any(np.all(np.asarray(ln.get_ydata()) == 0) for ln in ax.lines)  # the zero line
    assert ax.get_xlabel() == "epochs (ACT: one window per demo)"
    assert "1 - latent / direct" in ax.get_ylabel()
    assert "method paper" in ax.get_title() and "2 training seeds x 4 episodes" in ax.get_title()
    assert "as given" not in ax.get_title()


def test_noise_increase_curves_in_cm(plt):
    from dexjax.analysis import study_view

    ax = study_view.noise_increase_curves(SUMMARY, "windows")
    np.testing.assert_allclose(_line(ax, "latent").get_ydata(), [1.0, 2.0])
    np.testing.assert_allclose(_line(ax, "direct").get_ydata(), [3.0, 4.0])
    np.testing.assert_allclose(_line(ax, "latent_minus_direct").get_ydata(), [-2.0, -2.0])
    np.testing.assert_allclose(_band(ax, 2), [(5.0, -4.0, 0.0), (10.0, -3.0, -1.0)])
    assert ax.get_xlabel() == "epochs (every window of every demo)"
    assert "noise 1 minus at 0 (cm)" in ax.get_ylabel()
    with pytest.raises(ValueError, match="one noise level"):
        study_view.noise_increase_curves({**SUMMARY, "noise_increase": {}}, "act")


def test_success_curves_draw_the_rates_and_wilson_bands(plt):
    from dexjax.analysis import study_view

    rows = [{S.HEAD: h, S.NOISE: n, S.EPOCH: e, S.EPOCH_UNIT: "act", S.EPISODES: 12,
             S.SUCCESS_RATE: r, S.SUCCESS_RATE_LO: r - 0.1, S.SUCCESS_RATE_HI: r + 0.05}
            for h, n, e, r in (("latent", 0.0, 10, 0.5), ("latent", 0.0, 20, 0.75),
                               ("direct", 1.0, 10, 0.25), ("direct", 1.0, 20, 0.5))]
    ax = study_view.success_curves(pd.DataFrame(rows), seeds=3, title="method default")
    np.testing.assert_allclose(_line(ax, "head=latent").get_ydata(), [0.5, 0.75])
    np.testing.assert_allclose(_line(ax, "head=direct").get_ydata(), [0.25, 0.5])
    np.testing.assert_allclose(_band(ax, 1), [(10.0, 0.15, 0.3), (20.0, 0.4, 0.55)])
    assert "3 training seeds x 4 episodes" in ax.get_title() and "Wilson" in ax.get_title()
    assert ax.get_xlabel() == "epochs (ACT: one window per demo)"


def test_diagnostic_curves_mean_over_seeds_and_latent_only_columns(plt):
    from dexjax.analysis import study_view

    col, z = S.HELDOUT_DIAGNOSTIC[S.BC_WRIST_MM], S.HELDOUT_DIAGNOSTIC[S.Z_DIST_SIGMA]
    values = {("latent", 0): [1.0, 2.0], ("latent", 1): [3.0, 6.0],
              ("direct", 0): [4.0, 4.0], ("direct", 1): [8.0, 2.0]}
    rows = [{S.HEAD: h, S.TRAIN_SEED: s, S.EPOCH: e, S.EPOCH_UNIT: "act", col: v[i],
             z: 0.5 * v[i] if h == "latent" else math.nan}
            for (h, s), v in values.items() for i, e in enumerate((50, 100))]
    ax = study_view.diagnostic_curves(rows, col)
    np.testing.assert_allclose(_line(ax, "latent (mean)").get_ydata(), [2.0, 4.0])
    np.testing.assert_allclose(_line(ax, "direct (mean)").get_ydata(), [6.0, 3.0])
    assert len(ax.lines) == 2 + 4  # the means, then each seed
    assert ax.get_ylabel() == "heldout_bc_wrist_mm (mm)"
    ax2 = study_view.diagnostic_curves(rows, z)  # NaN for the direct head: not drawn
    assert [ln.get_label() for ln in ax2.lines if "mean" in ln.get_label()] == ["latent (mean)"]
    np.testing.assert_allclose(ax2.lines[0].get_ydata(), [1.0, 2.0])
    fig = study_view.diagnostics_figure(rows, [{S.HEAD: "latent", S.NOISE: 0.0, S.EPOCH: 50,
                                                S.EPOCH_UNIT: "act", S.EPISODES: 4,
                                                S.SUCCESS_RATE: 0.5, S.SUCCESS_RATE_LO: 0.2,
                                                S.SUCCESS_RATE_HI: 0.8}], seeds=2,
                                        columns=(col, z))
    assert [a.get_ylabel() for a in fig.axes] == [
        "heldout_bc_wrist_mm (mm)", "heldout_z_dist_sigma (x posterior std)", "success rate"]


def test_tables_hold_the_summary_values():
    from dexjax.analysis import study_view

    acc = study_view.accuracy_table({"paper": SUMMARY})
    assert acc[S.NOISE].tolist() == [0.0, 1.0]
    assert acc.loc[0, f"latent {S.EPOCH}"] == 5 and acc.loc[0, f"direct {S.SAMPLES}"] == 150
    assert acc.loc[0, "latent / direct epochs"] == 0.5
    assert math.isnan(acc.loc[1, f"direct {S.EPOCH}"])  # never
    assert math.isnan(acc.loc[1, "latent / direct epochs"])
    stab = study_view.stability_table({"paper": SUMMARY}).set_index([S.HEAD, S.NOISE])
    assert stab.loc[("direct", 1.0), "final_dist_jump"] == 0.02
    assert stab.loc[("direct", 0.0), "worst_after_best"] == 2.0
    assert set(stab[S.METHOD]) == {"paper"}


def test_noise_levels_by_level_and_bad_keys():
    from dexjax.analysis import study_view

    assert study_view.noise_levels({"noise1": 0, "noise0.5": 0, "noise0": 0}) == {
        "noise0": 0.0, "noise0.5": 0.5, "noise1": 1.0}
    with pytest.raises(ValueError, match="'clean'.*expected 'noise<level>'"):
        study_view.noise_levels({"clean": 0})


def test_answer_markdown_rows_hold_the_summary_values():
    from dexjax.analysis import study_view

    rate = lambda d, s: {"final_dist_m": {"mean": d}, "success": {"rate": s}}
    summary = {**SUMMARY, "rates": {h: {n: {e: rate(0.01 * k + 0.001 * int(e), 0.25 * k)
                                            for e in ("5", "10")}
                                        for n in ("noise0", "noise1")}
                                    for k, h in ((1, "latent"), (2, "direct"))}}
    lines = study_view.answer_markdown(summary).splitlines()
    assert len(lines) == 4 and [ln.split(" | ")[0] for ln in lines[2:]] == ["| 5", "| 10"]
    cells = lines[3].split(" | ")  # epoch 10: latent 2.0 cm, 25%; direct 3.0 cm, 50%
    assert cells[1] == "2.0 / 2.0 (25%)" and cells[2] == "3.0 / 3.0 (50%)"
    assert cells[3] == "+25 [+10, +40]"
    assert cells[4] == "2.0 [1.0, 3.0] / 4.0 [3.0, 6.0] / -2.0 [-3.0, -1.0]"
    assert cells[5] == "latent |"  # with noise, only the latent head reached accuracy (at 10)
