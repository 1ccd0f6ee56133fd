"""Error vs number of demonstrations (the paper's low-data study: 500 epochs, latent vs direct).

For each number of demos (the first k that passed validation), each head and seed, a policy is
trained for ``epochs`` and evaluated closed loop at each noise level. One row per episode; writes
tables/episodes.csv, tables/aggregate.csv, figures/error_vs_num_demos.png.

    python experiments/num_demos.py --out results/num_demos
    python experiments/num_demos.py --scale paper --out results/num_demos_paper   # one GPU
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


@dataclasses.dataclass(frozen=True)
class NumDemosConfig:
    """Attributes:
        base: the pipeline settings.
        num_demos: the numbers of demos to train on.
        epochs: training epochs (the paper: 500).
        noise_levels: factors on the paper's observation noise.
        seeds: training seeds.
    """

    base: QuickstartConfig = QuickstartConfig()
    num_demos: tuple[int, ...] = (2, 5, 10, 15, 20)
    epochs: int = 150
    noise_levels: tuple[float, ...] = (0.0, 1.0)
    seeds: tuple[int, ...] = (0,)

    def __post_init__(self):
        if not self.num_demos or min(self.num_demos) < 1 or self.epochs < 1 or not self.seeds:
            raise ValueError(f"num_demos {self.num_demos}, epochs {self.epochs}, seeds "
                             f"{self.seeds}: expected positive values")


def run(cfg: NumDemosConfig, out: Path, pipeline: Path | None = None,
        shard: str = "") -> list[dict] | None:
    """The study into ``out``; ``pipeline`` and ``shard`` as in noise_robustness.run."""
    prep = prepare(cfg.base, pipeline or out / "pipeline")
    usable = [k for k in cfg.num_demos if k <= len(prep.demos)]
    if len(usable) < len(cfg.num_demos):
        print(f"only {len(prep.demos)} validated demos: skipping num_demos "
              f"{sorted(set(cfg.num_demos) - set(usable))}")
    rows = []
    jobs = [(k, head) for k in usable for head in HEADS]  # a job's seeds train together
    for k, head in shard_jobs(jobs, shard):
        rows += train_and_evaluate(cfg.base, prep, head, cfg.seeds, cfg.epochs, cfg.epochs,
                                   cfg.noise_levels,
                                   [out / f"policy_{head}_k{k}_seed{seed}" for seed in cfg.seeds],
                                   demos=prep.demos[:k], **{S.NUM_DEMOS: k})
    if shard:
        return None
    rd = ResultsDir(out)
    rd.write_config(cfg, study="num_demos", pipeline=str(pipeline or out / "pipeline"))
    agg = aggregate(rows, by=(S.HEAD, S.NUM_DEMOS, S.NOISE))
    rd.write_table(S.EPISODES_TABLE.name, rows)
    rd.write_table(S.AGGREGATE_TABLE.name, agg)
    from dexjax.analysis.plots import error_vs_num_demos

    ax = error_vs_num_demos(agg, value=S.FINAL_DIST, group=(S.HEAD, S.NOISE),
                            band=(S.FINAL_DIST_LO, S.FINAL_DIST_HI))
    ax.figure.savefig(rd.figure_path("error_vs_num_demos"), dpi=120, bbox_inches="tight")
    print(format_table(agg))
    return agg


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="results/num_demos")
    p.add_argument("--scale", default="default", choices=("tiny", "default", "paper"))
    p.add_argument("--pipeline", default="",
                   help="the prepared folder (prior, VAE, demos) to use (default: OUT/pipeline)")
    p.add_argument("--shard", default="",
                   help="I/N: train only this worker's policies, aggregate nothing")
    add_dataclass_args(p, NumDemosConfig)
    args = p.parse_args(argv)
    base = NumDemosConfig(base=quickstart_config(args.scale))
    if args.scale == "paper":
        base = dataclasses.replace(base, epochs=500, seeds=(0, 1, 2))
    if args.scale == "tiny":
        base = dataclasses.replace(base, num_demos=(2, 4), epochs=10)
    run(dataclass_from_args(base, args), Path(args.out),
        Path(args.pipeline) if args.pipeline else None, args.shard)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
