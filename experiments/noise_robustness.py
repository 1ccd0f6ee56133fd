"""Noise robustness over training epochs (the paper's Fig.: latent vs direct policy, with and
without observation noise, up to 1200 epochs, 15 demos).

Every ``eval_every`` epochs each policy runs ``episodes`` closed-loop episodes per noise level;
one table row per episode (method, head, train seed, epoch, epoch unit, steps, samples, noise,
final distance, success, lifted, NaN). Writes tables/episodes.csv, tables/aggregate.csv (per
method x head x epoch x noise: final distance with its seed-level interval, rates with Wilson
intervals), figures/error_vs_epochs_<method>.png and summary.json (per method, dexjax.stats:
the reduction 1 - latent/direct and the noise-induced increase at every evaluated epoch, epochs
to accuracy, seed-level intervals, NaN episodes, and the VAE's held-out error and cover report).

    python experiments/noise_robustness.py --out results/noise_robustness            # CPU, small
    python experiments/noise_robustness.py --scale tiny --methods default paper --out R
    python experiments/noise_robustness.py --scale paper --out results/noise_paper   # one GPU
"""

from __future__ import annotations

import argparse
import dataclasses
import json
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
    check_heads_alike,
    check_methods,
    check_study_folder,
    evaluated_so_far,
    method_folder,
    method_pipeline,
    read_diagnostics,
    shard_jobs,
    split_rows,
    study_record,
    summarise_methods,
    train_and_evaluate,
    write_study_config,
)


@dataclasses.dataclass(frozen=True)
class NoiseRobustnessConfig:
    """Attributes:
        base: the pipeline settings (prior, VAE, demos, policy, evaluation episodes/backend).
        methods: the method words to run (dexjax.presets.METHODS), each on its own pipeline.
        num_demos: demos used for training (the first ones that passed validation).
        epochs: training epochs of each policy (in its epoch unit: --base.policy-train.epoch-unit).
        eval_every: epochs between closed-loop evaluations.
        noise_levels: factors on the paper's observation noise.
        seeds: training seeds (each head is trained once per seed; the seeds train together).
        diagnostics: at every evaluation, measure each policy's BC error on its demos and the
            held-out ones, its latent against the encoder's posterior, the decoder's and its own
            parameters' sensitivity (dexjax.train.policy_diagnostics): tables/diagnostics.csv.
    """

    base: QuickstartConfig = QuickstartConfig()
    methods: tuple[str, ...] = ("default",)
    num_demos: int = 15
    epochs: int = 300
    eval_every: int = 50
    noise_levels: tuple[float, ...] = (0.0, 1.0)
    seeds: tuple[int, ...] = (0, 1)
    diagnostics: bool = True

    def __post_init__(self):
        if self.num_demos < 1 or self.epochs < 1 or self.eval_every < 1 or not self.seeds:
            raise ValueError(f"num_demos {self.num_demos}, epochs {self.epochs}, eval_every "
                             f"{self.eval_every}, seeds {self.seeds}: expected positive values")


def paper_config() -> NoiseRobustnessConfig:
    return NoiseRobustnessConfig(base=quickstart_config("paper"), epochs=1200, eval_every=100,
                                 seeds=(0, 1, 2))


def run(cfg: NoiseRobustnessConfig, out: Path, pipeline: Path | None = None,
        shard: str = "", aggregate_only: bool = False) -> dict | None:
    """The study into ``out``; ``pipeline``: the root of the prepared folders (one per method,
    dexjax.study.method_pipeline; default ``out/pipeline``). With ``shard`` ("I/N") only that
    worker's policies are trained and nothing is aggregated; a later run without it trains
    whatever is missing (resuming) and writes the tables. With ``aggregate_only`` nothing is
    trained: the tables hold the epochs that every policy has evaluated so far (a study cut
    short), and each method's summary says so (``evaluated_to``)."""
    methods = check_methods(cfg.methods)
    record = study_record(cfg, methods, "noise_robustness")
    check_study_folder(out, record)
    write_study_config(out, record)
    root = pipeline or out / "pipeline"
    rows, pipelines = [], {m: method_pipeline(root, m) for m in methods}
    jobs = [(m, head) for m in methods for head in HEADS]  # a head's seeds train together
    if aggregate_only:
        rows = evaluated_so_far([method_folder(out, m) / f"policy_{h}_seed{s}"
                                 for m, h in jobs for s in cfg.seeds])
        jobs = []
    for method, head in shard_jobs(jobs, shard):
        base = apply_method(cfg.base, method)
        prep = prepare(base, pipelines[method])
        if len(prep.demos) < cfg.num_demos:
            raise ValueError(f"{len(prep.demos)} validated demos; the study needs num_demos = "
                             f"{cfg.num_demos}")
        folder = method_folder(out, method)
        rows += train_and_evaluate(base, prep, head, cfg.seeds, cfg.epochs, cfg.eval_every,
                                   cfg.noise_levels,
                                   [folder / f"policy_{head}_seed{seed}" for seed in cfg.seeds],
                                   demos=prep.demos[: cfg.num_demos],
                                   diagnostics=cfg.diagnostics,
                                   **{S.NUM_DEMOS: cfg.num_demos, S.METHOD: method})
    if shard:
        return None
    rd = ResultsDir(out)
    agg = aggregate(rows, by=(S.METHOD, S.EPOCH_UNIT, S.HEAD, S.EPOCH, S.NOISE))
    rd.write_table(S.EPISODES_TABLE.name, rows)
    rd.write_table(S.AGGREGATE_TABLE.name, agg)
    diagnostics = []
    for m in methods:  # one seed's folders per head: the seeds' configs differ only in the seed
        check_heads_alike({h: method_folder(out, m) / f"policy_{h}_seed{cfg.seeds[0]}"
                           for h in HEADS})
        diagnostics += [d for d in read_diagnostics(method_folder(out, m) / f"policy_{h}_seed{s}"
                                                    for h in HEADS for s in cfg.seeds)
                        if d[S.EPOCH] <= max(r[S.EPOCH] for r in rows)]
    if diagnostics:
        rd.write_table(S.DIAGNOSTICS_TABLE.name, diagnostics)
    summary = summarise_methods(rows, methods, pipelines, diagnostics)
    for m in methods if aggregate_only else ():
        summary[m]["evaluated_to"] = max(r[S.EPOCH] for r in rows)
    rd.write_summary(summary)
    for method, mine in split_rows(agg, S.METHOD).items():
        ax = study_curves(mine, f"noise robustness, method {method}", len(cfg.seeds))
        savefig(ax.figure, rd.figure_path(f"error_vs_epochs_{method}"), dpi=120)
        pyplot().close(ax.figure)
    print(format_table(agg))
    print(json.dumps({m: s["reduction"] for m, s in summary.items()}, indent=1))
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="results/noise_robustness")
    p.add_argument("--scale", default="default", choices=SCALES)
    p.add_argument("--prepare-only", action="store_true",
                   help="stop after the prior, the VAE and the demos (a later run resumes)")
    p.add_argument("--pipeline", default="",
                   help="the root of the prepared folders (prior, VAE, demos; one per method) "
                   "(default: OUT/pipeline)")
    p.add_argument("--shard", default="",
                   help="I/N: train only this worker's policies, aggregate nothing")
    p.add_argument("--aggregate-only", action="store_true",
                   help="train nothing: aggregate the epochs every policy has evaluated so far")
    add_dataclass_args(p, NoiseRobustnessConfig)
    args = p.parse_args(argv)
    base = paper_config() if args.scale == "paper" else NoiseRobustnessConfig(
        base=quickstart_config(args.scale))
    if args.scale == "tiny":
        base = dataclasses.replace(base, num_demos=min(base.base.demos.num, 4), epochs=10,
                                   eval_every=5, seeds=(0, 1))
    try:
        cfg = dataclass_from_args(base, args)
        check_base_flags(cfg.base, given_fields(cfg.base, args, "base."), cfg.methods)
    except UsageError as e:
        p.error(str(e))
    pipeline = Path(args.pipeline) if args.pipeline else None
    if args.prepare_only:
        for method in check_methods(cfg.methods):
            prepare(apply_method(cfg.base, method),
                    method_pipeline(pipeline or Path(args.out) / "pipeline", method))
        return 0
    try:
        run(cfg, Path(args.out), pipeline, args.shard, args.aggregate_only)
    except UsageError as e:
        p.error(str(e))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
