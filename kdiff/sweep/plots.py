"""Figures of sweep tables: a heatmap over two swept axes, a line with a band.

Both work on the tidy table of :func:`kdiff.sweep.run_sweep` (or
:func:`kdiff.sweep.read_csv`): rows are grouped by the swept columns with
:func:`kdiff.sweep.tables.aggregate`, which summarises the rows of every group (the
scenarios, usually) by their mean with a 95% interval of the mean, or by the
median with the 2.5-97.5% quantiles. Pure presentation: no simulation.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from kdiff.sweep.tables import aggregate

STATS = ("mean", "median")
BANDS = ("ci", "quantile", None)


def pivot(
    table: dict,
    x: str,
    y: str,
    value: str,
    stat: str = "mean",
    where: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(xs, ys, grid)`` with ``grid[j, i]`` the ``stat`` of ``value`` at x_i, y_j.

    Missing combinations (and groups whose values are all NaN) are NaN.
    """
    if stat not in STATS:
        raise ValueError(f"stat must be one of {STATS}, got {stat!r}")
    agg = aggregate(table, [x, y], value, where=where)
    xs, ys = np.unique(agg[x]), np.unique(agg[y])
    grid = np.full((len(ys), len(xs)), np.nan)
    for xv, yv, v in zip(agg[x], agg[y], agg[stat], strict=True):
        grid[np.searchsorted(ys, yv), np.searchsorted(xs, xv)] = v
    return xs, ys, grid


def _label(v: float) -> str:
    return f"{v:.3g}"


def heatmap(
    ax,
    table: dict,
    x: str,
    y: str,
    value: str,
    *,
    stat: str = "mean",
    where: np.ndarray | None = None,
    cmap: str = "viridis",
    vmin: float | None = None,
    vmax: float | None = None,
    fmt: str = "{:.2f}",
    annotate: bool = True,
    colorbar_label: str | None = None,
):
    """One cell per (x, y) combination of two swept axes, coloured by ``value``.

    The axes are categorical (one cell per swept value, labelled with it), so
    log-spaced and irregular grids read as evenly as regular ones.

    Args:
        ax: matplotlib axes.
        table: a sweep table.
        x, y: swept columns for the horizontal and vertical axes.
        value: the column to summarise per cell.
        stat: ``"mean"`` or ``"median"`` over the rows of a cell (NaN skipped).
        where: optional row mask (e.g. successful runs only).
        cmap, vmin, vmax: colour map and limits.
        fmt: format of the cell annotations.
        annotate: write the value in each cell.
        colorbar_label: label of the colour bar (default: ``stat value``).

    Returns:
        The image (``AxesImage``).
    """
    xs, ys, grid = pivot(table, x, y, value, stat, where)
    image = ax.imshow(
        grid,
        origin="lower",
        aspect="auto",
        cmap=cmap,
        vmin=vmin,
        vmax=vmax,
        interpolation="nearest",
    )
    ax.set_xticks(range(len(xs)), [_label(v) for v in xs])
    ax.set_yticks(range(len(ys)), [_label(v) for v in ys])
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    if annotate:
        finite = grid[np.isfinite(grid)]
        mid = 0.5 * (finite.min() + finite.max()) if finite.size else 0.0
        for j in range(len(ys)):
            for i in range(len(xs)):
                v = grid[j, i]
                text = "n/a" if not np.isfinite(v) else fmt.format(v)
                color = "k" if np.isfinite(v) and v > mid else "w"
                ax.text(i, j, text, ha="center", va="center", fontsize=7, color=color)
    ax.figure.colorbar(image, ax=ax, label=colorbar_label or f"{stat} {value}")
    return image


def line_band(
    ax,
    table: dict,
    x: str,
    value: str,
    *,
    hue: str | None = None,
    band: str | None = "ci",
    where: np.ndarray | None = None,
    logx: bool = False,
    label: str | None = None,
    colors: Sequence | None = None,
):
    """``value`` against one swept axis: a line with a shaded band.

    Args:
        ax: matplotlib axes.
        table: a sweep table.
        x: the swept column on the horizontal axis.
        value: the column to summarise at each x.
        hue: optional second column; one line per distinct value.
        band: ``"ci"`` (mean and its 95% interval), ``"quantile"`` (median and
            the 2.5-97.5% quantiles of the rows) or None (mean only).
        where: optional row mask.
        logx: logarithmic x axis (non-positive x values are dropped).
        label: legend label (a hue line gets ``hue=value`` appended).
        colors: colours of the lines, cycled.

    Returns:
        The list of line artists.
    """
    if band not in BANDS:
        raise ValueError(f"band must be one of {BANDS}, got {band!r}")
    mask = np.ones(len(table[x]), bool) if where is None else np.asarray(where, bool)
    hues = [None] if hue is None else list(np.unique(np.asarray(table[hue])))
    lines = []
    for k, h in enumerate(hues):
        sel = mask if h is None else mask & (np.asarray(table[hue]) == h)
        agg = aggregate(table, [x], value, where=sel)
        keep = agg["n"] > 0
        if logx:
            keep &= agg[x] > 0
        xs = agg[x][keep]
        if band == "quantile":
            mid, lo, hi = agg["median"], agg["q025"], agg["q975"]
        else:
            mid, lo, hi = agg["mean"], agg["ci_low"], agg["ci_high"]
        name = label
        if h is not None:
            name = f"{label + ', ' if label else ''}{hue}={_label(h)}"
        kw = {} if colors is None else {"color": colors[k % len(colors)]}
        (line,) = ax.plot(xs, mid[keep], marker="o", ms=3, label=name, **kw)
        if band is not None:
            ax.fill_between(
                xs, lo[keep], hi[keep], color=line.get_color(), alpha=0.2, lw=0
            )
        lines.append(line)
    if logx:
        ax.set_xscale("log")
        ticks = np.unique(np.asarray(table[x], dtype=float)[mask])
        ticks = ticks[ticks > 0]
        if len(ticks) <= 8:  # few swept values: label them, not the decades
            ax.set_xticks(ticks, [_label(v) for v in ticks])
            ax.minorticks_off()
    ax.set_xlabel(x)
    ax.set_ylabel(value)
    ax.grid(alpha=0.3)
    return lines
