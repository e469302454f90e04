"""Matplotlib SVG figures of stored runs, matched to the thesis's figures.

Every function takes plain tables (a trajectory table as returned by
``Store.load_trajectory``, or the runs table of ``Store.load_runs``) and returns one
standalone SVG document as a string. Nothing here reads the store or simulates.

Output is deterministic (technical notes, ecosystem notes "HTML and browser tests"): a fixed
``svg.hashsalt``, no date in the metadata, ``layout="constrained"``, text drawn as paths (so a
page looks the same without any font installed). Long trajectories are thinned by keeping the
minimum and the maximum of each bucket of samples, so a chattering input keeps its envelope and
an SVG stays near 100 kB. ``max_points``, a keyword of the functions that draw trajectories, is
the samples kept per line (min/max per bucket).

The thesis figures each function matches: docs/reports.md, "Thesis figures and how to
reproduce each"; :data:`THESIS_FIGURES` maps each case's figures.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

import nhstab

from . import _plot as P
from ._plot import STATE_CHANNELS, norm_inf, to_svg

__all__ = [
    "THESIS_FIGURES", "STATE_CHANNELS", "norm_inf", "to_svg", "states_figure", "inputs_figure",
    "surfaces_figure", "disturbance_figure", "overlay_figure", "arm_figure", "chatters",
    "envelope_figure", "ARMS",
]

#: thesis figure numbers per case preset (technical notes §4) and figure kind
THESIS_FIGURES: dict[str, dict[str, str]] = {
    "bs_ppr_1": {"states": "4.2", "inputs": "4.3"},
    "bs_ppr_2": {"states": "4.4", "inputs": "4.5"},
    "bs_ppr_3": {"states": "4.6", "inputs": "4.7"},
    "asmc_fl_1": {"states": "5.2", "surfaces": "5.3", "inputs": "5.4"},
    "asmc_fl_2": {"states": "5.5", "surfaces": "5.6", "inputs": "5.7"},
    "asmc_fl_3": {"states": "5.8", "surfaces": "5.9", "inputs": "5.10"},
    "asmcbf_fl_1": {"states": "5.11", "surfaces": "5.12", "disturbance": "5.13",
                    "inputs": "5.14"},
}

#: per arm (notes §2, §3): the plant's class in :mod:`nhstab` (named: read on use, ``import
#: reports`` loads no numba), the sketch's carriage x and y and link angle coordinates, and the
#: drawn passive link (plant parameter, factor: 2d for the free link, l3 for the PPR)
ARMS = {"free_link": ("FreeLink", ("x", "y", "theta"), ("d", 2)),
        "ppr": ("PPR", ("q2", "q1", "q3"), ("l3", 1))}


def states_figure(traj: pd.DataFrame, *, max_points: int = 600) -> str:
    """Positions x1, x3, x5 and velocities x2, x4, x6 of one run's trajectory table (thesis
    figs 4.2, 5.2, ...)."""
    with P.style():
        fig, axs = P.grid_figure(1, 2)
        for i, (ax, name) in enumerate(zip(axs, ("positions", "velocities"), strict=True)):
            chans = STATE_CHANNELS[i::2]  # x1, x3, x5; x2, x4, x6
            _plot_channels(ax, traj, chans, max_points)
            ax.set_ylabel(f"{name} ({P.UNITS[chans[0]]})")
            P.axes_title(ax, f"{P.panel_letter(i)} {name.capitalize()}")
            ax.legend(loc="best", ncols=3)
        return P.finish(axs, fig)


def inputs_figure(traj: pd.DataFrame, *, w_applied: bool = True, max_points: int = 600) -> str:
    """Control inputs v1, v2, the virtual input w where recorded, and forces where recorded.

    Thesis figs 4.3, 5.4, ... show u1 = v1 and u2 = v2. ``w`` (the virtual third input, notes
    §1) gets its own panel when it is finite somewhere; at ``chained``/``physical`` fidelity it
    was computed but not applied, which the panel title says (``w_applied=False``). At
    ``physical`` fidelity the actuator forces (f_x, f_y or F_x, F_y) get a panel too.
    """
    panels: list[tuple[tuple[str, ...], str]] = [(("v1",), "u₁ = v₁"), (("v2",), "u₂ = v₂")]
    if P.has_channel(traj, "w"):
        panels.append((("w",), "w (virtual input)" if w_applied else "w (computed, not applied)"))
    forces = tuple(f for f in ("f_x", "f_y", "F_x", "F_y") if P.has_channel(traj, f))
    if forces:
        panels.append((forces, "actuator forces"))
    with P.style():
        fig, axs = P.panel_grid(len(panels), 2)
        for i, (ax, (chans, name)) in enumerate(zip(axs, panels, strict=True)):
            _plot_channels(ax, traj, chans, max_points)
            P.axes_title(ax, f"{P.panel_letter(i)} {name}")
            ax.set_ylabel("force (N)" if chans == forces else P.channel_ylabel(chans[0]))
            if len(chans) > 1:
                ax.legend(loc="best", ncols=len(chans))
        return P.finish(axs, fig)


def surfaces_figure(traj: pd.DataFrame, *, max_points: int = 600) -> str:
    """Sliding surfaces s1, s2 (and s3 for ASMC-BF) of one run (thesis figs 5.3, 5.6, 5.9, 5.12).
    """
    chans = [c for c in ("s1", "s2", "s3") if P.has_channel(traj, c)]
    if not chans:
        raise ValueError("surfaces_figure: the trajectory has no sliding surface (s1, s2, s3)")
    with P.style():
        fig, axs = P.grid_figure(1, len(chans), height=2.4)
        for i, (ax, ch) in enumerate(zip(axs, chans, strict=True)):
            P.plot_channel(ax, traj, ch, max_points, color=P.COLORS[i])
            P.axes_title(ax, f"{P.panel_letter(i)} Sliding surface {P.channel_label(ch)}")
            ax.set_ylabel(P.channel_ylabel(ch))
        return P.finish(axs, fig)


def disturbance_figure(runs: Sequence[tuple[str, pd.DataFrame]], *,
                       styles: Sequence[Mapping] | None = None, max_points: int = 600) -> str:
    """Injected disturbances d1, d2, d3 against their estimates (thesis fig. 5.13).

    The injected signal is taken from the first run; each run adds its estimate
    ``d_i_hat`` (e.g. the ``leakage`` and the ``oracle`` adaptation, technical notes §4);
    ``runs`` are (label, trajectory) pairs of a law that records them (ASMC-BF), ``styles``
    the line properties of each run's estimate (default: colour and line style cycle).
    """
    if not runs:
        raise ValueError("disturbance_figure: no runs given")
    if styles is None:
        styles = [dict(color=P.COLORS[(j + 1) % 10], ls=P.LINESTYLES[(j + 1) % 4])
                  for j in range(len(runs))]
    for label, traj in runs:
        if not P.has_channel(traj, "d1_hat"):
            raise ValueError(f"disturbance_figure: run {label!r} records no estimate d1_hat")
    with P.style():
        fig, axs = P.grid_figure(3, 1, height=5.6)
        for i, ax in enumerate(axs):
            ch = f"d{i + 1}"
            P.plot_channel(ax, runs[0][1], ch, max_points, color="#444444", lw=1.4,
                           label="injected dᵢ")
            for (lab, traj), st in zip(runs, styles, strict=True):
                P.plot_channel(ax, traj, f"{ch}_hat", max_points, label=f"estimate d̂ᵢ ({lab})",
                               **st)
            ax.set_ylabel(P.channel_ylabel(ch))
            P.axes_title(ax, f"{P.panel_letter(i)} {P.channel_label(ch)} and its estimate")
        P.legend_below(fig, axs[:1])
        return P.finish(axs, fig)


def overlay_figure(runs: Sequence[tuple[str, pd.DataFrame]], channels: Sequence[str], *,
                   ncols: int | None = None, styles: Sequence[Mapping] | None = None,
                   band: Sequence[float] | None = None, max_points: int = 600) -> str:
    """Several runs on shared axes, one panel per channel, a legend naming each run.

    ``runs`` are (label, trajectory) pairs, the label naming what varies between them (e.g.
    ``fidelity=chained``); a run whose curves equal an earlier run's on every channel
    (``_plot.coinciding``: drawn over it, hiding it) is named "``label`` (coincides with
    ``earlier label``)". ``channels`` are trajectory columns, one panel each (``ncols`` a row,
    default up to 3): ``norm_inf`` is ‖x‖∞ on a log axis, ``force_x`` and ``force_y`` the
    actuator forces of either plant (f_x or F_x, ...); a channel a run does not record (or
    records as NaN only, like ``w`` of sigma_process) is skipped for that run. ``styles``:
    line properties per run (default: colour and line style cycle); ``band``: each run's
    settling band, drawn on the ``norm_inf`` panel (notes §6).
    """
    if not runs:
        raise ValueError("overlay_figure: no runs given")
    if not channels:
        raise ValueError("overlay_figure: no channels given")
    styles = P.line_styles(len(runs)) if styles is None else styles
    same = P.coinciding(runs, channels)  # a run drawn over an earlier one's curves says so
    labels = [f"{lab} (coincides with {same[lab]})" if lab in same else lab for lab, _ in runs]
    with P.style():
        fig, axs = P.panel_grid(len(channels), ncols or 3)
        for i, (ax, ch) in enumerate(zip(axs, channels, strict=True)):
            peaks = []
            for lab, (_, traj), st in zip(labels, runs, styles, strict=True):
                if ch != "norm_inf" and not P.has_channel(traj, ch):
                    continue
                P.plot_channel(ax, traj, ch, max_points, label=lab, **st)
                peaks.append(float(np.nanmax(np.abs(P.series(traj, ch)))))
            if ch == "norm_inf":
                P.log_axis(ax, "log")
                drawn = [] if band is None else [
                    (b, st) for b, st in zip(band, styles, strict=True) if b and np.isfinite(b)]
                for b, st in drawn:
                    ax.axhline(b, color=st.get("color", "#444444"), lw=0.6, ls=":")
                if drawn:  # below a hundredth of the band nothing is left to see
                    lo, hi = ax.get_ylim()
                    ax.set_ylim(max(lo, 0.01 * min(b for b, _ in drawn)), hi)
            else:
                _symlog_if_wide((ax,), peaks)
            P.axes_title(ax, f"{P.panel_letter(i)} {P.channel_label(ch)}")
            ax.set_ylabel(P.channel_ylabel(ch))
        P.legend_below(fig, axs)  # every panel's runs: one may miss from the first (e.g. no w)
        return P.finish(axs, fig)


def chatters(traj: pd.DataFrame, ch: str, *, share: float = 0.3) -> bool:
    """True when ``ch`` reverses direction at more than ``share`` of its stored samples (a
    switching law's input, drawn as a line, fills a solid block)."""
    if not P.has_channel(traj, ch):
        return False
    y = P.series(traj, ch)
    d = np.sign(np.diff(y[np.isfinite(y)]))
    d = d[d != 0]
    return len(d) > 10 and float(np.mean(d[1:] != d[:-1])) > share


def _bins(t: np.ndarray, y: np.ndarray, n: int):
    """Per time bin: centre, min, max and mean of the finite samples."""
    edges = np.linspace(t[0], t[-1], n + 1)
    k = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, n - 1)
    ok = np.isfinite(y)
    cnt = np.bincount(k[ok], minlength=n).astype(float)
    mean = np.bincount(k[ok], weights=y[ok], minlength=n) / np.where(cnt > 0, cnt, np.nan)
    lo, hi = np.full(n, np.inf), np.full(n, -np.inf)
    np.minimum.at(lo, k[ok], y[ok])
    np.maximum.at(hi, k[ok], y[ok])
    keep = cnt > 0
    return (0.5 * (edges[:-1] + edges[1:]))[keep], lo[keep], hi[keep], mean[keep]


def envelope_figure(runs: Sequence[tuple[str, pd.DataFrame]], channel: str, *,
                    styles: Sequence[Mapping] | None = None, bins: int = 40) -> str:
    """An input that chatters: per run its envelope (min–max per time bin, shaded) and its
    bin mean (line) over ``bins`` time bins, beside a panel of the stored samples over
    min(0.5 s, a tenth of the horizon) from a tenth of the horizon. A run of ``runs`` ((label,
    trajectory) pairs) that does not record ``channel`` (e.g. ``v2``) is skipped with its
    style; ``styles``: line properties per run (``color``, ``ls``, ``lw``).
    """
    if styles is None:
        styles = [dict(color=P.COLORS[i % len(P.COLORS)]) for i in range(len(runs))]
    kept = [(run, st) for run, st in zip(runs, styles, strict=False)
            if P.has_channel(run[1], channel)]
    runs, styles = [run for run, _ in kept], [st for _, st in kept]
    if not runs:
        raise ValueError(f"envelope_figure: no run records {channel!r}")
    t_end = max(float(tr["t"].iloc[-1]) for _, tr in runs)
    zoom = (0.1 * t_end, 0.1 * t_end + min(0.5, 0.1 * t_end))
    with P.style():
        fig, axs = P.grid_figure(1, 2, height=2.9)
        ax, zax = axs
        peaks = []
        for (lab, tr), st in zip(runs, styles, strict=False):
            t, y = tr["t"].to_numpy(dtype=float), P.series(tr, channel)
            c, lo, hi, mean = _bins(t, y, bins)
            color = st.get("color", "#444444")
            ax.fill_between(c, lo, hi, color=color, alpha=0.18, lw=0)
            ax.plot(c, mean, color=color, ls=st.get("ls", "-"), lw=st.get("lw", 1.2),
                    label=f"{lab} (band: min–max, line: mean)")
            sel = (t >= zoom[0]) & (t <= zoom[1])
            zax.plot(t[sel], y[sel], color=color, ls=st.get("ls", "-"), lw=0.8)
            peaks.append(float(np.nanmax(np.abs(y))))
        _symlog_if_wide((ax, zax), peaks)
        ax.axvspan(*zoom, color="#888888", alpha=0.15, lw=0)
        per = f"{t_end / bins:.2g} s"
        P.axes_title(ax, f"(a) {P.channel_label(channel)}: envelope and mean per {per}")
        P.axes_title(zax, f"(b) stored samples, {zoom[0]:g}–{zoom[1]:g} s (shaded in a)")
        ax.set_ylabel(P.channel_ylabel(channel))
        P.legend_below(fig, [ax])
        return P.finish(axs, fig)


def _symlog_if_wide(axes, peaks: Sequence[float]) -> None:
    """A symlog scale on ``axes`` when one line's peak is > 50x another's (e.g. sigma_process's
    v2, notes §5), linear up to the smallest peak, with ticks at 0 and a few powers of ten above
    the linear band (matplotlib's symlog locator puts ±linthresh next to 0, where their labels
    overlap)."""
    pos = [p for p in peaks if p > 0 and np.isfinite(p)]
    if not (len(pos) > 1 and max(pos) > 50 * min(pos)):
        return
    lin = max(min(p for p in peaks if p > 0), 1e-6)
    k0 = math.floor(math.log10(lin)) + 1
    for ax in axes:
        P.log_axis(ax, "symlog", linthresh=lin)
        lo, hi = ax.get_ylim()
        top = max(abs(lo), abs(hi))
        k1 = math.floor(math.log10(top)) if top > 0 else k0
        if k1 < k0:
            continue
        step = max(1, math.ceil((k1 - k0 + 1) / 3))
        ks = list(range(k1, k0 - 1, -step))
        ticks = [0.0] + [10.0**k for k in ks if 10.0**k <= hi] + [-(10.0**k) for k in ks
                                                                 if -(10.0**k) >= lo]
        ax.yaxis.set_major_locator(P.mpl().ticker.FixedLocator(sorted(ticks)))


def _plot_channels(ax, traj: pd.DataFrame, chans: Sequence[str], max_points: int) -> None:
    """One line per channel in the colour and line-style cycle, labelled by its name."""
    for j, ch in enumerate(chans):
        P.plot_channel(ax, traj, ch, max_points, color=P.COLORS[j], ls=P.LINESTYLES[j],
                       label=P.channel_label(ch))


def arm_figure(traj: pd.DataFrame, *, plant: str, link_length: float, instants: int = 5,
               max_points: int = 600) -> str:
    """Joint coordinates against time and an x–y sketch of the arm at a few instants.

    Free link (notes §2): the carriage of the two prismatic joints at (x, y), the passive link
    of length ``link_length`` (2d for a uniform link) at angle θ. PPR (notes §3): the carriage at
    (q2, q1) (x ↔ q2, y ↔ q1), the third link of length ``link_length`` (l3) at angle q3. The
    sketch draws the vertical rail of the y-joint, the x-slide from it to the carriage, and the
    link at ``instants`` instants evenly spaced over the run, later ones darker. ``traj``: a
    ``physical``-fidelity trajectory (plant coordinates recorded); ``plant``: ``"free_link"``
    or ``"ppr"``.
    """
    if plant not in ARMS:
        raise ValueError(f"arm_figure: plant must be 'free_link' or 'ppr', got {plant!r}")
    names, (xc, yc, ac) = getattr(nhstab, ARMS[plant][0]).coord_names, ARMS[plant][1]
    missing = [c for c in names if c not in traj.columns]
    if missing:
        raise ValueError(f"arm_figure: trajectory lacks the plant coordinates {missing}"
                         " (only physical-fidelity runs record them)")
    if not (np.isfinite(link_length) and link_length > 0):
        raise ValueError(f"arm_figure: link_length must be > 0, got {link_length!r}")
    t = traj["t"].to_numpy(dtype=float)
    X, Y, A = (traj[c].to_numpy(dtype=float) for c in (xc, yc, ac))
    with P.style():
        fig = P.new_figure(P.WIDTH, 2.7)
        ax_q, ax_a, ax_s = fig.subplots(1, 3, width_ratios=(1, 1, 1.15))
        for ax in (ax_q, ax_a, ax_s):
            ax.xaxis.set_major_locator(P.mpl().ticker.MaxNLocator(5))
            ax.yaxis.set_major_locator(P.mpl().ticker.MaxNLocator(5))
        _plot_channels(ax_q, traj, names[:2], max_points)
        ax_q.set_ylabel("prismatic joints (m)")
        P.axes_title(ax_q, "(a) Prismatic joints")
        ax_q.legend(loc="best", ncols=2)
        P.plot_channel(ax_a, traj, names[2], max_points, color=P.COLORS[2],
                       label=P.channel_label(names[2]))
        ax_a.set_ylabel(f"passive angle {P.channel_label(names[2])} (rad)")
        P.axes_title(ax_a, "(b) Passive joint")
        for ax in (ax_q, ax_a):
            ax.set_xlabel("t (s)")
        # the sketch
        picks = np.unique(np.linspace(0, len(t) - 1, max(2, instants)).round().astype(int))
        ex, ey = X + link_length * np.cos(A), Y + link_length * np.sin(A)
        xs = np.concatenate([X[picks], ex[picks]])
        ys = np.concatenate([Y[picks], ey[picks]])
        span = max(np.ptp(xs), np.ptp(ys), link_length)
        rail_x = float(np.min(xs)) - 0.15 * span
        ax_s.axvline(rail_x, color="#999999", lw=2.0)
        tx, ty = P.decimate(t, X, max_points)[1], P.decimate(t, Y, max_points)[1]
        ax_s.plot(tx, ty, color="#bbbbbb", lw=0.8, ls="--", label="carriage path")
        for k, s in zip(picks, np.linspace(0.35, 1.0, len(picks)), strict=True):
            col = P.mpl().colormaps["Blues"](s)
            ax_s.plot([rail_x, X[k]], [Y[k], Y[k]], color=col, lw=1.0)
            ax_s.plot([X[k], ex[k]], [Y[k], ey[k]], color=col, lw=2.4, solid_capstyle="round")
            ax_s.plot([X[k]], [Y[k]], marker="s", ms=5, color=col)
            ax_s.annotate(f"{t[k]:.3g} s", (ex[k], ey[k]), fontsize=6.5, xytext=(2, 2),
                          textcoords="offset points")
        ax_s.set_aspect("equal", adjustable="datalim")
        ax_s.set_xlabel(f"{P.channel_label(xc)} (m)")
        ax_s.set_ylabel(f"{P.channel_label(yc)} (m)")
        P.axes_title(ax_s, "(c) Arm at a few instants")
        return to_svg(fig)


