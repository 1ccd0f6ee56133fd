"""The studies (experiments/noise_robustness.py, num_demos.py) as modules, and their pipeline and
training replaced by synthetic rows, so a whole study folder is written in seconds
(tests/test_study.py checks the machinery on it, tests/test_paper_notebook.py executes the paper
notebook against it).

The synthetic episodes: the latent head 20% closer to the goal than the direct one; the
diagnostics rows: every S.DIAGNOSTIC_COLUMNS value, latent-only ones NaN for the direct head.
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np

from dexjax import schema as S
from dexjax.evaluate.epoch_rows import write_rows
from dexjax.results import ResultsDir
from dexjax.study import DIAGNOSTICS_FILE, policy_train_config

REPO = Path(__file__).resolve().parents[1]


def experiment(name: str):
    """experiments/<name>.py as a module (loaded once: later calls return the same module)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, REPO / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


noise_robustness = experiment("noise_robustness")
num_demos = experiment("num_demos")


def fake_rows(head, seeds, epochs, eval_every, noise_levels, method, k=4):
    """Episode rows as train_and_evaluate returns them: latent 20% closer than direct."""
    rng = np.random.default_rng(len(head))
    rows = []
    for seed in seeds:
        for epoch in range(eval_every, epochs + 1, eval_every):
            for noise in noise_levels:
                for ep in range(k):
                    d = (0.05 if head == "latent" else 0.0625) * (1 + 0.1 * rng.standard_normal())
                    rows.append({S.CONFIG: f"noise{noise:g}", S.SEED: seed, S.EPISODE: ep,
                                 S.FINAL_DIST: d, S.SUCCESS: d < 0.055, S.LIFTED: True,
                                 S.NAN: False, S.NOISE: noise, S.HEAD: head, S.EPOCH: epoch,
                                 S.TRAIN_SEED: seed, S.METHOD: method, S.EPOCH_UNIT: "act",
                                 S.STEPS: epoch * 2, S.SAMPLES: epoch * 15})
    return rows


def fake_diagnostics(head, seed, epoch):
    """One diagnostics row's S.DIAGNOSTIC_COLUMNS values (latent-only columns NaN for direct)."""
    latent_only = {c for cols in (S.TRAIN_DIAGNOSTIC, S.HELDOUT_DIAGNOSTIC)
                   for k, c in cols.items() if k in S.LATENT_DIAGNOSTICS}
    return {c: math.nan if head != "latent" and c in latent_only else
            (1.0 + 0.1 * i + 0.01 * epoch + 0.5 * seed) * (0.8 if head == "latent" else 1.0)
            for i, c in enumerate(S.DIAGNOSTIC_COLUMNS)}


def patch_study(monkeypatch) -> list:
    """Both experiments with prepare and train_and_evaluate replaced (the fake training writes
    each seed's diagnostics.jsonl when asked to); returns the list of calls made, filled as the
    study runs: (base config, head, extra columns)."""
    calls = []

    def prepare(cfg, out, *a, **k):
        (out / "vae").mkdir(parents=True, exist_ok=True)
        (out / "vae" / "summary.json").write_text(json.dumps(
            {S.STEP: 10, S.VAL_RECON: 0.1, S.VAL_JOINT_RAD: 0.02, S.VAL_WRIST_DIST_MM: 3.0,
             S.VAL_ROT_DEG: 1.0}))
        (out / "vae_cover.json").write_text(json.dumps({"replay": {"lifted": 1.0}}))
        return type("Prep", (), {"demos": list(range(6)), "vae_dir": out / "vae",
                                 "env_cfg": None})()

    def train(base, prep, head, seeds, epochs, eval_every, noise_levels, outs, demos=None,
              log=print, diagnostics=False, **columns):
        calls.append((base, head, columns))
        for seed, out in zip(seeds, outs):  # the record training leaves
            ResultsDir(out).write_config(policy_train_config(
                base, head, seed, epochs=epochs, eval_every=eval_every,
                checkpoint_every=eval_every), study="policy")
        rows = [{**r, **columns}
                for r in fake_rows(head, seeds, epochs, eval_every, noise_levels,
                                   columns[S.METHOD])]
        if diagnostics:
            for seed, out in zip(seeds, outs):
                write_rows(out / DIAGNOSTICS_FILE, [
                    {S.EPOCH: e, S.TRAIN_SEED: seed, S.EPOCH_UNIT: "act", S.STEPS: e * 2,
                     S.SAMPLES: e * 15, S.HEAD: head, **columns,
                     **fake_diagnostics(head, seed, e)}
                    for e in range(eval_every, epochs + 1, eval_every)])
        return rows

    for mod in (noise_robustness, num_demos):
        monkeypatch.setattr(mod, "prepare", prepare)
        monkeypatch.setattr(mod, "train_and_evaluate", train)
    return calls
