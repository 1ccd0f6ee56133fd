"""The few figures dexjax's studies need, drawn from result tables (matplotlib, extra ``plot``).

Every function takes rows (a pandas DataFrame or dict rows) or arrays, draws into ``ax`` when
given (else a new figure) and returns the Axes (or the Figure, for multi-panel figures).
matplotlib is imported on first use.

Figures: ``heatmap`` (sweep over latent size D x chunk length N), ``comparison_bars`` (the
quickstart's final distance per head and noise), ``error_curves`` and its two presets
``error_vs_epochs`` / ``error_vs_num_demos`` (mean with bootstrap CI bands, one line per policy
and noise level), ``training_curves``, ``latent_pca_path``, ``chained_reconstruction``,
``frame_strip`` (rendered rollout frames, success and failure side by side). The retargeting
overlay (human vs robot keypoints) is in ``dexjax.analysis.retarget_view``; a noise-robustness
study's reduction, noise-induced increase, success and diagnostics curves in
``dexjax.analysis.study_view``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from dexjax import schema as S
from dexjax.analysis.results import require, where
from dexjax.analysis.stats import aggregate

Rows = pd.DataFrame | Iterable[Mapping[str, Any]]


def pyplot():
    """matplotlib.pyplot (a dependency of dexjax), on whatever backend the caller has."""
    import matplotlib.pyplot as plt  # headless machines fall back to Agg; notebooks keep theirs

    return plt


def _frame(rows: Rows) -> pd.DataFrame:
    return rows if isinstance(rows, pd.DataFrame) else pd.DataFrame(list(rows))


def axes_or_new(ax: Any = None, figsize: tuple[float, float] = (6.0, 4.0),
                projection: str | None = None) -> Any:
    """``ax``, or the Axes of a new figure of ``figsize`` inches (``projection``: e.g. "3d")."""
    if ax is not None:
        return ax
    plt = pyplot()
    fig = plt.figure(figsize=figsize)
    return fig.add_subplot(1, 1, 1, projection=projection)


def _num(v: Any) -> float:
    return math.nan if v is None or v == "" else float(v)


def _label(keys: Sequence[str], values: Sequence[Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in zip(keys, values))


def heatmap(
    rows: Rows,
    value: str = S.VAL_JOINT_RAD,
    x: str = S.CHUNK_LEN,
    y: str = S.LATENT_DIM,
    *,
    ax: Any = None,
    annotate: bool = True,
    fmt: str = "{:.3g}",
    cmap: str = "viridis",
    flag: str | None = S.NAN,
) -> Any:
    """Mean of ``value`` (over seeds) on a grid of ``y`` (rows) by ``x`` (columns).

    Cells with no run are blank; cells where some runs were NaN show ``(k NaN)``; the lowest mean
    is outlined in red.

    Args:
      rows: sweep rows, e.g. tables/sweep.csv (latent_dim, chunk_len, seed, val_joint_rad, ...).
      value: the column shown; x / y: the grid's columns.

    Returns:
      The Axes.
    """
    agg = aggregate(_frame(rows), (y, x), value, flag=flag, n_resamples=1).to_dict("records")
    xs = sorted({r[x] for r in agg})
    ys = sorted({r[y] for r in agg})
    grid = np.full((len(ys), len(xs)), np.nan)
    nans = np.zeros((len(ys), len(xs)), dtype=int)
    for r in agg:
        i, j = ys.index(r[y]), xs.index(r[x])
        grid[i, j], nans[i, j] = r[S.MEAN], r[S.N_NAN]
    ax = axes_or_new(ax, figsize=(1.1 * len(xs) + 2.5, 0.8 * len(ys) + 1.8))
    masked = np.ma.masked_invalid(grid)
    im = ax.imshow(masked, cmap=cmap, origin="lower", aspect="auto")
    ax.figure.colorbar(im, ax=ax, label=value)
    ax.set_xticks(range(len(xs)), [str(v) for v in xs])
    ax.set_yticks(range(len(ys)), [str(v) for v in ys])
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    if annotate:
        finite = grid[np.isfinite(grid)]
        mid = (finite.min() + finite.max()) / 2 if finite.size else 0.0
        for i in range(len(ys)):
            for j in range(len(xs)):
                text = "" if math.isnan(grid[i, j]) else fmt.format(grid[i, j])
                if nans[i, j]:
                    text += f"\n({nans[i, j]} NaN)"
                ax.text(j, i, text, ha="center", va="center", fontsize=8,
                        color="white" if not math.isnan(grid[i, j]) and grid[i, j] < mid
                        else "black")
    if np.isfinite(grid).any():
        i, j = np.unravel_index(np.nanargmin(grid), grid.shape)
        ax.add_patch(pyplot().Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, ec="red", lw=2))
    ax.set_title(f"{value} (mean over seeds)")
    return ax


def error_curves(
    rows: Rows,
    x: str,
    value: str = S.FINAL_DIST,
    group: Sequence[str] = (S.HEAD, S.NOISE),
    *,
    ax: Any = None,
    flag: str | None = S.NAN,
    confidence: float = 0.95,
    n_resamples: int = 1000,
    seed: int = 0,
    logy: bool = False,
    marker: str | None = "o",
    band: tuple[str, str] | None = None,
) -> Any:
    """Mean of ``value`` against ``x``, one line per ``group`` with its bootstrap CI band.

    Group columns that the table lacks are dropped (so a table without ``noise`` still plots).
    NaN or flagged rows are left out and their count is added to the legend.

    Args:
      band: for rows that are already aggregates (one row per group and x, e.g. a training
        run's periodic evaluations): the columns of their interval, e.g.
        ``("final_dist_m_lo", "final_dist_m_hi")``; ``value`` is then drawn as given.

    Returns:
      The Axes.
    """
    table = _frame(rows)
    require(table, x, value)
    group = tuple(g for g in group if g in table.columns)
    if band is not None:
        require(table, *band)
        agg = [{**{g: r[g] for g in (*group, x)}, S.MEAN: _num(r[value]),
                S.CI_LO: _num(r[band[0]]), S.CI_HI: _num(r[band[1]]),
                S.N_NAN: int(not math.isfinite(_num(r[value])))}
               for r in table.to_dict("records")]
    else:
        agg = aggregate(table, (*group, x), value, flag=flag, confidence=confidence,
                        n_resamples=n_resamples, seed=seed).to_dict("records")
    ax = axes_or_new(ax)
    lines: dict[tuple, list[dict]] = {}
    for r in agg:
        lines.setdefault(tuple(r[g] for g in group), []).append(r)
    for key, pts in lines.items():
        pts = sorted(pts, key=lambda r: r[x])
        xs = np.array([r[x] for r in pts], dtype=float)
        mean = np.array([r[S.MEAN] for r in pts])
        lo = np.array([r[S.CI_LO] for r in pts])
        hi = np.array([r[S.CI_HI] for r in pts])
        n_nan = sum(r[S.N_NAN] for r in pts)
        label = _label(group, key) or value
        if n_nan:
            label += f" ({n_nan} NaN left out)"
        (line,) = ax.plot(xs, mean, marker=marker, label=label)
        if np.any(hi > lo):
            ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
    ax.set_xlabel(x)
    ax.set_ylabel(value)
    if logy:
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    what = "as given" if band is not None else f"mean, {int(confidence * 100)}% bootstrap CI"
    ax.set_title(f"{value} vs {x} ({what})")
    return ax


def error_vs_epochs(rows: Rows, value: str = S.FINAL_DIST,
                    group: Sequence[str] = (S.HEAD, S.NOISE), **kwargs: Any) -> Any:
    """``error_curves`` over the ``epoch`` column (latent vs direct, with and without noise)."""
    return error_curves(rows, S.EPOCH, value, group, **kwargs)


def error_vs_num_demos(rows: Rows, value: str = S.FINAL_DIST,
                       group: Sequence[str] = (S.HEAD, S.NOISE), **kwargs: Any) -> Any:
    """``error_curves`` over the ``num_demos`` column (the low-data regime)."""
    return error_curves(rows, S.NUM_DEMOS, value, group, **kwargs)


EPOCH_UNIT_WORDS = {"act": "ACT: one window per demo", "windows": "every window of every demo"}
"""What one epoch of each epoch unit (dexjax.schema.EPOCH_UNIT) is, in an axis label."""


def epoch_axis_label(unit: str) -> str:
    """The x label of a curve over epochs of ``unit``, e.g. "epochs (ACT: one window per demo)"
    for "act" (an unknown unit is named as it is)."""
    return f"epochs ({EPOCH_UNIT_WORDS.get(unit, unit)})"


def study_curves(rows: Rows, title: str, seeds: int, x: str = S.EPOCH, ax: Any = None) -> Any:
    """A study's figure: the final distance to the goal (cm) against ``x`` (epochs, labelled
    with the rows' epoch unit; or num_demos), one line per head and noise level, the band its
    seed-level 95% interval; from aggregate rows of one method (dexjax.schema.AGGREGATE_TABLE).
    The title says what is drawn and over how many seeds and episodes."""
    frame = _frame(rows)
    require(frame, x, S.HEAD, S.NOISE, S.FINAL_DIST, S.FINAL_DIST_LO, S.FINAL_DIST_HI,
            S.EPISODES)
    cm = frame.copy()
    for c in (S.FINAL_DIST, S.FINAL_DIST_LO, S.FINAL_DIST_HI):
        cm[c] = cm[c].astype(float) * 100
    ax = error_curves(cm, x, S.FINAL_DIST, (S.HEAD, S.NOISE), ax=ax,
                      band=(S.FINAL_DIST_LO, S.FINAL_DIST_HI))
    ax.set_ylabel("final distance to goal (cm)")
    if x == S.EPOCH and S.EPOCH_UNIT in frame:
        ax.set_xlabel(epoch_axis_label(str(frame[S.EPOCH_UNIT].iloc[0])))
    episodes = int(frame[S.EPISODES].iloc[0])
    ax.set_title(f"{title}\nmean over {seeds} training seeds x {episodes // seeds} episodes; "
                 "band: seed-level 95% interval", fontsize=9)
    return ax


def comparison_bars(rows: Rows, ax: Any = None, seeds: int | None = None) -> Any:
    """The quickstart's comparison: the final distance to the goal (cm, mean with its 95%
    interval) per policy head and noise level, one bar each, from aggregate rows
    (dexjax.schema.AGGREGATE_TABLE); ``seeds``: the training seeds the interval is over (for the
    title)."""
    frame = _frame(rows)
    require(frame, S.HEAD, S.NOISE, S.FINAL_DIST, S.FINAL_DIST_LO, S.FINAL_DIST_HI)
    ax = axes_or_new(ax, figsize=(6.0, 3.5))
    mean = frame[S.FINAL_DIST].to_numpy(float) * 100
    lo = frame[S.FINAL_DIST_LO].to_numpy(float) * 100
    hi = frame[S.FINAL_DIST_HI].to_numpy(float) * 100
    labels = [f"{c}\nnoise {n:g}" for c, n in zip(frame[S.HEAD], frame[S.NOISE])]
    ax.bar(labels, mean, yerr=[mean - lo, hi - mean], capsize=4,
           color=["C0" if c == "latent" else "C1" for c in frame[S.HEAD]])
    ax.set_ylabel("final distance to goal (cm)")
    over = (f"{seeds} training seeds x {int(frame[S.EPISODES].iloc[0]) // seeds} episodes, "
            "seed-level 95% interval" if seeds and S.EPISODES in frame else "95% interval")
    ax.set_title(f"final distance per head and noise level\n({over})", fontsize=9)
    ax.figure.tight_layout()
    return ax


def training_curves(
    rows: Rows,
    x: str = S.STEP,
    ys: Sequence[str] = (S.LOSS, S.RECON, S.KL),
    *,
    ax: Any = None,
    logy: bool = True,
) -> Any:
    """Training metrics against ``x`` (step or epoch); columns of ``ys`` that are absent are
    skipped, but at least one must be there (KeyError naming them otherwise).

    Returns:
      The Axes.
    """
    table = _frame(rows)
    require(table, x)
    present = [c for c in ys if c in table.columns]
    if not present:
        raise KeyError(f"{where(table)} has none of the columns {list(ys)}; it has "
                       f"{list(table.columns)}")
    ax = axes_or_new(ax)
    xs = table[x].to_numpy(float)
    for c in present:
        v = table[c].to_numpy(float)
        if logy and np.any(v <= 0):
            logy = False
        ax.plot(xs, v, label=c)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(x)
    ax.grid(alpha=0.3)
    ax.legend()
    return ax


def latent_pca_path(
    path: np.ndarray,
    background: np.ndarray | None = None,
    *,
    ax: Any = None,
    explained: Sequence[float] | None = None,
    cmap: str = "plasma",
    title: str = "latent path (PCA)",
) -> Any:
    """A sequence's path through the latent space, projected on its first two principal axes.

    Args:
      path: [T, >=2] projected latents of consecutive windows of one sequence (the PCA itself is
        ``dexjax.analysis.latent``'s job); coloured by time, start and end marked.
      background: [M, >=2] other projected latents, drawn as grey points.
      explained: explained-variance ratios of the axes, shown in the axis labels.

    Returns:
      The Axes.
    """
    path = np.asarray(path, dtype=float)
    if path.ndim != 2 or path.shape[1] < 2 or path.shape[0] < 2:
        raise ValueError(f"path has shape {path.shape}: expected [T >= 2, >= 2] projected latents")
    plt = pyplot()
    from matplotlib.collections import LineCollection

    ax = axes_or_new(ax, figsize=(5.0, 4.5))
    if background is not None:
        bg = np.asarray(background, dtype=float)
        if bg.ndim != 2 or bg.shape[1] < 2:
            raise ValueError(f"background has shape {bg.shape}: expected [M, >= 2]")
        ax.scatter(bg[:, 0], bg[:, 1], s=4, c="0.8", label="other windows")
    segments = np.stack([path[:-1, :2], path[1:, :2]], axis=1)
    lc = LineCollection(segments, cmap=cmap, array=np.arange(len(segments)), lw=2)
    ax.add_collection(lc)
    plt.colorbar(lc, ax=ax, label="window index")
    ax.scatter(*path[0, :2], marker="o", c="green", s=40, zorder=3, label="start")
    ax.scatter(*path[-1, :2], marker="s", c="red", s=40, zorder=3, label="end")
    ax.autoscale_view()
    ev = list(explained) if explained is not None else None
    ax.set_xlabel("PC 1" + (f" ({ev[0]:.0%})" if ev else ""))
    ax.set_ylabel("PC 2" + (f" ({ev[1]:.0%})" if ev and len(ev) > 1 else ""))
    ax.legend(fontsize=8)
    ax.set_title(title)
    return ax


def chained_reconstruction(
    actions: np.ndarray,
    chained: np.ndarray,
    joints: Sequence[int] = (0, 5, 8, 11),
    *,
    fps: float = 30.0,
    ax: Any = None,
) -> Any:
    """A few joint angles of a sequence (solid) against its chained reconstruction (dashed).

    Args:
      actions, chained: [T, 25] physical units (joints in rad), the same length.
      joints: action indices to draw (default: a thumb joint and the index, middle, ring MCPs).

    Returns:
      The Axes.
    """
    from dexjax.spaces import HAND_JOINTS

    actions, chained = np.asarray(actions, float), np.asarray(chained, float)
    if actions.shape != chained.shape or actions.ndim != 2:
        raise ValueError(f"actions {actions.shape} and chained {chained.shape}: expected two "
                         "[T, A] of the same shape")
    ax = axes_or_new(ax, figsize=(7.0, 3.5))
    t = np.arange(len(actions)) / fps
    for j in joints:
        name = HAND_JOINTS[j] if j < len(HAND_JOINTS) else f"action {j}"
        (line,) = ax.plot(t, actions[:, j], lw=1.2, label=name)
        ax.plot(t, chained[:, j], lw=1.2, ls="--", color=line.get_color())
    ax.set_xlabel("time (s)")
    ax.set_ylabel("rad")
    ax.set_title("input (solid) vs chained reconstruction (dashed)")
    ax.legend(fontsize=8)
    return ax


def frame_strip(
    frames: np.ndarray | Mapping[str, np.ndarray],
    *,
    titles: Sequence[str] | None = None,
    width: float = 2.4,
) -> Any:
    """Rendered frames in a grid: one row per label (e.g. success / failure), one column per time.

    Args:
      frames: [K, H, W, 3] uint8 images (from MuJoCo's Renderer), or {row label: [K, H, W, 3]}
        with the same K in every row.
      titles: K column titles (e.g. ``"t = 1.0 s"``).

    Returns:
      The Figure.
    """
    rows = dict(frames) if isinstance(frames, Mapping) else {"": frames}
    if not rows:
        raise ValueError("frame_strip: no frames given")
    arrays = {k: np.asarray(v) for k, v in rows.items()}
    ks = {k: a.shape for k, a in arrays.items()}
    for k, a in arrays.items():
        if a.ndim != 4 or a.shape[-1] not in (3, 4):
            raise ValueError(f"frames {k!r} have shape {a.shape}: expected [K, H, W, 3 or 4]")
    n_cols = {a.shape[0] for a in arrays.values()}
    if len(n_cols) != 1:
        raise ValueError(f"every row needs the same number of frames, got {ks}")
    (k_cols,) = n_cols
    if titles is not None and len(titles) != k_cols:
        raise ValueError(f"{len(titles)} titles for {k_cols} frames")
    plt = pyplot()
    first = next(iter(arrays.values()))
    aspect = first.shape[1] / first.shape[2]
    fig, axes = plt.subplots(len(arrays), k_cols, squeeze=False,
                             figsize=(width * k_cols, width * aspect * len(arrays) + 0.4))
    for i, (label, imgs) in enumerate(arrays.items()):
        for j in range(k_cols):
            ax = axes[i, j]
            ax.imshow(imgs[j])
            ax.set_xticks([])
            ax.set_yticks([])
            if titles is not None and i == 0:
                ax.set_title(titles[j], fontsize=9)
            if j == 0 and label:
                ax.set_ylabel(label)
    fig.tight_layout()
    return fig
