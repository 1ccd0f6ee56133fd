"""The house rules of DESIGN.md, checked on the source: imports run downhill (the import-linter
layers contract in pyproject.toml, by `lint-imports`), no module over 450 lines, and the physics
stepped only by the two simulator modules."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "dexjax"
MAX_LINES = 450
SIMULATORS = {"dexjax/sim/env.py", "dexjax/sim/cenv.py"}


def modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def test_imports_keep_the_layers_contract():
    exe = shutil.which("lint-imports") or str(Path(sys.executable).parent / "lint-imports")
    if not Path(exe).exists():
        pytest.fail("lint-imports is missing: pip install -e '.[test]' (import-linter)")
    out = subprocess.run([exe, "--no-cache"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert "1 kept, 0 broken" in out.stdout


def test_no_module_is_over_450_lines():
    long = {str(p.relative_to(ROOT)): n for p in modules()
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def test_physics_is_stepped_only_by_the_simulator_modules():
    step = re.compile(r"\b(mujoco\.mj_step|mjx\.step|mj_step)\s*\(")
    callers = {str(p.relative_to(ROOT)) for p in modules() if step.search(p.read_text())}
    assert callers <= SIMULATORS, f"physics stepped outside {sorted(SIMULATORS)}: {callers - SIMULATORS}"
