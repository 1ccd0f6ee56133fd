"""The results folder: its files are written atomically, so a crash mid-write leaves the previous
file (or none), never a half-written one."""

import json
import os

import pytest

from dexjax.results import ResultsDir, atomic_open, atomic_write_text, read_csv


class _Crash(Exception):
    pass


def _crash(*_args, **_kwargs):
    raise _Crash("simulated crash")


def test_crash_before_the_rename_keeps_the_previous_file(tmp_path, monkeypatch):
    path = atomic_write_text(tmp_path / "a.json", "old\n")
    monkeypatch.setattr(os, "replace", _crash)
    with pytest.raises(_Crash):
        atomic_write_text(path, "new\n")
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]  # no temporary file left


def test_crash_mid_write_keeps_the_previous_file_or_none(tmp_path):
    path = tmp_path / "sub" / "b.bin"
    with pytest.raises(_Crash), atomic_open(path, "wb") as fh:
        fh.write(b"half")
        _crash()
    assert not path.exists() and list(path.parent.iterdir()) == []
    with atomic_open(path, "wb") as fh:
        fh.write(b"whole")
    with pytest.raises(_Crash), atomic_open(path, "wb") as fh:
        fh.write(b"half")
        _crash()
    assert path.read_bytes() == b"whole" and list(path.parent.iterdir()) == [path]
    with pytest.raises(ValueError, match=r"mode is 'a'; expected 'w' or 'wb'"):
        with atomic_open(path, "a"):
            pass


class _Unprintable:
    """A table value whose str() fails: the CSV writer dies after writing the rows before it."""

    def __str__(self):
        raise _Crash("simulated crash while writing a row")


def test_results_dir_files_survive_a_crash(tmp_path, monkeypatch):
    rd = ResultsDir(tmp_path)
    rows = [{"seed": 0, "loss": 0.5}, {"seed": 1, "loss": 0.25}]
    table = rd.write_table("losses", rows)  # a table the schema does not name: any columns
    with pytest.raises(_Crash):  # crash mid-write, after the header and the first row
        rd.write_table("losses", [{"seed": 2, "loss": 1.0}, {"seed": 3, "loss": _Unprintable()}])
    assert read_csv(table) == rows
    config = rd.write_config({"lr": 1e-3}, study="t")
    summary = rd.write_summary({"step": 40})
    monkeypatch.setattr(os, "replace", _crash)
    with pytest.raises(_Crash):
        rd.write_config({"lr": 2e-3}, study="t")
    with pytest.raises(_Crash):
        rd.write_summary({"step": 80})
    assert json.loads(config.read_text())["lr"] == 1e-3
    assert json.loads(summary.read_text()) == {"step": 40}
    assert sorted(p.name for p in tmp_path.rglob("*")) == [
        "config.json", "losses.csv", "summary.json", "tables"]


def _half_savez(fh, **_arrays):
    """np.savez that dies after writing the start of the archive."""
    fh.write(b"PK\x03\x04 half an archive")
    _crash()


def test_interrupted_rollout_and_figure_writes_leave_no_partial_file(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from dexjax import schema as S
    from dexjax.evaluate import backends
    from dexjax.results import savefig

    args = (np.zeros((3, 25)), np.zeros(3), np.zeros(25), 0,
            {S.SUCCESS: True, S.FINAL_DIST: 0.01}, "latent", 1.0, 0)
    rollout = backends.save_rollout(tmp_path / "r" / "latent_ep0.npz", *args)
    with monkeypatch.context() as m:
        m.setattr(np, "savez", _half_savez)
        with pytest.raises(_Crash):
            backends.save_rollout(rollout, *args)
        with pytest.raises(_Crash):
            backends.save_rollout(tmp_path / "r" / "latent_ep1.npz", *args)
    with np.load(rollout) as z:
        assert z["actions"].shape == (3, 25) and float(z["final_distance_m"]) == 0.01
    assert [p.name for p in rollout.parent.iterdir()] == ["latent_ep0.npz"]

    fig = plt.figure(figsize=(1, 1))
    png = savefig(fig, tmp_path / "f" / "a.png", dpi=20)
    plt.close(fig)
    whole = png.read_bytes()
    assert whole.startswith(b"\x89PNG")  # the format chosen by the suffix

    class HalfFigure:
        def savefig(self, path, **_kwargs):
            assert path.suffix == ".png" and path.parent == png.parent
            path.write_bytes(whole[:10])
            _crash()

    with pytest.raises(_Crash):
        savefig(HalfFigure(), png)
    assert png.read_bytes() == whole and list(png.parent.iterdir()) == [png]
    with pytest.raises(FileNotFoundError, match="nothing was written"):
        savefig(type("NoFigure", (), {"savefig": lambda self, path: None})(), png)
    assert png.read_bytes() == whole and list(png.parent.iterdir()) == [png]


def test_content_hashes_change_with_any_input_file(tmp_path):
    import hashlib

    from dexjax.results import content_hash, input_hashes

    run, other = tmp_path / "run", tmp_path / "elsewhere.npy"
    (run / "ckpt" / "params").mkdir(parents=True)
    (run / "prior.npz").write_bytes(b"prior v1")
    (run / "ckpt" / "meta").write_text("{}")
    (run / "ckpt" / "params" / "0").write_bytes(b"weights")
    other.write_bytes(b"keypoints")
    first = input_hashes([run / "prior.npz", run / "ckpt", other], run)
    assert first["prior.npz"] == hashlib.sha256(b"prior v1").hexdigest()
    assert first[str(other)] == hashlib.sha256(b"keypoints").hexdigest()
    lines = [f"meta\0{hashlib.sha256(b'{}').hexdigest()}\n",
             f"params/0\0{hashlib.sha256(b'weights').hexdigest()}\n"]
    assert first["ckpt"] == hashlib.sha256("".join(lines).encode()).hexdigest()

    (run / "prior.npz").write_bytes(b"prior v2")
    assert input_hashes([run / "prior.npz"], run)["prior.npz"] != first["prior.npz"]
    (run / "ckpt" / ".meta.1234.tmp").write_text("half")  # an interrupted atomic write
    assert content_hash(run / "ckpt") == first["ckpt"]
    for change in (lambda: (run / "ckpt" / "params" / "0").write_bytes(b"weightz"),
                   lambda: (run / "ckpt" / "params" / "0").rename(run / "ckpt" / "params" / "1"),
                   lambda: (run / "ckpt" / "extra").write_text("")):
        before = content_hash(run / "ckpt")
        change()
        assert content_hash(run / "ckpt") != before
    with pytest.raises(FileNotFoundError, match="missing.npz does not exist"):
        content_hash(run / "missing.npz")
