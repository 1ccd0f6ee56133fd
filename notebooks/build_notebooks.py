"""Write notebooks/0*.ipynb from the cell lists below (no outputs stored).

    python notebooks/build_notebooks.py          # (re)write the notebooks
    python notebooks/build_notebooks.py --check  # exit 1 if a notebook differs from this script

The notebooks are thin: they open a results folder ($DEXJAX_RESULTS, default results/quickstart),
read its tables through dexjax.analysis (pandas DataFrames, columns named by dexjax.schema) and draw
the figures; they train nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import nbformat

HERE = Path(__file__).resolve().parent

PAPER = (
    "Small defaults: `dexjax quickstart --out results/quickstart` (CPU, minutes). "
    "Paper scale (one GPU): `dexjax quickstart --scale paper --out results/paper`, then "
    "`DEXJAX_RESULTS=results/paper jupyter lab notebooks/`. Several folders can be opened at once: "
    "`DEXJAX_RESULTS=results/quickstart:results/noise_robustness`."
)

def setup(std: str = "", np_: bool = False, display: str = "display",
          analysis: str = "load_results, plots, results_folder",
          default: str = "results/quickstart") -> str:
    """The first code cell: imports, then the results folder opened (``default`` where
    $DEXJAX_RESULTS is unset)."""
    lines = [std + "\n"] if std else []
    lines += ["import matplotlib.pyplot as plt"] + (["import numpy as np"] if np_ else [])
    lines += [f"from IPython.display import {display}", "",
              "from dexjax import schema as S",
              f"from dexjax.analysis import {analysis}", "",
              "res = load_results(results_folder())  # $DEXJAX_RESULTS, default results/quickstart"
              if default == "results/quickstart" else
              f'res = load_results(results_folder(default="{default}"))  # or $DEXJAX_RESULTS',
              "print(res.roots)", 'print("runs:", res.names)']
    return "\n".join(lines)


def md(text: str) -> tuple[str, str]:
    return ("markdown", text)


def code(text: str) -> tuple[str, str]:
    return ("code", text)


NB01 = [
    md(f"""# 01 Retargeting quality

Human hand keypoints -> robot joint angles by per-finger Levenberg-Marquardt IK on the fingertips.
This notebook reads the `retarget` sub-run of a results folder: per frame and finger the fingertip
residual (metres) and whether the solver converged, on the real 621-frame MediaPipe sequence
shipped with dexjax (`assets/data/`); then it retargets a few frames of that sequence again to draw
the human targets over the robot's keypoints.

Results folder: `$DEXJAX_RESULTS` (default `results/quickstart`). {PAPER}"""),
    code(setup("import os", np_=True, display="Image, display",
               analysis="aggregate, load_results, plots, require, results_folder")),
    md("## Residuals per finger\nMean fingertip residual (mm) with 95% bootstrap CIs over frames; "
       "frames where the IK went NaN are counted in `n_nan` and never averaged in."),
    code("""\
run = res.run("retarget") if res.has_run("retarget") else None
frames = run.table(S.REAL_SEQUENCE_TABLE.name) if run is not None else None
if frames is None:
    print("no retarget run here: `dexjax quickstart --out <folder>` makes one (it retargets the "
          "real sequence shipped with dexjax)")
else:
    require(frames, S.FRAME, S.FINGER, S.RESIDUAL_M, S.CONVERGED)
    summary = aggregate(frames, S.FINGER, S.RESIDUAL_M).set_index(S.FINGER)
    mm = [S.MEAN, S.CI_LO, S.CI_HI]
    summary[mm] *= 1e3  # m -> mm
    summary = summary.rename(columns={c: f"{c} (mm)" for c in mm}).drop(columns=S.STD)
    summary[S.CONVERGED] = aggregate(frames, S.FINGER, S.CONVERGED).set_index(S.FINGER)[S.MEAN]
    display(summary)"""),
    code("""\
if frames is not None:
    ax = plots.error_curves(frames, S.FRAME, S.RESIDUAL_M, group=(S.FINGER,), marker=None,
                            logy=True)
    ax.set_title("fingertip residual over the real sequence")
    plt.show()
    for name, path in run.figures.items():  # figures the run saved itself
        print(name)
        display(Image(filename=str(path)))"""),
    md("## Human targets over the robot's keypoints\nA few frames of the real sequence retargeted "
       "again here (`dexjax.retarget`), the robot's keypoints from its forward kinematics "
       "(`dexjax.hand`); red lines join each human fingertip target to the robot's fingertip."),
    code("""\
from pathlib import Path

from dexjax.analysis import retarget_view
from dexjax.hand.model import REAL_SEQUENCE, asset_path

saved = retarget_view.find_trajectory(run.path) if run is not None else None  # kept by the run
REAL = Path(os.environ.get("DEXJAX_REAL_SEQUENCE") or asset_path(REAL_SEQUENCE))
if saved is not None:
    from dexjax.data.containers import Trajectory, load

    print(f"overlay of {saved}")
    human, robot = retarget_view.overlay_from_trajectory(load(saved, expect=Trajectory))
elif REAL.is_file():  # retarget 11 frames, 2 s apart, here (compiles once: ~1 min on a CPU)
    print(f"overlay of {REAL.name}, frames 0, 60, ..., 600 retargeted here")
    human, robot = retarget_view.overlay_keypoints(np.load(REAL)[::60], fps=30.0)
else:
    human = None
    print(f"no saved trajectory and no real sequence at {REAL}: overlay skipped")
if human is not None:
    tips = [4, 8, 12, 16, 20]
    err = 1e3 * np.linalg.norm(human[:, tips] - robot[:, tips], axis=-1)
    print("fingertip distance to the target, mm (thumb..pinky), median over frames:",
          np.round(np.median(err, axis=0), 2))
    retarget_view.retarget_overlays(human, robot, frames=[0, len(human) // 2, len(human) - 1])
    plt.show()"""),
]

NB02 = [
    md(f"""# 02 The VAE sweep and the latent space

The LSTM VAE compresses chunks of N actions (25-D, 30 fps) into a latent z of size D. The paper's
sweep over D x N finds a sweet spot at D = 20, N = 15. This notebook shows the sweep heatmaps
(validation joint error in rad, wrist error in mm; mean over seeds) where a sweep is in the
results, the training curves of the `vae` sub-run, and, from its checkpoint and the prior dataset,
the path of a validation sequence through the latent space (PCA of its sliding-window latents)
and the paper's chained reconstruction.

Results folder: `$DEXJAX_RESULTS` (default `results/quickstart`). {PAPER} The sweep, on the
quickstart's prior: `python experiments/vae_sweep.py --prior results/quickstart/prior
--out results/vae_sweep` (paper grid: the defaults, on a GPU), opened with
`DEXJAX_RESULTS=results/quickstart:results/vae_sweep`."""),
    code(setup(np_=True, analysis="aggregate, load_results, plots, require, results_folder")),
    md("## Sweep over latent size D and chunk length N"),
    code("""\
if S.SWEEP_TABLE.name in res.table_names:
    sweep = res.table(S.SWEEP_TABLE.name)  # every run with tables/sweep.csv
    metrics = [S.VAL_JOINT_RAD, S.VAL_WRIST_MM]
    require(sweep, S.LATENT_DIM, S.CHUNK_LEN, *metrics)
    fig, axes = plt.subplots(1, len(metrics), figsize=(6 * len(metrics), 4), squeeze=False)
    for ax, m in zip(axes[0], metrics):
        plots.heatmap(sweep, m, x=S.CHUNK_LEN, y=S.LATENT_DIM, ax=ax)
    fig.tight_layout()
    plt.show()
    cells = aggregate(sweep, (S.LATENT_DIM, S.CHUNK_LEN), metrics[0])
    best = cells.loc[cells[S.MEAN].idxmin()]  # the first lowest mean (cells with n = 0: NaN)
    print(f"lowest {metrics[0]} ({metrics[0].unit}): D={best[S.LATENT_DIM]}, "
          f"N={best[S.CHUNK_LEN]}, {best[S.MEAN]:.4g} [{best[S.CI_LO]:.4g}, {best[S.CI_HI]:.4g}] "
          f"over {best[S.N]} seeds")
    display(cells)
else:
    print("no sweep table here (the quickstart trains one VAE): run `python "
          "experiments/vae_sweep.py --prior results/quickstart/prior --out results/vae_sweep` "
          "and open both folders")"""),
    md("## Training of the `vae` sub-run"),
    code("""\
vae = res.run("vae")
train = vae.table(S.VAE_METRICS_TABLE.name)
ax = plots.training_curves(train[train[S.LOSS].notna()], x=S.STEP, ys=(S.LOSS, S.RECON, S.KL))
ax.set_title("VAE training")
plt.show()
val = [c for c in S.VALIDATION if c in train.columns]  # on evaluation steps only
if val:
    display(train.loc[train[val[0]].notna(), [S.STEP, *val]])
print("summary:", vae.summary)"""),
    md("## The latent space\nSliding windows (stride 1) of the first validation sequence of the "
       "prior, encoded with the trained encoder (`dexjax.analysis.latent`), on the first two "
       "principal axes of its latents; then the sequence rebuilt by chaining decoded chunks."),
    code("""\
prior_dir = res.run("prior").path if res.has_run("prior") else None
ready = (vae.checkpoint_dir.is_dir() and any(vae.checkpoint_dir.iterdir())
         and prior_dir is not None and (prior_dir / "prior.npz").is_file())
if not ready:
    print(f"latent figures need a VAE checkpoint ({vae.checkpoint_dir}) and the prior dataset "
          f"({prior_dir}/prior.npz), which `dexjax quickstart` writes: skipped")
else:
    from dexjax.analysis import latent
    from dexjax.data.windows import load_prior
    from dexjax.train.vae_checkpoint import load_vae

    cfg, params, mean, std, _, _ = load_vae(vae.path)
    prior = load_prior(prior_dir)
    s = int(np.flatnonzero(prior.split == 1)[0]) if (prior.split == 1).any() else 0
    actions = prior.frames[prior.seq_offsets[s]:prior.seq_offsets[s + 1]]
    out = latent.analyze_actions(params, cfg, mean, std, actions)
    pc = latent.pca(out["latents"], k=2)
    print(f"sequence {s}: {len(actions)} frames, D = {cfg.latent_dim}, N = {cfg.chunk_len}; "
          f"chained reconstruction {out['joint_rad']:.4f} rad, {out['wrist_mm']:.2f} mm; "
          f"latent roughness {out['roughness']:.3f}")
    fig, axes = plt.subplots(1, 2, figsize=(13, 4))
    plots.latent_pca_path(pc.scores, explained=pc.explained_variance_ratio, ax=axes[0])
    plots.chained_reconstruction(actions, out["chained"], ax=axes[1])
    fig.tight_layout()
    plt.show()"""),
]

NB03 = [
    md(f"""# 03 Noise robustness and the number of demonstrations

Latent policy (predicts z, decoded by the frozen VAE decoder) against the direct baseline (predicts
the action chunk), evaluated closed loop on the pick-and-place task with and without observation
noise (1.0 = the paper's sigmas: 2 deg joints, 5 mm positions, 1 deg orientations). Shown: final
cube-to-goal distance per policy and noise level (mean, 95% bootstrap CI over episodes; NaN
episodes counted apart, never averaged in), error vs training epochs, error vs number of demos.

Results folder: `$DEXJAX_RESULTS` (default `results/quickstart`). {PAPER} The studies:
`python experiments/noise_robustness.py --out results/noise_robustness` and
`python experiments/num_demos.py --out results/num_demos`, opened with
`DEXJAX_RESULTS=results/quickstart:results/noise_robustness:results/num_demos`."""),
    code(setup("import pandas as pd",
               analysis="aggregate, load_results, plots, relative_reduction, require, "
                        "results_folder")),
    md("## Final evaluation (`eval` sub-run)\nOne row per episode; its columns and units as "
       "`dexjax.schema` names them:"),
    code("""\
display(pd.DataFrame(S.describe(S.EPISODES_TABLE)).set_index("column"))
ep = res.run("eval").table(S.EPISODES_TABLE.name)
require(ep, S.HEAD, S.NOISE, S.FINAL_DIST, S.SUCCESS, S.NAN)
display(aggregate(ep, (S.HEAD, S.NOISE), S.FINAL_DIST))
ax = plots.error_curves(ep, S.NOISE, S.FINAL_DIST, group=(S.HEAD,))  # latent vs direct
ax.set_xlabel("observation noise (x the paper's sigmas)")
plt.show()
display(aggregate(ep, (S.HEAD, S.NOISE), S.SUCCESS))
ok = ep[~ep[S.NAN].astype(bool)]
for s in ep[S.NOISE].unique():
    at = ok[ok[S.NOISE] == s]
    lat = at.loc[at[S.HEAD] == "latent", S.FINAL_DIST].to_numpy(float)
    dire = at.loc[at[S.HEAD] == "direct", S.FINAL_DIST].to_numpy(float)
    if lat.size and dire.size and dire.mean() > 0:
        r = relative_reduction(lat, dire)
        word = "lower" if r["reduction"] >= 0 else "higher"
        print(f"noise {s}: latent mean error {abs(r['reduction']):.0%} {word} than direct "
              f"(reduction 1 - latent/direct, 95% CI {r[S.CI_LO]:+.0%} .. {r[S.CI_HI]:+.0%})")"""),
    md("""## Robustness curves over the noise scale (`experiments/noise_curves.py`)

Each policy at noise scales 0 - 4 x the paper's sigmas, on all noise components and on each alone
(joint angles, positions, orientations): final distance and success rate with 95% bootstrap CIs;
NaN episodes counted apart. A policy breaks at the smallest scale whose success-rate CI upper
bound is below half its clean success rate (when its clean success is distinguishable from none:
a CI lower bound above 0)."""),
    code("""\
from IPython.display import Image

runs = [r for r in res.runs if r.config.get("study") == "noise_curves"]
for run in runs:
    curves = run.table(S.CURVES_TABLE.name)
    display(curves[[c for c in S.CURVES_TABLE.columns if c != S.HEAD]])
    if "noise_curves" in run.figures:
        display(Image(filename=str(run.figures["noise_curves"])))
    print(f"{run.name}: a policy {run.summary.get('break_rule', '')}")
    for line in run.summary.get("break_lines", {}).values():
        print(line)
if not runs:
    print("no noise-curve results here (a folder whose config.json says study noise_curves): run "
          "`python experiments/noise_curves.py --quickstart results/quickstart "
          "--out results/noise_curves` and open both folders, "
          "DEXJAX_RESULTS=results/quickstart:results/noise_curves")"""),
    md("## Error vs training epochs"),
    code("""\
by_epoch = res.runs_with(S.EPISODES_TABLE.name, [S.EPOCH])
if by_epoch:  # the policy runs' evaluations during training; experiments/noise_robustness.py
    t = res.table(S.EPISODES_TABLE.name, runs=by_epoch)
    plots.error_vs_epochs(t, S.FINAL_DIST, group=(S.HEAD, S.NOISE))
    plt.show()
else:
    print("no per-epoch evaluations here: run "
          "`python experiments/noise_robustness.py --out results/noise_robustness`")"""),
    md("## Error vs number of demonstrations"),
    code("""\
by_demos = res.runs_with(S.EPISODES_TABLE.name, [S.NUM_DEMOS])
if by_demos:
    t = res.table(S.EPISODES_TABLE.name, runs=by_demos)
    plots.error_vs_num_demos(t, S.FINAL_DIST, group=(S.HEAD, S.NOISE))
    plt.show()
else:
    print("no results with a num_demos column here: run "
          "`python experiments/num_demos.py --out results/num_demos` and open both folders")"""),
    md("## Policy training"),
    code("""\
fig, ax = plt.subplots(figsize=(6, 4))
for run in res.runs_with(S.POLICY_LOSS_TABLE.name, [S.EPOCH, S.LOSS]):
    t = run.table(S.POLICY_LOSS_TABLE.name)
    ax.plot(t[S.EPOCH], t[S.LOSS], label=run.name)
ax.set_xlabel("epoch")
ax.set_ylabel("behaviour-cloning loss")
ax.set_yscale("log")
ax.legend()
plt.show()"""),
]

NB04 = [
    md(f"""# 04 Rollout viewer

Frames of episodes, a success and a failure side by side, rendered with MuJoCo. An evaluation run
may keep a few episodes (`eval/.../rollouts/*.npz`: simulator states, or executed actions replayed
in C MuJoCo); where none was kept, the recorded demonstrations are replayed instead (those that
passed validation and those that failed it).

Results folder: `$DEXJAX_RESULTS` (default `results/quickstart`). {PAPER}"""),
    code(setup()),
    code("""\
from dexjax.analysis import rollouts

eps = rollouts.find_rollouts(res)
print(f"{len(eps)} saved rollouts:", [e.label for e in eps])
if res.has_run("eval"):
    ep = res.run("eval").table(S.EPISODES_TABLE.name)
    display(ep[[S.HEAD, S.NOISE, S.SEED, S.EPISODE, S.FINAL_DIST, S.SUCCESS, S.NAN]])"""),
    code("""\
picked = rollouts.pick_success_failure(eps)
if len(picked) < 2 and res.has_run("demos"):
    print("no saved success and failure episodes: replaying demonstrations instead")
    picked = {**rollouts.pick_success_failure(rollouts.demo_rollouts(res.run("demos"))),
              **picked}
print({k: e.num_steps for k, e in picked.items()}, "steps")"""),
    code("""\
try:
    renderer = rollouts.make_renderer(width=240, height=180)
except Exception as e:  # noqa: BLE001 - no OpenGL here: MUJOCO_GL=egl (GPU) or osmesa (CPU)
    renderer = None
    print(f"rendering skipped: no OpenGL here ({type(e).__name__}); `apt-get install libosmesa6` "
          "and start Jupyter with MUJOCO_GL=osmesa, or use MUJOCO_GL=egl on an NVIDIA GPU")
if renderer is not None and picked:
    strips = {k: rollouts.render_frames(renderer, e, count=5) for k, e in picked.items()}
    first = next(iter(picked.values()))
    plots.frame_strip(strips, titles=[f"t = {t:.1f} s" for t in rollouts.frame_times(first, 5)])
    plt.show()
elif not picked:
    print("nothing to show: no saved rollouts and no demonstrations in this results folder "
          "(`dexjax quickstart` makes both)")"""),
    md("""## Videos
The episodes as mp4, captioned with the episode, head, noise and outcome: those written by
`dexjax evaluate ... --video K --out DIR` or `dexjax demos show DIR --video` under this results
folder, else the success and the failure above, replayed and rendered now (imageio-ffmpeg,
`pip install 'dexjax[video]'`)."""),
    code("""\
import tempfile
from pathlib import Path

from IPython.display import Video

from dexjax.analysis import video

mp4s = sorted(p for root in res.roots for p in Path(root).rglob("videos/*.mp4"))
reason = None if mp4s else video.video_unavailable(video.VideoConfig(240, 180))
if reason is None and not mp4s and picked:
    mp4s = video.rollout_videos(list(picked.values()), tempfile.mkdtemp(),
                                video.VideoConfig(240, 180))
for p in mp4s[:2]:
    print(p.name)
    display(Video(str(p), embed=True, width=360, html_attributes="controls loop muted"))
if reason is not None:
    print(f"rendering skipped for the videos: {reason}")"""),
]

NB05 = [
    md("""# 05 The paper's comparison: noise robustness over training epochs

The latent policy (predicts z, decoded by the frozen VAE decoder) against the direct baseline
(predicts the action chunk), trained on the same demos and evaluated closed loop every few epochs
with and without observation noise (1.0 = the paper's sigmas), once per method word (`default`:
dexjax's pipeline; `paper`: every setting the paper states). Everything drawn here is what the
study wrote (`experiments/noise_robustness.py`: tables/aggregate.csv, tables/diagnostics.csv,
summary.json, dexjax.stats): final distances in cm with seed-level 95% bootstrap intervals
(two-level: training seeds, then episodes), rates with Wilson intervals (a NaN episode a
failure), nothing recomputed.

Results folder: `$DEXJAX_RESULTS` (default `results/noise_robustness`), any noise-robustness study
folder. Small (CPU, minutes): `python experiments/noise_robustness.py --scale tiny --methods
default paper --out results/noise_robustness`. Paper scale (one GPU): `python
experiments/noise_robustness.py --scale paper --methods default paper --out results/noise_paper`,
then `DEXJAX_RESULTS=results/noise_paper jupyter lab notebooks/`."""),
    code(setup(analysis="load_results, plots, results_folder, study_view",
               default="results/noise_robustness")),
    code("""\
studies = [m for run in study_view.study_runs(res) for m in study_view.method_results(run)]
if not studies:
    print("no noise-robustness study here (a folder whose config.json says study "
          "noise_robustness, with a summary.json): run `python experiments/noise_robustness.py "
          "--scale tiny --methods default paper --out results/noise_robustness`")
for m in studies:
    settings = m.run.config["method_settings"][m.method] or "dexjax's defaults"
    print(f"{m.title}: {m.seeds} training seeds, epoch unit {m.unit!r}, "
          f"{m.summary['ci']}; settings {settings}")
    print(f"  its VAE, held out: {m.summary['vae']['held_out']}")
    print(f"  NaN episodes: {m.summary['nan_episodes']}")"""),
    md("## Final distance over training epochs\nPer head and noise level (aggregate.csv)."),
    code("""\
for m in studies:
    plots.study_curves(m.aggregate, f"final distance, {m.title}", m.seeds)
    plt.show()"""),
    md("""## The reduction and the noise-induced increase
Left: the paper's headline number, 1 - latent / direct of the mean final distance, paired on the
same (seed, episode), at each noise level; above zero the latent policy is closer. Right: each
head's increase of the final distance from noise (noisy minus clean, paired per episode) and
their difference (latent_minus_direct; below zero the latent policy suffers less from noise)."""),
    code("""\
for m in studies:
    fig, axes = plt.subplots(1, 2, figsize=(13, 4))
    study_view.reduction_curves(m.summary, m.unit, m.title, ax=axes[0])
    if m.summary["noise_increase"]:
        study_view.noise_increase_curves(m.summary, m.unit, m.title, ax=axes[1])
    else:
        axes[1].set_visible(False)
        print(f"{m.title}: one noise level, no noise-induced increase")
    fig.tight_layout()
    plt.show()"""),
    md("## Success rate\nPer head and noise level, 95% Wilson bands (aggregate.csv)."),
    code("""\
for m in studies:
    study_view.success_curves(m.aggregate, m.seeds, m.title)
    plt.show()"""),
    md("""## What tracks the swing: policy diagnostics
Per epoch and head, on the held-out demos (tables/diagnostics.csv,
dexjax.train.policy_diagnostics): the behaviour-cloning wrist error, the executed wrist's move
under a small relative perturbation of the policy's parameters, and (latent head) the predicted
z's distance from the encoder's posterior in posterior stds; the success rate beside them."""),
    code("""\
for m in studies:
    if m.diagnostics is None:
        print(f"{m.title}: no tables/diagnostics.csv rows (a study run with --diagnostics "
              "false): diagnostics figure skipped")
        continue
    study_view.diagnostics_figure(m.diagnostics, m.aggregate, m.seeds, title=m.title)
    plt.show()"""),
    md("""## Epochs to accuracy and stability
Epochs to accuracy: per head the first evaluated epoch whose seed-mean final distance is within
10% of the best any head reaches (NaN: never), with its optimiser steps and training windows
seen. Stability: final_dist_jump (m) and success_jump (fraction), the mean |change| of a seed's
mean between consecutive evaluations; worst_after_best, the largest seed-mean final distance
after the best epoch over the best (1 = it never got worse)."""),
    code("""\
for run in study_view.study_runs(res):
    summaries = {m.method: m.summary for m in studies if m.run is run}
    print(f"study {run.path}")
    display(study_view.accuracy_table(summaries))
    display(study_view.stability_table(summaries))"""),
]

NOTEBOOKS = {
    "01_retargeting.ipynb": NB01,
    "02_vae_sweep_and_latent.ipynb": NB02,
    "03_noise_robustness_and_demos.ipynb": NB03,
    "04_rollout_viewer.ipynb": NB04,
    "05_paper_comparison.ipynb": NB05,
}


def build(cells: list[tuple[str, str]]) -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3",
                                 "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    for i, (kind, src) in enumerate(cells):
        cell = (nbformat.v4.new_markdown_cell if kind == "markdown" else nbformat.v4.new_code_cell)(
            src)
        cell["id"] = f"cell-{i:02d}"
        nb.cells.append(cell)
    return nb


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="only compare, write nothing")
    args = parser.parse_args(argv)
    stale = []
    for name, cells in NOTEBOOKS.items():
        text = nbformat.writes(build(cells)) + "\n"
        path = HERE / name
        if args.check:
            if not path.is_file() or path.read_text() != text:
                stale.append(name)
        else:
            path.write_text(text)
    if stale:
        print(f"notebooks out of date with build_notebooks.py: {stale}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
