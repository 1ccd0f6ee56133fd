"""benchmarks/bench_study.py at a tiny size on the CPU (slow: four MJX compiles): it ends with one
JSON result line, and the study program's rows equal the old per-seed, per-noise path's (the same
episodes: same keys, float32 rounding only)."""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


@pytest.mark.slow
def test_tiny_study_bench_prints_its_line_and_the_paths_agree():
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks", "bench_study.py"), "--tiny",
         "--seeds", "2", "--noise", "0", "1", "--episodes", "3", "--batch", "4",
         "--old-batch", "2", "--steps", "4", "--head", "latent"],
        capture_output=True, text=True, check=True, cwd=ROOT, timeout=900).stdout
    line = json.loads(out.strip().splitlines()[-1])
    assert line["bench"] == "study" and line["ours_per_s"] > 0
    assert set(line["baselines"]) == {"evaluate_one_program", "study_per_seed_noise"}
    assert line["settings"]["total_episodes"] == 12
    assert {name: acc["episodes"] for name, acc in line["accuracy"].items()
            if "episodes" in acc} == {"study": 12, "evaluate_one_program": 12,
                                      "study_per_seed_noise": 12}
    agree = line["accuracy"]["study_vs_per_seed_noise"]
    assert agree["max_abs_final_dist_diff_m"] < 1e-5 and agree["success_mismatches"] == 0
