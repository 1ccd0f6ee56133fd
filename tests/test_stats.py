"""dexjax.stats against independent references: Wilson against scipy, the two-level bootstrap
against a loop written here, the exact bootstrap distribution and scipy (one seed), analytic
paired cases, hand-built epochs-to-accuracy, and a study summary against numpy on synthetic rows."""

import itertools
import math

import numpy as np
import pytest
import scipy.stats

from dexjax import schema as S
from dexjax.stats import (
    bootstrap_interval,
    epochs_to_accuracy,
    finite_pairs,
    paired_difference,
    paired_reduction,
    rate,
    relative_reduction,
    seed_bootstrap,
    seed_level_aggregate,
    study_summary,
    wilson,
)

# ---------------------------------------------------------------- rates


@pytest.mark.parametrize("k,n,confidence", [(0, 8, 0.95), (8, 8, 0.95), (3, 8, 0.95), (1, 1, 0.95),
                                            (0, 1, 0.9), (17, 40, 0.9), (250, 1000, 0.99)])
def test_wilson_matches_scipy(k, n, confidence):
    ref = scipy.stats.binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    r, lo, hi = wilson(k, n, confidence)
    assert r == k / n
    np.testing.assert_allclose([lo, hi], [ref.low, ref.high], rtol=1e-12, atol=1e-15)
    assert lo <= r <= hi and (k > 0 or (lo == 0 and hi > 0)) and (k < n or (hi == 1 and lo < 1))


def test_wilson_edges():
    assert all(math.isnan(v) for v in wilson(0, 0))
    with pytest.raises(ValueError, match="k=9, n=8"):
        wilson(9, 8)


def test_rate_counts_a_nan_episode_as_a_failure():
    got = rate([True, True, True, False, True], [False, False, False, False, True])
    ref = scipy.stats.binomtest(3, 5).proportion_ci(method="wilson")
    assert (got["rate"], got["n"], got["nan"]) == (3 / 5, 5, 1)
    np.testing.assert_allclose([got["lo"], got["hi"]], [ref.low, ref.high], rtol=1e-12)


# ---------------------------------------------------------------- the two-level bootstrap


def _loop_two_level(groups, resamples, seed):
    """The two-level bootstrap of the mean written as loops: seeds with replacement, then the
    episodes of each drawn seed with replacement, the mean of the pooled draw."""
    rng = np.random.default_rng(seed)
    means = []
    for _ in range(resamples):
        drawn = [groups[rng.integers(len(groups))] for _ in groups]
        means.append(np.mean(np.concatenate([g[rng.integers(0, g.size, g.size)] for g in drawn])))
    return np.quantile(means, [0.025, 0.975])


def test_seed_bootstrap_against_a_loop_ragged_seeds():
    rng = np.random.default_rng(1)
    groups = [rng.normal(mu, 0.01, k) for mu, k in ((0.02, 5), (0.05, 9), (0.03, 3), (0.04, 12))]
    est, lo, hi = seed_bootstrap(groups, n_resamples=6000, seed=2)
    ref = _loop_two_level(groups, 6000, seed=7)
    assert est == pytest.approx(np.concatenate(groups).mean())
    np.testing.assert_allclose([lo, hi], ref, atol=0.08 * (ref[1] - ref[0]))


def exact_bootstrap_quantiles(x, q):
    """Every one of the n^n equally likely resamples: the exact bootstrap distribution of the
    mean, and its quantiles (the limit of the Monte-Carlo percentile bootstrap)."""
    n = len(x)
    means = np.array(
        [np.mean([x[i] for i in idx]) for idx in itertools.product(range(n), repeat=n)]
    )
    return np.quantile(means, q)


def test_one_seed_is_the_episode_bootstrap_brute_force():
    x = np.array([0.3, 1.1, 0.2, 2.5, 0.9, 0.4])
    exact = exact_bootstrap_quantiles(x, [0.025, 0.975])
    mean, lo, hi = seed_bootstrap([x], n_resamples=200_000, seed=1)
    assert mean == pytest.approx(x.mean())
    np.testing.assert_allclose([lo, hi], exact, atol=0.02)


def test_one_seed_is_the_episode_bootstrap_scipy():
    x = np.random.default_rng(0).exponential(0.05, size=200)
    ref = scipy.stats.bootstrap(
        (x,), np.mean, confidence_level=0.9, n_resamples=20_000, method="percentile", random_state=0
    ).confidence_interval
    _, lo, hi = seed_bootstrap([x], confidence=0.9, n_resamples=20_000, seed=0)
    se = x.std() / math.sqrt(len(x))
    # two Monte-Carlo estimates of one interval: each quantile has an error of ~0.015 se
    np.testing.assert_allclose([lo, hi], [ref.low, ref.high], atol=0.1 * se)


def test_seed_bootstrap_edge_cases():
    assert all(math.isnan(v) for v in seed_bootstrap([]))
    assert all(math.isnan(v) for v in seed_bootstrap([[], []]))  # every episode NaN
    assert seed_bootstrap([[0.7]]) == (0.7, 0.7, 0.7)
    with pytest.raises(ValueError, match="NaN"):
        seed_bootstrap([[1.0, float("nan")]])
    with pytest.raises(ValueError, match="confidence"):
        seed_bootstrap([[1.0, 2.0]], confidence=1.5)


def test_seed_level_is_wider_when_seeds_differ_and_agrees_when_they_do_not():
    rng = np.random.default_rng(3)
    spread = [rng.normal(mu, 0.001, 40) for mu in (0.01, 0.02, 0.03, 0.04, 0.05)]
    _, lo, hi = seed_bootstrap(spread, n_resamples=4000, seed=0)
    plo, phi = bootstrap_interval(np.concatenate(spread), n_resamples=4000, seed=0)
    assert hi - lo > 2 * (phi - plo)
    same = [rng.exponential(0.03, 40)] * 5
    _, lo, hi = seed_bootstrap(same, n_resamples=4000, seed=0)
    plo, phi = bootstrap_interval(np.concatenate(same), n_resamples=4000, seed=0)
    assert hi - lo == pytest.approx(phi - plo, rel=0.15)


# ---------------------------------------------------------------- pairs


def test_paired_reduction_collapses_on_an_exact_ratio_and_drops_nan_pairs():
    b = np.random.default_rng(4).uniform(0.02, 0.1, (3, 8))
    red, lo, hi = paired_reduction(0.5 * b, b)
    np.testing.assert_allclose([red, lo, hi], 0.5, rtol=1e-12)
    a = 0.3 * b * np.random.default_rng(8).uniform(0.5, 1.5, b.shape)
    a[0, 2], b[1, 5] = np.nan, np.nan
    (ka, _), left_out = finite_pairs(a, b)
    assert left_out == 2 and [g.size for g in ka] == [7, 7, 8]
    keep = np.isfinite(a) & np.isfinite(b)
    red, lo, hi = paired_reduction(a, b)
    assert red == pytest.approx(1 - a[keep].mean() / b[keep].mean())
    assert lo < red < hi
    ra, rb = np.r_[a[0, :2], a[2]], np.r_[b[0, :2], b[2]]  # seed 0: its first 3 episodes
    ragged = paired_reduction([a[0, :3], a[2]], [b[0, :3], b[2]])
    assert ragged[0] == pytest.approx(1 - ra.mean() / rb.mean()) and ragged[1] < ragged[2]


def test_paired_is_narrower_than_unpaired_when_pairs_correlate():
    rng = np.random.default_rng(5)
    b = rng.lognormal(np.log(0.05), 0.8, 60)  # episode difficulty spreads widely
    a = 0.3 * b * rng.normal(1.0, 0.03, 60)  # and the other head follows it
    red, lo, hi = paired_reduction([a], [b], n_resamples=4000)
    unpaired = relative_reduction(a, b, n_resamples=4000)
    assert lo <= red <= hi
    assert hi - lo < 0.25 * (unpaired[S.CI_HI] - unpaired[S.CI_LO])


def test_paired_difference():
    b = np.random.default_rng(6).uniform(0.0, 0.1, (3, 8))
    np.testing.assert_allclose(paired_difference(b + 0.01, b), 0.01, rtol=1e-9)
    a = b + np.random.default_rng(7).normal(0.02, 0.01, b.shape)
    a[2, 0] = np.nan
    d, lo, hi = paired_difference(a, b)
    assert d == pytest.approx(np.nanmean(a - b)) and lo < d < hi


# ---------------------------------------------------------------- epochs to accuracy


def test_epochs_to_accuracy_hand_built():
    latent = [(10, 100, 3200, 0.05), (20, 200, 6400, 0.0215), (30, 300, 9600, 0.02)]
    direct = [(10, 100, 3200, 0.08), (20, 200, 6400, float("nan")), (30, 300, 9600, 0.03),
              (40, 400, 12800, 0.0219)]
    got = epochs_to_accuracy({"latent": latent, "direct": direct})  # best 0.02: within 0.022
    assert got["latent"] == {"epoch": 20, "steps": 200, "samples": 6400}
    assert got["direct"] == {"epoch": 40, "steps": 400, "samples": 12800}
    assert got["ratio"] == 0.5
    never = epochs_to_accuracy({"latent": latent, "direct": direct[:3]})
    assert never["direct"] is None and never["ratio"] is None
    assert epochs_to_accuracy({"latent": latent, "direct": direct}, tolerance=0.0)["latent"][
        "epoch"] == 30
    with pytest.raises(ValueError, match="direct"):
        epochs_to_accuracy({"latent": latent})


# ---------------------------------------------------------------- tables


EPOCHS, SEEDS, K = (10, 20, 30), (0, 1, 2), 8
BASE = {"latent": {10: 0.02, 20: 0.02, 30: 0.02}, "direct": {10: 0.08, 20: 0.05, 30: 0.021}}


def _rows():
    """2 heads x 3 seeds x 2 noise levels x 3 epochs x 8 episodes; per (head, noise, epoch) the
    seed means equal BASE (x 1.5 for direct, x 1.1 for latent at noise 1): seed offsets and the
    episode pattern have mean 0. One NaN episode: latent, noise 1, epoch 30, seed 0, episode 3."""
    pattern = np.linspace(-0.05, 0.05, K)
    rows = []
    for head, noise, epoch, seed, ep in itertools.product(BASE, (0.0, 1.0), EPOCHS, SEEDS,
                                                          range(K)):
        scale = 1.0 if noise == 0 else (1.1 if head == "latent" else 1.5)
        d = BASE[head][epoch] * scale * (1 + 0.1 * (seed - 1) + pattern[ep])
        nan = (head, noise, epoch, seed, ep) == ("latent", 1.0, 30, 0, 3)
        rows.append({S.HEAD: head, S.TRAIN_SEED: seed, S.EPOCH: epoch, S.NOISE: noise,
                     S.EPISODE: ep, S.FINAL_DIST: math.nan if nan else d, S.NAN: nan,
                     S.SUCCESS: bool(d < 0.03) and not nan, S.LIFTED: ep % 2 == 0,
                     S.STEPS: 7 * epoch, S.SAMPLES: 7 * 64 * epoch, S.METHOD: "default"})
    return rows


def _select(rows, head, noise, epoch):
    return [r for r in rows if (r[S.HEAD], r[S.NOISE], r[S.EPOCH]) == (head, noise, epoch)]


def test_study_summary_structure_and_values():
    rows = _rows()
    s = study_summary(rows, n_resamples=300)
    assert set(s) == {"reduction", "noise_increase", "epochs_to_accuracy", "ci", "nan_episodes",
                      "rates", "stability"}
    assert s["ci"] == "seed-level two-level bootstrap, 3 seeds"
    entry = {"mean", "lo", "hi", "seeds", "episodes", "left_out"}
    assert set(s["reduction"]) == {"noise0", "noise1"}
    for n in ("noise0", "noise1"):
        assert set(s["reduction"][n]) == {"10", "20", "30"}
        assert all(set(v) == entry for v in s["reduction"][n].values())
    red = s["reduction"]["noise1"]["30"]
    assert (red["seeds"], red["episodes"], red["left_out"]) == (3, 23, 1)
    lat, dire = (np.array([r[S.FINAL_DIST] for r in _select(rows, h, 1.0, 30)]) for h in BASE)
    keep = np.isfinite(lat)
    assert red["mean"] == pytest.approx(1 - lat[keep].mean() / dire[keep].mean())
    assert red["lo"] <= red["mean"] <= red["hi"]
    assert s["reduction"]["noise0"]["10"]["mean"] == pytest.approx(0.75)
    assert set(s["noise_increase"]) == {"latent", "direct", "latent_minus_direct"}
    inc = s["noise_increase"]["direct"]["20"]
    assert inc["mean"] == pytest.approx(0.5 * 0.05) and inc["episodes"] == 24
    diff = s["noise_increase"]["latent_minus_direct"]["10"]
    assert diff["mean"] == pytest.approx(0.1 * 0.02 - 0.5 * 0.08)
    assert s["noise_increase"]["latent_minus_direct"]["30"]["left_out"] == 1
    # seed means: latent 0.02 throughout, direct 0.021 at 30 (within 10 % of 0.02)
    e2a = s["epochs_to_accuracy"]["noise0"]
    assert e2a["latent"] == {"epoch": 10, "steps": 70, "samples": 4480}
    assert e2a["direct"]["epoch"] == 30 and e2a["ratio"] == pytest.approx(1 / 3)
    assert s["epochs_to_accuracy"]["noise1"]["direct"] is None  # 1.5 x 0.021 vs best 0.022
    assert s["nan_episodes"] == {"latent": {"noise0": 0, "noise1": 1},
                                 "direct": {"noise0": 0, "noise1": 0}}
    cell = s["rates"]["latent"]["noise1"]["30"]
    succ = sum(r[S.SUCCESS] for r in _select(rows, "latent", 1.0, 30))
    assert (cell[S.SUCCESS]["rate"], cell[S.SUCCESS]["n"], cell[S.SUCCESS]["nan"]) == (
        succ / 24, 24, 1)
    assert cell[S.LIFTED]["rate"] == 0.5  # the NaN episode 3 was not lifted anyway
    assert cell[S.FINAL_DIST]["mean"] == pytest.approx(np.nanmean(lat))
    assert cell[S.FINAL_DIST]["episodes"] == 23
    assert study_summary([r for r in rows if r[S.NOISE] == 0], n_resamples=50)[
        "noise_increase"] == {}


def test_study_summary_names_what_is_wrong():
    rows = _rows()
    bad = [dict(r) for r in rows]
    del bad[5][S.STEPS]
    with pytest.raises(ValueError, match="row 5 has no column.*'steps'"):
        study_summary(bad, n_resamples=10)
    with pytest.raises(ValueError, match="unpaired"):
        study_summary(rows[:-1], n_resamples=10)
    with pytest.raises(ValueError, match="method"):
        study_summary(rows + [{**rows[0], S.METHOD: "paper", S.EPISODE: 99}], n_resamples=10)
    with pytest.raises(ValueError, match="'other'"):
        study_summary(rows + [{**rows[0], S.HEAD: "other"}], n_resamples=10)
    with pytest.raises(ValueError, match="repeats"):
        study_summary(rows + [rows[0]], n_resamples=10)


def test_seed_level_aggregate_seed_interval_and_wilson_rates():
    rows = _rows()
    sub = _select(rows, "latent", 1.0, 30)
    (row,) = seed_level_aggregate(sub, (S.HEAD,), n_resamples=500, seed=3)
    groups = [np.array([r[S.FINAL_DIST] for r in sub if r[S.TRAIN_SEED] == s and not r[S.NAN]])
              for s in SEEDS]
    assert (row[S.FINAL_DIST], row[S.FINAL_DIST_LO], row[S.FINAL_DIST_HI]) == seed_bootstrap(
        groups, n_resamples=500, seed=3)
    assert (row[S.EPISODES], row[S.NAN_EPISODES]) == (24, 1)
    k = sum(r[S.SUCCESS] for r in sub)
    ref = scipy.stats.binomtest(k, 24).proportion_ci(method="wilson")
    np.testing.assert_allclose([row[S.SUCCESS_RATE], row[S.SUCCESS_RATE_LO],
                                row[S.SUCCESS_RATE_HI]], [k / 24, ref.low, ref.high], rtol=1e-12)
    assert list(row)[1:] == list(S.AGGREGATE_COLUMNS)
    one_seed = [{c: v for c, v in r.items() if c != S.TRAIN_SEED} for r in sub]
    (plain,) = seed_level_aggregate(one_seed, (S.HEAD,), n_resamples=500, seed=3)
    finite = np.array([r[S.FINAL_DIST] for r in sub if not r[S.NAN]])
    assert (plain[S.FINAL_DIST_LO], plain[S.FINAL_DIST_HI]) == bootstrap_interval(
        finite, n_resamples=500, seed=3)


def test_stability_on_a_hand_computed_swing():
    from dexjax.stats import stability

    # two seeds, three evaluations; seed means of distance: seed 0 0.1, 0.3, 0.2; seed 1 0.2,
    # 0.2, 0.2 -> jumps |0.2|, |0.1|, 0, 0: mean 0.075; curve 0.15, 0.25, 0.2: best at 0, worst
    # after it 0.25 / 0.15
    dist = [[np.array([0.1, 0.1]), np.array([0.2, 0.2])],
            [np.array([0.2, 0.4, np.nan]), np.array([0.2])],
            [np.array([0.2]), np.array([0.1, 0.3])]]
    success = [[np.array([1.0, 1.0]), np.array([0.0, 0.0])],
               [np.array([0.0, 0.0, 0.0]), np.array([0.0])],
               [np.array([1.0]), np.array([1.0, 0.0])]]
    got = stability(dist, success)
    assert got["final_dist_jump"] == pytest.approx(0.075)
    assert got["success_jump"] == pytest.approx((1 + 1 + 0 + 0.5) / 4)
    assert got["worst_after_best"] == pytest.approx(0.25 / 0.15)
    assert np.isnan(stability(dist[:1], success[:1])["worst_after_best"])
