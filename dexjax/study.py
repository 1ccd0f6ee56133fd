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
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax

from dexjax import schema as S
from dexjax.configs import UsageError, from_dict, save_json, to_dict
from dexjax.evaluate.epoch_rows import read_rows, write_rows
from dexjax.evaluate.study import StudyEvaluator, seed_policy
from dexjax.presets import QuickstartConfig, check_method_flags, method_settings
from dexjax.results import ResultsDir
from dexjax.stats import study_summary
from dexjax.train.checkpoint import config_differences
from dexjax.train.policy_config import PolicyTrainConfig, progress_columns
from dexjax.train.policy_data import make_normalizer, make_policy_data
from dexjax.train.policy_diagnostics import diagnostics_row
from dexjax.train.policy_loop import train_policies
from dexjax.train.vae_checkpoint import load_vae

TASK_FILE = "task.json"
"""Beside a trained policy's config.json: the task (EnvConfig: the demos' goal, start pose and
episode length) it was trained for, which `dexjax evaluate` runs by default."""

DIAGNOSTICS_FILE = "diagnostics.jsonl"
"""Beside a study policy's episodes.jsonl: one row of dexjax.train.policy_diagnostics per
evaluated epoch (S.DIAGNOSTIC_COLUMNS with head, train seed and epoch)."""


@dataclasses.dataclass(frozen=True)
class Prepared:
    """What step 2 of the method needs: the VAE results folder, the validated demos, the task.

    Attributes:
        vae_dir: the VAE's results folder (checkpoints inside).
        demos: the demos that passed validation (list of dexjax.data.containers.Demo).
        env_cfg: the task with the demos' goal and start pose (dexjax.sim.task.EnvConfig).
    """

    vae_dir: Path
    demos: list
    env_cfg: object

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
    nothing is written then. A new folder, or one of the same settings (a resume), passes. The
    base fields the study sets itself (STUDY_FIELDS) are not compared: the study's own flags,
    which are, decide them; nor are those every method of the study sets (its method words,
    which are compared, decide them: a paper-only study ignores the base's EMA)."""
    path = Path(out) / "config.json"
    if not path.exists():
        return
    before = {k: v for k, v in json.loads(path.read_text()).items() if k != "created"}
    if "base" in before:  # a field added since compares as its default
        before["base"] = as_json(from_dict(QuickstartConfig, before["base"]))
    now = json.loads(json.dumps(record, default=str))
    overridden = set.intersection(*(set(method_settings(m)) for m in record["methods"]))
    diff = [d for d in config_differences(before, now)
            if not any(d.startswith(f"base.{f}:") for f in (*STUDY_FIELDS, *overridden))]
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
                      pipelines: dict[str, Path], diagnostics: Sequence[dict] = ()) -> dict:
    """summary.json of a study: per method, dexjax.stats.study_summary of its rows (reduction,
    noise-induced increase, epochs to accuracy, stability, seed-level intervals, NaN episodes),
    the VAE's record (``vae_record``) and, with ``diagnostics`` rows, the checkpoint chosen by
    the held-out loss (``selected_by_heldout_loss``)."""
    out = {}
    for m in methods:
        mine = [r for r in rows if r[S.METHOD] == m]
        out[m] = {**study_summary(mine), "vae": vae_record(pipelines[m])}
        diag = [d for d in diagnostics if d[S.METHOD] == m]
        if diag:
            out[m]["selected_by_heldout_loss"] = selected_by_heldout_loss(mine, diag)
    return out


def heldout_choice(diagnostics: Sequence[dict]) -> dict[tuple, int]:
    """{(head, train_seed): the evaluated epoch of lowest held-out BC loss} (the same rule for
    both heads; a checkpoint is kept at every evaluation)."""
    best: dict[tuple, tuple[float, int]] = {}
    loss = S.HELDOUT_DIAGNOSTIC[S.BC_LOSS]
    for d in diagnostics:
        key, value = (d[S.HEAD], d[S.TRAIN_SEED]), (float(d[loss]), int(d[S.EPOCH]))
        best[key] = min(best.get(key, value), value)
    return {k: v[1] for k, v in best.items()}


def selected_by_heldout_loss(rows: Sequence[dict], diagnostics: Sequence[dict]) -> dict:
    """The study as if each policy were the checkpoint of its lowest held-out loss
    (``heldout_choice``): dexjax.stats.study_summary's reduction and rates on those rows, with
    every (head, seed)'s chosen epoch. The chosen rows are relabelled as one evaluation (epoch,
    steps and samples 1) so that the heads pair across their different epochs."""
    choice = heldout_choice(diagnostics)
    chosen = [{**r, S.EPOCH: 1, S.STEPS: 1, S.SAMPLES: 1} for r in rows
              if choice.get((r[S.HEAD], r[S.TRAIN_SEED])) == r[S.EPOCH]]
    summary = study_summary(chosen)
    return {"epochs": {f"{h}/seed{s}": e for (h, s), e in sorted(choice.items())},
            "reduction": {n: v["1"] for n, v in summary["reduction"].items()},
            "rates": {h: {n: v["1"] for n, v in by_noise.items()}
                      for h, by_noise in summary["rates"].items()}}


def check_heads_alike(folders: dict[str, Path]) -> None:
    """ValueError naming the first difference when the recorded training settings of the study
    policies in ``folders`` ({head: folder}) differ in anything but the head (and the seed):
    both heads get the same budget, data, recipe, checkpoint rule and evaluation."""
    recorded = {h: recorded_config(f) for h, f in folders.items()}
    base = None
    for head, cfg in recorded.items():
        if cfg is None:
            raise ValueError(f"{folders[head]}: no config.json (the policy was never trained)")
        cfg = json.loads(json.dumps(cfg))
        cfg["policy"].pop("head"), cfg.pop("seed")
        if base is None:
            base = (head, cfg)
        elif cfg != base[1]:
            diff = config_differences(base[1], cfg)
            raise ValueError(f"the {base[0]} and {head} policies of this study were trained with "
                             f"other settings: {diff[0]}; expected the same but for the head")


def split_rows(rows: Sequence[dict], key: str) -> dict[Any, list[dict]]:
    """Rows grouped by the value of column ``key`` (in order of first appearance)."""
    groups: dict[Any, list[dict]] = {}
    for r in rows:
        groups.setdefault(r[key], []).append(r)
    return groups


def policy_train_config(cfg: QuickstartConfig, head: str, seed: int, **changes
                        ) -> PolicyTrainConfig:
    """The behaviour-cloning config of ``head`` and training ``seed`` (plus ``changes``)."""
    pol = dataclasses.replace(cfg.policy_train.policy, head=head)
    return dataclasses.replace(cfg.policy_train, policy=pol, seed=seed, **changes)


class Diagnosed:
    """The study's evaluation hook with the policy diagnostics beside it: every call evaluates
    the seeds closed loop (``evaluator``, a StudyEvaluator) and appends, per seed, one
    dexjax.train.policy_diagnostics row (on the demos trained on and on the held-out ones) to
    ``paths[i]`` (.jsonl, read back on construction so a resumed study keeps its rows)."""

    def __init__(self, evaluator: StudyEvaluator, vae, train_data, heldout_data,
                 paths: Sequence[Path], columns: Callable[[int], dict],
                 log: Callable[[str], None] | None = None, **extra):
        self.evaluator, self.vae, self.log = evaluator, vae, log
        self.train_data, self.heldout_data = train_data, heldout_data
        self.paths, self.columns, self.extra = list(paths), columns, extra
        self.rows = [read_rows(p) for p in self.paths]

    def __call__(self, policy, epoch: int) -> list[dict]:
        out = self.evaluator(policy, epoch)
        if all(any(r[S.EPOCH] == epoch for r in rows) for rows in self.rows):
            return out  # measured already (see StudyEvaluator: the same seeded run)
        t0 = time.perf_counter()
        for i, seed in enumerate(self.evaluator.seeds):
            row = diagnostics_row(seed_policy(policy, i), self.vae, self.train_data,
                                  self.heldout_data, jax.random.PRNGKey(epoch))
            self.rows[i] = [r for r in self.rows[i] if r[S.EPOCH] != epoch] + [
                {S.EPOCH: epoch, S.TRAIN_SEED: seed, **self.columns(epoch), **self.extra, **row}]
            write_rows(self.paths[i], self.rows[i])
        if self.log:
            self.log(f"epoch {epoch}: diagnostics of {len(self.paths)} seeds in "
                     f"{time.perf_counter() - t0:.1f} s")
        return out


def train_and_evaluate(cfg: QuickstartConfig, prep: Prepared, head: str, seeds: Sequence[int],
                       epochs: int, eval_every: int, noise_levels: Sequence[float],
                       outs: Sequence[Path], demos: list | None = None,
                       log: Callable[[str], None] = print, diagnostics: bool = False,
                       checkpoint_every: int = 0, **columns) -> list[dict]:
    """Behaviour-cloning runs of ``head``, one per seed, trained together (seeds vmapped:
    dexjax.train.policy_loop.train_policies), with closed-loop evaluations every ``eval_every``
    epochs (and at the end) of every seed at every noise level in one program
    (dexjax.evaluate.study.StudyEvaluator); returns every episode row with ``epoch``,
    ``epoch_unit``, ``steps``, ``samples``, ``head``, ``train_seed`` and ``columns`` added.

    Seed ``seeds[i]`` checkpoints into ``outs[i]`` (every ``checkpoint_every`` epochs; 0: at
    every evaluation) and its rows go to
    ``outs[i]/episodes.jsonl`` after every evaluation, so an interrupted run resumes with both;
    seeds already trained and evaluated there are not trained again. ``demos``: the demos to
    train on (default: all of ``prep``'s); with ``diagnostics`` the held-out ones (the rest of
    ``prep.demos``, or the training demos when none is left) are measured too, into
    ``outs[i]/diagnostics.jsonl`` (``Diagnosed``)."""
    if len(outs) != len(seeds):
        raise ValueError(f"{len(outs)} output folders for {len(seeds)} seeds; expected one each")
    demos = prep.demos if demos is None else demos
    tcfg = policy_train_config(cfg, head, seeds[0], epochs=epochs, eval_every=eval_every,
                               checkpoint_every=checkpoint_every or eval_every)
    windows = sum(d.num_frames for d in demos)
    at = lambda epoch: progress_columns(tcfg, epoch, windows, len(demos))
    extra = {S.HEAD: head, **columns}
    done = [i for i, (s, out) in enumerate(zip(seeds, outs))
            if recorded_config(out) == as_json(dataclasses.replace(tcfg, seed=int(s)))
            and epochs in StudyEvaluator(prep.env_cfg, cfg.eval, noise_levels, [s],
                                         [out / "episodes.jsonl"]).evaluated_epochs(0)]
    rows = [r for i in done for r in read_rows(outs[i] / "episodes.jsonl")]
    for i in done:
        log(f"{outs[i]}: trained and evaluated to epoch {epochs} already (its episodes.jsonl)")
    todo = [i for i in range(len(seeds)) if i not in done]
    if not todo:
        return rows
    for i in todo:
        save_json(prep.env_cfg, outs[i] / TASK_FILE)
    hook = StudyEvaluator(prep.env_cfg, cfg.eval, noise_levels, [seeds[i] for i in todo],
                          [outs[i] / "episodes.jsonl" for i in todo], columns=at, log=log,
                          **extra)
    evaluate = hook
    if diagnostics:  # the data normalised as train_policies normalises it (its Normalizer)
        vae = load_vae(prep.vae_dir)
        norm = make_normalizer(vae.mean, vae.std, vae.state_mean, vae.state_std, demos,
                               tcfg.policy.object_input)
        heldout = prep.demos[len(demos):] or demos
        evaluate = Diagnosed(hook, vae, make_policy_data(demos, norm),
                             make_policy_data(heldout, norm),
                             [outs[i] / DIAGNOSTICS_FILE for i in todo], at, log, **extra)
    fits = train_policies(tcfg, demos, prep.vae_dir, [seeds[i] for i in todo],
                          [outs[i] for i in todo], eval_stacked=evaluate, log=log)
    if any(epochs not in hook.evaluated_epochs(j) for j in range(len(todo))):
        evaluate(stack_policies([f.policy for f in fits]), epochs)  # the last epoch, always
    return rows + [r for log_ in hook.logs for r in log_.rows]


def evaluated_so_far(folders: Sequence[Path]) -> list[dict]:
    """The episode rows (episodes.jsonl) of the study policy folders ``folders``, at the epochs
    that every one of them has evaluated (a study cut short: ``--aggregate-only``);
    ValueError naming a folder that has none."""
    rows = {Path(f): read_rows(Path(f) / "episodes.jsonl") for f in folders}
    empty = [str(f) for f, r in rows.items() if not r]
    if empty:
        raise ValueError(f"{empty[0]}: no evaluated epoch yet (episodes.jsonl); nothing to "
                         "aggregate")
    common = set.intersection(*({r[S.EPOCH] for r in rs} for rs in rows.values()))
    return [r for rs in rows.values() for r in rs if r[S.EPOCH] in common]


def read_diagnostics(folders) -> list[dict]:
    """Every diagnostics row (``Diagnosed``) of the study policy folders ``folders``."""
    return [r for f in folders for r in read_rows(Path(f) / DIAGNOSTICS_FILE)]


def stack_policies(policies: Sequence) -> Any:
    """One TrainedPolicy of several seeds' (same configs): params stacked on a leading seed axis
    [S, ...], normaliser and decoder those of the first (a study's seeds share them)."""
    return dataclasses.replace(policies[0], params=jax.tree.map(
        lambda *xs: jax.numpy.stack(xs), *[p.params for p in policies]))


def shard_jobs(jobs: Sequence, shard: str) -> list:
    """The jobs of worker ``shard`` = "I/N" (every N-th job from the I-th; "" = all of them), so
    N processes can share one GPU or host without training any job twice."""
    if not shard:
        return list(jobs)
    try:
        i, n = (int(v) for v in shard.split("/"))
    except ValueError:
        raise ValueError(f"shard is {shard!r}; expected 'I/N' with integers 0 <= I < N") from None
    if not 0 <= i < n:
        raise ValueError(f"shard is {shard!r}; expected 'I/N' with 0 <= I < N")
    return list(jobs)[i::n]


def as_json(cfg) -> dict:
    """A config as its config.json holds it (JSON types)."""
    return json.loads(json.dumps(to_dict(cfg), default=str))


def recorded_config(out: Path) -> dict | None:
    """A results folder's config.json without its ``study`` and ``created`` fields."""
    path = Path(out) / "config.json"
    if not path.exists():
        return None
    return {k: v for k, v in json.loads(path.read_text()).items() if k not in ("study", "created")}
