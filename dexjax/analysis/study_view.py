"""The figures and tables of a noise-robustness study folder (experiments/noise_robustness.py),
drawn from what it wrote: one method's summary.json entry (dexjax.stats.study_summary's dict), its
rows of tables/aggregate.csv and of tables/diagnostics.csv (dexjax.schema.DIAGNOSTICS_TABLE).

Nothing is recomputed: every band is the interval the study wrote (seed-level bootstrap for
distances and the reduction, Wilson for rates). Distances are drawn in cm. Each figure function
draws into ``ax`` when given (else a new figure) and returns the Axes (``diagnostics_figure``: the
Figure); the two table functions return pandas DataFrames.

    from dexjax.analysis import load_results, study_view
    run = study_view.study_runs(load_results("results/noise_robustness"))[0]
    study_view.reduction_curves(run.summary["default"], "act", "method default")
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from dexjax import schema as S
from dexjax.analysis.plots import Rows, axes_or_new, epoch_axis_label, error_curves, pyplot
from dexjax.analysis.results import Results, Run, require

STUDY = "noise_robustness"
"""The ``study`` its config.json names (dexjax.study.study_record)."""

DIAGNOSTIC_PANELS = (S.HELDOUT_DIAGNOSTIC[S.BC_WRIST_MM], S.HELDOUT_DIAGNOSTIC[S.PARAM_SENS_MM],
                     S.HELDOUT_DIAGNOSTIC[S.Z_DIST_SIGMA])
"""The diagnostics ``diagnostics_figure`` draws by default (on the held-out demos): the
behaviour-cloning wrist error (mm), the parameter sensitivity (mm) and, latent head only, the
predicted z's distance from the encoder's posterior (posterior stds)."""

_NOISE = "noise"
"""The prefix of summary.json's noise keys (``noise<level:g>``, dexjax.stats.study_summary)."""


def study_runs(res: Results, study: str = STUDY) -> list[Run]:
    """The runs of ``res`` whose config.json names ``study`` and that have a summary.json."""
    return [r for r in res.runs if r.config.get("study") == study and r.summary]


@dataclasses.dataclass(frozen=True)
class MethodResults:
    """One method of a study folder, as its figures need it.

    Attributes:
      run: the study folder's run; method: the method word.
      summary: its summary.json entry (dexjax.stats.study_summary's dict, plus "vae").
      aggregate: its rows of tables/aggregate.csv.
      diagnostics: its rows of tables/diagnostics.csv; None where the study has none.
      seeds: the training seeds (config.json "seeds").
    """

    run: Run
    method: str
    summary: dict
    aggregate: pd.DataFrame
    diagnostics: pd.DataFrame | None
    seeds: int

    @property
    def unit(self) -> str:
        """Its epoch unit (dexjax.schema.EPOCH_UNIT), one for the whole method."""
        return str(_one(self.aggregate, S.EPOCH_UNIT))

    @property
    def title(self) -> str:
        """"method <word>", after the run's name when the study is not the folder opened."""
        return f"method {self.method}" if self.run.name == "." else (
            f"{self.run.name}, method {self.method}")


def method_results(run: Run) -> list[MethodResults]:
    """Every method of a study run (config.json "methods", in order), its summary entry and its
    rows of the aggregate and diagnostics tables. ValueError naming a method that summary.json or
    the aggregate table lacks."""
    agg = run.table(S.AGGREGATE_TABLE.name)
    diag = (run.table(S.DIAGNOSTICS_TABLE.name) if run.has_table(S.DIAGNOSTICS_TABLE.name)
            else pd.DataFrame())
    out = []
    for method in run.config["methods"]:
        mine = agg[agg[S.METHOD] == method]
        if method not in run.summary or mine.empty:
            raise ValueError(f"{run.path}: method {method!r} of config.json has no summary.json "
                             f"entry or no aggregate rows; summary has {list(run.summary)}")
        d = diag[diag[S.METHOD] == method] if S.METHOD in diag else diag
        out.append(MethodResults(run, method, run.summary[method], mine.reset_index(drop=True),
                                 d.reset_index(drop=True) if len(d) else None,
                                 len(run.config["seeds"])))
    return out


def noise_levels(by_noise: Mapping[str, Any]) -> dict[str, float]:
    """{key: level} of a summary dict keyed ``noise<level>`` (e.g. ``"noise0.5"`` -> 0.5), in
    increasing level; ValueError naming a key of another form."""
    out = {}
    for key in by_noise:
        try:
            if not key.startswith(_NOISE):
                raise ValueError
            out[key] = float(key[len(_NOISE):])
        except ValueError:
            raise ValueError(f"summary key {key!r}: expected '{_NOISE}<level>', e.g. "
                             f"'{_NOISE}1'") from None
    return dict(sorted(out.items(), key=lambda kv: kv[1]))


def _value(v: Any) -> float:
    return math.nan if v is None else float(v)


def _curve(by_epoch: Mapping[str, Mapping[str, Any]], scale: float = 1.0
           ) -> tuple[np.ndarray, ...]:
    """(epochs [E], mean [E], lo [E], hi [E]) of {epoch: entry}, by increasing epoch, times
    ``scale`` (None -> NaN)."""
    epochs = sorted(by_epoch, key=int)
    cols = [[_value(by_epoch[e][k]) * scale for e in epochs] for k in ("mean", "lo", "hi")]
    return (np.asarray([int(e) for e in epochs], float), *map(np.asarray, cols))


def _band_line(ax: Any, by_epoch: Mapping[str, Mapping[str, Any]], label: str,
               scale: float = 1.0) -> None:
    """One entry curve: its mean as a line, its interval as a band; left-out pairs in the
    label."""
    x, mean, lo, hi = _curve(by_epoch, scale)
    left = sum(int(e.get("left_out", 0)) for e in by_epoch.values())
    (line,) = ax.plot(x, mean, marker="o", label=label + (f" ({left} NaN pairs left out)"
                                                          if left else ""))
    ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, lw=0)


def _over(curves: Sequence[Mapping[str, Mapping[str, Any]]]) -> str:
    """"S training seeds x K episodes" of the entries' first evaluation (pairs used + left
    out, per seed)."""
    first = next(iter(curves[0].values()))
    seeds = int(first["seeds"])
    pairs = int(first["episodes"]) + int(first.get("left_out", 0))
    return f"{seeds} training seeds x {pairs // max(seeds, 1)} episodes"


def _heads(summary: Mapping[str, Any]) -> list[str]:
    """The two heads of a method's summary (its ``rates`` keys: compared, then baseline)."""
    heads = list(summary["rates"])
    if len(heads) != 2:
        raise ValueError(f"summary rates of heads {heads}: expected two")
    return heads


def _finish(ax: Any, unit: str, ylabel: str, title: str) -> Any:
    ax.axhline(0.0, color="0.4", lw=0.8)
    ax.set_xlabel(epoch_axis_label(unit))
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    return ax


def reduction_curves(summary: Mapping[str, Any], unit: str, title: str = "",
                     ax: Any = None) -> Any:
    """The reduction 1 - mean(latent) / mean(direct) of the final distance at every evaluated
    epoch, one line per noise level, its band the seed-level 95% interval (summary "reduction"),
    a zero line; y as a percentage. ``summary``: one method's summary.json entry; ``unit``: the
    epoch unit ("act", "windows") for the x label."""
    red = summary["reduction"]
    compared, baseline = _heads(summary)
    ax = axes_or_new(ax)
    for key, level in noise_levels(red).items():
        _band_line(ax, red[key], f"noise {level:g}")
    from matplotlib.ticker import PercentFormatter

    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    return _finish(ax, unit, f"1 - {compared} / {baseline} (final distance)",
                   f"{title + ': ' if title else ''}reduction of the final distance by "
                   f"{compared}\npaired, {_over(list(red.values()))}; band: seed-level 95% "
                   "interval")


def noise_increase_curves(summary: Mapping[str, Any], unit: str, title: str = "",
                          ax: Any = None) -> Any:
    """The noise-induced increase of the final distance (cm) at every evaluated epoch: each
    head's (final distance at the highest noise minus at the lowest, paired per episode) and
    their difference (summary "noise_increase", e.g. latent_minus_direct), bands the seed-level
    95% intervals, a zero line. ValueError when the study has one noise level."""
    inc = summary["noise_increase"]
    if not inc:
        raise ValueError("summary noise_increase is empty: the study has one noise level")
    levels = list(noise_levels(summary["reduction"]).values())
    ax = axes_or_new(ax)
    for key, by_epoch in inc.items():
        _band_line(ax, by_epoch, key, scale=100.0)
    return _finish(ax, unit, f"final distance at noise {levels[-1]:g} minus at {levels[0]:g} (cm)",
                   f"{title + ': ' if title else ''}noise-induced increase of the final "
                   f"distance\npaired, {_over(list(inc.values()))}; band: seed-level 95% "
                   "interval")


def _one(frame: pd.DataFrame, col: str) -> Any:
    values = frame[col].unique()
    if len(values) != 1:
        raise ValueError(f"column {col!r} holds {list(values)}: expected the rows of one value")
    return values[0]


def success_curves(rows: Rows, seeds: int, title: str = "", ax: Any = None) -> Any:
    """The success rate against epochs, one line per head and noise level, its band the 95%
    Wilson interval (NaN episodes as failures), from one method's aggregate rows
    (dexjax.schema.AGGREGATE_TABLE: success_rate, _lo, _hi, episodes, epoch_unit); ``seeds``:
    the training seeds the episodes are over (for the title)."""
    frame = rows if isinstance(rows, pd.DataFrame) else pd.DataFrame(list(rows))
    require(frame, S.EPOCH, S.HEAD, S.NOISE, S.EPISODES, S.EPOCH_UNIT, S.SUCCESS_RATE,
            S.SUCCESS_RATE_LO, S.SUCCESS_RATE_HI)
    ax = error_curves(frame, S.EPOCH, S.SUCCESS_RATE, (S.HEAD, S.NOISE), ax=ax,
                      band=(S.SUCCESS_RATE_LO, S.SUCCESS_RATE_HI))
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(epoch_axis_label(str(_one(frame, S.EPOCH_UNIT))))
    ax.set_ylabel("success rate")
    episodes = int(_one(frame, S.EPISODES))
    ax.set_title(f"{title + ': ' if title else ''}success rate\n{seeds} training seeds x "
                 f"{episodes // seeds} episodes; band: 95% Wilson interval", fontsize=9)
    return ax


def diagnostic_curves(rows: Rows, column: str, ax: Any = None) -> Any:
    """One policy diagnostic against epochs (dexjax.schema.DIAGNOSTICS_TABLE rows of one method):
    per head its mean over the training seeds (thick, with markers) and each seed (thin); a head
    whose values are all NaN (a latent-only diagnostic of the direct head) is not drawn."""
    frame = rows if isinstance(rows, pd.DataFrame) else pd.DataFrame(list(rows))
    require(frame, S.HEAD, S.TRAIN_SEED, S.EPOCH, S.EPOCH_UNIT, column)
    ax = axes_or_new(ax)
    seeds = frame[S.TRAIN_SEED].nunique()
    for head, mine in frame.groupby(S.HEAD, sort=False):
        if not mine[column].notna().any():
            continue
        mean = mine.groupby(S.EPOCH)[column].mean()
        (line,) = ax.plot(mean.index.to_numpy(float), mean.to_numpy(float), marker="o", lw=2,
                          label=f"{head} (mean)")
        for _, one in mine.groupby(S.TRAIN_SEED):
            one = one.sort_values(S.EPOCH)
            ax.plot(one[S.EPOCH].to_numpy(float), one[column].to_numpy(float), lw=0.7,
                    alpha=0.5, color=line.get_color())
    unit = getattr(column, "unit", "")
    ax.set_xlabel(epoch_axis_label(str(_one(frame, S.EPOCH_UNIT))))
    ax.set_ylabel(f"{column} ({unit})" if unit else str(column))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{column}\nthin: each of {seeds} training seeds, thick: their mean", fontsize=9)
    return ax


def diagnostics_figure(diagnostics: Rows, aggregate: Rows, seeds: int,
                       columns: Sequence[str] = DIAGNOSTIC_PANELS, title: str = "") -> Any:
    """One row of panels: ``diagnostic_curves`` of each of ``columns``, then ``success_curves``
    beside them (one method's diagnostics and aggregate rows), so what tracks the success swing
    shows. Returns the Figure."""
    fig, axes = pyplot().subplots(1, len(columns) + 1, figsize=(4.2 * (len(columns) + 1), 3.8),
                                  squeeze=False)
    for ax, col in zip(axes[0], columns):
        diagnostic_curves(diagnostics, col, ax=ax)
    success_curves(aggregate, seeds, title, ax=axes[0][-1])
    fig.tight_layout()
    return fig


def accuracy_table(summaries: Mapping[str, Mapping[str, Any]]) -> pd.DataFrame:
    """Epochs to accuracy (summary "epochs_to_accuracy": the first epoch within 10% of the best
    error any head reaches), one row per method and noise level: per head its epoch, steps and
    samples (NaN: never), then the ratio of the first head's epoch to the second's."""
    out = []
    for method, s in summaries.items():
        heads = _heads(s)
        by_noise = s["epochs_to_accuracy"]
        for key, level in noise_levels(by_noise).items():
            row: dict[str, Any] = {S.METHOD: method, S.NOISE: level}
            for h in heads:
                hit = by_noise[key][h] or {}
                row.update({f"{h} {c}": _value(hit.get(c)) for c in (S.EPOCH, S.STEPS,
                                                                      S.SAMPLES)})
            row[f"{heads[0]} / {heads[1]} epochs"] = _value(by_noise[key]["ratio"])
            out.append(row)
    return pd.DataFrame(out)


def stability_table(summaries: Mapping[str, Mapping[str, Any]]) -> pd.DataFrame:
    """The stability of each method's heads (summary "stability", dexjax.stats.stability), one
    row per method, head and noise level, its measures as the summary gives them."""
    return pd.DataFrame([{S.METHOD: method, S.HEAD: head, S.NOISE: level, **by_noise[key]}
                         for method, s in summaries.items()
                         for head, by_noise in s["stability"].items()
                         for key, level in noise_levels(by_noise).items()])


def _ci_cell(x: Mapping[str, Any] | None, scale: float, fmt: str) -> str:
    """'mean [lo, hi]' of a summary interval scaled by ``scale`` ('-' when absent)."""
    if not x:
        return "-"
    return (f"{scale * x['mean']:{fmt}} [{scale * x['lo']:{fmt}}, "
            f"{scale * x['hi']:{fmt}}]")


def answer_markdown(summary: Mapping[str, Any], clean: str = "noise0",
                    noisy: str = "noise1") -> str:
    """One method's study as the markdown table of docs/results.md, a row per evaluated epoch:
    each head's final distance (cm, clean / noisy) and noisy success, the reduction
    1 - latent/direct with noise (%, seed-level 95%), each head's noise-induced increase and
    their difference (cm, paired), and whether each head is within 10% of the best error
    (epochs to accuracy)."""
    heads = _heads(summary)
    rates, inc = summary["rates"], summary["noise_increase"]
    eta = {h: (summary["epochs_to_accuracy"][noisy][h] or {}).get(S.EPOCH) for h in heads}
    head_cols = " | ".join(f"{h}: cm clean / noisy (success)" for h in heads)
    lines = [f"| epoch | {head_cols} | reduction with noise (%) | noise increase (cm): "
             f"{' / '.join(heads)} / difference | accuracy reached |",
             "|" + "---|" * (len(heads) + 4)]
    for e in sorted(summary["reduction"][noisy], key=int):
        cells = []
        for h in heads:
            c, n = rates[h][clean][e], rates[h][noisy][e]
            cells.append(f"{100 * c['final_dist_m']['mean']:.1f} / "
                         f"{100 * n['final_dist_m']['mean']:.1f} "
                         f"({100 * n['success']['rate']:.0f}%)")
        increase = " / ".join(_ci_cell(inc[k].get(e), 100, ".1f")
                              for k in (*heads, f"{heads[0]}_minus_{heads[1]}"))
        accurate = ", ".join(h for h in heads if eta[h] is not None and int(e) >= eta[h]) or "-"
        lines.append(f"| {e} | {' | '.join(cells)} | "
                     f"{_ci_cell(summary['reduction'][noisy][e], 100, '+.0f')} | {increase} | "
                     f"{accurate} |")
    return "\n".join(lines)
