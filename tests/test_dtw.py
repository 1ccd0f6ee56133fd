"""DTW against a brute-force enumeration of every monotone path, and demo alignment: the
length-normalised medoid, the strictly increasing time map, and no aligned jump larger than the
largest raw one."""

import warnings

import numpy as np
import pytest

from dexjax.data.dtw import align_to_reference, band_mask, dtw, resample_at, time_map


def _all_paths(ta, tb):
    def rec(i, j):
        if (i, j) == (ta - 1, tb - 1):
            yield [(i, j)]
            return
        for di, dj in ((1, 0), (0, 1), (1, 1)):
            if i + di < ta and j + dj < tb:
                for rest in rec(i + di, j + dj):
                    yield [(i, j)] + rest
    yield from rec(0, 0)


def _brute(a, b, mask=None):
    a, b = a.reshape(len(a), -1), b.reshape(len(b), -1)
    best, best_path = np.inf, None
    for p in _all_paths(len(a), len(b)):
        if mask is not None and not all(mask[i, j] for i, j in p):
            continue
        c = sum(np.linalg.norm(a[i] - b[j]) for i, j in p)
        if c < best:
            best, best_path = c, p
    return best, best_path


@pytest.mark.parametrize("ta,tb", [(1, 1), (1, 4), (3, 3), (4, 6), (6, 4), (5, 5)])
def test_dtw_equals_brute_force(ta, tb):
    rng = np.random.default_rng(ta * 10 + tb)
    for _ in range(3):
        a, b = rng.normal(size=(ta, 2)), rng.normal(size=(tb, 2))
        cost, path = dtw(a, b)
        ref, _ = _brute(a, b)
        assert cost == pytest.approx(ref, rel=1e-9, abs=1e-12)
        # the path returned is monotone, starts and ends at the corners, and costs what it says
        assert tuple(path[0]) == (0, 0) and tuple(path[-1]) == (ta - 1, tb - 1)
        steps = np.diff(path, axis=0)
        assert np.all((steps >= 0) & (steps <= 1)) and np.all(steps.sum(1) >= 1)
        assert sum(np.linalg.norm(a[i] - b[j]) for i, j in path) == pytest.approx(cost)


@pytest.mark.parametrize("band", [0, 1, 2])
def test_dtw_band_equals_brute_force_restricted_to_the_band(band):
    rng = np.random.default_rng(band)
    a, b = rng.normal(size=(6, 1)), rng.normal(size=(5, 1))
    mask = band_mask(6, 5, band)
    cost, path = dtw(a, b, band=band)
    assert cost == pytest.approx(_brute(a, b, mask)[0])
    assert all(mask[i, j] for i, j in path)
    assert cost >= dtw(a, b)[0] - 1e-12


def test_dtw_recovers_a_known_time_warp():
    t = np.linspace(0, 1, 60)
    ref = np.sin(2 * np.pi * t)[:, None]
    warped_t = t ** 1.5
    demo = np.sin(2 * np.pi * warped_t)[:, None]
    cost, path = dtw(demo, ref)
    assert cost < 0.2 * dtw(demo, ref[::-1])[0]
    with pytest.raises(ValueError, match="NaN"):
        dtw(np.array([[np.nan]]), ref)
    with pytest.raises(ValueError, match="features"):
        dtw(np.zeros((3, 2)), np.zeros((3, 3)))


def test_align_to_medoid_puts_every_demo_on_the_reference_time_base():
    demos, feats = [], []
    for k, p in enumerate((1.0, 1.3, 0.8, 1.1)):
        n = 40 + 5 * k
        tt = np.linspace(0, 1, n) ** p
        x = np.stack([np.sin(2 * np.pi * tt), np.cos(np.pi * tt)], axis=1)
        demos.append(x)
        feats.append(x)
    al = align_to_reference(demos, feats)
    pair = al.pairwise
    assert al.reference == int(np.argmin(pair.sum(1)))
    ref_len = len(demos[al.reference])
    for i, x in enumerate(al.aligned):
        assert x.shape == (ref_len, 2)
        # aligned demos are closer to the reference frame by frame than the raw resampled demos
        raw = np.stack([np.interp(np.linspace(0, 1, ref_len), np.linspace(0, 1, len(demos[i])),
                                  demos[i][:, c]) for c in range(2)], 1)
        ref = demos[al.reference]
        assert np.abs(x - ref).mean() <= np.abs(raw - ref).mean() + 1e-12
    fixed = align_to_reference(demos, reference=2)
    assert fixed.reference == 2 and fixed.pairwise is None
    with pytest.raises(ValueError, match="reference"):
        align_to_reference(demos, reference=9)



def _curve(u):
    """[T, 3] a smooth test trajectory at phases u in [0, 1]."""
    return np.stack([np.sin(2 * np.pi * u), np.cos(3 * np.pi * u), u ** 2], axis=1)


def _warped_demos(seed, n=8, noise=0.005):
    """Time-warped noisy copies of one curve: lengths 40-120 frames, warps u ** (0.6 to 1.6)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        t = int(rng.integers(40, 121))
        u = np.linspace(0, 1, t) ** rng.uniform(0.6, 1.6)
        out.append(_curve(u) + noise * rng.normal(size=(t, 3)))
    return out


def _demos_with_a_pause(seed=3):
    """Three demos of 60, 70, 80 frames and one of 110 that holds its pose for 40 frames."""
    rng = np.random.default_rng(seed)
    out = [_curve(np.linspace(0, 1, t)) + 0.003 * rng.normal(size=(t, 3)) for t in (60, 70, 80)]
    u = np.linspace(0, 1, 70)
    u = np.concatenate([u[:35], np.full(40, u[35]), u[35:]])
    out.append(_curve(u) + 0.003 * rng.normal(size=(len(u), 3)))
    return out


def _max_steps(x):
    return np.abs(np.diff(np.asarray(x).reshape(len(x), -1), axis=0)).max(0)


def test_medoid_uses_length_normalised_costs_and_picks_the_median_length():
    # noisy copies of one curve at different (uniform) speeds: DTW costs are mostly noise summed
    # over the path, whose length is at least the longer demo's, so raw sums favour short demos
    lengths = [25, 30, 35, 60, 90, 100, 110]
    for seed in range(3):
        rng = np.random.default_rng(seed)
        demos = [_curve(np.linspace(0, 1, t)) + 0.1 * rng.normal(size=(t, 3)) for t in lengths]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the noise makes the longest demos "full speed"
            al = align_to_reference(demos)
        raw = np.array([[dtw(a, b)[0] for b in demos] for a in demos])
        assert lengths[int(np.argmin(raw.sum(1)))] in (30, 35)  # the old rule: a short demo
        assert lengths[al.reference] == 60  # the median length
        norm = np.array([[len(a) + len(b) for b in demos] for a in demos])
        np.testing.assert_allclose(al.pairwise, np.where(np.eye(7, dtype=bool), 0, raw / norm),
                                   rtol=1e-12, atol=1e-12)
        assert al.reference == int(np.argmin(al.pairwise.sum(1)))
        assert al.costs[al.reference] == 0
        for i, d in enumerate(demos):
            if i != al.reference:
                assert al.costs[i] == pytest.approx(raw[i, al.reference])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_time_map_is_strictly_increasing_with_fixed_endpoints(seed):
    demos = _warped_demos(seed) + _demos_with_a_pause(seed)
    for i in range(1, len(demos)):
        path = dtw(demos[i], demos[0])[1]
        for speed in (None, np.linspace(0, 1, len(demos[i]) - 1)):
            tau = time_map(path, len(demos[i]), len(demos[0]), speed)
            assert tau.shape == (len(demos[0]),)
            assert tau[0] == 0.0 and tau[-1] == len(demos[i]) - 1
            steps = np.diff(tau)
            assert steps.min() >= 0.05 - 1e-12  # min_slope
            assert steps.max() <= 20.0 + 1e-9  # max_slope (feasible: the speeds are <= 1)
    al = align_to_reference(demos)
    for i, tau in enumerate(al.time_maps):
        assert tau[0] == 0 and tau[-1] == len(demos[i]) - 1 and np.all(np.diff(tau) > 0)
        np.testing.assert_allclose(al.aligned[i], resample_at(demos[i], tau), atol=1e-12)


def warp_to_reference(x: np.ndarray, path: np.ndarray, ref_len: int) -> np.ndarray:
    """Put series x on the reference time base along a DTW path (x is the path's first index,
    the reference its second): frame j = mean of the x frames matched to j. x: [T, ...] ->
    [ref_len, ...].

    The old method, kept here as the comparison: ``align_to_reference`` uses ``time_map`` +
    ``resample_at``, because a path's horizontal and vertical runs make this mean hold still and
    then jump.
    """
    x = np.asarray(x, dtype=np.float64)
    flat = x.reshape(x.shape[0], -1)
    sums = np.zeros((ref_len, flat.shape[1]))
    np.add.at(sums, path[:, 1], flat[path[:, 0]])
    counts = np.bincount(path[:, 1], minlength=ref_len)
    return (sums / counts[:, None]).reshape((ref_len,) + x.shape[1:])


def _check_jumps(demos, reference):
    raw_max = np.max([_max_steps(d) for d in demos], axis=0)  # pooled over demos, per channel
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # these cases are feasible: no warning
        al = align_to_reference(demos, reference=reference)
    np.testing.assert_allclose(al.max_step, raw_max)
    ratio = np.max([_max_steps(x) / raw_max for x in al.aligned])
    path_mean = [warp_to_reference(d, p, len(demos[al.reference]))
                 for d, p in zip(demos, al.paths)]
    old_ratio = np.max([_max_steps(x) / raw_max for x in path_mean])
    return al, ratio, old_ratio


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_aligned_jumps_never_exceed_the_largest_raw_jump(seed):
    demos = _warped_demos(seed)
    al, ratio, _ = _check_jumps(demos, "medoid")
    assert ratio <= 1.0 + 1e-9
    for i, x in enumerate(al.aligned):  # and the alignment still aligns
        ref = demos[al.reference]
        uniform = resample_at(demos[i], np.linspace(0, len(demos[i]) - 1, len(ref)))
        assert np.abs(x - ref).mean() <= np.abs(uniform - ref).mean() + 1e-12


@pytest.mark.parametrize("reference", ["medoid", 1, 2, 3])
def test_aligned_jumps_stay_within_the_raw_ones_with_a_pause(reference):
    demos = _demos_with_a_pause()
    al, ratio, old_ratio = _check_jumps(demos, reference)
    assert ratio <= 1.0 + 1e-9
    if reference == 3:  # onto the paused demo, the path mean jumps past the raw maximum
        assert old_ratio > 1.05
    ref = demos[al.reference]
    for i, x in enumerate(al.aligned):
        assert np.abs(x - ref).mean() < 0.03  # curve units (amplitude 1)


def test_a_demo_too_long_for_the_reference_warns_and_keeps_the_stated_bound():
    # demo 1 goes there and back at the reference's speed: 78 full-speed steps into 39 frames
    ref = _curve(np.linspace(0, 1, 40))
    back = np.concatenate([ref, ref[-2::-1]])
    with pytest.warns(UserWarning, match="demo 1"):
        al = align_to_reference([ref, back], reference=0)
    raw_max = np.max([_max_steps(d) for d in (ref, back)], axis=0)
    speed = np.max(np.abs(np.diff(back, axis=0)) / raw_max, axis=1)
    bound = np.clip(speed, 1 / 20, 1).sum() / (len(ref) - 1)  # L / (T_ref - 1)
    assert bound > 1.5
    assert 1 < np.max(_max_steps(al.aligned[1]) / raw_max) <= bound + 1e-9
    assert np.all(np.diff(al.time_maps[1]) > 0)


def test_aligning_a_sequence_to_itself_is_the_identity():
    x = _curve(np.linspace(0, 1, 70) ** 1.3)
    for reference in (0, "medoid"):
        al = align_to_reference([x, x.copy()], reference=reference)
        np.testing.assert_allclose(al.aligned[1 - al.reference], x, atol=1e-9, rtol=0)
        np.testing.assert_allclose(al.time_maps[1 - al.reference], np.arange(70), atol=1e-9)
    path = np.stack([np.arange(50)] * 2, 1)
    for speed in (None, np.random.default_rng(0).uniform(0, 1, 49)):
        np.testing.assert_allclose(time_map(path, 50, 50, speed), np.arange(50), atol=1e-9)


@pytest.mark.parametrize("ref_len,demo_len", [(60, 90), (90, 60), (80, 100)])
def test_a_known_linear_time_warp_is_recovered(ref_len, demo_len):
    ref = _curve(np.linspace(0, 1, ref_len))
    demo = _curve(np.linspace(0, 1, demo_len))  # demo time = (demo_len-1)/(ref_len-1) * ref time
    al = align_to_reference([ref, demo], reference=0)
    truth = np.arange(ref_len) * (demo_len - 1) / (ref_len - 1)
    assert np.abs(al.time_maps[1] - truth).max() < 0.6  # frames
    assert np.abs(al.aligned[1] - ref).max() < 0.04  # curve units (amplitude 1)


def test_align_rejects_bad_input_naming_the_bad_value():
    x = _curve(np.linspace(0, 1, 20))
    with pytest.raises(ValueError, match="no sequences"):
        align_to_reference([])
    with pytest.raises(ValueError, match="demo 1 has NaN"):
        align_to_reference([x, np.where(np.arange(20)[:, None] == 3, np.nan, x)])
    with pytest.raises(ValueError, match=r"features\[1\] has 2 channels"):
        align_to_reference([x, x], [x, x[:, :2]])
    with pytest.raises(ValueError, match="demo 1 has frames of shape"):
        align_to_reference([x, x[:, :2]])
    with pytest.raises(ValueError, match=r"features\[0\] has NaN"):
        align_to_reference([x, x], [np.full_like(x, np.nan), x])
    with pytest.raises(ValueError, match="demo 0: 20 frames but 19"):
        align_to_reference([x, x], [x[:19], x])
    path = np.stack([np.arange(20)] * 2, 1)
    with pytest.raises(ValueError, match="min_slope is 0"):
        time_map(path, 20, 20, min_slope=0)
    with pytest.raises(ValueError, match="max_slope is 0.5"):
        time_map(path, 20, 20, max_slope=0.5)
    with pytest.raises(ValueError, match="path runs from"):
        time_map(path, 21, 20)
    with pytest.raises(ValueError, match="speed has shape"):
        time_map(path, 20, 20, speed=np.full(19, 2.0))
