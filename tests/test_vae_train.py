"""VAE training: resumption gives the uninterrupted result (also after a crash mid-append to the
metrics log), checkpoints load, metrics in physical units, the CLI resumes, bad priors and a
diverging loss stop with errors, and the latent analysis helpers against brute force / closed
forms."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_vae import TINY, write_smooth_prior

from dexjax.train.checkpoint import Checkpointer
from dexjax.train.metrics import MetricsLog, action_errors, read_jsonl
from dexjax.train.vae_checkpoint import (
    STOPPED_EARLY,
    load_vae,
    run_config,
    saved_run_config,
    vae_finished,
)
from dexjax.train.vae_config import TrainConfig
from dexjax.train.vae_loop import stopped_improving, train_vae

TCFG = TrainConfig(
    steps=40,
    batch_size=32,
    lr=5e-3,
    warmup_steps=5,
    log_every=10,
    eval_every=20,
    max_val_windows=64,
)


@pytest.fixture(scope="module")
def prior(tmp_path_factory):
    return write_smooth_prior(tmp_path_factory.mktemp("prior") / "prior")


@pytest.fixture(scope="module")
def full_run(prior, tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    params, metrics = train_vae(TINY, TCFG, prior, out, show_progress=False)
    return out, params, metrics


def test_resumed_equals_uninterrupted(prior, full_run, tmp_path, capsys):
    _, params_full, metrics_full = full_run
    _, m1 = train_vae(TINY, TCFG, prior, tmp_path, stop_after=20, show_progress=False)
    assert m1["step"] == 20 and not (tmp_path / "summary.json").exists()
    with open(tmp_path / "metrics.jsonl", "a") as fh:  # killed while appending the next line
        fh.write('{"step": 30, "loss": 0.1')
    params, metrics = train_vae(TINY, TCFG, prior, tmp_path, show_progress=False)
    assert "metrics.jsonl:3: dropped the unparseable last line" in capsys.readouterr().out
    assert metrics["step"] == 40
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(params_full)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-6)
    assert metrics["val_joint_rad"] == pytest.approx(metrics_full["val_joint_rad"], abs=1e-6)
    steps = [r["step"] for r in read_jsonl(tmp_path / "metrics.jsonl")]
    assert steps == [10, 20, 30, 40]


def test_resume_on_another_prior_is_refused(prior, tmp_path):
    """Issue 13 item 2: a run stopped on one prior and resumed with another refuses, naming both;
    the same prior resumes."""
    other = write_smooth_prior(tmp_path / "other", seed=7)
    train_vae(TINY, TCFG, prior, tmp_path / "run", stop_after=20, show_progress=False)
    with pytest.raises(ValueError, match=r"trained on another prior .*other.* it was trained on "
                                         rf".*{prior.name}"):
        train_vae(TINY, TCFG, other, tmp_path / "run", show_progress=False)
    _, metrics = train_vae(TINY, TCFG, prior, tmp_path / "run", show_progress=False)
    assert metrics["step"] == TCFG.steps


def test_metrics_log_drops_only_a_partial_last_line(tmp_path, capsys):
    path = tmp_path / "metrics.jsonl"
    good = [{"step": s, "loss": 1.0 / s} for s in (10, 20, 30)]
    path.write_text("".join(json.dumps(r) + "\n" for r in good) + '{"step": 40, "lo')
    log = MetricsLog(path, resume_step=20)
    assert "metrics.jsonl:4: dropped the unparseable last line" in capsys.readouterr().out
    assert log.rows() == good[:2]
    log.write({"step": 30, "loss": 0.5})
    assert [r["step"] for r in log.rows()] == [10, 20, 30]
    path.write_text(json.dumps(good[0]) + '\n{"step": 20, "lo\n' + json.dumps(good[2]) + "\n")
    with pytest.raises(ValueError, match=r"metrics.jsonl:2: not a JSON line"):
        MetricsLog(path, resume_step=30)
    assert MetricsLog(path).rows() == []  # a fresh run starts empty, whatever the file held


def test_prior_with_non_finite_frames_is_refused(prior, tmp_path):
    """NaN frames in a validation sequence only (the train chunk statistics never see them)."""
    from dexjax.data.windows import load_prior

    p = load_prior(prior)
    first = int(p.seq_offsets[np.flatnonzero(p.split == 1)[0]]) + 5
    frames = p.frames.copy()
    frames[first:first + 3, 0] = np.nan
    bad = dataclasses.replace(p, frames=frames)
    with pytest.raises(ValueError, match=rf"3 of {len(frames)} frames have NaN or infinite "
                                         rf"values \(first: frame {first}\)"):
        train_vae(TINY, TCFG, bad, tmp_path, show_progress=False)
    assert Checkpointer(tmp_path / "checkpoints").all_steps() == []


def test_non_finite_loss_stops_without_saving(prior, tmp_path):
    """lr = 1e30: the loss overflows at step 3; the run stops there, naming the step, and keeps
    the checkpoints of steps 1 and 2 (finite parameters) and their metrics lines."""
    cfg = dataclasses.replace(TCFG, steps=10, lr=1e30, log_every=1, eval_every=1)
    with pytest.raises(FloatingPointError, match=r"loss is (nan|inf) at step 3 .*expected finite"
                                                 r".*stay at steps \[1, 2\]"):
        train_vae(TINY, cfg, prior, tmp_path, show_progress=False)
    assert Checkpointer(tmp_path / "checkpoints").all_steps() == [1, 2]
    leaves = jax.tree.leaves(load_vae(tmp_path).params)
    assert leaves and all(np.isfinite(np.asarray(x)).all() for x in leaves)
    assert [r["step"] for r in read_jsonl(tmp_path / "metrics.jsonl")] == [1, 2]


def test_results_folder_and_load(prior, full_run):
    out, params, metrics = full_run
    assert {"val_joint_rad", "val_wrist_mm", "val_rot_deg", "val_kl"} <= set(metrics)
    assert (out / "config.json").exists() and (out / "tables" / "metrics.csv").exists()
    assert json.loads((out / "summary.json").read_text())["step"] == 40
    cfg, loaded, mean, std, state_mean, state_std = load_vae(out)
    assert cfg == TINY
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    from dexjax.data.windows import load_prior

    p = load_prior(prior)
    # the state statistics are the prior's own (they normalise a policy's state inputs)
    np.testing.assert_array_equal(np.asarray(state_mean), p.mean)
    np.testing.assert_array_equal(np.asarray(state_std), p.std)
    # the chunk statistics: every training window of N + 1 frames (stride 1), its chunk in
    # TINY's chunk frame, against a plain numpy reference
    ref_mean, ref_std = _anchored_chunk_stats(p, TINY.chunk_len, TINY.chunk_frame)
    np.testing.assert_allclose(np.asarray(mean), ref_mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(std), ref_std, rtol=1e-5, atol=1e-6)


def _anchored_chunk_stats(p, n: int, chunk_frame: str):
    """Mean and std (floored at 1e-2) over all chunks of the prior's TRAIN sequences: frames
    s+1 .. s+n of each window of n + 1 frames, the wrist relative to frame s (p_a, R_a) as
    (R_a^T (p - p_a), R_a^T R) for "anchor"; plain numpy, float64, orthonormal rot6d."""

    def rot(r6):  # [.., 6] orthonormal columns -> [.., 3, 3]
        c0, c1 = r6[..., :3], r6[..., 3:]
        return np.stack([c0, c1, np.cross(c0, c1)], axis=-1)

    frames = np.asarray(p.frames, np.float64)
    chunks = []
    for s_id in np.flatnonzero(np.asarray(p.split) == 0):
        a, b = int(p.seq_offsets[s_id]), int(p.seq_offsets[s_id + 1])
        for s in range(a, b - n):
            anchor, c = frames[s], frames[s + 1:s + n + 1].copy()
            if chunk_frame == "anchor":
                ra = rot(anchor[19:25])
                c[:, 16:19] = (c[:, 16:19] - anchor[16:19]) @ ra
                rr = ra.T[None] @ rot(c[:, 19:25])
                c[:, 19:25] = np.concatenate([rr[:, :, 0], rr[:, :, 1]], axis=-1)
            chunks.append(c)
    x = np.concatenate(chunks)
    return x.mean(0), np.maximum(x.std(0), 1e-2)


def test_mismatched_config_is_refused(prior, full_run):
    out = full_run[0]
    with pytest.raises(ValueError, match="latent_dim"):
        train_vae(dataclasses.replace(TINY, latent_dim=5), TCFG, prior, out, show_progress=False)


def test_cli_trains_and_resumes(prior, tmp_path):
    from dexjax.cli import main

    flags = [
        "vae",
        "train",
        "--prior",
        str(prior),
        "--out",
        str(tmp_path),
        "--latent-dim",
        "4",
        "--chunk-len",
        "6",
        "--hidden",
        "32",
        "--mlp",
        "32",
        "--steps",
        "40",
        "--batch-size",
        "32",
        "--lr",
        "5e-3",
        "--warmup-steps",
        "5",
        "--log-every",
        "10",
        "--eval-every",
        "20",
        "--max-val-windows",
        "64",
    ]
    assert main(flags + ["--stop-after", "20"]) == 0
    # resuming needs only --prior and --out: the rest comes from the saved config
    assert main(["vae", "train", "--prior", str(prior), "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["step"] == 40


def test_action_errors_physical_units():
    rng = np.random.default_rng(0)
    r1 = Rotation.random(10, random_state=1)
    r2 = r1 * Rotation.from_rotvec(rng.normal(scale=0.2, size=(10, 3)))
    a = np.concatenate(
        [
            rng.normal(size=(10, 16)),
            rng.normal(size=(10, 3)),
            r1.as_matrix()[:, :, 0],
            r1.as_matrix()[:, :, 1],
        ],
        axis=1,
    )
    b = a.copy()
    b[:, :16] += 0.01
    b[:, 16:19] += np.array([0.003, -0.004, 0.0])
    b[:, 19:22], b[:, 22:25] = r2.as_matrix()[:, :, 0], r2.as_matrix()[:, :, 1]
    e = {k: np.asarray(v) for k, v in action_errors(jnp.asarray(a), jnp.asarray(b)).items()}
    np.testing.assert_allclose(e["joint_rad"], 0.01, rtol=1e-4)
    np.testing.assert_allclose(e["wrist_mm"], 7.0 / 3, rtol=1e-4)
    np.testing.assert_allclose(e["wrist_dist_mm"], 5.0, rtol=1e-4)
    ref = np.degrees((r1.inv() * r2).magnitude())
    np.testing.assert_allclose(e["rot_deg"], ref, atol=2e-2)
    with pytest.raises(ValueError, match="25"):
        action_errors(jnp.zeros((3, 24)), jnp.zeros((3, 24)))


def test_chained_reconstruction_brute_force():
    from dexjax.analysis.latent import chained_reconstruction

    x = jnp.asarray(np.random.default_rng(0).normal(size=(12, 25)), jnp.float32)
    n = 4
    # a "reconstruction" that marks each window: frame j of window w -> x + 100 w + j
    mark = lambda tau: (
        tau + 100 * jnp.arange(tau.shape[0])[:, None, None] + jnp.arange(n)[None, :, None]
    )
    got = np.asarray(chained_reconstruction(mark, x, n))
    ref = np.empty((12, 25))
    for t in range(12):  # frame t comes from window 0 if t < n, else from window t - n + 1
        w = 0 if t < n else t - n + 1
        ref[t] = np.asarray(x[t]) + 100 * w + (t - w)
    np.testing.assert_allclose(got, ref, rtol=1e-6)
    with pytest.raises(ValueError, match="T >= N"):
        chained_reconstruction(mark, x[:3], n)


def test_pca_against_eigh_and_roughness_closed_form():
    from dexjax.analysis.latent import pca, roughness

    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 4)) * np.array([3.0, 2.0, 1.0, 0.5])
    res = pca(x, k=3)
    cov = np.cov(x.T, bias=True)
    w, v = np.linalg.eigh(cov)
    np.testing.assert_allclose(res.explained_variance_ratio, (w[::-1] / w.sum())[:3], rtol=1e-8)
    np.testing.assert_allclose(np.abs(res.components @ v[:, ::-1][:, :3]), np.eye(3), atol=1e-8)
    w_rad = 2 * np.pi / 50  # 40 full periods
    t = np.arange(2001)
    sine = np.sin(w_rad * t)[:, None]
    assert roughness(sine) == pytest.approx(4 * np.sin(w_rad / 2) ** 2, rel=2e-3)
    assert roughness(rng.normal(size=(20000, 3))) == pytest.approx(2.0, rel=0.03)


def test_analysis_on_trained_vae(full_run, tmp_path):
    from test_vae import smooth_trajectory

    from dexjax.analysis.latent import analyze_trajectory
    from dexjax.data.containers import Trajectory, save

    out = full_run[0]
    traj = Trajectory(
        actions=smooth_trajectory(np.random.default_rng(5), 80), fps=30.0, meta={"name": "held-out"}
    )
    path = save(tmp_path / "traj", traj)
    summary = analyze_trajectory(out, path, tmp_path / "an")
    assert (tmp_path / "an" / "figures" / "latent.png").exists()
    assert np.isfinite(summary["joint_rad"]) and summary["frames"] == 80
    assert summary["wrist_mm"] >= 0 and 0 <= summary["roughness"] < 2


# -- issue 26 ----------------------------------------------------------------------------------


@pytest.mark.parametrize("field, dim", [("std", 4), ("mean", 0)])
def test_a_prior_with_non_finite_statistics_is_refused(prior, tmp_path, field, dim):
    """H6: a prior.npz whose std or mean holds a NaN is refused when read, naming the file, the
    field and the dimension; nothing is trained or saved."""
    with np.load(prior / "prior.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays[field] = arrays[field].copy()
    arrays[field][dim] = np.nan
    (tmp_path / "p").mkdir()
    np.savez(tmp_path / "p" / "prior.npz", **arrays)
    with pytest.raises(ValueError, match=rf"prior.npz: {field} is nan at dimension {dim} "
                                         r"\(1 of 25 non-finite\); expected finite"):
        train_vae(TINY, TCFG, tmp_path / "p", tmp_path / "run", show_progress=False)
    assert Checkpointer(tmp_path / "run" / "checkpoints").all_steps() == []


def test_an_integer_prior_is_refused(prior, tmp_path):
    """L5: frames stored as integers (milliradians) are refused when read."""
    from dexjax.data.windows import load_prior

    with np.load(prior / "prior.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["frames"] = np.round(arrays["frames"] * 1000).astype(np.int32)
    np.savez(tmp_path / "prior.npz", **arrays)
    with pytest.raises(ValueError, match=r"prior.npz: frames are int32; expected float"):
        load_prior(tmp_path)


def test_vae_train_refuses_a_second_writer(prior, tmp_path):
    """M4: a second `vae train` into the --out another one writes is refused in one line,
    naming the folder and the holder's pid, before it writes anything."""
    import os

    from dexjax.results import FolderBusy, folder_lock

    with folder_lock(tmp_path / "run"):
        with pytest.raises(FolderBusy, match=rf"run is being written by another dexjax process "
                                             rf"\(pid {os.getpid()},"):
            train_vae(TINY, TCFG, prior, tmp_path / "run", show_progress=False)
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [".dexjax.lock"]


def test_a_finished_vae_run_again_keeps_its_timing(prior, full_run, tmp_path):
    """M3: `vae train` on a finished run trains nothing and leaves its summary.json (the
    train_seconds of the run that trained) as it was."""
    import shutil

    out = tmp_path / "again"
    shutil.copytree(full_run[0], out)
    before = (out / "summary.json").read_text()
    _, metrics = train_vae(TINY, TCFG, prior, out, show_progress=False)
    assert (out / "summary.json").read_text() == before
    assert metrics["train_seconds"] == json.loads(before)["train_seconds"]


@pytest.mark.parametrize("history, patience, stops", [
    ([3.0, 2.0, 1.0], 1, False),         # still improving
    ([3.0, 2.0, 2.5], 1, True),          # the last pass is worse than the best before it
    ([3.0, 2.0, 2.5, 1.9], 2, False),    # one of the last two beats 2.0
    ([3.0, 2.0, 2.5, 2.1], 2, True),
    ([1.0, 0.9995], 1, True),            # 0.05% better is not 0.1% better
    ([1.0, 0.998], 1, False),
    ([3.0, 4.0], 2, False),              # too few passes to judge
    ([3.0, 4.0, 5.0], 0, False),         # patience 0: never
])
def test_stopped_improving_cases(history, patience, stops):
    assert stopped_improving(history, patience) is stops


def test_patience_finishes_a_run_that_stopped_improving(prior, tmp_path):
    """At a learning rate too small to move the weights the held-out reconstruction is flat:
    patience 1 finishes the run at the second validation (step 20 of 40); the folder counts as
    finished, and running it again trains no further."""
    cfg = dataclasses.replace(TCFG, lr=1e-12, warmup_steps=0, eval_every=10, patience=1)
    _, first = train_vae(TINY, cfg, prior, tmp_path, show_progress=False)
    assert first["step"] == 20 and first[STOPPED_EARLY] is True
    assert json.loads((tmp_path / "summary.json").read_text())[STOPPED_EARLY] is True
    assert vae_finished(tmp_path, TINY, cfg)
    _, again = train_vae(TINY, cfg, prior, tmp_path, show_progress=False)
    assert again == json.loads((tmp_path / "summary.json").read_text())
    assert Checkpointer(tmp_path / "checkpoints").latest_step() == 20
    with pytest.raises(ValueError, match="TrainConfig.patience must be an int >= 0, got -1"):
        TrainConfig(patience=-1)


def test_a_checkpoint_saved_before_a_field_existed_compares_as_its_default():
    """A meta config without ``patience`` (checkpoints older than the field) is the run config
    of patience 0, the old behaviour; any other saved value still differs."""
    cfg = dataclasses.replace(TCFG, patience=0)
    meta = {"config": json.loads(json.dumps(run_config(TINY, cfg)))}
    del meta["config"]["train"]["patience"]
    assert saved_run_config(meta) == run_config(TINY, cfg)
    assert saved_run_config(meta) != run_config(TINY, dataclasses.replace(cfg, patience=2))
