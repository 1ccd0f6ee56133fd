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
from dexjax.analysis.plots import pyplot, study_curves
from dexjax.configs import UsageError, add_dataclass_args, dataclass_from_args, given_fields
from dexjax.evaluate.metrics import aggregate, format_table
from dexjax.pipeline import prepare
from dexjax.presets import HEADS, SCALES, QuickstartConfig, apply_method, quickstart_config
from dexjax.results import ResultsDir, savefig
from dexjax.study import (
    check_base_flags,
    check_methods,
    check_study_folder,
    method_folder,
    method_pipeline,
    shard_jobs,
    split_rows,
    study_record,
    summarise_methods,
    train_and_evaluate,
    write_study_config,
)


@dataclasses.dataclass(frozen=True)
class NumDemosConfig:
    """Attributes:
        base: the pipeline settings.
        methods: the method words to run (dexjax.presets.METHODS), each on its own pipeline.
        num_demos: the numbers of demos to train on.
        epochs: training epochs (the paper: 500), in the policy's epoch unit.
        noise_levels: factors on the paper's observation noise.
        seeds: training seeds (a head's seeds train together).
    """

    base: QuickstartConfig = QuickstartConfig()
    methods: tuple[str, ...] = ("default",)
    num_demos: tuple[int, ...] = (2, 5, 10, 15, 20)
    epochs: int = 150
    noise_levels: tuple[float, ...] = (0.0, 1.0)
    seeds: tuple[int, ...] = (0, 1, 2)

    def __post_init__(self):
        if not self.num_demos or min(self.num_demos) < 1 or self.epochs < 1 or not self.seeds:
            raise ValueError(f"num_demos {self.num_demos}, epochs {self.epochs}, seeds "
                             f"{self.seeds}: expected positive values")


def run(cfg: NumDemosConfig, out: Path, pipeline: Path | None = None,
        shard: str = "") -> dict | None:
    """The study into ``out``; ``pipeline`` and ``shard`` as in noise_robustness.run."""
    methods = check_methods(cfg.methods)
    record = study_record(cfg, methods, "num_demos")
    check_study_folder(out, record)
    write_study_config(out, record)
    root = pipeline or out / "pipeline"
    rows, pipelines = [], {}
    jobs = [(m, k, head) for m in methods for k in cfg.num_demos for head in HEADS]
    for method, k, head in shard_jobs(jobs, shard):  # a job's seeds train together
        base = apply_method(cfg.base, method)
        pipelines[method] = method_pipeline(root, method)
        prep = prepare(base, pipelines[method])
        if k > len(prep.demos):
            raise ValueError(f"num_demos {k}: only {len(prep.demos)} demos passed validation")
        folder = method_folder(out, method)
        rows += train_and_evaluate(base, prep, head, cfg.seeds, cfg.epochs, cfg.epochs,
                                   cfg.noise_levels,
                                   [folder / f"policy_{head}_k{k}_seed{seed}" for seed in cfg.seeds],
                                   demos=prep.demos[:k], **{S.NUM_DEMOS: k, S.METHOD: method})
    if shard:
        return None
    rd = ResultsDir(out)
    agg = aggregate(rows, by=(S.METHOD, S.HEAD, S.NUM_DEMOS, S.NOISE))
    rd.write_table(S.EPISODES_TABLE.name, rows)
    rd.write_table(S.AGGREGATE_TABLE.name, agg)
    summary = {}
    for method, mine in split_rows(rows, S.METHOD).items():
        by_k = split_rows(mine, S.NUM_DEMOS)
        summary[method] = {
            "by_num_demos": {str(k): summarise_methods(r, [method], pipelines)[method]
                             for k, r in by_k.items()}}
    rd.write_summary(summary)
    for method, mine in split_rows(agg, S.METHOD).items():
        ax = study_curves(mine, f"error vs number of demos after {cfg.epochs} epochs, method "
                          f"{method}", len(cfg.seeds), x=S.NUM_DEMOS)
        ax.set_xlabel("demonstrations trained on")
        savefig(ax.figure, rd.figure_path(f"error_vs_num_demos_{method}"), dpi=120)
        pyplot().close(ax.figure)
    print(format_table(agg))
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="results/num_demos")
    p.add_argument("--scale", default="default", choices=SCALES)
    p.add_argument("--pipeline", default="",
                   help="the root of the prepared folders (one per method) (default: "
                   "OUT/pipeline)")
    p.add_argument("--shard", default="",
                   help="I/N: train only this worker's policies, aggregate nothing")
    add_dataclass_args(p, NumDemosConfig)
    args = p.parse_args(argv)
    base = NumDemosConfig(base=quickstart_config(args.scale))
    if args.scale == "paper":
        base = dataclasses.replace(base, epochs=500)
    if args.scale == "tiny":
        base = dataclasses.replace(base, num_demos=(2, 4), epochs=10, seeds=(0, 1))
    try:
        cfg = dataclass_from_args(base, args)
        check_base_flags(cfg.base, given_fields(cfg.base, args, "base."), cfg.methods)
        run(cfg, Path(args.out), Path(args.pipeline) if args.pipeline else None, args.shard)
    except UsageError as e:
        p.error(str(e))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
