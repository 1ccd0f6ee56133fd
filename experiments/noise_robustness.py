"""Noise robustness over training epochs (the paper's Fig.: latent vs direct policy, with and
without observation noise, up to 1200 epochs, 15 demos).

Every ``eval_every`` epochs each policy runs ``episodes`` closed-loop episodes per noise level;
one table row per episode (head, train seed, epoch, noise, final distance, success, lifted, NaN).
Writes tables/episodes.csv, tables/aggregate.csv (per head x epoch x noise: means and rates with
95% CIs, seed-level for the final distance, Wilson for the rates), figures/error_vs_epochs.png
and summary.json (the last evaluated epoch's reduction of the latent policy's error against the
direct one, 1 - latent / direct, per noise level, paired on the same episodes, with its
seed-level CI: dexjax.stats.paired_reductions).

    python experiments/noise_robustness.py --out results/noise_robustness            # CPU, small
    python experiments/noise_robustness.py --scale paper --out results/noise_paper   # one GPU
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from dexjax import schema as S
from dexjax.configs import add_dataclass_args, dataclass_from_args
from dexjax.evaluate.metrics import aggregate, format_table
from dexjax.pipeline import prepare, shard_jobs, train_and_evaluate
from dexjax.presets import HEADS, QuickstartConfig, quickstart_config
from dexjax.results import ResultsDir
from dexjax.stats import paired_reductions


@dataclasses.dataclass(frozen=True)
class NoiseRobustnessConfig:
    """Attributes:
        base: the pipeline settings (prior, VAE, demos, policy, evaluation episodes/backend).
        num_demos: demos used for training (the first ones that passed validation).
        epochs: training epochs of each policy.
        eval_every: epochs between closed-loop evaluations.
        noise_levels: factors on the paper's observation noise.
        seeds: training seeds (each head is trained once per seed).
    """

    base: QuickstartConfig = QuickstartConfig()
    num_demos: int = 15
    epochs: int = 300
    eval_every: int = 50
    noise_levels: tuple[float, ...] = (0.0, 1.0)
    seeds: tuple[int, ...] = (0, 1)

    def __post_init__(self):
        if self.num_demos < 1 or self.epochs < 1 or self.eval_every < 1 or not self.seeds:
            raise ValueError(f"num_demos {self.num_demos}, epochs {self.epochs}, eval_every "
                             f"{self.eval_every}, seeds {self.seeds}: expected positive values")


def paper_config() -> NoiseRobustnessConfig:
    return NoiseRobustnessConfig(base=quickstart_config("paper"), epochs=1200, eval_every=100,
                                 seeds=(0, 1, 2))


def run(cfg: NoiseRobustnessConfig, out: Path, pipeline: Path | None = None,
        shard: str = "") -> dict | None:
    """The study into ``out``; ``pipeline``: the prepared folder (default ``out/pipeline``).
    With ``shard`` ("I/N") only that worker's policies are trained and nothing is aggregated;
    a later run without it trains whatever is missing (resuming) and writes the tables."""
    prep = prepare(cfg.base, pipeline or out / "pipeline")
    if len(prep.demos) < cfg.num_demos:
        raise ValueError(f"{len(prep.demos)} validated demos; the study needs num_demos = "
                         f"{cfg.num_demos}")
    demos = prep.demos[: cfg.num_demos]
    rows = []
    for head in shard_jobs(HEADS, shard):  # a head's seeds train together (vmapped)
        rows += train_and_evaluate(cfg.base, prep, head, cfg.seeds, cfg.epochs, cfg.eval_every,
                                   cfg.noise_levels,
                                   [out / f"policy_{head}_seed{seed}" for seed in cfg.seeds],
                                   demos=demos, **{S.NUM_DEMOS: cfg.num_demos})
    if shard:
        return None
    rd = ResultsDir(out)
    rd.write_config(cfg, study="noise_robustness", pipeline=str(pipeline or out / "pipeline"))
    agg = aggregate(rows, by=(S.HEAD, S.EPOCH, S.NOISE))
    rd.write_table(S.EPISODES_TABLE.name, rows)
    rd.write_table(S.AGGREGATE_TABLE.name, agg)
    last = max(r[S.EPOCH] for r in rows)  # the final evaluated epoch
    summary = {S.EPOCH: last, "reduction": {noise: by_epoch[str(last)] for noise, by_epoch in
                                            paired_reductions(rows, heads=HEADS).items()},
               "ci": f"seed-level two-level bootstrap, {len(cfg.seeds)} seeds"}
    rd.write_summary(summary)
    _plot(agg, rd.figure_path("error_vs_epochs"))
    print(format_table(agg))
    print(summary)
    return summary


def _plot(agg: list[dict], path: Path) -> None:
    from dexjax.analysis.plots import error_vs_epochs

    ax = error_vs_epochs(agg, value=S.FINAL_DIST, group=(S.HEAD, S.NOISE),
                         band=(S.FINAL_DIST_LO, S.FINAL_DIST_HI))
    ax.figure.savefig(path, dpi=120, bbox_inches="tight")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="results/noise_robustness")
    p.add_argument("--scale", default="default", choices=("tiny", "default", "paper"))
    p.add_argument("--prepare-only", action="store_true",
                   help="stop after the prior, the VAE and the demos (a later run resumes)")
    p.add_argument("--pipeline", default="",
                   help="the prepared folder (prior, VAE, demos) to use (default: OUT/pipeline)")
    p.add_argument("--shard", default="",
                   help="I/N: train only this worker's policies, aggregate nothing")
    add_dataclass_args(p, NoiseRobustnessConfig)
    args = p.parse_args(argv)
    base = paper_config() if args.scale == "paper" else NoiseRobustnessConfig(
        base=quickstart_config(args.scale))
    if args.scale == "tiny":
        base = dataclasses.replace(base, num_demos=min(base.base.demos.num, 4), epochs=10,
                                   eval_every=5, seeds=(0,))
    cfg = dataclass_from_args(base, args)
    pipeline = Path(args.pipeline) if args.pipeline else None
    if args.prepare_only:
        prepare(cfg.base, pipeline or Path(args.out) / "pipeline")
        return 0
    run(cfg, Path(args.out), pipeline, args.shard)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
