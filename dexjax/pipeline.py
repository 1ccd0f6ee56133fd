"""The whole method end to end on the built-in defaults: what `dexjax quickstart` runs.

prior (generator -> retarget) -> LSTM VAE -> simulated demos (filter, DTW, validation) -> latent
and direct ACT-style policies -> closed-loop evaluation with and without observation noise -> a
printed comparison table and figures, all in one results folder (layout: dexjax.results; one
sub-folder per stage). Each stage is skipped when its output is already there, and the training
stages resume from their checkpoints, so an interrupted quickstart picks up where it stopped.
summary.json keeps, per stage, the time and the content hash (sha256) of each input file or
checkpoint it consumed (``stage_inputs``), from the run that did the stage, written as each
stage ends and, for the resumable training stages (VAE, policies), also as they begin, so an
interrupted run leaves them too (``record_stage``). A stage whose recorded inputs have changed since, or whose output is there
with no record of its inputs (a foreign file, an older dexjax's folder), is not reused or resumed
(``reuse_stage``: a clear error instead). One process writes a folder at a time
(dexjax.results.folder_lock).

Scales (dexjax.presets): "tiny" (the notebook tests, ~2 min on a 2-core CPU), "default" (a 2-core
CPU, about 15 minutes), "paper" (the paper's sizes; for one GPU).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from dexjax import schema as S
from dexjax.analysis.plots import comparison_bars, pyplot
from dexjax.configs import from_dict, to_dict
from dexjax.data.containers import HandMotion, load_npy, save
from dexjax.data.workspace import WorkspaceConfig
from dexjax.evaluate.backends import evaluate_policy
from dexjax.evaluate.cover import CoverConfig, cover_report, format_cover
from dexjax.evaluate.metrics import aggregate
from dexjax.presets import HEADS, QuickstartConfig
from dexjax.results import ResultsDir, atomic_write_text, folder_lock, input_hashes, savefig
from dexjax.retarget import retarget, retarget_batch
from dexjax.retarget.plots import plot_retarget_strip
from dexjax.retarget.prior import build_prior
from dexjax.sim.demos import load_demos, make_demos, plot_demos, task_config
from dexjax.sim.task import EnvConfig, load_task_mjmodel, start_action, task_ids
from dexjax.spaces import FINGERS, WRIST_POS, WRIST_ROT6D
from dexjax.study import (
    Prepared,
    as_json,
    recorded_config,
    train_and_evaluate,
)
from dexjax.train.checkpoint import config_differences
from dexjax.train.policy_checkpoint import load_policy
from dexjax.train.vae_checkpoint import load_vae, vae_finished
from dexjax.train.vae_loop import train_vae


def scene_workspace(base: WorkspaceConfig) -> WorkspaceConfig:
    """``base`` enabled and centred on the scene's start palm pose (position and orientation);
    its ranges are kept. Task-agnostic: it uses the robot's scene, not the demos."""
    env_cfg = EnvConfig()
    m = load_task_mjmodel(env_cfg)
    a = np.asarray(start_action(m, task_ids(m), env_cfg), float)
    return dataclasses.replace(base, enabled=True, centre_pos=tuple(a[WRIST_POS]),
                               centre_rot6d=tuple(a[WRIST_ROT6D]))


def _stage(log: Callable[[str], None], name: str):
    log(f"\n== {name} ==")
    return time.perf_counter()


def latest_checkpoint(run_dir: Path) -> Path:
    """The newest step folder of ``run_dir``'s orbax checkpoints/ (integer-named folders).
    Raises FileNotFoundError naming the folder when it holds none."""
    steps = [p for p in (run_dir / "checkpoints").glob("*") if p.is_dir() and p.name.isdigit()]
    if not steps:
        raise FileNotFoundError(f"{run_dir / 'checkpoints'}: no checkpoint step folder")
    return max(steps, key=lambda p: int(p.name))


def demo_files(directory: Path) -> list[Path]:
    """The files of a demo dataset (dexjax.sim.demos): index.json and every file it lists."""
    index = json.loads((directory / "index.json").read_text())
    return [directory / "index.json", *(directory / r["file"] for r in index["demos"])]


def prepare(cfg: QuickstartConfig, out: Path, log: Callable[[str], None] = print,
            timings: dict | None = None, inputs: dict | None = None) -> Prepared:
    """Step 1 of the method and the demos: retarget the real sequence (if any), build the prior,
    train the VAE, make and validate the demos. Stages whose output exists are skipped (and keep
    the timings and input hashes an earlier run put in ``timings`` / ``inputs``: stage ->
    {file: sha256}, ``stage_inputs``); the VAE resumes from its checkpoint."""
    timings = _stage_timings(out) if timings is None else timings
    inputs = stage_inputs(out) if inputs is None else inputs
    if cfg.real_sequence:
        t0 = _stage(log, "retarget the real sequence")
        retarget_real_sequence(Path(cfg.real_sequence), out / "retarget", cfg.prior.retarget, log)
        timings["retarget_s"] = time.perf_counter() - t0
        inputs["retarget"] = input_hashes([cfg.real_sequence], out)

    t0 = _stage(log, "prior: generator -> retarget -> 25-D trajectories")
    prior_npz = out / "prior" / "prior.npz"
    # the dataset folders (dexycb, arctic, grab: gigabytes) are named in config.json only
    prior_inputs = [f for f in (cfg.prior.mano_model,) if f]
    vae_done = vae_finished(out / "vae", cfg.vae, cfg.vae_train) and (out / "vae_cover.json").exists()
    if vae_done:
        log("the VAE finished and its cover report exists: the prior is not needed again")
        reuse_stage("vae", inputs, input_hashes(_existing([prior_npz]), out))
    elif prior_npz.exists():
        reuse_stage("prior", inputs, input_hashes(_existing(prior_inputs), out))
    else:
        prior_cfg = dataclasses.replace(cfg.prior, chunk_len=cfg.vae.chunk_len)
        if cfg.workspace_from_scene:
            prior_cfg = dataclasses.replace(prior_cfg, workspace=scene_workspace(prior_cfg.workspace))
        current = input_hashes(prior_inputs, out)
        report = build_prior(prior_cfg, out / "prior")
        log(f"prior: {report.get('frames', '?')} frames in {report.get('sequences', '?')} sequences")
        record_stage(out, "prior", time.perf_counter() - t0, current, timings, inputs)

    t0 = _stage(log, "LSTM VAE")
    if not vae_done:
        current = input_hashes([prior_npz], out)
        if any((out / "vae" / "checkpoints").glob("[0-9]*")):  # resumed: from the same prior
            reuse_stage("vae", inputs, current)
        record_stage(out, "vae", None, current, timings, inputs)  # before: a resume checks it
        _, vae_summary = train_vae(cfg.vae, cfg.vae_train, out / "prior", out / "vae")
        log(f"vae: {vae_summary}")
        record_stage(out, "vae", time.perf_counter() - t0, current, timings, inputs)

    t0 = _stage(log, "demos: simulated demonstrator -> retarget -> filter -> DTW -> validate")
    if (out / "demos" / "index.json").exists():
        reuse_stage("demos", inputs, {})
    else:
        make_demos(cfg.demos, out / "demos", retarget_batch, log=log)
        record_stage(out, "demos", time.perf_counter() - t0, {}, timings,  # from the config
                     inputs)
    demos, index = load_demos(out / "demos")
    plot_demos(out / "demos", ResultsDir(out / "demos").figure_path("demos"))
    log(f"demos: {len(demos)} of {cfg.demos.num} passed validation")

    t0 = _stage(log, "VAE cover: prior coverage, decoder floor and decoded replay on the demos")
    env_cfg = task_config(index)
    cover_inputs = [prior_npz, latest_checkpoint(out / "vae"), *demo_files(out / "demos")]
    if vae_done:
        reuse_stage("cover", inputs, input_hashes(_existing(cover_inputs), out))
        report = json.loads((out / "vae_cover.json").read_text())
    else:
        current = input_hashes(cover_inputs, out)
        report = run_cover(out / "prior", out / "vae", demos, env_cfg, cfg, out / "vae_cover.json")
        record_stage(out, "cover", time.perf_counter() - t0, current, timings, inputs)
    log(format_cover(report))
    return Prepared(vae_dir=out / "vae", demos=demos, env_cfg=env_cfg)


def run_cover(prior_dir: Path, vae_dir: Path, demos: list, env_cfg, cfg: QuickstartConfig,
              path: Path) -> dict:
    """``dexjax vae cover`` for the quickstart (dexjax.evaluate.cover.cover_report), with the
    policy's chunking and tolerances, written to ``path`` (JSON)."""
    cover_cfg = CoverConfig(policy=cfg.policy_train.policy, tolerances=cfg.policy_train.tolerances,
                            blend=cfg.eval.blend)
    report = cover_report(prior_dir, load_vae(vae_dir), demos, env_cfg, cover_cfg)
    atomic_write_text(path, json.dumps(report, indent=2) + "\n")
    return report


def run_quickstart(cfg: QuickstartConfig, out_dir: str | Path,
                   log: Callable[[str], None] = print) -> list[dict]:
    """Run (or resume) every stage into ``out_dir``; returns the aggregate comparison rows (one
    per head and noise level, seed-level intervals over ``cfg.seeds``: dexjax.stats)."""
    out = Path(out_dir)
    recorded = recorded_config(out)
    if recorded is not None:  # a field added since compares as its default
        recorded = as_json(from_dict(QuickstartConfig, recorded))
    if recorded is not None and recorded != as_json(cfg):
        diff = config_differences(recorded, as_json(cfg), saved_in="config.json")
        raise ValueError(f"{out} holds a quickstart run with other settings ({'; '.join(diff[:4])}"
                         f"{'; ...' if len(diff) > 4 else ''}); use a new --out folder, or the "
                         "same settings to resume it")
    with folder_lock(out):  # one writer per folder
        if recorded is None:  # a resumed run keeps the record (and "created") of the first
            ResultsDir(out).write_config(cfg, study="quickstart")
        timings, inputs = _stage_timings(out), stage_inputs(out)
        agg = _run_stages(cfg, out, log, timings, inputs)
    log("\n" + format_comparison(agg, len(cfg.seeds)))
    log(format_cover(json.loads((out / "vae_cover.json").read_text())))
    return agg


def _run_stages(cfg: QuickstartConfig, out: Path, log: Callable[[str], None], timings: dict,
                inputs: dict) -> list[dict]:
    """``run_quickstart``'s stages into ``out`` (its lock held), recording each stage's time
    and inputs in ``timings`` / ``inputs`` and summary.json as it ends."""
    prep = prepare(cfg, out, log, timings, inputs)
    epochs = cfg.policy_train.epochs
    rows: list[dict] = []
    for head in HEADS:
        t0 = _stage(log, f"{head} policy ({len(cfg.seeds)} seeds trained together)")
        folders = [policy_dir(out, head, s) for s in cfg.seeds]
        current = _policy_inputs(out, prep)
        if any(any((f / "checkpoints").glob("[0-9]*")) or (f / "episodes.jsonl").exists()
               for f in folders):  # made or begun by an earlier run: from the same inputs only
            reuse_stage(f"policy_{head}", inputs, current)
        record_stage(out, f"policy_{head}", None, current, timings, inputs)
        head_rows = train_and_evaluate(
            cfg, prep, head, cfg.seeds, epochs, cfg.policy_train.eval_every or epochs,
            cfg.noise_levels, folders, log=log,
            checkpoint_every=cfg.policy_train.checkpoint_every)
        # every evaluated epoch of every seed: the head's epoch curves
        ResultsDir(out / f"policy_{head}").write_table(S.EPISODES_TABLE.name, head_rows)
        rows += [r for r in head_rows if r[S.EPOCH] == epochs]
        record_stage(out, f"policy_{head}", time.perf_counter() - t0, current, timings, inputs)
        keep_rollouts(cfg, prep, head, out, log)
    agg = aggregate(rows, by=(S.HEAD, S.NOISE, S.BACKEND, S.REAL_ROBOT))
    ev = ResultsDir(out / "eval")
    ev.write_config({"seeds": list(cfg.seeds), "epoch": epochs, "eval": to_dict(cfg.eval)},
                    study="quickstart_eval")
    ev.write_table(S.EPISODES_TABLE.name, rows)
    ev.write_table(S.AGGREGATE_TABLE.name, agg)
    ax = comparison_bars(agg, seeds=len(cfg.seeds))
    savefig(ax.figure, ev.figure_path("comparison"), dpi=120)
    pyplot().close(ax.figure)
    ResultsDir(out).write_summary({**timings, "total_s": sum(timings.values()),  # each stage's
                                   "inputs": inputs})  # own run
    return agg


def policy_dir(out: Path, head: str, seed: int) -> Path:
    """The results folder of the quickstart's ``head`` policy of training seed ``seed``
    (``dexjax evaluate --policy`` reads it)."""
    return out / f"policy_{head}" / f"seed{seed}"


def keep_rollouts(cfg: QuickstartConfig, prep: Prepared, head: str, out: Path,
                  log: Callable[[str], None]) -> None:
    """The first ``cfg.eval.keep_rollouts`` episodes of the first seed's final ``head`` policy at
    each noise level, saved for the rollout viewer (dexjax.analysis.rollouts) under
    ``out/rollouts/<head>_noise<n>/rollouts/`` (C MuJoCo only; the comparison's rows are the
    study evaluation's, not these)."""
    if cfg.eval.backend != "c" or not cfg.eval.keep_rollouts:
        return
    policy = None
    for noise in cfg.noise_levels:
        rd = ResultsDir(out / "rollouts" / f"{head}_noise{noise:g}")
        if (rd.path / "config.json").exists():
            continue
        policy = policy or load_policy(policy_dir(out, head, cfg.seeds[0]))
        ecfg = dataclasses.replace(cfg.eval, noise=float(noise), seed=cfg.seeds[0],
                                   episodes=cfg.eval.keep_rollouts)
        evaluate_policy(policy, prep.env_cfg, ecfg, config=head, rollout_dir=rd.path / "rollouts")
        rd.write_config({"eval": to_dict(ecfg), S.TRAIN_SEED: cfg.seeds[0]}, study="rollouts")
    if policy is not None:
        log(f"kept {cfg.eval.keep_rollouts} {head} episodes per noise level in {out / 'rollouts'}")


def format_comparison(agg: Sequence[dict], seeds: int) -> str:
    """The quickstart's table: per head and noise level the final distance (cm) with its
    seed-level 95% interval, success and lifted rates (%) with Wilson intervals."""
    def cell(row: dict, col: str, scale: float, digits: int) -> str:
        lo, hi = S.interval(col)
        return (f"{scale * row[col]:.{digits}f} [{scale * row[lo]:.{digits}f}, "
                f"{scale * row[hi]:.{digits}f}]")

    header = ("head", "noise", "final distance (cm)", "success (%)", "lifted (%)",
              "episodes (NaN)")
    rows = [(str(r[S.HEAD]), f"{r[S.NOISE]:g}", cell(r, S.FINAL_DIST, 100, 1),
             cell(r, S.SUCCESS_RATE, 100, 0), cell(r, S.LIFTED_RATE, 100, 0),
             f"{r[S.EPISODES]} ({r[S.NAN_EPISODES]})") for r in agg]
    widths = [max(len(c) for c in col) for col in zip(header, *rows)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(line, widths)).rstrip()
             for line in (header, *rows)]
    note = (f"(95% intervals: final distance over {seeds} training seeds, seed-level two-level "
            "bootstrap; rates Wilson, a NaN episode counted as a failure)")
    return "\n".join([*lines, note])


def retarget_real_sequence(path: Path, out_dir: Path, rcfg, log) -> None:
    """Retarget a real [T, 21, 3] keypoint sequence (wrist frame) and write its per-frame,
    per-finger residual table and a strip figure."""
    keypoints = load_npy(path)
    motion = HandMotion.from_wrist_frame_keypoints(keypoints, fps=30.0, meta={"name": path.stem})
    traj = retarget(motion, rcfg)
    res = np.asarray(traj.extras["fingertip_residual"])
    conv = np.asarray(traj.extras["converged"])
    rd = ResultsDir(out_dir)
    save(rd.path / "real_sequence.npz", traj)
    rd.write_table(S.REAL_SEQUENCE_TABLE.name, [
        {S.FRAME: t, S.FINGER: f, S.RESIDUAL_M: float(res[t, i]), S.CONVERGED: bool(conv[t, i])}
        for t in range(res.shape[0]) for i, f in enumerate(FINGERS)])
    plot_retarget_strip(motion, traj, rd.figure_path("strip"), cfg=rcfg)
    log(f"retargeted {res.shape[0]} frames: median fingertip residual "
        f"{np.median(res) * 1e3:.2f} mm, p95 {np.percentile(res, 95) * 1e3:.2f} mm, "
        f"converged {conv.mean():.1%}")


def _stage_timings(out: Path) -> dict[str, float]:
    """The stage timings (``*_s``) of an earlier run into ``out`` (summary.json), so a resumed run
    keeps the time of each stage where it actually ran; {} for a new folder."""
    path = out / "summary.json"
    if not path.exists():
        return {}
    return {k: v for k, v in json.loads(path.read_text()).items()
            if k.endswith("_s") and k != "total_s"}


def stage_inputs(out: Path) -> dict[str, dict[str, str]]:
    """The input hashes of an earlier run into ``out`` (summary.json's ``inputs``: stage ->
    {input file or checkpoint folder, relative to ``out`` where inside it: sha256 hex of its
    content, dexjax.results.content_hash}); {} for a new folder."""
    path = out / "summary.json"
    return json.loads(path.read_text()).get("inputs", {}) if path.exists() else {}


def _policy_inputs(out: Path, prep: Prepared) -> dict[str, str]:
    """The input hashes of a policy stage: the VAE checkpoint it decodes with, the demos."""
    return input_hashes([latest_checkpoint(prep.vae_dir), *demo_files(out / "demos")], out)


def record_stage(out: Path, stage: str, seconds: float | None, current: dict[str, str],
                 timings: dict, inputs: dict) -> None:
    """Record in summary.json that ``stage`` is made (or begun: ``seconds`` None) from the inputs
    ``current`` ({name: sha256}, ``input_hashes``), so a run interrupted after it can check them
    (``reuse_stage``); a stage's time (``<stage>_s``) is that of the first run that finished it.
    Updates ``timings`` and ``inputs`` in place."""
    inputs[stage] = {**inputs.get(stage, {}), **current}
    if seconds is not None:
        timings.setdefault(f"{stage}_s", seconds)
    ResultsDir(out).write_summary({**timings, "inputs": inputs})


def reuse_stage(stage: str, recorded: dict[str, dict[str, str]], current: dict[str, str]) -> None:
    """Before a stage's output in a results folder is reused or resumed: ValueError unless the
    inputs it was made from were recorded (``record_stage``: a stage whose output no run of
    this folder recorded is a foreign file or an older dexjax's, and cannot be trusted) and are
    unchanged (``check_unchanged``)."""
    if stage not in recorded:
        raise ValueError(f"stage {stage}: its output is in the folder but the inputs it was made "
                         "from were never recorded (summary.json \"inputs\"); use a new --out "
                         "folder, or delete the stage's output to make it again")
    check_unchanged(stage, recorded, current)


def check_unchanged(stage: str, recorded: dict[str, dict[str, str]], current: dict[str, str]
                    ) -> None:
    """Refuse to reuse a stage's output when an input it was made from has changed since.

    Args:
        stage: the stage's name in summary.json's ``inputs`` (e.g. "policy_latent").
        recorded: the earlier run's hashes (``stage_inputs``); a stage it lacks is not checked
            (a run interrupted before its summary was written).
        current: the hashes of the same inputs now (``input_hashes``); an input no longer there
            is not compared (a finished VAE does not need its prior again).

    Raises:
        ValueError naming the stage, the input and both hashes, on the first that differs.
    """
    for name, now in sorted(current.items()):
        before = recorded.get(stage, {}).get(name)
        if before is not None and before != now:
            raise ValueError(f"stage {stage}: its input {name} changed since the stage was made "
                             f"(sha256 {before[:12]}... then, {now[:12]}... now); use a new --out "
                             "folder, or delete the stage's output to make it again")


def _existing(paths) -> list[Path]:
    return [Path(p) for p in paths if Path(p).exists()]
