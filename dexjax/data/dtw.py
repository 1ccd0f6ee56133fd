"""Dynamic Time Warping: the alignment of demonstrations in phase and speed (FACTS.md 1).

``dtw(a, b)`` finds the monotone path through the T_a x T_b grid, from (0, 0) to
(T_a - 1, T_b - 1) with steps (1, 0), (0, 1) and (1, 1), that minimises the sum of Euclidean
distances ||a_i - b_j|| over the cells it visits. The dynamic programme is filled one
anti-diagonal at a time (vectorised numpy: T_a + T_b - 1 steps of array operations).

A Sakoe-Chiba band of half-width ``band`` frames allows only cells with
|i - j * (T_a - 1) / (T_b - 1)| <= band (the diagonal of a non-square grid).

``align_to_reference`` warps every demo onto the time base of a reference demo. The default
reference is the medoid: the demo whose summed *length-normalised* DTW cost, cost / (T_a + T_b),
to all the others is smallest (a real, typical demo, not an average of misaligned ones; a raw
summed cost grows with the path length and so favours short demos).

A warped demo is not a mean of the frames along the DTW path (a path's long horizontal and
vertical runs make such a mean hold still and then jump). Instead ``time_map`` turns the path
into a smooth, strictly increasing map tau: reference frame j -> fractional demo time tau_j,
with tau_0 = 0 and tau_{T_ref-1} = T_demo - 1, and the demo is linearly interpolated at tau
(``resample_at``). The map's steps are limited so that no aligned frame-to-frame change of any
channel is larger than the largest raw frame-to-frame change of that channel over all demos
(see ``time_map`` for the bound and when it cannot be met).

Shape letters: T_a, T_b frames, D features, K path length, C channels of a warped sequence.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np


def _as_2d(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] < 1:
        raise ValueError(f"{name} has shape {x.shape}; expected [T, D] with T >= 1")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} has NaN or infinite values; DTW needs finite features")
    return x


def band_mask(ta: int, tb: int, band: int | None) -> np.ndarray:
    """[T_a, T_b] bool: cells allowed by a Sakoe-Chiba band (None: all cells).

    A cell (i, j) is allowed when its distance from the straight diagonal between (0, 0) and
    (T_a - 1, T_b - 1), measured in frames of the longer series, is at most ``band``. The band is
    widened to at least ceil(longer / shorter) frames so that a monotone path always exists.
    """
    if band is None:
        return np.ones((ta, tb), bool)
    if band < 0:
        raise ValueError(f"band is {band}; expected a half-width >= 0 frames or None")
    long_, short = max(ta - 1, tb - 1), max(min(ta - 1, tb - 1), 1)
    width = max(float(band), float(np.ceil(long_ / short)))
    u = np.arange(ta)[:, None] / max(ta - 1, 1)
    v = np.arange(tb)[None, :] / max(tb - 1, 1)
    return np.abs(u - v) * long_ <= width + 1e-9


def accumulated_cost(cost: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """The DTW cumulative cost table.

    Args:
        cost: [T_a, T_b] local costs.
        mask: optional [T_a, T_b] bool of allowed cells.

    Returns:
        [T_a, T_b] table; acc[i, j] = cost of the best path from (0, 0) to (i, j) (inf if none).
    """
    ta, tb = cost.shape
    c = np.where(mask, cost, np.inf) if mask is not None else cost
    acc = np.full((ta + 1, tb + 1), np.inf)  # padded: acc[i + 1, j + 1] is cell (i, j)
    acc[0, 0] = 0.0
    for k in range(ta + tb - 1):  # anti-diagonal i + j = k
        i = np.arange(max(0, k - tb + 1), min(k, ta - 1) + 1)
        j = k - i
        best = np.minimum(np.minimum(acc[i, j], acc[i, j + 1]), acc[i + 1, j])
        acc[i + 1, j + 1] = c[i, j] + best
    return acc[1:, 1:]


def backtrack(acc: np.ndarray) -> np.ndarray:
    """The optimal path [K, 2] (i, j), from (0, 0) to the last cell, from a cumulative table."""
    i, j = acc.shape[0] - 1, acc.shape[1] - 1
    path = [(i, j)]
    while i > 0 or j > 0:
        cands = []
        if i > 0 and j > 0:
            cands.append((acc[i - 1, j - 1], i - 1, j - 1))
        if i > 0:
            cands.append((acc[i - 1, j], i - 1, j))
        if j > 0:
            cands.append((acc[i, j - 1], i, j - 1))
        _, i, j = min(cands, key=lambda c: c[0])
        path.append((i, j))
    return np.asarray(path[::-1], dtype=np.int64)


def dtw(a: np.ndarray, b: np.ndarray, band: int | None = None) -> tuple[float, np.ndarray]:
    """DTW between two series.

    Args:
        a: [T_a, D] (or [T_a]) features.
        b: [T_b, D] (or [T_b]) features.
        band: Sakoe-Chiba half-width in frames, or None for no constraint.

    Returns:
        (cost, path): the summed Euclidean distance along the best path, and the path [K, 2]
        of (index into a, index into b) pairs.
    """
    a, b = _as_2d(a, "a"), _as_2d(b, "b")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"a has {a.shape[1]} features and b has {b.shape[1]}; expected equal")
    cost = np.sqrt(np.maximum(
        np.sum(a * a, 1)[:, None] + np.sum(b * b, 1)[None, :] - 2.0 * a @ b.T, 0.0))
    mask = band_mask(len(a), len(b), band)
    acc = accumulated_cost(cost, mask)
    if not np.isfinite(acc[-1, -1]):
        raise ValueError(f"no path within band={band} for lengths {len(a)} and {len(b)}")
    return float(acc[-1, -1]), backtrack(acc)


def _smooth_shrink(r: np.ndarray, half: int) -> np.ndarray:
    """Centred moving average of half-width ``half``; near the ends the window shrinks
    symmetrically (so the end values stay and a straight line is left unchanged)."""
    n = len(r)
    h = np.minimum(np.minimum(np.arange(n), n - 1 - np.arange(n)), half)
    c = np.concatenate([[0.0], np.cumsum(r)])
    j = np.arange(n)
    return (c[j + h + 1] - c[j - h]) / (2 * h + 1)


def _fit_steps(g: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """A sequence v close to g: [T] with v_0 = g_0, v_{T-1} = g_{T-1} and every step in
    [lo, hi] (needs (T - 1) lo <= g_{T-1} - g_0 <= (T - 1) hi): the mean of a forward and a
    backward pass that each follow g as closely as the step limits and the end allow (a convex
    combination of two such sequences is one too). A jump in g is spread over its neighbours only,
    so the rest of the map is left where g put it."""
    n, g0, total = len(g), g[0], g[-1] - g[0]
    j = np.arange(n)
    low = g0 + np.maximum(j * lo, total - (n - 1 - j) * hi)  # reachable from both ends
    high = g0 + np.minimum(j * hi, total - (n - 1 - j) * lo)
    fwd, bwd = np.empty(n), np.empty(n)
    fwd[0], bwd[-1] = g[0], g[-1]
    for k in range(1, n):
        fwd[k] = min(max(g[k], fwd[k - 1] + lo, low[k]), fwd[k - 1] + hi, high[k])
        m = n - 1 - k
        bwd[m] = min(max(g[m], bwd[m + 1] - hi, low[m]), bwd[m + 1] - lo, high[m])
    return 0.5 * (fwd + bwd)


def step_speed(x: np.ndarray, max_step: np.ndarray) -> np.ndarray:
    """Per-step speed of a sequence relative to per-channel step limits.

    Args:
        x: [T, ...] sequence (channels = the trailing dimensions, flattened).
        max_step: [C] largest allowed frame-to-frame change per channel (units of x); channels
            with 0 are ignored.

    Returns:
        [T - 1] speed_k = max_c |x[k + 1, c] - x[k, c]| / max_step[c], in [0, 1] when max_step
        is at least this sequence's own largest step per channel.
    """
    flat = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    step = np.abs(np.diff(flat, axis=0))
    m = np.asarray(max_step, dtype=np.float64)
    ok = m > 0
    if not np.any(ok) or len(flat) < 2:
        return np.zeros(max(len(flat) - 1, 0))
    return np.max(step[:, ok] / m[ok], axis=1)


def time_map(path: np.ndarray, src_len: int, ref_len: int, speed: np.ndarray | None = None,
             smooth: int = 2, min_slope: float = 0.05, max_slope: float = 20.0) -> np.ndarray:
    """A smooth, strictly increasing map from reference frames to fractional source times.

    1. raw map: r_j = mean source index the DTW path matches to reference frame j, with
       r_0 = 0 and r_{ref_len-1} = src_len - 1;
    2. smoothed by a centred moving average of half-width ``smooth`` reference frames
       (shrinking at the ends, so the endpoints stay and a straight map is left unchanged);
    3. put on a "motion clock" V of the source: V is piecewise linear in source time, V(0) = 0,
       with rate rate_k = clip(speed_k, 1/max_slope, 1) on source step k (1/max_slope everywhere
       when ``speed`` is None); L := V(src_len - 1). A held pose costs little clock, so a pause
       can be crossed quickly;
    4. its steps e_j = V(tau_{j+1}) - V(tau_j) kept in [lo, hi], lo = min(min_slope * max_k
       rate_k, L / (ref_len - 1)), hi = max(1, L / (ref_len - 1)), by ``_fit_steps`` (a forward
       and a backward pass, averaged: an excess is spread over the neighbouring frames only, so a
       DTW jump across a pause does not shift the rest of the map); then tau = V^{-1}(v).

    Guarantees (x linearly interpolated at tau):
    * tau_0 = 0, tau_{ref_len-1} = src_len - 1, and tau_{j+1} - tau_j >= lo / max_k rate_k > 0
      (= min_slope unless the source is too short for it);
    * tau_{j+1} - tau_j <= max_slope * hi (= max_slope when L <= ref_len - 1);
    * if |x[k+1, c] - x[k, c]| <= speed_k * M_c for all k (``step_speed`` with limits M), then
      every aligned step |x(tau_{j+1}) - x(tau_j)|_c <= M_c * (V(tau_{j+1}) - V(tau_j)) <= M_c hi,
      because x_c changes by at most M_c * speed_k <= M_c * rate_k per unit of source time on
      step k. So no aligned step exceeds M_c whenever L <= ref_len - 1, i.e. whenever the source
      holds no more full-speed frames of motion than the reference has steps. Otherwise (when no
      monotone map with these endpoints could meet M_c for a source moving at full speed) the
      steps are spread evenly on V and reach at most M_c * L / (ref_len - 1).

    Args:
        path: [K, 2] DTW path (source index, reference index), from (0, 0) to
            (src_len - 1, ref_len - 1).
        src_len, ref_len: frames of the source and the reference.
        speed: optional [src_len - 1] per-step speed in [0, 1] (``step_speed``).
        smooth: moving-average half-width in reference frames (0: none).
        min_slope: lower limit on the slope (source frames per reference frame), > 0.
        max_slope: upper limit on the slope, >= 1; a pause in the source (speed 0) is crossed at
            most this fast. With min_slope <= 1 / max_slope a diagonal path maps to tau_j = j.

    Returns:
        [ref_len] float64 tau, in source frames.
    """
    path = np.asarray(path)
    if path.ndim != 2 or path.shape[1] != 2 or len(path) == 0:
        raise ValueError(f"path has shape {path.shape}; expected [K, 2] with K >= 1")
    if tuple(path[0]) != (0, 0) or tuple(path[-1]) != (src_len - 1, ref_len - 1):
        raise ValueError(f"path runs from {tuple(path[0])} to {tuple(path[-1])}; expected (0, 0) "
                         f"to ({src_len - 1}, {ref_len - 1})")
    if not 0 < min_slope <= 1:
        raise ValueError(f"min_slope is {min_slope}; expected 0 < min_slope <= 1")
    if not max_slope >= 1:
        raise ValueError(f"max_slope is {max_slope}; expected >= 1")
    if smooth < 0:
        raise ValueError(f"smooth is {smooth}; expected a half-width >= 0 frames")
    if ref_len == 1 or src_len == 1:
        return np.zeros(ref_len) if src_len == 1 else np.zeros(1)
    if speed is None:
        rate = np.full(src_len - 1, 1.0 / max_slope)
    else:
        speed = np.asarray(speed, dtype=np.float64)
        if speed.shape != (src_len - 1,) or not np.all((speed >= 0) & (speed <= 1 + 1e-12)):
            rng = f"[{speed.min():.3g}, {speed.max():.3g}]" if speed.size else "empty"
            raise ValueError(f"speed has shape {speed.shape} and range {rng}; expected "
                             f"[{src_len - 1}] in [0, 1]")
        rate = np.clip(speed, 1.0 / max_slope, 1.0)
    counts = np.bincount(path[:, 1], minlength=ref_len)
    r = np.bincount(path[:, 1], weights=path[:, 0], minlength=ref_len) / counts
    r[0], r[-1] = 0.0, src_len - 1.0
    grid = np.concatenate([[0.0], np.cumsum(rate)])
    total = grid[-1]
    g = np.interp(_smooth_shrink(r, int(smooth)), np.arange(src_len), grid)
    mean_step = total / (ref_len - 1)
    lo, hi = min(min_slope * rate.max(), mean_step), max(1.0, mean_step)
    g[0], g[-1] = 0.0, total
    v = _fit_steps(g, lo, hi)
    tau = np.interp(v, grid, np.arange(src_len, dtype=np.float64))
    tau[0], tau[-1] = 0.0, src_len - 1.0
    return tau


def resample_at(x: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Linear interpolation of x: [T, ...] at fractional frames tau: [T'] in [0, T - 1] ->
    [T', ...]. (rot6d / quaternion channels come out unnormalised: re-orthonormalise after.)"""
    x = np.asarray(x, dtype=np.float64)
    tau = np.asarray(tau, dtype=np.float64)
    if len(x) == 1:
        return np.repeat(x, len(tau), axis=0)
    i0 = np.clip(np.floor(tau).astype(np.int64), 0, len(x) - 2)
    f = (tau - i0).reshape((-1,) + (1,) * (x.ndim - 1))
    return x[i0] * (1.0 - f) + x[i0 + 1] * f


@dataclasses.dataclass(frozen=True)
class Alignment:
    """The result of ``align_to_reference``.

    Attributes:
        aligned: list of [T_ref, ...] arrays, one per demo (the reference itself unchanged), in
            the units of the input sequences; linear interpolations of the demos, so rot6d and
            quaternion channels need re-orthonormalising / renormalising.
        reference: index of the reference demo.
        paths: list of [K_i, 2] DTW paths (demo index, reference index).
        costs: [n] summed DTW cost of each demo against the reference (0 for the reference;
            feature units, not normalised).
        pairwise: [n, n] length-normalised DTW costs cost_ij / (T_i + T_j) between all demos
            when the medoid was chosen (its row sums pick the medoid), else None.
        time_maps: list of [T_ref] fractional demo frames tau (``time_map``); aligned[i] is
            demo i linearly interpolated at time_maps[i].
        max_step: [C] the largest raw frame-to-frame change of each channel over all demos (the
            limit the aligned steps keep to; see ``time_map``).
    """

    aligned: list
    reference: int
    paths: list
    costs: np.ndarray
    pairwise: np.ndarray | None
    time_maps: list = dataclasses.field(default_factory=list)
    max_step: np.ndarray | None = None


def align_to_reference(sequences: list, features: list | None = None,
                       reference: int | str = "medoid", band: int | None = None,
                       smooth: int = 2, min_slope: float = 0.05,
                       max_slope: float = 20.0) -> Alignment:
    """Align demos to one reference demo by DTW and a smooth, strictly increasing time map.

    The medoid is the demo with the smallest sum of cost_ij / (T_i + T_j): a raw summed DTW cost
    grows with the path length, which is at least max(T_i, T_j), so it favours short demos.
    T_i + T_j is used rather than the path length K because it does not depend on the path: the
    path DTW finds (minimal sum) is then also the one of minimal normalised cost, and K lies in
    [max(T_i, T_j), T_i + T_j - 1], so the two differ by at most a factor 2.

    Each demo i is then linearly interpolated at ``time_map`` of its path, with step limits M_c =
    the largest |x[t+1, c] - x[t, c]| of channel c over all raw demos, so that (see ``time_map``)
    no aligned frame-to-frame change of a channel exceeds M_c unless demo i holds more
    full-speed motion than the reference has frames (then a warning says by how much at most).

    Args:
        sequences: n arrays [T_i, ...] to warp (e.g. actions, object poses stacked per frame),
            with equal trailing shapes.
        features: n arrays [T_i, D] used to compute the alignment (default: the sequences
            flattened per frame). Put features on comparable scales (e.g. normalised actions).
        reference: "medoid" or the index of the reference demo.
        band: Sakoe-Chiba half-width in frames (None: none).
        smooth, min_slope, max_slope: ``time_map`` settings (reference frames; demo frames per
            reference frame). The slope range is wide on purpose: the jump limit comes from the
            motion clock, not from the slope, and a narrow range (e.g. [1/3, 3]) forces a demo
            to move while the reference holds still or to hold while it moves: on time-warped
            test curves with a 40-frame pause that raised the mean aligned error from ~0.02 to
            ~0.2 (curve units), with no smaller jumps.

    Returns:
        An Alignment. Warped actions should go through resample.orthonormalize_actions (an
        interpolation of rot6d vectors is not a rotation) and quaternions be renormalised.
    """
    n = len(sequences)
    if n == 0:
        raise ValueError("align_to_reference got no sequences; expected at least one")
    seqs = [np.asarray(s, dtype=np.float64) for s in sequences]
    for i, s in enumerate(seqs):
        if s.ndim < 1 or len(s) < 1:
            raise ValueError(f"demo {i} has shape {s.shape}; expected [T, ...] with T >= 1")
        if s.shape[1:] != seqs[0].shape[1:]:
            raise ValueError(f"demo {i} has frames of shape {s.shape[1:]} and demo 0 "
                             f"{seqs[0].shape[1:]}; expected equal")
        if not np.all(np.isfinite(s)):
            raise ValueError(f"demo {i} has NaN or infinite values; expected finite sequences")
    if features is None:
        features = [s.reshape(len(s), -1) for s in seqs]
    if len(features) != n:
        raise ValueError(f"{len(features)} feature arrays for {n} sequences; expected equal")
    features = [_as_2d(f, f"features[{i}]") for i, f in enumerate(features)]
    for i, (s, f) in enumerate(zip(seqs, features)):
        if len(s) != len(f):
            raise ValueError(f"demo {i}: {len(s)} frames but {len(f)} feature frames")
        if f.shape[1] != features[0].shape[1]:
            raise ValueError(f"features[{i}] has {f.shape[1]} channels and features[0] "
                             f"{features[0].shape[1]}; expected equal")
    pairwise = None
    if reference == "medoid":
        pairwise = np.zeros((n, n))
        for i in range(n):
            for j in range(i + 1, n):
                c = dtw(features[i], features[j], band)[0] / (len(features[i]) + len(features[j]))
                pairwise[i, j] = pairwise[j, i] = c
        ref = int(np.argmin(pairwise.sum(1)))
    elif isinstance(reference, (int, np.integer)) and 0 <= reference < n:
        ref = int(reference)
    else:
        raise ValueError(f"reference is {reference!r}; expected 'medoid' or an index in [0, {n})")
    flat = [s.reshape(len(s), -1) for s in seqs]
    steps = [np.abs(np.diff(f, axis=0)) for f in flat if len(f) > 1]
    max_step = np.max(np.concatenate(steps), axis=0) if steps else np.zeros(flat[0].shape[1])
    ref_len = len(seqs[ref])
    aligned, paths, costs, maps = [], [], np.zeros(n), []
    for i in range(n):
        if i == ref:
            aligned.append(seqs[i])
            paths.append(np.stack([np.arange(ref_len)] * 2, axis=1))
            maps.append(np.arange(ref_len, dtype=np.float64))
            continue
        costs[i], path = dtw(features[i], features[ref], band)
        speed = step_speed(seqs[i], max_step)
        tau = time_map(path, len(seqs[i]), ref_len, speed, smooth, min_slope, max_slope)
        held = np.clip(speed, 1.0 / max_slope, 1.0).sum() / max(ref_len - 1, 1)
        if held > 1.0 + 1e-9:
            warnings.warn(f"demo {i} ({len(seqs[i])} frames) holds {held:.3g}x more full-speed "
                          f"motion than the reference ({ref_len} frames) has steps: its aligned "
                          f"steps may reach {held:.3g}x the largest raw step", stacklevel=2)
        paths.append(path)
        maps.append(tau)
        aligned.append(resample_at(seqs[i], tau))
    return Alignment(aligned, ref, paths, costs, pairwise, maps, max_step)
