"""Prior coverage (dexjax.data.coverage): exact nearest-frame distances against numpy and a k-d
tree, an analytic grid, the report on a synthetic prior, bad input, and `dexjax prior build
--demos` writing the coverage into prior.json."""

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dexjax.data import coverage as C
from dexjax.data.windows import PriorDataset


def _brute(q, r):
    q, r = np.asarray(q, np.float64), np.asarray(r, np.float64)
    return np.sqrt(((q[:, None, :] - r[None, :, :]) ** 2).sum(-1)).min(1)


@pytest.mark.parametrize("query_chunk,ref_chunk", [(8, 13), (37, 101), (1024, 16384), (1, 1)])
def test_nearest_distances_match_numpy_and_kdtree(query_chunk, ref_chunk):
    rng = np.random.default_rng(0)
    r = rng.uniform(-1.5, 1.5, size=(101, 16)).astype(np.float32)
    q = rng.uniform(-1.5, 1.5, size=(37, 16)).astype(np.float32)
    q[:5] = r[[3, 50, 99, 100, 0]]  # exact hits, in the first, middle and last chunks
    d = C.nearest_distances(q, r, query_chunk=query_chunk, ref_chunk=ref_chunk)
    assert d.shape == (37,) and d.dtype == np.float32
    np.testing.assert_allclose(d, _brute(q, r), atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(d, cKDTree(r.astype(np.float64)).query(q)[0], atol=1e-5,
                               rtol=1e-5)
    assert np.all(d[:5] == 0.0)


def test_near_zero_distances_stay_exact_far_from_the_origin():
    """The winner's distance is recomputed from differences: 1e-4 rad offsets of poses far from
    0 (|q|^2 ~ 100) are not lost to the float32 expansion |q|^2 - 2 q.r + |r|^2."""
    rng = np.random.default_rng(1)
    r = (2.5 + rng.uniform(-0.5, 0.5, size=(500, 16))).astype(np.float32)
    off = np.zeros((50, 16), np.float32)
    off[np.arange(50), np.arange(50) % 16] = 1e-4
    q = r[:50] + off
    d = C.nearest_distances(q, r, query_chunk=16, ref_chunk=64)
    np.testing.assert_allclose(d, np.linalg.norm(q.astype(np.float64) - r[:50], axis=1),
                               rtol=2e-2)


def test_analytic_grid():
    """Reference: a 2-D grid of spacing h in joints 0 and 1 (the other joints 0). A query at
    grid point + (a, b) with |a|, |b| < h / 2 and c on joint 7 is sqrt(a^2 + b^2 + c^2) away."""
    h, k = 0.1, 9
    gi, gj = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    r = np.zeros((k * k, 16), np.float32)
    r[:, 0], r[:, 1] = h * gi.ravel() - 0.4, h * gj.ravel() - 0.4
    rng = np.random.default_rng(2)
    n = 60
    idx = rng.integers(0, k * k, n)
    a, b = rng.uniform(-0.45 * h, 0.45 * h, (2, n))
    c = rng.uniform(-0.2, 0.2, n)
    q = r[idx].copy()
    q[:, 0] += a
    q[:, 1] += b
    q[:, 7] = c
    d = C.nearest_distances(q, r, query_chunk=7, ref_chunk=10)
    np.testing.assert_allclose(d, np.sqrt(a ** 2 + b ** 2 + c ** 2), atol=1e-6)


def _prior(num_seq=12, length=40, seed=0):
    """Smooth random walks in the 16 joints (rad), every third sequence val."""
    rng = np.random.default_rng(seed)
    seqs = []
    for _ in range(num_seq):
        start = rng.uniform(-0.3, 0.3, 16)
        seqs.append(start + np.cumsum(rng.normal(scale=0.02, size=(length, 16)), axis=0))
    joints = np.concatenate(seqs)
    frames = np.zeros((len(joints), 25), np.float32)
    frames[:, :16] = joints
    frames[:, 16:19] = rng.normal(size=(len(joints), 3))  # wrist columns: must be ignored
    offsets = np.arange(num_seq + 1, dtype=np.int64) * length
    split = (np.arange(num_seq) % 3 == 2).astype(np.int8)
    return PriorDataset(frames, offsets, split, frames.mean(0), np.ones(25, np.float32))


def _rows(ds, which):
    return np.concatenate([ds.frames[ds.seq_offsets[s]:ds.seq_offsets[s + 1], :16]
                           for s in ds.sequence_ids(which)])


def test_report_on_a_synthetic_prior():
    ds = _prior()
    train, val = _rows(ds, "train"), _rows(ds, "val")
    rep = C.coverage_report(ds, max_queries=None)
    d_val = _brute(val, train)
    assert rep["prior_nn_rad_median"] == pytest.approx(np.median(d_val), rel=1e-5)
    assert rep["prior_nn_rad_p95"] == pytest.approx(np.percentile(d_val, 95), rel=1e-5)
    assert rep["queries"] == {"prior": len(val)} and rep["reference_frames"] == len(train)
    assert "ratio" not in rep and "demo_nn_rad_median" not in rep
    # the reason for val vs train: a train frame's nearest other frame is its neighbour in time
    assert np.median(_brute(train[1:], train[:-1])) < 0.5 * rep["prior_nn_rad_median"]
    json.dumps(rep)  # JSON-ready

    # demos far from the prior: ratio >> 1, goal missed
    far = val + 3.0
    rep_far = C.coverage_report(ds, far, max_queries=None)
    assert rep_far["demo_nn_rad_median"] == pytest.approx(np.median(_brute(far, train)),
                                                          rel=1e-5)
    assert rep_far["ratio"] > 5 and rep_far["meets_goal"] is False
    assert rep_far["queries"] == {"prior": len(val), "demo": len(val)}

    # demos copied from the val frames: the same queries, ratio exactly 1 ...
    rep_same = C.coverage_report(ds, val.copy(), max_queries=None)
    assert rep_same["ratio"] == pytest.approx(1.0) and rep_same["meets_goal"] is True
    # ... and about 1 when both query sets are capped (different samples of the same frames)
    rep_cap = C.coverage_report(ds, val.copy(), max_queries=64, seed=3)
    assert rep_cap["queries"] == {"prior": 64, "demo": 64}
    assert rep_cap["query_frames"] == {"prior": len(val), "demo": len(val)}
    assert 0.7 < rep_cap["ratio"] < 1.3
    # a capped reference is a sample of the train frames (coverage can only get worse)
    rep_ref = C.coverage_report(ds, max_queries=None, max_reference=50)
    assert rep_ref["reference_frames"] == 50
    assert rep_ref["prior_nn_rad_median"] >= rep["prior_nn_rad_median"]


def test_report_without_a_val_split():
    ds = _prior()
    ds = PriorDataset(ds.frames, ds.seq_offsets, np.zeros_like(ds.split), ds.mean, ds.std)
    rep = C.coverage_report(ds, ds.frames[:10, :16] + 0.5)
    assert rep["prior_nn_rad_median"] is None and rep["ratio"] is None
    assert rep["meets_goal"] is None and rep["demo_nn_rad_median"] > 0


def test_bad_input_names_the_value():
    r = np.zeros((5, 16), np.float32)
    with pytest.raises(ValueError, match="queries has shape"):
        C.nearest_distances(np.zeros((3, 15)), r)
    with pytest.raises(ValueError, match="queries has shape"):
        C.nearest_distances(np.zeros(16), r)
    with pytest.raises(ValueError, match="reference has 0 rows"):
        C.nearest_distances(np.zeros((3, 16)), np.zeros((0, 16)))
    bad = r.copy()
    bad[2, 4] = np.nan
    with pytest.raises(ValueError, match=r"reference has NaN .* \(first \[2\]\)"):
        C.nearest_distances(np.zeros((3, 16)), bad)
    with pytest.raises(ValueError, match="queries has NaN"):
        C.nearest_distances(bad, r)
    with pytest.raises(ValueError, match="query_chunk"):
        C.nearest_distances(r, r, query_chunk=0)
    assert C.nearest_distances(np.zeros((0, 16)), r).shape == (0,)
    ds = _prior()
    with pytest.raises(ValueError, match=r"demo_joints has shape \(4, 25\)"):
        C.coverage_report(ds, np.zeros((4, 25)))
    with pytest.raises(ValueError, match="demo_joints has NaN"):
        C.coverage_report(ds, np.full((4, 16), np.nan))
    with pytest.raises(ValueError, match="demo_joints has 0 rows"):
        C.coverage_report(ds, np.zeros((0, 16)))
    with pytest.raises(ValueError, match="max_queries"):
        C.coverage_report(ds, max_queries=0)


def _stand_in_retarget(motions, rcfg):
    """Actions = 16 keypoint coordinates | wrist position | identity rot6d."""
    from dexjax.data.containers import Trajectory

    out = []
    for m in motions:
        kp = np.asarray(m.keypoints).reshape(m.num_frames, -1)[:, :16]
        rot6d = np.tile([1.0, 0, 0, 0, 1, 0], (m.num_frames, 1))
        out.append(Trajectory(np.concatenate([kp, m.wrist_pos, rot6d], axis=1), m.fps, {}, {}))
    return out


def _demo_folder(path, actions_passed, actions_failed):
    from dexjax.data.containers import Demo, save

    path.mkdir()
    records = []
    for i, (a, passed) in enumerate([(x, True) for x in actions_passed]
                                    + [(x, False) for x in actions_failed]):
        t = len(a)
        save(path / f"demo_{i:03d}.npz",
             Demo(a, a.copy(), np.tile([0, 0, 0, 1.0, 0, 0, 0], (t, 1)), 30.0,
                  {"name": f"demo_{i:03d}"}))
        records.append({"name": f"demo_{i:03d}", "file": f"demo_{i:03d}.npz", "passed": passed})
    (path / "index.json").write_text(json.dumps({"fps": 30.0, "demos": records}))


def test_prior_build_writes_coverage_with_and_without_demos(tmp_path, monkeypatch, capsys):
    from dexjax.cli import main
    from dexjax.data.windows import load_prior
    from dexjax.retarget import prior as P

    monkeypatch.setattr(P, "retarget_batch", _stand_in_retarget)
    flags = ["--gen.num-sequences", "6", "--gen.seq-len", "40", "--val-fraction", "0.34"]
    assert main(["prior", "build", "--out", str(tmp_path / "a")] + flags) == 0
    cov = load_prior(tmp_path / "a").info["coverage"]
    assert cov["prior_nn_rad_median"] > 0 and "demo_nn_rad_median" not in cov
    assert cov["queries"]["prior"] == load_prior(tmp_path / "a").info["val_frames"]

    rng = np.random.default_rng(0)
    passed = [rng.normal(size=(20, 25)), rng.normal(size=(13, 25))]
    _demo_folder(tmp_path / "demos", passed, [np.full((9, 25), 5.0)])
    capsys.readouterr()
    assert main(["prior", "build", "--out", str(tmp_path / "b"), "--demos",
                 str(tmp_path / "demos")] + flags) == 0
    assert '"demo_nn_rad_median"' in capsys.readouterr().out
    info = json.loads((tmp_path / "b" / "prior.json").read_text())
    cov_b = info["coverage"]
    assert cov_b["query_frames"]["demo"] == 33  # passed demos only
    assert cov_b["prior_nn_rad_median"] == pytest.approx(cov["prior_nn_rad_median"])
    ds = load_prior(tmp_path / "b")
    train = _rows(ds, "train")
    joints = np.concatenate([a[:, :16] for a in passed])
    assert cov_b["demo_nn_rad_median"] == pytest.approx(np.median(_brute(joints, train)),
                                                        rel=1e-4)
    assert cov_b["ratio"] == pytest.approx(cov_b["demo_nn_rad_median"]
                                           / cov_b["prior_nn_rad_median"])

    # bad demo joints fail before anything is retargeted
    def no_retarget(motions, rcfg):
        raise AssertionError("retargeted before the demo joints were checked")

    with pytest.raises(ValueError, match="demo_joints has shape"):
        P.build_prior(P.PriorBuildConfig(), tmp_path / "c", no_retarget,
                      demo_joints=np.zeros((4, 25)))
    empty = tmp_path / "empty"
    _demo_folder(empty, [], [np.zeros((5, 25))])
    with pytest.raises(ValueError, match="no demo passed validation"):
        main(["--debug", "prior", "build", "--out", str(tmp_path / "d"), "--demos", str(empty)]
             + flags)
