"""What every study (experiments/noise_robustness.py, num_demos.py) shares: the method words it
runs under, the flags it refuses, its folder's identity, and its seed-level summary.

A study runs each method word of ``methods`` (dexjax.presets.METHODS) on its own prepared
pipeline (``method_pipeline``: the paper's chunks are in world coordinates, so its VAE differs),
and tags every row with ``method``. Its results folder records the study's whole config (the
methods and every value each set) before any work; a later run into the same folder with other
settings is refused in one line (``check_study_folder``), so no folder ever mixes two methods,
two epoch units or two candidate settings.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dexjax import schema as S
from dexjax.configs import UsageError, to_dict
from dexjax.presets import QuickstartConfig, check_method_flags, method_settings
from dexjax.results import ResultsDir
from dexjax.stats import study_summary
from dexjax.train.checkpoint import config_differences

STUDY_FIELDS: dict[str, str] = {
    "seeds": "--seeds",
    "noise_levels": "--noise-levels",
    "policy_train.epochs": "--epochs",
    "policy_train.eval_every": "--eval-every",
    "policy_train.checkpoint_every": "--eval-every (checkpoints at every evaluation)",
    "policy_train.seed": "--seeds",
    "policy_train.policy.head": "(both heads are trained)",
    "eval.noise": "--noise-levels",
    "eval.seed": "--seeds (each training seed evaluates with its own episode seed)",
}
"""The QuickstartConfig fields a study sets itself, and the study flag that sets each."""


def check_base_flags(base: QuickstartConfig, given: Sequence[str],
                     methods: Sequence[str]) -> None:
    """UsageError in one line for a ``--base.*`` flag the study would override (``given``: the
    dotted fields set, dexjax.configs.given_fields) or that a method word sets otherwise."""
    for path in given:
        if path in STUDY_FIELDS:
            raise UsageError(f"--base.{path.replace('_', '-')} is set by the study itself; use "
                             f"{STUDY_FIELDS[path]}")
    for method in methods:
        try:
            check_method_flags(base, list(given), method, prefix="base.")
        except ValueError as e:
            raise UsageError(str(e)) from None


def check_methods(methods: Sequence[str]) -> tuple[str, ...]:
    """``methods`` as a tuple, each a known method word, none twice (UsageError otherwise)."""
    methods = tuple(methods)
    if not methods or len(set(methods)) != len(methods):
        raise UsageError(f"--methods {' '.join(methods)}: expected distinct method words")
    for m in methods:
        try:
            method_settings(m)
        except ValueError as e:
            raise UsageError(f"--methods: {e}") from None
    return methods


def method_pipeline(root: Path, method: str) -> Path:
    """The prepared pipeline (prior, VAE, demos, cover) of ``method`` under ``root``."""
    return Path(root) / method


def method_folder(out: Path, method: str) -> Path:
    """Where a study keeps the policies of ``method``."""
    return Path(out) / method


def study_record(cfg: Any, methods: Sequence[str], study: str) -> dict:
    """What a study folder's config.json holds: the study's config, its methods and every value
    each method set (dexjax.presets.method_settings)."""
    return {"study": study, **to_dict(cfg), "methods": list(methods),
            "method_settings": {m: method_settings(m) for m in methods}}


def check_study_folder(out: Path, record: dict) -> None:
    """UsageError in one line when ``out`` holds a study made with other settings than
    ``record`` (another method, epoch unit, candidate...), naming the first differences;
    nothing is written then. A new folder, or one of the same settings (a resume), passes."""
    path = Path(out) / "config.json"
    if not path.exists():
        return
    before = {k: v for k, v in json.loads(path.read_text()).items() if k != "created"}
    now = json.loads(json.dumps(record, default=str))
    diff = config_differences(before, now)
    if diff:
        raise UsageError(f"{out} holds a study made with other settings ({'; '.join(diff[:3])}"
                         f"{'; ...' if len(diff) > 3 else ''}); use a new --out folder, or the "
                         "same settings to resume it")


def write_study_config(out: Path, record: dict) -> None:
    """config.json of the study folder (after ``check_study_folder``)."""
    ResultsDir(out).write_config({k: v for k, v in record.items() if k != "study"},
                                 study=record["study"])


def vae_record(pipeline: Path) -> dict:
    """The VAE a comparison decodes with: its held-out reconstruction (normalised, rad, mm, deg:
    the VAE run's summary.json) and its ``vae cover`` report (decoder floor, decoded replay,
    coverage), so no comparison hides an under-trained VAE."""
    summary = json.loads((Path(pipeline) / "vae" / "summary.json").read_text())
    cover = json.loads((Path(pipeline) / "vae_cover.json").read_text())
    held_out = {c: summary[c] for c in S.VALIDATION if c in summary}
    return {"held_out": {"step": summary.get(S.STEP), **held_out}, "cover": cover}


def summarise_methods(rows: Sequence[dict], methods: Sequence[str],
                      pipelines: dict[str, Path]) -> dict:
    """summary.json of a study: per method, dexjax.stats.study_summary of its rows (reduction,
    noise-induced increase, epochs to accuracy, seed-level intervals, NaN episodes) and the
    VAE's record (``vae_record``)."""
    out = {}
    for m in methods:
        mine = [r for r in rows if r[S.METHOD] == m]
        out[m] = {**study_summary(mine), "vae": vae_record(pipelines[m])}
    return out


def split_rows(rows: Sequence[dict], key: str) -> dict[Any, list[dict]]:
    """Rows grouped by the value of column ``key`` (in order of first appearance)."""
    groups: dict[Any, list[dict]] = {}
    for r in rows:
        groups.setdefault(r[key], []).append(r)
    return groups
