"""A non-editable install works on its own: the wheel holds py.typed, every file of assets/ and the
shipped real sequence with its notice, and an installed copy run from another folder finds them
(the hand model loads, the quickstart's default real sequence is the shipped file)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import REAL_SEQUENCE as SHARED_SEQUENCE
from conftest import REPO

from dexjax.hand.model import REAL_SEQUENCE, asset_path

ASSET_FILES = sorted(p.relative_to(REPO).as_posix() for p in (REPO / "assets").rglob("*")
                     if p.is_file())


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """`pip wheel . --no-deps` of a copy of the build's inputs (the build writes build/ and
    *.egg-info into its source folder, which stays untouched this way; links stay links)."""
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    for name in ("dexjax", "assets"):
        shutil.copytree(REPO / name, src / name, symlinks=True,
                        ignore=shutil.ignore_patterns("__pycache__"))
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-w",
                           str(out)], capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (path,) = out.glob("dexjax-*.whl")
    return path


def test_wheel_holds_py_typed_and_every_asset(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "dexjax/py.typed" in names
    assert ASSET_FILES and any(f.endswith(".xml") for f in ASSET_FILES)
    missing = [f for f in ASSET_FILES if f"dexjax/{f}" not in names]
    assert not missing, f"assets missing from {wheel.name}: {missing}"
    assert f"dexjax/assets/{REAL_SEQUENCE}" in names


_PROBE = """
import json, sys
import dexjax, dexjax.pipeline
from dexjax.cli import main
from dexjax.hand.model import REAL_SEQUENCE, asset_path, load_hand_mjmodel
import numpy as np

seen = {}
dexjax.pipeline.run_quickstart = lambda cfg, out: seen.setdefault("cfg", cfg)
main(["quickstart", "--scale", "tiny", "--out", "results"])
print(json.dumps({"package": dexjax.__file__, "hand": str(asset_path("hand.xml")),
                  "bodies": load_hand_mjmodel().nbody, "real": str(asset_path(REAL_SEQUENCE)),
                  "shape": list(np.load(asset_path(REAL_SEQUENCE)).shape),
                  "quickstart_real_sequence": seen["cfg"].real_sequence}))
"""


def test_installed_copy_finds_its_assets_from_another_folder(wheel, tmp_path):
    site = tmp_path / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index",
                           "--target", str(site), str(wheel)], capture_output=True, text=True,
                          timeout=600, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    elsewhere = tmp_path / "elsewhere"  # no checkout, no ../shared beside it
    elsewhere.mkdir()
    env = dict(os.environ, PYTHONPATH=str(site), JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", _PROBE], cwd=elsewhere, env=env,
                          capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    installed = site / "dexjax"
    assert Path(got["package"]).parent == installed
    assert Path(got["hand"]) == installed / "assets" / "hand.xml" and got["bodies"] > 1
    assert Path(got["real"]) == installed / "assets" / REAL_SEQUENCE
    assert got["shape"] == [621, 21, 3]
    assert got["quickstart_real_sequence"] == got["real"]


def test_shipped_real_sequence_and_its_notice():
    path = asset_path(REAL_SEQUENCE)
    assert path.resolve() == (REPO / "assets" / REAL_SEQUENCE).resolve()
    kp = np.load(path)
    assert kp.shape == (621, 21, 3) and kp.dtype == np.float64 and np.isfinite(kp).all()
    if SHARED_SEQUENCE.is_file():  # the copy is the original, value for value
        np.testing.assert_array_equal(kp, np.load(SHARED_SEQUENCE))
    notice = (path.parent / "README.md").read_text()
    for text in ("dex-retargeting", "MIT License", "Copyright (c) 2023 Yuzhe Qin",
                 "The above copyright notice and this permission notice shall be included"):
        assert text in notice, text
