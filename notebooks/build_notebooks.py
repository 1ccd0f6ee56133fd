"""Write notebooks/0*.ipynb from the cell lists below (no outputs stored).

    python notebooks/build_notebooks.py          # (re)write the notebooks
    python notebooks/build_notebooks.py --check  # exit 1 if a notebook differs from this script

The notebooks are thin: they open a results folder ($DEXJAX_RESULTS, default results/quickstart),
read its tables through dexjax.analysis and draw the figures; they train nothing.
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
          analysis: str = "load_results, plots, results_folder") -> str:
    """The first code cell: imports, then the results folder opened."""
    lines = [std + "\n"] if std else []
    lines += ["import matplotlib.pyplot as plt"] + (["import numpy as np"] if np_ else [])
    lines += [f"from IPython.display import {display}", "",
              f"from dexjax.analysis import {analysis}", "",
              "res = load_results(results_folder())  # $DEXJAX_RESULTS, default results/quickstart",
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
               analysis="aggregate, load_results, plots, results_folder")),
    md("## Residuals per finger\nMean fingertip residual (mm) with 95% bootstrap CIs over frames; "
       "frames where the IK went NaN are counted in `n_nan` and never averaged in."),
    code("""\
from dexjax.analysis import Table

run = res.run("retarget") if res.has_run("retarget") else None
frames = run.table("real_sequence") if run is not None else None
if frames is None:
    print("no retarget run here: `dexjax quickstart --out <folder>` makes one (it retargets the "
          "real sequence shipped with dexjax)")
else:
    residual = frames.pick("residual_m", "fingertip_residual_m", "residual")
    frames.require("frame", "finger")
    summary = aggregate(frames, "finger", residual)
    rows = [{"finger": r["finger"], "n": r["n"], "n_nan": r["n_nan"], "mean_mm": 1e3 * r["mean"],
             "ci_lo_mm": 1e3 * r["ci_lo"], "ci_hi_mm": 1e3 * r["ci_hi"]} for r in summary]
    if frames.has("converged"):
        conv = {r["finger"]: r["mean"] for r in aggregate(frames, "finger", "converged")}
        for r in rows:
            r["converged"] = conv[r["finger"]]
    display(Table(rows, name="fingertip residual per finger"))"""),
    code("""\
if frames is not None:
    ax = plots.error_curves(frames, "frame", residual, group=("finger",), marker=None,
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
    plots.retarget_overlays(human, robot, frames=[0, len(human) // 2, len(human) - 1])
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
    code(setup(np_=True, analysis="aggregate, load_results, plots, results_folder")),
    md("## Sweep over latent size D and chunk length N"),
    code("""\
if "sweep" in res.table_names:
    sweep = res.table("sweep")  # every run with tables/sweep.csv
    sweep.require("latent_dim", "chunk_len")
    metrics = [c for c in ("val_joint_rad", "val_wrist_mm") if sweep.has(c)] or [
        sweep.pick("val_joint_rad", "val_loss", "val_recon")]
    fig, axes = plt.subplots(1, len(metrics), figsize=(6 * len(metrics), 4), squeeze=False)
    for ax, m in zip(axes[0], metrics):
        plots.heatmap(sweep, m, x="chunk_len", y="latent_dim", ax=ax)
    fig.tight_layout()
    plt.show()
    cells = aggregate(sweep, ("latent_dim", "chunk_len"), metrics[0])
    best = min((r for r in cells if r["n"]), key=lambda r: r["mean"])
    print(f"lowest {metrics[0]}: D={best['latent_dim']}, N={best['chunk_len']}, "
          f"{best['mean']:.4g} [{best['ci_lo']:.4g}, {best['ci_hi']:.4g}] over {best['n']} seeds")
    display(cells)
else:
    print("no sweep table here (the quickstart trains one VAE): run `python "
          "experiments/vae_sweep.py --prior results/quickstart/prior --out results/vae_sweep` "
          "and open both folders")"""),
    md("## Training of the `vae` sub-run"),
    code("""\
vae = res.run("vae")
train = vae.pick_table("train_metrics", "metrics")
x = train.pick("step", "epoch")
ax = plots.training_curves(train.where(lambda r: r.get("loss", "") != ""), x=x,
                           ys=("loss", "recon", "kl", "train_loss"))
ax.set_title("VAE training")
plt.show()
val = [c for c in train.columns if c.startswith("val")]
if val:
    display(train.where(lambda r: r.get(val[0], "") != "").select(x, *val))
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
    from dexjax.train.vae import load_vae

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
    code(setup(analysis="aggregate, load_results, plots, relative_reduction, results_folder")),
    md("## Final evaluation (`eval` sub-run)"),
    code("""\
ep = res.run("eval").table("episodes")
dist = ep.pick("final_distance_m", "final_dist_m", "final_dist")
noise = ep.pick("noise_scale", "noise")
policy = ep.pick("policy", "head", "config")
display(aggregate(ep, (policy, noise), dist))
ax = plots.error_curves(ep, noise, dist, group=(policy,))  # latent vs direct, per noise level
ax.set_xlabel("observation noise (x the paper's sigmas)")
plt.show()
if ep.has("success"):
    display(aggregate(ep, (policy, noise), "success"))
for s in ep.unique(noise):
    ok = ep.where(lambda r: not r.get("nan", False), **{noise: s})
    lat = ok.where(**{policy: "latent"}).column(dist)
    dire = ok.where(**{policy: "direct"}).column(dist)
    if lat.size and dire.size and dire.mean() > 0:
        r = relative_reduction(lat, dire)
        word = "lower" if r["reduction"] >= 0 else "higher"
        print(f"noise {s}: latent mean error {abs(r['reduction']):.0%} {word} than direct "
              f"(reduction 1 - latent/direct, 95% CI {r['ci_lo']:+.0%} .. {r['ci_hi']:+.0%})")"""),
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
    display(run.table("curves").select("policy", "component", "noise", "episodes",
                                       "nan_episodes", "final_dist_m", "final_dist_m_lo",
                                       "final_dist_m_hi", "success_rate", "success_rate_lo",
                                       "success_rate_hi", "lifted_rate"))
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
by_epoch = res.runs_with("episodes", ["epoch"])
evals = [n for n in ("policy_evals", "epoch_eval") if n in res.table_names]
if by_epoch:  # experiments/noise_robustness.py: one row per episode and epoch
    t = res.table("episodes", runs=by_epoch)
    plots.error_vs_epochs(t, t.pick("final_distance_m", "final_dist_m", "final_dist"),
                          group=(t.pick("policy", "head", "config"),
                                 t.pick("noise_scale", "noise")))
    plt.show()
elif evals:  # the policy runs' own evaluations every few epochs (already aggregated)
    t = res.table(evals[0])
    v = t.pick("final_distance_m", "final_dist_m", "mean")
    band = (f"{v}_lo", f"{v}_hi") if t.has(f"{v}_lo", f"{v}_hi") else None
    group = [c for c in ("policy", "config", "noise_scale", "noise") if t.has(c)] or ["run"]
    plots.error_vs_epochs(t, v, group=group, band=band)
    plt.show()
else:
    print("no per-epoch evaluations here: run "
          "`python experiments/noise_robustness.py --out results/noise_robustness`")"""),
    md("## Error vs number of demonstrations"),
    code("""\
by_demos = res.runs_with("episodes", ["num_demos"])
if by_demos:
    t = res.table("episodes", runs=by_demos)
    plots.error_vs_num_demos(t, t.pick("final_distance_m", "final_dist_m", "final_dist"),
                             group=(t.pick("policy", "head", "config"),
                                    t.pick("noise_scale", "noise")))
    plt.show()
else:
    print("no results with a num_demos column here: run "
          "`python experiments/num_demos.py --out results/num_demos` and open both folders")"""),
    md("## Policy training"),
    code("""\
fig, ax = plt.subplots(figsize=(6, 4))
for name in ("policy_loss", "train_metrics"):
    for run in res.runs_with(name, ["epoch"]):
        t = run.table(name)
        if t.has("loss") and run.name.split("/")[-1].startswith("policy"):
            ax.plot(t.column("epoch"), t.column("loss"), label=run.name)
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
    ep = res.run("eval").table("episodes")
    cols = [c for c in ("policy", "config", "noise_scale", "noise", "seed", "episode",
                        "final_distance_m", "final_dist_m", "success", "nan") if ep.has(c)]
    display(ep.select(*cols))"""),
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

NOTEBOOKS = {
    "01_retargeting.ipynb": NB01,
    "02_vae_sweep_and_latent.ipynb": NB02,
    "03_noise_robustness_and_demos.ipynb": NB03,
    "04_rollout_viewer.ipynb": NB04,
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
