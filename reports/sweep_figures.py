"""SVG figures of a sweep's groups: settling-time ECDFs, success rates with their intervals,
outcomes by initial condition and trajectory bands (every group on its own, on shared axes, in
the colours of :func:`group_color`). Each figure function returns one standalone SVG document
as a string. Nothing here reads the store or simulates; plumbing in :mod:`reports._plot`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from . import _plot as P
from ._cells import _flag

__all__ = ["OUTCOMES", "STATUS_OUTCOME", "outcome", "outcomes", "group_color", "settling_ecdf",
           "success_interval_figure", "roa_panels", "band_figure", "RASTER_MARKERS"]

#: the outcomes of a run in display order (a run that did not settle is an outcome, not a
#: number), each with a colour (colour-blind safe, Dark2) and a distinct marker, for print
_OUTCOME_STYLE = {
    "settled": ("#1b9e77", "o"),
    "not settled": ("#d95f02", "X"),
    "diverged": ("#7570b3", "^"),
    "left domain": ("#e7298a", "s"),
    "failed": ("#666666", "D"),
}
OUTCOMES = tuple(_OUTCOME_STYLE)

#: the outcome of a run whose status says it did not complete
STATUS_OUTCOME = {"failed": "failed", "diverged": "diverged", "left_domain": "left domain"}


def outcome(status: str, settled) -> str:
    """Outcome of one run: its status when it did not complete, else settled / not settled."""
    return STATUS_OUTCOME.get(status) or ("settled" if _flag(settled) else "not settled")


def outcomes(runs: pd.DataFrame) -> pd.Series:
    """:func:`outcome` of every row of a runs table (columns ``status``, ``settled``)."""
    return pd.Series([outcome(s, v) for s, v in zip(runs["status"], runs["settled"],
                                                    strict=True)], index=runs.index)


def _ic_label(col: str) -> str:
    name = col.removeprefix("ic_")
    return f"initial {P.channel_ylabel(name)}" if name != col and name in P.UNITS else col


def group_color(i: int) -> str:
    """The colour of the i-th group, the same in every figure of a page."""
    return P.COLORS[i % len(P.COLORS)]


def settling_ecdf(groups: Sequence[tuple[str, np.ndarray, int]], *,
                  xlim: tuple[float, float] | None = None) -> str:
    """Empirical distribution of settling times per group, on shared axes.

    For a group of n runs with settling times t₍₁₎ ≤ … ≤ t₍ₖ₎ of its k settled runs, the step
    curve is F(t) = #{i : t₍ᵢ₎ ≤ t} / n: the share of *all* the group's runs settled by time t
    (settling time as in technical notes §6). A run that did not settle has no time; it keeps the
    curve below 1, which ends at the group's success rate k / n.

    ``groups``: (label, settling times of the settled runs, n) per group, in display order;
    ``xlim``: the time axis, shared by several figures (default 0 to the largest time).
    """
    if not groups:
        raise ValueError("settling_ecdf: no groups given")
    with P.style():
        fig = P.new_figure(P.WIDTH, 2.9)
        ax = fig.subplots()
        t_max = max((float(np.max(s)) for _, s, _ in groups if len(s)), default=1.0)
        hi = xlim[1] if xlim else max(t_max * 1.05, 1e-9)
        for (lab, st, n), style in zip(groups, P.line_styles(len(groups)), strict=True):
            st = np.sort(np.asarray(st, dtype=float))
            k = len(st)
            xs = np.concatenate([[0.0], st, [hi]])
            ys = np.concatenate([[0.0], np.arange(1, k + 1) / max(n, 1), [k / max(n, 1)]])
            ax.step(xs, 100 * ys, where="post", **style, label=f"{lab}: {k} of {n} settled")
        ax.set_xlim(*(xlim or (0.0, hi)))
        ax.set_ylim(0, 102)
        ax.set_xlabel("settling time t (s)")
        ax.set_ylabel("runs settled by t (%)")
        P.axes_title(ax, "Settling time by group: share of each group's runs settled by t")
        fig.legend(loc="outside lower center",
                   ncols=P.legend_cols([g[0] + " 00 of 000 settled" for g in groups]))
        return P.to_svg(fig)


def success_interval_figure(frame: pd.DataFrame) -> str:
    """Success rate per group with its 95 % interval (columns of
    :func:`reports.comparison.comparison_frame`: ``group``, ``settled``, ``n``,
    ``success_rate``, ``ci_low``, ``ci_high``; Clopper–Pearson, :mod:`reports.stats`).
    """
    if frame.empty:
        raise ValueError("success_interval_figure: no groups given")
    labels = [str(g) for g in frame["group"]]
    columns = ("success_rate", "ci_low", "ci_high")
    rate, lo, hi = (100 * frame[c].to_numpy(dtype=float) for c in columns)
    with P.style():
        fig = P.new_figure(P.WIDTH, 0.9 + 0.3 * len(labels))
        ax = fig.subplots()
        y = np.arange(len(labels))
        ax.barh(y, rate, color=[group_color(i) for i in range(len(labels))], alpha=0.55)
        ax.errorbar(rate, y, xerr=[rate - lo, hi - rate], fmt="none", ecolor="#222222",
                    elinewidth=1.0, capsize=3)
        ax.set_yticks(y, labels)
        ax.invert_yaxis()
        for yi, r, a, b, k, n in zip(y, rate, lo, hi, frame["settled"], frame["n"],
                                     strict=True):
            ax.annotate(f"{r:.0f}% ({k} of {n}; 95% CI {a:.0f}–{b:.0f}%)", (b, yi),
                        xytext=(4, 0), textcoords="offset points", va="center", fontsize=7)
        ax.set_xlim(0, 160)
        ax.xaxis.set_major_locator(P.mpl().ticker.FixedLocator([0, 25, 50, 75, 100]))
        ax.set_xlabel("runs that settled (%), with the exact (Clopper–Pearson) 95% interval")
        P.axes_title(ax, "Success rate by group")
        ax.grid(axis="y", visible=False)
        return P.to_svg(fig)


#: above this many runs the region-of-attraction markers are one embedded image per panel
RASTER_MARKERS = 2000


def roa_panels(runs: pd.DataFrame, labels: pd.Series, x: str, y: str, *,
               order: Sequence[str] | None = None,
               lims: tuple[tuple[float, float], tuple[float, float]] | None = None) -> str:
    """Outcome by initial condition per group: one panel per group on the same axes, each run
    marked by its outcome, so two laws from the same initial conditions never hide each other.

    ``runs`` has ``status``, ``settled`` and the initial-condition columns ``x``, ``y`` (e.g.
    ``ic_x``, ``ic_theta``); ``labels`` is each run's group label, aligned with it; ``order``
    the groups in panel order (default: first appearance), three per row; ``lims`` the axis
    limits ((x0, x1), (y0, y1)), shared by several figures (default: the runs' range).
    """
    for c in (x, y):
        if c not in runs.columns:
            raise ValueError(f"roa_panels: no column {c!r} in the runs table")
    order = list(order) if order is not None else list(dict.fromkeys(labels))
    out = outcomes(runs)
    xs_all, ys_all = (runs[c].to_numpy(dtype=float) for c in (x, y))
    lims = lims or (P.padded_range(xs_all), P.padded_range(ys_all))
    ncols = max(1, min(3, len(order)))
    # thousands of markers as SVG elements weigh ~140 bytes each: draw them as one embedded
    # image instead (axes, ticks and text stay vector)
    raster = len(runs) > RASTER_MARKERS
    with P.style():
        fig, axs = P.panel_grid(len(order), ncols, width=P.WIDTH * (1 if ncols > 1 else 0.6),
                                base=0.5, per_row=2.3, sharex=True, sharey=True)
        if raster:
            fig.set_dpi(150)
        seen = set()
        for i, (ax, g) in enumerate(zip(axs, order, strict=True)):
            in_g = (labels == g).to_numpy()
            for o in OUTCOMES:
                sel = in_g & (out == o).to_numpy()
                if sel.any():
                    col, mk = _OUTCOME_STYLE[o]
                    ax.scatter(xs_all[sel], ys_all[sel], s=10 if not raster else 5, c=col,
                               marker=mk, linewidths=0.3, rasterized=raster,
                               label=o if o not in seen else None)
                    seen.add(o)
            k = int((in_g & (out == "settled").to_numpy()).sum())
            P.axes_title(ax, f"{P.panel_letter(i)} {g}: {k} of {int(in_g.sum())} settled")
            ax.set_xlim(*lims[0])
            ax.set_ylim(*lims[1])
            if i % ncols == 0:
                ax.set_ylabel(_ic_label(y))
            if i + ncols >= len(order):
                ax.set_xlabel(_ic_label(x))
        fig.legend(loc="outside lower center", ncols=len(OUTCOMES))
        return P.to_svg(fig)


def band_figure(bands: pd.DataFrame, *, order: Sequence[str] | None = None) -> str:
    """Median and 10–90 % band per group against time, one panel per channel.

    ``bands`` is :func:`reports.comparison.trajectory_bands`: per group and time bin the
    quantiles ``<channel>_q10``, ``_q50``, ``_q90`` over the group's runs (computed in the
    store by DuckDB). ‖x‖∞ (notes §6) is drawn on a log scale.
    """
    if bands.empty:
        raise ValueError("band_figure: no bands given")
    order = list(order) if order is not None else list(dict.fromkeys(bands["group"]))
    channels = [c for c in P.BAND_CHANNELS if f"{c}_q50" in bands.columns]
    with P.style():
        fig, axs = P.grid_figure(1, len(channels), height=2.7)
        for j, (ax, ch) in enumerate(zip(axs, channels, strict=True)):
            # a log scale needs a positive value (every run at the origin has none)
            log = ch == "norm_inf" and any((bands[f"{ch}_{q}"] > 0).any()
                                           for q in P.BAND_QUANTILES)
            for i, g in enumerate(order):
                b = bands[bands["group"] == g]
                if b.empty:
                    continue
                t = b["t"].to_numpy(dtype=float)
                lo, med, hi = (b[f"{ch}_{q}"].to_numpy(dtype=float) for q in P.BAND_QUANTILES)
                if log:
                    lo, med, hi = (np.where(a > 0, a, np.nan) for a in (lo, med, hi))
                ax.fill_between(t, lo, hi, color=group_color(i), alpha=0.18, linewidth=0)
                ax.plot(t, med, color=group_color(i), lw=1.1, label=g if j == 0 else None)
            if log:
                P.log_axis(ax, "log")
            P.axes_title(ax, f"{P.panel_letter(j)} {P.channel_label(ch)}: median, 10–90%")
            ax.set_ylabel(P.channel_ylabel(ch))
        fig.legend(loc="outside lower center", ncols=P.legend_cols(order))
        return P.finish(axs, fig)
