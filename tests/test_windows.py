"""Windows over the concatenated prior: gather equals slicing, no window crosses a sequence,
the split is by sequence, and the stats and files round-trip."""

import jax
import numpy as np
import pytest

from dexjax.data.windows import (
    STD_FLOOR,
    check_finite_frames,
    compute_stats,
    denormalize,
    gather_windows,
    load_prior,
    normalize,
    save_prior,
    split_by_sequence,
    window_starts,
)


def _toy(lengths, seed=0):
    rng = np.random.default_rng(seed)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    frames = rng.normal(size=(offsets[-1], 25)).astype(np.float32)
    return frames, offsets


def test_window_starts_stay_inside_sequences_and_match_a_loop():
    lengths = [20, 3, 15, 16, 40]
    frames, offsets = _toy(lengths)
    seq_of_frame = np.repeat(np.arange(len(lengths)), lengths)
    for n, stride in ((15, 1), (15, 4), (1, 1), (16, 5)):
        starts = window_starts(offsets, np.arange(len(lengths)), n, stride)
        ref = [offsets[s] + k for s in range(len(lengths))
               for k in range(0, lengths[s] - n + 1, stride)]
        np.testing.assert_array_equal(starts, ref)
        assert np.all(seq_of_frame[starts] == seq_of_frame[starts + n - 1])
    assert len(window_starts(offsets, np.array([1]), 15)) == 0
    with pytest.raises(ValueError, match="stride"):
        window_starts(offsets, np.arange(5), 15, 0)


def test_gather_equals_slicing_eager_and_jitted():
    frames, offsets = _toy([30, 25, 18])
    starts = window_starts(offsets, np.arange(3), 15, 2)
    ref = np.stack([frames[s:s + 15] for s in starts])
    np.testing.assert_array_equal(np.asarray(gather_windows(frames, starts, 15)), ref)
    jitted = jax.jit(gather_windows, static_argnums=2)
    np.testing.assert_array_equal(np.asarray(jitted(frames, starts, 15)), ref)


def test_split_is_by_sequence_and_disjoint():
    frames, offsets = _toy([20] * 30)
    split = split_by_sequence(30, 0.2, seed=3)
    assert split.sum() == 6
    np.testing.assert_array_equal(split, split_by_sequence(30, 0.2, seed=3))
    train = window_starts(offsets, np.flatnonzero(split == 0), 15)
    val = window_starts(offsets, np.flatnonzero(split == 1), 15)
    seq = np.repeat(np.arange(30), 20)
    train_frames = set((train[:, None] + np.arange(15)).ravel())
    val_frames = set((val[:, None] + np.arange(15)).ravel())
    assert not train_frames & val_frames
    assert not set(seq[list(train_frames)]) & set(seq[list(val_frames)])
    assert split_by_sequence(2, 0.01, 0).sum() == 1 and split_by_sequence(1, 0.5, 0).sum() == 0


def test_stats_normalise_and_clip():
    frames, _ = _toy([100])
    frames[:, 3] = 1.5  # constant dimension -> std clipped
    mean, std = compute_stats(frames, chunk=7)
    np.testing.assert_allclose(mean, frames.astype(np.float64).mean(0), atol=1e-6)
    ref_std = frames.astype(np.float64).std(0)
    np.testing.assert_allclose(std[np.arange(25) != 3], ref_std[np.arange(25) != 3], rtol=1e-5)
    assert std[3] == pytest.approx(STD_FLOOR)
    x = normalize(frames, mean, std)
    np.testing.assert_allclose(denormalize(x, mean, std), frames, atol=1e-5)
    frames[5, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        compute_stats(frames)


def test_save_load_round_trip_and_corrupt_file(tmp_path):
    frames, offsets = _toy([20, 30])
    split = np.array([0, 1], np.int8)
    mean, std = compute_stats(frames)
    save_prior(tmp_path / "p", frames, offsets, split, mean, std, {"fps": 30})
    ds = load_prior(tmp_path / "p")
    np.testing.assert_array_equal(ds.frames, frames)
    assert ds.info["fps"] == 30 and ds.num_sequences == 2
    assert len(ds.starts(15, 1, "val")) == 16 and len(ds.starts(15, 1, "train")) == 6
    raw = (tmp_path / "p" / "prior.npz").read_bytes()
    (tmp_path / "p" / "prior.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="prior.npz"):
        load_prior(tmp_path / "p")
    with pytest.raises(ValueError, match="seq_offsets"):
        save_prior(tmp_path / "q", frames, offsets[:-1], split[:1], mean, std, {})


def test_L1_invalid_prior_json_names_the_file(tmp_path):
    """L1: a prior.json that is invalid JSON (or no object) is refused naming the file."""
    frames, offsets = _toy([20, 30])
    mean, std = compute_stats(frames)
    save_prior(tmp_path, frames, offsets, np.array([0, 1], np.int8), mean, std, {"fps": 30})
    (tmp_path / "prior.json").write_text('{"fps": 30,')
    with pytest.raises(ValueError, match=r"prior\.json: not valid JSON") as e:
        load_prior(tmp_path)
    assert str(tmp_path / "prior.json") in str(e.value)
    (tmp_path / "prior.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"prior\.json: a JSON list; expected an object"):
        load_prior(tmp_path)


def test_a_crash_while_saving_leaves_no_prior_npz(tmp_path, monkeypatch):
    """A crash mid-write of prior.npz leaves no prior.npz (a rerun builds it again instead of
    skipping the stage and failing on a truncated file), and no temporary file once handled."""
    frames, offsets = _toy([20, 30])
    split = np.array([0, 1], np.int8)
    mean, std = compute_stats(frames)
    save_prior(tmp_path, frames, offsets, split, mean, std, {"fps": 30, "build": 1})

    def half_savez(fh, **_arrays):
        fh.write(b"PK\x03\x04 half a zip")
        raise OSError("simulated crash: disk full")

    monkeypatch.setattr(np, "savez", half_savez)
    with pytest.raises(OSError, match="disk full"):
        save_prior(tmp_path, frames, offsets, split, mean, std, {"fps": 30, "build": 2})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["prior.json"]
    with pytest.raises(FileNotFoundError, match="no prior here"):
        load_prior(tmp_path)
    monkeypatch.undo()
    save_prior(tmp_path, frames, offsets, split, mean, std, {"fps": 30, "build": 3})
    assert load_prior(tmp_path).info["build"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["prior.json", "prior.npz"]


def test_non_finite_frames_are_named_by_count_and_first_index():
    frames, _ = _toy([50])
    check_finite_frames(frames)
    frames[17, 3], frames[40, 0], frames[41, 24] = np.nan, np.inf, -np.inf
    with pytest.raises(ValueError, match=r"3 of 50 frames have NaN or infinite values \(first: "
                                         r"frame 17\)"):
        check_finite_frames(frames)
