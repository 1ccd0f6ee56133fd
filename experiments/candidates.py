"""The candidate fixes of the latent head's swing, each a noise-robustness study of its own.

Every candidate is the same study (experiments/noise_robustness.py: 15 demos, both heads, the
same seeds, episodes, epochs, epoch unit and evaluation epochs) with a few --base flags: the
settings of both heads alike. The epoch unit is the study's (experiments/candidates_gpu.sh:
ACT's by default), not the candidate's. ``flags NAME`` prints a candidate's flags (experiments/candidates_gpu.sh runs them);
``table DIR`` reads each candidate's study folder DIR/<name>/summary.json and prints the table of
docs/results.md: per candidate and head, the noisy final distance at every evaluated epoch, the
stability metrics, the reduction at the last epoch with its seed-level interval.

    python experiments/candidates.py flags ema
    python experiments/candidates.py pipeline smooth_vae results/gpu_study/pipeline
    python experiments/candidates.py table results/candidates
    python experiments/candidates.py latent results/act_cands results/act/constant latent_reg
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dexjax import schema as S
from dexjax.evaluate.epoch_rows import read_rows
from dexjax.stats import study_summary
from dexjax.train.policy_config import ACT_RECIPE

NO_EMA = ["--base.policy-train.ema-decay", "0"]
EMA = ["--base.policy-train.ema-decay", "0.99"]
CANDIDATES: dict[str, list[str]] = {
    # the recipe before the presets' EMA: constant lr 1e-4, batch 64 (ACT unit: one step of the
    # 15 windows), the raw weights evaluated
    "constant": NO_EMA,
    # an exponential moving average of the weights, evaluated (diffusion policy, robomimic): the
    # presets' default since it was measured (dexjax.presets.EMA_DECAY)
    "ema": EMA,
    # linear warm-up, then cosine decay of the lr to its end
    "cosine": [*NO_EMA, "--base.policy-train.lr-schedule", "cosine",
               "--base.policy-train.warmup-steps", "50"],
    "ema_cosine": [*EMA, "--base.policy-train.lr-schedule", "cosine",
                   "--base.policy-train.warmup-steps", "50"],
    # z pulled to the frozen encoder's posterior of the target chunk: 0.01 x mean_d of its
    # distance in posterior stds squared (early in training ~10, the BC loss ~0.05-0.09;
    # docs/data/candidates_h200_2026-12-22/*/tables/diagnostics.csv)
    "latent_reg": [*NO_EMA, "--base.policy-train.latent-reg", "0.01"],
    # z decoded with one posterior std of noise in training: a flatter minimum in z
    "latent_noise": [*NO_EMA, "--base.policy-train.latent-noise", "1.0"],
    # a smoother latent: the VAE's KL weight 3e-3 (the default 1e-3) after a 1,000-step ramp, so
    # the posterior is wider and the decoder flatter per unit z; its own pipeline (PIPELINES),
    # guarded by its cover report (vae_cover.json)
    "smooth_vae": [*NO_EMA, "--base.vae.gamma", "0.003", "--base.vae.kl-warmup", "1000"],
    # ACT's recipe (batch 8, lr 1e-5) on dexjax's pipeline
    "act_recipe": [*NO_EMA, "--base.policy-train.batch-size", str(ACT_RECIPE["batch_size"]),
                   "--base.policy-train.lr", str(ACT_RECIPE["lr"])],
}
"""Candidate name -> the --base flags it adds to the noise-robustness study."""

PIPELINES: dict[str, str] = {"smooth_vae": "smooth"}
"""Candidates whose flags change the prepared pipeline (the VAE) -> the suffix of their pipeline
folder: candidate NAME runs on PIPELINE_<suffix> (``pipeline NAME PIPELINE``), the rest on
PIPELINE."""


def candidate_table(root: Path) -> str:
    """The markdown table of every candidate folder under ``root`` that has a summary.json."""
    lines = [("| candidate | method | head | noisy final distance (cm) per evaluated epoch | "
              "stability: mean jump of final distance (cm) / success (points) | reduction at "
              "the last epoch, noisy [95%] |"), "|---|---|---|---|---|---|"]
    for name in (*CANDIDATES, "paper"):  # "paper": the paper's method word, no candidate
        path = root / name / "summary.json"
        if not path.exists():
            continue
        for method, s in json.loads(path.read_text()).items():
            noisy = max(s["reduction"], key=lambda k: float(k.removeprefix("noise")))
            last = max(s["reduction"][noisy], key=int)
            red = s["reduction"][noisy][last]
            for head, rates in s["rates"].items():
                curve = rates[noisy]
                dists = " / ".join(f"{100 * curve[e]['final_dist_m']['mean']:.1f}"
                                   for e in sorted(curve, key=int))
                stab = s["stability"][head][noisy]
                lines.append(f"| {name} | {method} | {head} | {dists} | "
                             f"{100 * stab['final_dist_jump']:.2f} / "
                             f"{100 * stab['success_jump']:.1f} | "
                             f"{100 * red['mean']:+.0f}% [{100 * red['lo']:+.0f}, "
                             f"{100 * red['hi']:+.0f}] |")
    return "\n".join(lines)


def head_rows(folder: Path, head: str) -> list[dict]:
    """Every episode row of ``head``'s policies (all seeds) in a study folder of the default
    method (FOLDER/default/policy_<head>_seed*/episodes.jsonl)."""
    return [r for path in sorted((folder / "default").glob(f"policy_{head}_seed*/episodes.jsonl"))
            for r in read_rows(path)]


def later_epochs(latent: list[dict], epochs: list[int]) -> str:
    """'epoch: cm (success %)' with noise, mean over every seed's episodes (equal counts, so the
    mean of the seeds' means), for the epochs after the last of ``epochs`` that ``latent``
    has."""
    out = []
    for e in sorted(e for e in {r[S.EPOCH] for r in latent} if e > max(epochs)):
        rows = [r for r in latent if r[S.EPOCH] == e and r[S.NOISE] > 0 and not r[S.NAN]]
        dist = sum(r[S.FINAL_DIST] for r in rows) / len(rows)
        out.append(f"{e}: {100 * dist:.1f} ({100 * sum(r[S.SUCCESS] for r in rows) / len(rows):.0f}%)")
    return ", ".join(out) or "-"


def latent_only_table(root: Path, names: list[str], reference: Path) -> str:
    """The markdown table of candidates whose options only the latent head reads (latent_reg,
    latent_noise, smooth_vae: run with SHARDS=0, their latent heads alone): each one's latent
    head against the direct head of the ``reference`` study ("constant"), which is the same run
    (the direct head reads neither option, and smooth_vae's VAE has the same normalisation:
    tests/test_latent_terms.py), over the epochs both evaluated, with noise (noise1): the
    latent head's final distance and success per epoch, its stability over those epochs
    (dexjax.stats.stability) and the reduction 1 - latent/direct at the last of them, paired
    over (seed, episode) with a seed-level 95% interval. The epochs are those the direct head and
    every latent head evaluated; the reference's own latent head is the first row."""
    direct = head_rows(reference, "direct")
    folders = [(reference.name, reference), *((n, root / n) for n in names)]
    latents = {name: head_rows(folder, "latent") for name, folder in folders}
    epochs = sorted(set.intersection({r[S.EPOCH] for r in direct},
                                     *({r[S.EPOCH] for r in rows} for rows in latents.values())))
    lines = ["| candidate | epochs | noisy final distance (cm) | noisy success (%) | stability: "
             "mean jump cm / points, worst after best | reduction at the last epoch, noisy | "
             "latent head alone at later epochs: cm (success) |", "|---|---|---|---|---|---|---|"]
    for name, latent in latents.items():
        s = study_summary([r for r in latent + direct if r[S.EPOCH] in epochs])
        rates, last = s["rates"]["latent"]["noise1"], str(epochs[-1])
        stab, red = s["stability"]["latent"]["noise1"], s["reduction"]["noise1"][last]
        dist = " / ".join(f"{100 * rates[str(e)][S.FINAL_DIST]['mean']:.1f}" for e in epochs)
        wins = " / ".join(f"{100 * rates[str(e)][S.SUCCESS]['rate']:.0f}" for e in epochs)
        lines.append(
            f"| {name} | {', '.join(map(str, epochs))} | {dist} | {wins} | "
            f"{100 * stab['final_dist_jump']:.1f} / {100 * stab['success_jump']:.0f}, "
            f"{stab['worst_after_best']:.2f}x | {100 * red['mean']:+.0f}% "
            f"[{100 * red['lo']:+.0f}, {100 * red['hi']:+.0f}] | {later_epochs(latent, epochs)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    f = sub.add_parser("flags", help="print a candidate's --base flags")
    f.add_argument("name", choices=sorted(CANDIDATES))
    pp = sub.add_parser("pipeline", help="the prepared pipeline folder a candidate runs on")
    pp.add_argument("name", choices=sorted(CANDIDATES))
    pp.add_argument("root", help="the pipeline folder of the candidates that keep the VAE")
    t = sub.add_parser("table", help="the candidate table of the study folders under DIR")
    t.add_argument("dir")
    lat = sub.add_parser("latent", help="latent-only candidates under DIR against the direct "
                         "head of the reference study REF")
    lat.add_argument("dir")
    lat.add_argument("ref")
    lat.add_argument("names", nargs="+", choices=sorted(CANDIDATES))
    args = p.parse_args(argv)
    if args.what == "flags":
        print(" ".join(CANDIDATES[args.name]))
    elif args.what == "pipeline":
        print(f"{args.root}_{PIPELINES[args.name]}" if args.name in PIPELINES else args.root)
    elif args.what == "latent":
        print(latent_only_table(Path(args.dir), args.names, Path(args.ref)))
    else:
        print(candidate_table(Path(args.dir)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
