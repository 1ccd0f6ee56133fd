"""Execute every notebook in notebooks/ on a small results folder; a failing cell fails the test.

The results folder comes from the real pipeline: `dexjax quickstart --scale tiny --out <tmp>`
(once per session). ``DEXJAX_NOTEBOOK_RESULTS=<folder>`` reuses a folder made earlier instead
(``.ci/run`` passes the one its own tiny quickstart made); a quickstart's folder is held to the
same checks as one made here.
Only while the command does not exist, a stand-in folder in the same layout is written
(``_fake_quickstart``, for developing the notebooks); each test prints which source it used.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import REPO

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("matplotlib")
pytest.importorskip("ipykernel")

NOTEBOOKS = sorted((REPO / "notebooks").glob("[0-9][0-9]_*.ipynb"))
CELL_TIMEOUT_S = 240


def _quickstart_exists() -> bool:
    return importlib.util.find_spec("dexjax.commands.quickstart") is not None


def _fake_quickstart(out: Path) -> None:
    """A stand-in for `dexjax quickstart --scale tiny`: the layout dexjax.pipeline writes, with
    made-up numbers (for developing the notebooks only; nothing is trained, so no checkpoint)."""
    from dexjax.configs import to_dict
    from dexjax.data.containers import Demo, save
    from dexjax.results import ResultsDir
    from dexjax.sim.task import EnvConfig

    rng = np.random.default_rng(0)
    root = ResultsDir(out)
    root.write_config({"scale": "tiny", "seed": 0}, study="quickstart")
    rt = ResultsDir(out / "retarget")
    rt.write_table("real_sequence", [
        {"frame": t, "finger": f, "residual_m": float(abs(rng.normal(0, 1e-4))),
         "converged": bool(rng.uniform() > 0.02)}
        for t in range(621) for f in ("thumb", "index", "middle", "ring", "pinky")])
    prior = ResultsDir(out / "prior")
    (prior.path / "prior.json").write_text(json.dumps({"fps": 30, "sequences": 0}))
    vae = ResultsDir(out / "vae")
    vae.write_config({"latent_dim": 8, "chunk_len": 5}, study="vae")
    vae.write_table("metrics", [{"step": s, "loss": 1.0 / (s + 1), "recon": 0.8 / (s + 1),
                                 "kl": 0.05, "val_joint_rad": 0.1 / (s + 1) if s % 50 == 0
                                 else ""} for s in range(0, 200, 10)])
    sweep = ResultsDir(out / "sweep")
    sweep.write_config({"latent_dims": [4, 8], "chunk_lens": [5, 10]}, study="vae_sweep")
    sweep.write_table("sweep", [
        {"latent_dim": d, "chunk_len": n, "seed": s, "val_joint_rad": 0.1 / d + 0.01 * n
         + 0.001 * s, "val_wrist_mm": 5.0 / d + n * 0.1, "kl": 0.1, "train_s": 1.0}
        for d in (4, 8) for n in (5, 10) for s in (0, 1)])
    demos = ResultsDir(out / "demos")
    start = np.zeros(25)
    start[16:19], start[19], start[23] = (0.0, 0.0, 0.25), 1.0, 1.0  # identity rot6d, 25 cm up
    still = np.tile(start, (20, 1))
    index = {"fps": 30.0, "task": to_dict(EnvConfig()), "demos": []}
    for i, ok in enumerate((True, False)):
        save(demos.path / f"demo_{i}.npz", Demo(
            actions=still, robot_state=still, fps=30.0,
            object_pose=np.tile([0.02 * i, 0, 0.05, 1, 0, 0, 0], (20, 1))))
        index["demos"].append({"name": f"demo_{i}", "file": f"demo_{i}.npz", "passed": ok,
                               "success": ok})
    (demos.path / "index.json").write_text(json.dumps(index))
    for head in ("latent", "direct"):
        pr = ResultsDir(out / f"policy_{head}")
        pr.write_config({"policy": {"head": head}}, study="policy")
        pr.write_table("policy_loss", [{"epoch": e + 1, "loss": 1.0 / (e + 1)} for e in range(20)])
        evals = []
        for e in (5, 10, 20):
            m = float(rng.uniform(0.01, 0.1))
            evals.append({"epoch": e, "config": head, "noise": 1.0, "final_dist_m": m,
                          "final_dist_m_lo": m - 0.01, "final_dist_m_hi": m + 0.01})
        pr.write_table("policy_evals", evals)
    ev = ResultsDir(out / "eval")
    rows = []
    for head in ("latent", "direct"):
        for z in (0.0, 1.0):
            for e in range(4):
                d = float(rng.uniform(0.0, 0.05 if head == "latent" else 0.15))
                rows.append({"config": head, "seed": 0, "episode": e, "final_dist_m": d,
                             "success": d < 0.03, "lifted": True, "nan": False, "noise": z})
    rows[-1].update(final_dist_m=float("nan"), nan=True, success=False)
    ev.write_table("episodes", rows)


def _working_gl() -> str | None:
    """A MUJOCO_GL backend that renders here (the current one first), or None."""
    probe = ("import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom "
             "size=\".1\"/></worldbody></mujoco>'); r = mujoco.Renderer(m, 8, 8)")
    for gl in dict.fromkeys([os.environ.get("MUJOCO_GL"), "egl", "osmesa", "glfw"]):
        if gl is None:
            continue
        env = dict(os.environ, MUJOCO_GL=gl)
        if subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                          timeout=60, check=False).returncode == 0:
            return gl
    return None


@pytest.fixture(scope="session")
def small_results(tmp_path_factory) -> tuple[Path, str]:
    given = os.environ.get("DEXJAX_NOTEBOOK_RESULTS")  # reuse a folder made earlier
    if given:
        config = Path(given) / "config.json"
        made_by = json.loads(config.read_text()).get("study") if config.is_file() else None
        if made_by == "quickstart":
            return Path(given), f"dexjax quickstart (reused: $DEXJAX_NOTEBOOK_RESULTS={given})"
        return Path(given), f"$DEXJAX_NOTEBOOK_RESULTS={given}"
    out = tmp_path_factory.mktemp("quickstart") / "results"
    if _quickstart_exists():
        cmd = [sys.executable, "-m", "dexjax.cli", "quickstart", "--scale", "tiny",
               "--out", str(out)]
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900,
                              check=False)
        assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout}\n{proc.stderr}"
        return out, "dexjax quickstart --scale tiny"
    _fake_quickstart(out)
    return out, "stand-in folder (dexjax quickstart does not exist yet)"


def test_notebooks_are_built_from_the_script():
    proc = subprocess.run([sys.executable, str(REPO / "notebooks" / "build_notebooks.py"),
                           "--check"], capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr


def test_every_notebook_has_a_results_env_and_paper_command():
    assert len(NOTEBOOKS) == 4, NOTEBOOKS
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        first = nb.cells[0].source
        assert "DEXJAX_RESULTS" in first and "--scale paper" in first, path.name
        assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), path.name


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, small_results, monkeypatch):
    out, source = small_results
    print(f"results from: {source}")
    monkeypatch.setenv("DEXJAX_RESULTS", str(out))
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend keeps figures
    # the kernels compile with the suite's JAX settings and share its persistent compile cache
    monkeypatch.setenv("JAX_PLATFORMS", os.environ.get("JAX_PLATFORMS", "cpu"))
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(Path.home() / ".cache" / "dexjax-jax"))
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1.0")
    gl = _working_gl() if "rollout" in path.name else None
    if gl:
        monkeypatch.setenv("MUJOCO_GL", gl)
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(path.parent)}})
    try:
        client.execute()
    except nbclient.exceptions.CellExecutionError as e:
        pytest.fail(f"{path.name} (results: {source}) failed:\n{e}")
    keep = os.environ.get("DEXJAX_EXECUTED_NOTEBOOKS")  # a folder to keep executed copies in
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        nbformat.write(nb, Path(keep) / path.name)
    outputs = [o for cell in nb.cells for o in cell.get("outputs", [])]
    figures = sum("image/png" in o.get("data", {}) for o in outputs)
    assert figures >= 1, f"{path.name} drew no figure"
    skipped = [o["text"].strip() for o in outputs
               if o.get("name") == "stdout" and "skipped" in o.get("text", "")]
    for text in skipped:
        print(f"{path.name}: {text}")
    if source.startswith("dexjax quickstart"):  # the real pipeline makes everything they need
        unexpected = [t for t in skipped if not ("rendering" in t and gl is None)]
        assert not unexpected, f"{path.name} skipped parts on quickstart results: {unexpected}"


def test_quickstart_summary_records_each_stages_inputs(small_results):
    """summary.json names what made each stage: the sha256 of every input file it consumed."""
    import hashlib

    from dexjax.hand.model import REAL_SEQUENCE, asset_path
    from dexjax.pipeline import demo_files, latest_checkpoint
    from dexjax.results import content_hash

    out, source = small_results
    if source.startswith("stand-in"):
        pytest.skip("the stand-in folder records no stage inputs")
    inputs = json.loads((out / "summary.json").read_text())["inputs"]

    def sha(path: Path) -> str:
        return hashlib.sha256(path.read_bytes()).hexdigest()

    assert inputs["retarget"] == {str(asset_path(REAL_SEQUENCE)): sha(asset_path(REAL_SEQUENCE))}
    assert inputs["prior"] == {} and inputs["demos"] == {}
    assert inputs["vae"] == {"prior/prior.npz": sha(out / "prior" / "prior.npz")}
    vae_ckpt = latest_checkpoint(out / "vae")
    demos = {p.relative_to(out).as_posix(): sha(p) for p in demo_files(out / "demos")}
    assert len(demos) > 1 and "demos/index.json" in demos
    assert inputs["cover"] == {"prior/prior.npz": sha(out / "prior" / "prior.npz"),
                               vae_ckpt.relative_to(out).as_posix(): content_hash(vae_ckpt),
                               **demos}
    for head in ("latent", "direct"):
        assert inputs[f"policy_{head}"] == {
            vae_ckpt.relative_to(out).as_posix(): content_hash(vae_ckpt), **demos}
        ckpt = latest_checkpoint(out / f"policy_{head}")
        for noise in ("0", "1"):
            assert inputs[f"eval_{head}_noise{noise}"] == {
                ckpt.relative_to(out).as_posix(): content_hash(ckpt)}


def test_check_unchanged_names_the_changed_input():
    from dexjax.pipeline import check_unchanged

    recorded = {"cover": {"demos/index.json": "a" * 64, "prior/prior.npz": "b" * 64}}
    check_unchanged("cover", recorded, {"demos/index.json": "a" * 64})  # same: reused
    check_unchanged("policy_latent", recorded, {"demos/index.json": "c" * 64})  # no record
    with pytest.raises(ValueError, match=r"stage cover: its input prior/prior.npz changed.*"
                                         r"sha256 bbbbbbbbbbbb\.\.\. then, dddddddddddd\.\.\. now"):
        check_unchanged("cover", recorded, {"demos/index.json": "a" * 64,
                                            "prior/prior.npz": "d" * 64})


def test_resume_refuses_a_stage_whose_input_changed(small_results, tmp_path):
    """A finished quickstart folder whose demos were edited afterwards: preparing it again
    refuses to reuse the cover report made from the old demos, naming the edited file."""
    import dataclasses
    import shutil

    from dexjax.pipeline import prepare, quickstart_config, stage_inputs

    out, source = small_results
    if not source.startswith("dexjax quickstart"):
        pytest.skip("needs a real quickstart folder")
    copy = tmp_path / "results"
    shutil.copytree(out, copy)
    cfg = dataclasses.replace(quickstart_config("tiny"), real_sequence="")  # no retarget here
    prepare(cfg, copy, log=lambda _: None, inputs=stage_inputs(copy))  # unchanged: reused
    with (copy / "demos" / "index.json").open("a") as fh:
        fh.write("\n")  # same JSON, other bytes
    with pytest.raises(ValueError, match=r"stage cover: its input demos/index.json changed"):
        prepare(cfg, copy, log=lambda _: None, inputs=stage_inputs(copy))
