"""Robustness curves: trained policies over observation-noise scales, all and per component.

Each policy (a policy results folder: checkpoints/ and task.json, as a quickstart's policy_latent/
and policy_direct/) is evaluated closed loop at noise scales 0, 0.5, 1, 2, 3, 4 x the paper's
sigmas (dexjax.sim.noise: 2 deg joint angles, 5 mm positions, 1 deg orientations) on all noise
components together and on each alone (joint angles, positions, orientations); scale 0 is one
clean level shared by every curve (dexjax.evaluate.curves). Episode i of every level has the same
cube start and standard-normal draws (common random numbers). On MJX (GPU) every episode of every
level of a policy is one vmapped call (>= 256 episodes per level by default); on C MuJoCo (CPU)
the levels run in a loop.

A policy breaks at the smallest noise scale > 0 whose success-rate 95% CI upper bound is below
half its clean (scale 0) success rate; a policy whose clean success-rate CI lower bound is 0 (its
clean success not distinguishable from none) cannot break by this rule.

Writes tables/episodes.csv (one row per episode), tables/curves.csv (per policy, component and
scale: episodes, NaN episodes counted apart and left out of every mean, final distance, success
and lifted rates with 95% bootstrap CIs), figures/noise_curves.png (final distance and success
vs noise scale, one line per policy and component, CI bands) and summary.json (the break scales,
the rule, timings, the inputs' content hashes, the tasks).

    python experiments/noise_curves.py --quickstart results/quickstart --out results/noise_curves
    python experiments/noise_curves.py --quickstart results/quickstart --backend mjx \\
        --out results/noise_curves_gpu                                     # one GPU, 256 / level
    python experiments/noise_curves.py --policies A/policy_latent B/policy_direct --out DIR
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax

from dexjax import schema as S
from dexjax.configs import UsageError, add_dataclass_args, dataclass_from_args, to_dict
from dexjax.evaluate.backends import BACKENDS, EvalConfig
from dexjax.evaluate.curves import (
    BREAK_RULE,
    CURVE_COMPONENTS,
    SCALES,
    break_scale,
    curve_levels,
    evaluate_levels,
    with_clean_points,
)
from dexjax.evaluate.metrics import aggregate, format_table
from dexjax.pipeline import latest_checkpoint
from dexjax.presets import HEADS
from dexjax.results import ResultsDir, input_hashes, savefig

DEFAULT_EPISODES = {"mjx": 256, "c": 16}
"""Episodes per level when NoiseCurvesConfig.episodes is 0, per backend."""
TABLE_COLUMNS = tuple(c for c in S.CURVES_TABLE.columns if c != S.HEAD)
"""The columns of the curves table printed at the end."""


@dataclasses.dataclass(frozen=True)
class NoiseCurvesConfig:
    """Attributes:
        scales: noise scales, x the paper's sigmas (dexjax.sim.noise).
        components: the curves: "all" (every noise component) and each component alone
            ("joint": hand joint angles, "pos": wrist and object positions, "rot": wrist and
            object orientations).
        episodes: episodes per level; 0: 256 on mjx, 16 on c.
        backend: "mjx" (every episode of every level in one vmapped call; GPUs) or "c" (C MuJoCo,
            the levels in a loop; CPUs).
        seed: evaluation seed (episode i of every level: the same cube start and draws).
        num_steps: control steps per episode; 0: the task's episode length.
        real_robot: feed the commanded actions back as the robot state (the paper's real robot).
    """

    scales: tuple[float, ...] = SCALES
    components: tuple[str, ...] = CURVE_COMPONENTS
    episodes: int = 0
    backend: str = "c"
    seed: int = 0
    num_steps: int = 0
    real_robot: bool = False

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f"NoiseCurvesConfig.backend is {self.backend!r}; expected one of "
                             f"{BACKENDS}")
        if not isinstance(self.episodes, int) or self.episodes < 0:
            raise ValueError(f"NoiseCurvesConfig.episodes is {self.episodes!r}; expected an int "
                             ">= 0 (0: the backend's default)")
        if 0 not in self.scales:
            raise ValueError(f"NoiseCurvesConfig.scales is {self.scales}; expected 0 among them "
                             "(the clean level every curve starts from and breaks against)")
        curve_levels(self.scales, self.components)  # ValueError naming a bad scale / component
        self.eval_config()

    @property
    def episodes_per_level(self) -> int:
        """``episodes``, or the backend's default (DEFAULT_EPISODES) when it is 0."""
        return self.episodes or DEFAULT_EPISODES[self.backend]

    def eval_config(self) -> EvalConfig:
        """The evaluation settings every level shares (its noise is the level's)."""
        return EvalConfig(episodes=self.episodes_per_level, noise=0.0, backend=self.backend,
                          real_robot=self.real_robot, seed=self.seed, num_steps=self.num_steps)


def policy_dirs(policies: list[str], quickstart: str) -> list[Path]:
    """The policy folders to evaluate: ``policies``, or a quickstart folder's policy_<head>/
    for each head. UsageError naming a folder without checkpoints/."""
    if bool(policies) == bool(quickstart):
        raise UsageError("give --policies DIR [DIR ...] or --quickstart DIR (one of them)")
    dirs = [Path(p) for p in policies] or [Path(quickstart) / f"policy_{h}" for h in HEADS]
    for d in dirs:
        if not (d / "checkpoints").is_dir():
            raise UsageError(f"{d}: no checkpoints/ folder; expected a trained policy's results "
                             "folder (a quickstart's policy_latent/ or policy_direct/)")
    return dirs


def task_of(policy: Path, demos: str, quickstart: str):
    """The task a policy is evaluated on: ``demos``'s when given, else the task.json saved
    beside it, else (a quickstart's policy without one) the quickstart's demos/ task."""
    from dexjax.commands.evaluate import saved_task, task_for

    if not demos and quickstart and saved_task(policy) is None:
        demos = str(Path(quickstart) / "demos")
    return task_for(str(policy), demos or None)


def policy_names(heads: list[str], dirs: list[Path]) -> list[str]:
    """One name per policy for the tables: its head, or head@folder when heads repeat."""
    if len(set(heads)) == len(heads):
        return list(heads)
    return [f"{h}@{d}" for h, d in zip(heads, dirs)]


def curve_breaks(agg: list[dict], components: tuple[str, ...]) -> dict[str, dict]:
    """{policy: {component: break scale or None}} (BREAK_RULE) from the curves table (clean
    level once, as ``aggregate`` wrote it)."""
    rows = with_clean_points(agg)
    return {n: {c: break_scale([r for r in rows if r[S.POLICY] == n and r[S.COMPONENT] == c])
                for c in components}
            for n in dict.fromkeys(r[S.POLICY] for r in rows)}


def break_lines(agg: list[dict], breaks: dict[str, dict]) -> dict[str, str]:
    """Per policy, one line: where its "all" curve breaks, then where each component alone
    does (``curve_breaks``), with the clean success rate the rule compares with."""
    top = max(r[S.NOISE] for r in agg)
    text = lambda s: f"does not break up to {top:g}x" if s is None else f"breaks at {s:g}x"
    lines = {}
    for name, where in breaks.items():
        row = next(r for r in agg if r[S.POLICY] == name and r[S.NOISE] == 0)
        clean, lo, hi = row[S.SUCCESS_RATE], row[S.SUCCESS_RATE_LO], row[S.SUCCESS_RATE_HI]
        if not lo > 0:
            lines[name] = (f"{name}: clean success {clean:.2f} (95% CI {lo:.2f} .. {hi:.2f}) is "
                           "not distinguishable from none: cannot break by this rule")
            continue
        parts = [f"all components {text(where['all'])}"] if "all" in where else []
        parts += [f"{c} alone {text(s)}" for c, s in where.items() if c != "all"]
        lines[name] = (f"{name}: " + "; ".join(parts) + f" (x the paper's sigmas; clean success "
                       f"{clean:.2f}, half of it {clean / 2:.2f})")
    return lines


def plot_curves(agg: list[dict], path: Path) -> Path:
    """figures/noise_curves.png: final distance (top) and success rate (bottom) vs noise scale
    with their CI bands, one panel per component (all, then each alone), one line per policy;
    each component's curve starts from the clean level."""
    import matplotlib.pyplot as plt

    from dexjax.analysis.plots import error_curves

    rows = with_clean_points(agg)
    comps = list(dict.fromkeys(r[S.COMPONENT] for r in rows))
    fig, axes = plt.subplots(2, len(comps), figsize=(4.2 * len(comps), 7.5), sharey="row",
                             squeeze=False)
    for j, comp in enumerate(comps):
        mine = [r for r in rows if r[S.COMPONENT] == comp]
        for i, value in enumerate((S.FINAL_DIST, S.SUCCESS_RATE)):
            ax = error_curves(mine, S.NOISE, value, group=(S.POLICY,), ax=axes[i, j],
                              band=S.interval(value))
            ax.set_title(f"{comp} noise: {value} (95% CI)", fontsize=10)
            ax.set_xlabel("noise (x the paper's sigmas)")
    fig.tight_layout()
    savefig(fig, path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def run(cfg: NoiseCurvesConfig, dirs: list[Path], out: Path, demos: str = "",
        quickstart: str = "") -> dict:
    """The study into ``out``; returns the summary."""
    from dexjax.train.policy_checkpoint import load_policy

    levels = curve_levels(cfg.scales, cfg.components)
    policies = [load_policy(d) for d in dirs]
    tasks = [task_of(d, demos, quickstart) for d in dirs]
    heads = [p.cfg.policy.head for p in policies]
    names = policy_names(heads, dirs)
    ev = cfg.eval_config()
    rows, timings = [], {}
    for name, head, policy, task in zip(names, heads, policies, tasks):
        t0, mjx_t = time.perf_counter(), {}
        rows += [{S.POLICY: name, **r} for r in evaluate_levels(
            policy, task, ev, levels, timings=mjx_t, progress_desc=f"noise curves {name}",
            **{S.HEAD: head})]
        timings[name] = {"seconds": time.perf_counter() - t0, **mjx_t,
                         S.EPISODES: len(levels) * cfg.episodes_per_level}
    agg = aggregate(rows, by=(S.POLICY, S.HEAD, S.COMPONENT, S.NOISE))
    breaks = curve_breaks(agg, cfg.components)
    lines = break_lines(agg, breaks)
    rd = ResultsDir(out)
    rd.write_config(cfg, study="noise_curves", episodes_per_level=cfg.episodes_per_level,
                    policies=[str(d) for d in dirs], levels=levels, break_rule=BREAK_RULE)
    rd.write_table(S.EPISODES_TABLE.name, rows)
    rd.write_table(S.CURVES_TABLE.name, agg)
    plot_curves(agg, rd.figure_path("noise_curves"))
    summary = {
        "break_rule": BREAK_RULE,
        "breaks": breaks,
        "break_lines": lines,
        "episodes_per_level": cfg.episodes_per_level,
        "levels": len(levels),
        S.BACKEND: cfg.backend,
        "device": str(jax.devices()[0]),
        "timings": timings,
        "inputs": {n: input_hashes([latest_checkpoint(d)], out) for n, d in zip(names, dirs)},
        "tasks": {n: to_dict(t) for n, t in zip(names, tasks)},
    }
    rd.write_summary(summary)
    print(format_table(agg, TABLE_COLUMNS))
    print(f"Break rule: a policy {BREAK_RULE}.")
    for line in lines.values():
        print(line)
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--policies", nargs="+", default=[], metavar="DIR",
                   help="policy results folders (checkpoints/ and task.json)")
    p.add_argument("--quickstart", default="",
                   help="a quickstart folder: its policy_latent/ and policy_direct/")
    p.add_argument("--demos", default="",
                   help="evaluate this demos folder's task (default: each policy's task.json; "
                        "with --quickstart, its demos/ for a policy without one)")
    p.add_argument("--out", default="results/noise_curves")
    add_dataclass_args(p, NoiseCurvesConfig, choices={(NoiseCurvesConfig, "backend"): BACKENDS})
    args = p.parse_args(argv)
    try:
        cfg = dataclass_from_args(NoiseCurvesConfig(), args)
        run(cfg, policy_dirs(args.policies, args.quickstart), Path(args.out), args.demos,
            args.quickstart)
    except UsageError as e:
        p.error(str(e))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
