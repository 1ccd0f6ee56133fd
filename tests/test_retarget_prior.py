"""`dexjax prior build`: sources -> 30 fps -> retarget -> cached prior + report. A stand-in
retargeter keeps the default tests fast; the real one runs in a slow test."""

import json

import numpy as np
import pytest

from dexjax.data.containers import HandMotion, Trajectory
from dexjax.data.generator import GeneratorConfig
from dexjax.data.windows import load_prior, window_starts
from dexjax.retarget import prior as P
from dexjax.spaces import quat_to_matrix


def _rot6d(q):
    r = quat_to_matrix(q, xp=np)
    return np.concatenate([r[:, :, 0], r[:, :, 1]], axis=1)


def stand_in_retarget(motions, rcfg):
    """Actions = (16 keypoint coordinates | wrist pos | rot6d of the wrist quaternion); frames
    with NaN flagged; fingertip IK marked non-converged where the thumb tip is above z = 0."""
    out = []
    for m in motions:
        kp = np.asarray(m.keypoints)
        nan = ~np.all(np.isfinite(kp), axis=(1, 2))
        q = np.where(nan[:, None], [1.0, 0, 0, 0], m.wrist_quat)
        a = np.concatenate([np.nan_to_num(kp.reshape(len(kp), -1)[:, :16]), m.wrist_pos,
                            _rot6d(q)], axis=1)
        conv = np.ones((len(kp), 5), bool)
        conv[:, 0] = ~(np.nan_to_num(kp[:, 4, 2]) > 0.0)
        out.append(Trajectory(a, m.fps, {"name": m.meta.get("name")},
                              {"nan_frames": nan, "converged": conv}))
    return out


def _motion(t, fps, name, nan_at=()):
    rng = np.random.default_rng(len(name) + t)
    kp = rng.normal(scale=0.05, size=(t, 21, 3))
    kp[:, 0] = 0
    kp[list(nan_at)] = np.nan
    return HandMotion(kp, rng.normal(size=(t, 3)), np.tile([1.0, 0, 0, 0], (t, 1)), fps,
                      meta={"name": name})


def test_build_counts_nan_short_and_splits_by_sequence(tmp_path):
    sources = {
        "a": [_motion(60, 30, "a0", nan_at=(20, 21)),   # runs 20 | 38
              _motion(10, 30, "a1"),                     # shorter than N = 15
              _motion(50, 25, "a2")],                    # 25 fps -> 59 frames at 30 fps
        "b": [_motion(40, 30, f"b{i}", nan_at=(5,)) for i in range(6)],  # runs 5 (short) | 34
    }
    cfg = P.PriorBuildConfig(generator="off", dexycb="unused", chunk_len=15, val_fraction=0.3)
    rep = P.build_prior(cfg, tmp_path / "prior", retarget_fn=stand_in_retarget, sources=sources)
    a, b = rep["sources"]["a"], rep["sources"]["b"]
    assert a["nan_frames"] == 2 and b["nan_frames"] == 6
    assert a["sequences_shorter_than_N"] == 1 and "a1" in rep["short_sequence_names"]
    assert a["runs_shorter_than_N"] == 1 and b["runs_shorter_than_N"] == 6
    assert a["frames_30fps"] == 60 + 10 + 59
    assert a["runs_kept"] == 3 and b["runs_kept"] == 6
    assert rep["frames"] == 20 + 38 + 59 + 6 * 34
    ds = load_prior(tmp_path / "prior")
    assert ds.frames.shape == (rep["frames"], 25) and ds.info["nan_frames"] == 8
    assert np.all(np.isfinite(ds.frames))
    # the two runs of a0 share their split (split by source sequence)
    lengths = np.diff(ds.seq_offsets)
    assert list(lengths[:2]) == [20, 38] and ds.split[0] == ds.split[1]
    train = ds.frames[np.concatenate([np.arange(ds.seq_offsets[s], ds.seq_offsets[s + 1])
                                      for s in ds.sequence_ids("train")])]
    np.testing.assert_allclose(ds.mean, train.mean(0), atol=1e-5)
    np.testing.assert_allclose(ds.std, np.maximum(train.std(0), 1e-2), rtol=1e-4, atol=1e-6)
    assert rep["ik_nonconverged_frames"] > 0
    assert len(window_starts(ds.seq_offsets, np.arange(ds.num_sequences), 15)) == sum(
        max(n - 14, 0) for n in lengths)
    assert json.loads((tmp_path / "prior" / "prior.json").read_text())["frames"] == rep["frames"]


def test_default_generator_source_and_cli(tmp_path, monkeypatch):
    from dexjax.cli import main

    monkeypatch.setattr(P, "retarget_batch", stand_in_retarget)
    rc = main(["prior", "build", "--out", str(tmp_path / "p"), "--gen.num-sequences", "6",
               "--gen.seq-len", "40", "--seed", "2"])
    assert rc == 0
    ds = load_prior(tmp_path / "p")
    assert ds.num_sequences == 6 and ds.frames.shape == (240, 25)
    assert ds.info["sources"]["generator"]["sequences_in"] == 6
    assert ds.info["config"]["gen"]["seq_len"] == 40
    assert main(["prior", "show", str(tmp_path / "p")]) == 0


def test_bad_config_and_empty_sources(tmp_path):
    with pytest.raises(ValueError, match="no source"):
        P.PriorBuildConfig(generator="off")
    with pytest.raises(ValueError, match="arctic_mode"):
        P.PriorBuildConfig(arctic_mode="x")
    with pytest.raises(ValueError, match="no motions"):
        P.build_prior(P.PriorBuildConfig(), tmp_path, stand_in_retarget, sources={"x": []})
    with pytest.raises(ValueError, match="valid frames"):
        P.build_prior(P.PriorBuildConfig(), tmp_path, stand_in_retarget,
                      sources={"x": [_motion(10, 30, "short")]})


def test_valid_runs_against_a_loop():
    rng = np.random.default_rng(0)
    for _ in range(20):
        v = rng.random(30) > 0.3
        runs, start = [], None
        for i, x in enumerate(list(v) + [False]):
            if x and start is None:
                start = i
            if not x and start is not None:
                runs.append((start, i))
                start = None
        assert P.valid_runs(v) == runs


@pytest.mark.slow
def test_build_with_the_real_retargeter(tmp_path):
    cfg = P.PriorBuildConfig(gen=GeneratorConfig(num_sequences=4, seq_len=60))
    rep = P.build_prior(cfg, tmp_path)
    assert rep["frames"] == 240 and rep["ik_nonconverged_frames"] < 0.05 * 240
