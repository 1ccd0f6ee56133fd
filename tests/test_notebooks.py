"""Execute every notebook in notebooks/ on a small results folder; a failing cell fails the test.

The results folder comes from the real pipeline: `dexjax quickstart --scale tiny --out <tmp>`
(once per session). ``DEXJAX_NOTEBOOK_RESULTS=<folder>`` reuses a folder made earlier instead
(``.ci/run`` passes the one its own tiny quickstart made); a quickstart's folder is held to the
same checks as one made here. Each test prints which source it used. The paper comparison (05)
reads a noise-robustness study folder instead: a synthetic one (tests/study_fakes.py), made in
seconds.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("matplotlib")
pytest.importorskip("ipykernel")

ALL_NOTEBOOKS = sorted((REPO / "notebooks").glob("[0-9][0-9]_*.ipynb"))
STUDY_NOTEBOOK = REPO / "notebooks" / "05_paper_comparison.ipynb"
"""Reads a noise-robustness study folder (test_paper_notebook_runs), not a quickstart's."""
NOTEBOOKS = [p for p in ALL_NOTEBOOKS if p != STUDY_NOTEBOOK]
CELL_TIMEOUT_S = 240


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
    cmd = [sys.executable, "-m", "dexjax.cli", "quickstart", "--scale", "tiny", "--out", str(out)]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900, check=False)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout}\n{proc.stderr}"
    return out, "dexjax quickstart --scale tiny"


def test_notebooks_are_built_from_the_script():
    proc = subprocess.run([sys.executable, str(REPO / "notebooks" / "build_notebooks.py"),
                           "--check"], capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr


def test_every_notebook_has_a_results_env_and_paper_command():
    assert len(ALL_NOTEBOOKS) == 5 and STUDY_NOTEBOOK in ALL_NOTEBOOKS, ALL_NOTEBOOKS
    for path in ALL_NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        first = nb.cells[0].source
        assert "DEXJAX_RESULTS" in first and "--scale paper" in first, path.name
        assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), path.name


def execute(path: Path, results: Path, source: str, monkeypatch, gl: str | None = None):
    """The notebook at ``path`` executed with $DEXJAX_RESULTS = ``results`` (a failing cell fails
    the test, naming ``source``); returns its outputs."""
    monkeypatch.setenv("DEXJAX_RESULTS", str(results))
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend keeps figures
    # the kernels compile with the suite's JAX settings and share its persistent compile cache
    monkeypatch.setenv("JAX_PLATFORMS", os.environ.get("JAX_PLATFORMS", "cpu"))
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(Path.home() / ".cache" / "dexjax-jax"))
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1.0")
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
    return [o for cell in nb.cells for o in cell.get("outputs", [])]


def _figures(outputs) -> int:
    return sum("image/png" in o.get("data", {}) for o in outputs)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, small_results, monkeypatch):
    out, source = small_results
    print(f"results from: {source}")
    gl = _working_gl() if "rollout" in path.name else None
    outputs = execute(path, out, source, monkeypatch, gl)
    figures = _figures(outputs)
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

    out, _ = small_results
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
        for seed in (0, 1, 2):  # each training seed's policy, evaluated inside the stage
            latest_checkpoint(out / f"policy_{head}" / f"seed{seed}")
    assert not [k for k in inputs if k.startswith("eval_")]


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

    from dexjax.pipeline import prepare, stage_inputs
    from dexjax.presets import quickstart_config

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


@pytest.fixture
def tiny_study(monkeypatch, tmp_path) -> Path:
    """A noise-robustness study folder of two methods in seconds: the experiment's main with its
    pipeline and training replaced by synthetic rows (tests/study_fakes.py), diagnostics on."""
    from study_fakes import noise_robustness, patch_study

    patch_study(monkeypatch)
    out = tmp_path / "study"
    noise_robustness.main(["--scale", "tiny", "--methods", "default", "paper", "--out", str(out)])
    return out


def test_paper_notebook_runs(tiny_study, monkeypatch):
    """05 on a study folder: per method its four figures (final distance; reduction and noise
    increase; success rate; diagnostics) and the tables of both methods; nothing skipped."""
    outputs = execute(STUDY_NOTEBOOK, tiny_study, "a synthetic tiny study", monkeypatch)
    assert _figures(outputs) == 2 * 4
    text = "".join(o.get("text", "") for o in outputs if o.get("name") == "stdout")
    assert "skipped" not in text and "no noise-robustness study" not in text, text
    assert all(f"method {m}:" in text for m in ("default", "paper")), text
    tables = [o["data"]["text/plain"] for o in outputs
              if "text/plain" in o.get("data", {}) and "image/png" not in o["data"]]
    assert any("latent / direct epochs" in t for t in tables)
    assert any("worst_after_best" in t for t in tables)
