"""Matplotlib SVG figures of stored runs, matched to the thesis's figures.

Every function takes plain tables (a trajectory table as returned by
``Store.load_trajectory``, or the runs table of ``Store.load_runs``) and returns one
standalone SVG document as a string. Nothing here reads the store or simulates.

Output is deterministic (technical notes, ecosystem notes "HTML and browser tests"): a fixed
``svg.hashsalt``, no date in the metadata, ``layout="constrained"``, text drawn as paths (so a
page looks the same without any font installed). Long trajectories are thinned by keeping the
minimum and the maximum of each bucket of samples, so a chattering input keeps its envelope and
an SVG stays near 100 kB.

Thesis figures and the functions that match them (:data:`THESIS_FIGURES` maps each case):

============================  ======================================================
function                      thesis figures
============================  ======================================================
:func:`states_figure`         positions and velocities: 4.2, 4.4, 4.6, 5.2, 5.5, 5.8, 5.11
:func:`inputs_figure`         control inputs u1 = v1, u2 = v2: 4.3, 4.5, 4.7, 5.4, 5.7, 5.10,
                              5.14
:func:`surfaces_figure`       sliding surfaces: 5.3, 5.6, 5.9, 5.12
:func:`disturbance_figure`    injected disturbance and its estimate: 5.13
============================  ======================================================
"""

from __future__ import annotations

import io
import math
import re
from collections.abc import Mapping, Sequence

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.ticker import (
    FixedLocator,
    FuncFormatter,
    LogLocator,
    MaxNLocator,
    NullLocator,
)

import nhstab
from nhstab.layout import CHAINED_NAMES

__all__ = [
    "THESIS_FIGURES", "OUTCOMES", "STATE_CHANNELS", "outcome", "outcomes", "norm_inf",
    "states_figure", "inputs_figure", "surfaces_figure", "disturbance_figure", "overlay_figure",
    "arm_figure", "settling_histogram", "success_rate_figure", "roa_scatter", "to_svg",
    "group_color", "settling_ecdf", "success_interval_figure", "roa_panels", "band_figure",
    "chatters", "envelope_figure",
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

#: outcome of a run, in display order; a run that did not settle is an outcome, not a number
OUTCOMES = ("settled", "not settled", "diverged", "left domain", "failed")
_OUTCOME_STYLE = {  # colour-blind safe (Dark2) and a distinct marker each, for print
    "settled": ("#1b9e77", "o"),
    "not settled": ("#d95f02", "X"),
    "diverged": ("#7570b3", "^"),
    "left domain": ("#e7298a", "s"),
    "failed": ("#666666", "D"),
}

STATE_CHANNELS = CHAINED_NAMES

_SUB = str.maketrans("0123456789", "₀₁₂₃₄₅₆₇₈₉")
_LINESTYLES = ("-", "--", ":", "-.")
_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf")

_RC = {
    "svg.hashsalt": "fixed",
    "svg.fonttype": "path",
    "font.size": 8.0,
    "axes.titlesize": 8.5,
    "axes.labelsize": 8.0,
    "legend.fontsize": 7.0,
    "xtick.labelsize": 7.5,
    "ytick.labelsize": 7.5,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.5,
    "lines.linewidth": 1.1,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "legend.frameon": False,
    "path.simplify": True,
}

_WIDTH = 7.2  # inches: a laptop column and an A4 page both fit it


# --------------------------------------------------------------------------------------------
# Plumbing
# --------------------------------------------------------------------------------------------
def _figure(nrows: int, ncols: int, *, height: float | None = None, width: float = _WIDTH,
            sharex: bool = False):
    fig = _new_figure(width, height if height is not None else 0.4 + 2.1 * nrows)
    axs = np.atleast_1d(fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)).ravel()
    for ax in axs:  # few ticks: tick artists are most of matplotlib's rendering time
        ax.xaxis.set_major_locator(MaxNLocator(4))
        ax.yaxis.set_major_locator(MaxNLocator(4))
    return fig, axs


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained")
    fig.get_layout_engine().set(w_pad=0.06, h_pad=0.05)  # inches; room for edge glyphs
    return fig


def to_svg(fig: Figure) -> str:
    """Render a figure to a deterministic standalone SVG document.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure (built inside :func:`_style`, so the rc settings apply).

    Returns
    -------
    str
        The SVG text: fixed hash salt for element ids, no date in the metadata.
    """
    buf = io.StringIO()
    with matplotlib.rc_context(_RC):
        fig.savefig(buf, format="svg", metadata={"Date": None})
    return buf.getvalue()


def _style():
    return matplotlib.rc_context(_RC)


def _label(ch: str) -> str:
    """``x1`` -> ``x₁``, ``d2_hat`` -> ``d̂₂`` (unicode, no mathtext: cheaper and deterministic)."""
    if ch.endswith("_hat"):
        base = ch[:-4]
        return base[0] + "\u0302" + base[1:].translate(_SUB)
    if ch == "norm_inf":
        return "‖x‖∞"
    m = re.fullmatch(r"([a-zA-Z]+)(\d+)", ch)
    if m:
        return m.group(1) + m.group(2).translate(_SUB)
    return {"theta": "θ", "dtheta": "θ'", "dx": "x'", "dy": "y'", "f_x": "f_x", "f_y": "f_y",
            "w_hat": "ŵ", "force_x": "force along x", "force_y": "force along y"}.get(ch, ch)


_UNITS = {
    "x1": "chained units", "x3": "chained units", "x5": "chained units",
    "x2": "chained units/s", "x4": "chained units/s", "x6": "chained units/s",
    "v1": "chained units/s²", "v2": "chained units/s²", "w": "chained units/s²",
    "d1": "chained units/s²", "d2": "chained units/s²", "d3": "chained units/s²",
    "s1": "chained units", "s2": "chained units", "s3": "chained units",
    "norm_inf": "log scale",
    "x": "m", "y": "m", "theta": "rad", "dx": "m/s", "dy": "m/s", "dtheta": "rad/s",
    "q1": "m", "q2": "m", "q3": "rad", "dq1": "m/s", "dq2": "m/s", "dq3": "rad/s",
    "f_x": "N", "f_y": "N", "F_x": "N", "F_y": "N", "force_x": "N", "force_y": "N",
}


def _ylabel(ch: str) -> str:
    unit = _UNITS.get(ch.removesuffix("_hat"))
    return f"{_label(ch)} ({unit})" if unit else _label(ch)


def _decimate(t: np.ndarray, y: np.ndarray, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Keep the first, last, and each bucket's min and max sample (envelope-preserving)."""
    n = len(t)
    if n <= max_points or max_points < 4:
        return t, y
    n_buckets = max_points // 2
    size = math.ceil(n / n_buckets)
    pad = n_buckets * size - n
    finite = np.isfinite(y)
    lo = np.concatenate([np.where(finite, y, np.inf), np.full(pad, np.inf)]).reshape(-1, size)
    hi = np.concatenate([np.where(finite, y, -np.inf), np.full(pad, -np.inf)]).reshape(-1, size)
    base = np.arange(n_buckets) * size
    idx = np.concatenate([base + lo.argmin(axis=1), base + hi.argmax(axis=1), [0, n - 1]])
    idx = np.unique(np.clip(idx, 0, n - 1))
    return t[idx], y[idx]


def _has(traj: pd.DataFrame, ch: str) -> bool:
    if ch in FORCE_ALIASES:
        return any(_has(traj, c) for c in FORCE_ALIASES[ch])
    return ch in traj.columns and bool(np.isfinite(traj[ch].to_numpy(dtype=float)).any())


def norm_inf(traj: pd.DataFrame) -> np.ndarray:
    """‖x(t)‖∞ over the six chained states (the quantity settling is defined on, notes §6)."""
    return np.abs(traj[list(STATE_CHANNELS)].to_numpy(dtype=float)).max(axis=1)


#: plant-independent names of the force channels (free link f_x/f_y, PPR F_x/F_y)
FORCE_ALIASES = {"force_x": ("f_x", "F_x"), "force_y": ("f_y", "F_y")}


def _series(traj: pd.DataFrame, ch: str) -> np.ndarray:
    if ch == "norm_inf":
        return norm_inf(traj)
    for name in FORCE_ALIASES.get(ch, ()):
        if name in traj.columns:
            return traj[name].to_numpy(dtype=float)
    return traj[ch].to_numpy(dtype=float)


def _plot(ax, traj: pd.DataFrame, ch: str, max_points: int, **kw) -> None:
    t, y = _decimate(traj["t"].to_numpy(dtype=float), _series(traj, ch), max_points)
    if ch == "norm_inf":
        y = np.where(y > 0, y, np.nan)  # log axis
    ax.plot(t, y, **kw)


def _finish(axs, fig: Figure, title: str | None) -> str:
    # time label under each column's lowest used panel (a hidden panel may sit below one)
    n = len(axs)
    for ax in axs:
        ss = ax.get_subplotspec()
        if ss.num1 + ss.get_gridspec().ncols >= n:
            ax.set_xlabel("t (s)")
    if title:
        fig.suptitle(title, fontsize=9)
    return to_svg(fig)


_SUP = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def _tick_text(v: float, _pos=None) -> str:
    """Tick label without mathtext (matplotlib's log formatter parses TeX for every label,
    which was half the cost of a log-scale figure): 10⁻², 0.5, 100, −10³."""
    if v == 0 or not math.isfinite(v):
        return "0" if v == 0 else ""
    e = math.log10(abs(v))
    if abs(e - round(e)) < 1e-9 and abs(round(e)) >= 3:
        return ("−" if v < 0 else "") + "10" + str(int(round(e))).translate(_SUP)
    return f"{v:g}".replace("-", "−")


def _log_axis(ax, kind: str, **kw) -> None:
    # no minor ticks: each is a full Tick artist, and a log axis over ten decades has ~80
    ax.set_yscale(kind, **kw)
    if kind == "log":
        ax.yaxis.set_major_locator(LogLocator(numticks=6))
    ax.yaxis.set_minor_locator(NullLocator())
    ax.yaxis.set_major_formatter(FuncFormatter(_tick_text))


def _title(ax, text: str) -> None:
    # an explicit y turns off matplotlib's automatic title placement, which measures every
    # tick label of the axes (a fifth of a figure's rendering time); y = 1 is where it ends up
    ax.set_title(text, y=1.0)


def _panel_letter(i: int) -> str:
    return f"({chr(ord('a') + i)})"


# --------------------------------------------------------------------------------------------
# One run, thesis-style
# --------------------------------------------------------------------------------------------
def states_figure(traj: pd.DataFrame, *, title: str | None = None,
                  max_points: int = 600) -> str:
    """Positions x1, x3, x5 and velocities x2, x4, x6 of one run (thesis figs 4.2, 5.2, ...).

    Parameters
    ----------
    traj : pandas.DataFrame
        The run's trajectory table (``t``, ``x1`` ... ``x6``).
    title : str, optional
        Figure title.
    max_points : int
        Samples kept per line (min/max per bucket).

    Returns
    -------
    str
        SVG document.
    """
    with _style():
        fig, axs = _figure(1, 2)
        for ax, chans, name in ((axs[0], ("x1", "x3", "x5"), "positions"),
                                (axs[1], ("x2", "x4", "x6"), "velocities")):
            for i, ch in enumerate(chans):
                _plot(ax, traj, ch, max_points, color=_COLORS[i], ls=_LINESTYLES[i],
                      label=_label(ch))
            unit = _UNITS[chans[0]]
            ax.set_ylabel(f"{name} ({unit})")
            _title(ax, f"{_panel_letter(int(name == 'velocities'))} {name.capitalize()}")
            ax.legend(loc="best", ncols=3)
        return _finish(axs, fig, title)


def inputs_figure(traj: pd.DataFrame, *, title: str | None = None, w_applied: bool = True,
                  max_points: int = 600) -> str:
    """Control inputs v1, v2, the virtual input w where recorded, and forces where recorded.

    Thesis figs 4.3, 5.4, ... show u1 = v1 and u2 = v2. ``w`` (the virtual third input, notes
    §1) gets its own panel when it is finite somewhere; at ``chained``/``physical`` fidelity it
    was computed but not applied, which the panel title says (``w_applied=False``). At
    ``physical`` fidelity the actuator forces (f_x, f_y or F_x, F_y) get a panel too.

    Parameters
    ----------
    traj : pandas.DataFrame
        The run's trajectory table.
    title : str, optional
        Figure title.
    w_applied : bool
        Whether ``w`` acted on the model (only at ``thesis`` fidelity).
    max_points : int
        Samples kept per line.

    Returns
    -------
    str
        SVG document.
    """
    panels: list[tuple[tuple[str, ...], str]] = [(("v1",), "u₁ = v₁"), (("v2",), "u₂ = v₂")]
    if _has(traj, "w"):
        panels.append((("w",), "w (virtual input)" if w_applied
                       else "w (computed, not applied)"))
    forces = tuple(f for f in ("f_x", "f_y", "F_x", "F_y") if _has(traj, f))
    if forces:
        panels.append((forces, "actuator forces"))
    ncols = 2 if len(panels) > 2 else len(panels)
    nrows = math.ceil(len(panels) / ncols)
    with _style():
        fig, axs = _figure(nrows, ncols)
        for i, (ax, (chans, name)) in enumerate(zip(axs, panels, strict=False)):
            for j, ch in enumerate(chans):
                _plot(ax, traj, ch, max_points, color=_COLORS[j], ls=_LINESTYLES[j],
                      label=_label(ch))
            _title(ax, f"{_panel_letter(i)} {name}")
            ax.set_ylabel("force (N)" if chans == forces else _ylabel(chans[0]))
            if len(chans) > 1:
                ax.legend(loc="best", ncols=len(chans))
        for ax in axs[len(panels):]:
            ax.set_visible(False)
        return _finish(axs[: len(panels)], fig, title)


def surfaces_figure(traj: pd.DataFrame, *, title: str | None = None,
                    max_points: int = 600) -> str:
    """Sliding surfaces s1, s2 (and s3 for ASMC-BF) of one run (thesis figs 5.3, 5.6, 5.9, 5.12).

    Parameters
    ----------
    traj : pandas.DataFrame
        The run's trajectory table with columns ``s1``, ``s2`` [, ``s3``].
    title : str, optional
        Figure title.
    max_points : int
        Samples kept per line.

    Returns
    -------
    str
        SVG document.
    """
    chans = [c for c in ("s1", "s2", "s3") if _has(traj, c)]
    if not chans:
        raise ValueError("surfaces_figure: the trajectory has no sliding surface (s1, s2, s3)")
    with _style():
        fig, axs = _figure(1, len(chans), height=2.4)
        for i, (ax, ch) in enumerate(zip(axs, chans, strict=True)):
            _plot(ax, traj, ch, max_points, color=_COLORS[i])
            _title(ax, f"{_panel_letter(i)} Sliding surface {_label(ch)}")
            ax.set_ylabel(_ylabel(ch))
        return _finish(axs, fig, title)


def disturbance_figure(runs: Sequence[tuple[str, pd.DataFrame]], *, title: str | None = None,
                       window: tuple[float, float] | None = None,
                       max_points: int = 600) -> str:
    """Injected disturbances d1, d2, d3 against their estimates (thesis fig. 5.13).

    The injected signal is taken from the first run; each run adds its estimate
    ``d_i_hat`` (e.g. the ``leakage`` and the ``oracle`` adaptation, technical notes §4).

    Parameters
    ----------
    runs : sequence of (label, trajectory)
        Runs of a law that records ``d1_hat`` ... ``d3_hat`` (ASMC-BF).
    title : str, optional
        Figure title.
    window : (float, float), optional
        Time window shown (default: the whole run).
    max_points : int
        Samples kept per line.

    Returns
    -------
    str
        SVG document.
    """
    if not runs:
        raise ValueError("disturbance_figure: no runs given")
    for label, traj in runs:
        if not _has(traj, "d1_hat"):
            raise ValueError(f"disturbance_figure: run {label!r} records no estimate d1_hat")
    runs = [(lab, _window(tr, window)) for lab, tr in runs]
    with _style():
        fig, axs = _figure(3, 1, height=5.6)
        for i, ax in enumerate(axs):
            ch = f"d{i + 1}"
            _plot(ax, runs[0][1], ch, max_points, color="#444444", lw=1.4,
                  label="injected dᵢ")
            for j, (lab, traj) in enumerate(runs):
                _plot(ax, traj, f"{ch}_hat", max_points, color=_COLORS[(j + 1) % 10],
                      ls=_LINESTYLES[(j + 1) % 4], label=f"estimate d̂ᵢ ({lab})")
            ax.set_ylabel(_ylabel(ch))
            _title(ax, f"{_panel_letter(i)} {_label(ch)} and its estimate")
        labels = axs[0].get_legend_handles_labels()
        fig.legend(*labels, loc="outside lower center", ncols=_legend_cols(labels[1]))
        return _finish(axs, fig, title)


def _window(traj: pd.DataFrame, window: tuple[float, float] | None) -> pd.DataFrame:
    if window is None:
        return traj
    lo, hi = window
    t = traj["t"].to_numpy(dtype=float)
    return traj[(t >= lo) & (t <= hi)]


# --------------------------------------------------------------------------------------------
# Several runs
# --------------------------------------------------------------------------------------------
def overlay_figure(runs: Sequence[tuple[str, pd.DataFrame]], channels: Sequence[str], *,
                   title: str | None = None, ncols: int | None = None,
                   styles: Sequence[Mapping] | None = None, band: Sequence[float] | None = None,
                   max_points: int = 600) -> str:
    """Several runs on shared axes, one panel per channel, a legend naming each run.

    Parameters
    ----------
    runs : sequence of (label, trajectory)
        The runs; ``label`` names what varies between them (e.g. ``fidelity=chained``).
    channels : sequence of str
        Trajectory columns, one panel each; ``norm_inf`` is ‖x‖∞ on a log axis, ``force_x``
        and ``force_y`` the actuator forces of either plant (f_x or F_x, ...). A channel a
        run does not record (or records as NaN only, like ``w`` of sigma_process) is skipped
        for that run.
    title : str, optional
        Figure title.
    ncols : int, optional
        Panels per row (default: up to 3).
    styles : sequence of mappings, optional
        Matplotlib line properties per run (default: colour and line style cycle).
    band : sequence of float, optional
        Per-run settling band drawn on the ``norm_inf`` panel (notes §6).
    max_points : int
        Samples kept per line.

    Returns
    -------
    str
        SVG document.
    """
    if not runs:
        raise ValueError("overlay_figure: no runs given")
    if not channels:
        raise ValueError("overlay_figure: no channels given")
    n = len(channels)
    ncols = ncols or min(n, 3)
    nrows = math.ceil(n / ncols)
    if styles is None:
        styles = [dict(color=_COLORS[i % 10], ls=_LINESTYLES[i // 10 % 4])
                  for i in range(len(runs))]
    with _style():
        fig, axs = _figure(nrows, ncols)
        for i, (ax, ch) in enumerate(zip(axs, channels, strict=False)):
            peaks = []
            for (lab, traj), st in zip(runs, styles, strict=True):
                if ch != "norm_inf" and not _has(traj, ch):
                    continue
                _plot(ax, traj, ch, max_points, label=lab, **st)
                peaks.append(float(np.nanmax(np.abs(_series(traj, ch)))))
            if ch == "norm_inf":
                _log_axis(ax, "log")
                if band is not None:
                    finite = [b for b in band if b and np.isfinite(b)]
                    for b, st in zip(band, styles, strict=True):
                        if b and np.isfinite(b):
                            ax.axhline(b, color=st.get("color", "#444444"), lw=0.6, ls=":")
                    if finite:  # below a hundredth of the band nothing is left to see
                        lo, hi = ax.get_ylim()
                        ax.set_ylim(max(lo, 0.01 * min(finite)), hi)
            elif _wide_range(peaks):
                lin = max(min(p for p in peaks if p > 0), 1e-6)
                _log_axis(ax, "symlog", linthresh=lin)
                _symlog_ticks(ax, lin)
            _title(ax, f"{_panel_letter(i)} {_label(ch)}")
            ax.set_ylabel(_ylabel(ch))
        for ax in axs[n:]:
            ax.set_visible(False)
        handles, labels = axs[0].get_legend_handles_labels()
        for ax in axs[1:n]:  # a run may miss from the first panel (e.g. no w)
            for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
                if lab not in labels:
                    handles.append(h)
                    labels.append(lab)
        fig.legend(handles, labels, loc="outside lower center", ncols=_legend_cols(labels))
        return _finish(axs[:n], fig, title)


def chatters(traj: pd.DataFrame, ch: str, *, share: float = 0.3) -> bool:
    """True when ``ch`` reverses direction at more than ``share`` of its stored samples (a
    switching law's input, drawn as a line, fills a solid block)."""
    if not _has(traj, ch):
        return False
    y = _series(traj, ch)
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
                    styles: Sequence[Mapping] | None = None,
                    zoom: tuple[float, float] | None = None, bins: int = 40,
                    title: str | None = None) -> str:
    """An input that chatters: per run its envelope (min–max per time bin, shaded) and its
    bin mean (line), beside a panel of the stored samples over ``zoom``.

    Parameters
    ----------
    runs : sequence of (label, trajectory)
        The runs; one that does not record ``channel`` is skipped.
    channel : str
        The input, e.g. ``v2``.
    styles : sequence of mappings, optional
        Line properties per run (``color``, ``ls``, ``lw``).
    zoom : (float, float), optional
        Time window of the zoomed panel (default: 0.5 s from a tenth of the horizon).
    bins : int
        Time bins of the envelope.
    title : str, optional
        Figure title.

    Returns
    -------
    str
        SVG document.
    """
    runs = [(lab, tr) for lab, tr in runs if _has(tr, channel)]
    if not runs:
        raise ValueError(f"envelope_figure: no run records {channel!r}")
    if styles is None:
        styles = [dict(color=_COLORS[i % 10]) for i in range(len(runs))]
    t_end = max(float(tr["t"].iloc[-1]) for _, tr in runs)
    if zoom is None:
        zoom = (0.1 * t_end, 0.1 * t_end + min(0.5, 0.1 * t_end))
    with _style():
        fig, axs = _figure(1, 2, height=2.9)
        ax, zax = axs
        peaks = []
        for (lab, tr), st in zip(runs, styles, strict=False):
            t, y = tr["t"].to_numpy(dtype=float), _series(tr, channel)
            c, lo, hi, mean = _bins(t, y, bins)
            color = st.get("color", "#444444")
            ax.fill_between(c, lo, hi, color=color, alpha=0.18, lw=0)
            ax.plot(c, mean, color=color, ls=st.get("ls", "-"), lw=st.get("lw", 1.2),
                    label=f"{lab} (band: min–max, line: mean)")
            sel = (t >= zoom[0]) & (t <= zoom[1])
            zax.plot(t[sel], y[sel], color=color, ls=st.get("ls", "-"), lw=0.8)
            peaks.append(float(np.nanmax(np.abs(y))))
        if _wide_range(peaks):
            lin = max(min(p for p in peaks if p > 0), 1e-6)
            for a in (ax, zax):
                _log_axis(a, "symlog", linthresh=lin)
                _symlog_ticks(a, lin)
        ax.axvspan(*zoom, color="#888888", alpha=0.15, lw=0)
        _title(ax, f"(a) {_label(channel)}: envelope and mean per {t_end / bins:.2g} s")
        _title(zax, f"(b) stored samples, {zoom[0]:g}–{zoom[1]:g} s (shaded in a)")
        ax.set_ylabel(_ylabel(channel))
        handles, labels = ax.get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncols=_legend_cols(labels))
        return _finish(axs, fig, title)


def _symlog_ticks(ax, linthresh: float) -> None:
    """0 and a few powers of ten above the linear band (matplotlib's symlog locator puts
    ±linthresh next to 0, where their labels overlap)."""
    lo, hi = ax.get_ylim()
    top = max(abs(lo), abs(hi))
    k0 = math.floor(math.log10(linthresh)) + 1
    k1 = math.floor(math.log10(top)) if top > 0 else k0
    if k1 < k0:
        return
    step = max(1, math.ceil((k1 - k0 + 1) / 3))
    ks = list(range(k1, k0 - 1, -step))
    ticks = [0.0] + [10.0**k for k in ks if 10.0**k <= hi] + [-(10.0**k) for k in ks
                                                             if -(10.0**k) >= lo]
    ax.yaxis.set_major_locator(FixedLocator(sorted(ticks)))


def _legend_cols(labels: Sequence[str], width_chars: int = 120) -> int:
    """Legend columns that fit the figure's width (~120 characters of 7 pt text)."""
    longest = max((len(lab) for lab in labels), default=1)
    return max(1, min(len(labels), width_chars // (longest + 8)))


def _wide_range(peaks: Sequence[float]) -> bool:
    """True when one line's peak is > 50x another's (e.g. sigma_process's v2, notes §5)."""
    pos = [p for p in peaks if p > 0 and np.isfinite(p)]
    return len(pos) > 1 and max(pos) > 50 * min(pos)


# --------------------------------------------------------------------------------------------
# The physical arm
# --------------------------------------------------------------------------------------------
def arm_figure(traj: pd.DataFrame, *, plant: str, link_length: float, instants: int = 5,
               title: str | None = None, max_points: int = 600) -> str:
    """Joint coordinates against time and an x–y sketch of the arm at a few instants.

    Free link (notes §2): the carriage of the two prismatic joints at (x, y), the passive link
    of length ``link_length`` (2d for a uniform link) at angle θ. PPR (notes §3): the carriage at
    (q2, q1) (x ↔ q2, y ↔ q1), the third link of length ``link_length`` (l3) at angle q3. The
    sketch draws the vertical rail of the y-joint, the x-slide from it to the carriage, and the
    link; later instants are darker.

    Parameters
    ----------
    traj : pandas.DataFrame
        A ``physical``-fidelity trajectory (plant coordinates recorded).
    plant : {"free_link", "ppr"}
        Which manipulator.
    link_length : float
        Drawn length of the passive link.
    instants : int
        Number of sketched instants, evenly spaced over the run.
    title : str, optional
        Figure title.
    max_points : int
        Samples kept per line.

    Returns
    -------
    str
        SVG document.
    """
    if plant == "free_link":
        names = nhstab.FreeLink.coord_names
        xc, yc, ac = "x", "y", "theta"
    elif plant == "ppr":
        names = nhstab.PPR.coord_names
        xc, yc, ac = "q2", "q1", "q3"
    else:
        raise ValueError(f"arm_figure: plant must be 'free_link' or 'ppr', got {plant!r}")
    missing = [c for c in names if c not in traj.columns]
    if missing:
        raise ValueError(f"arm_figure: trajectory lacks the plant coordinates {missing}"
                         " (only physical-fidelity runs record them)")
    if not (np.isfinite(link_length) and link_length > 0):
        raise ValueError(f"arm_figure: link_length must be > 0, got {link_length!r}")
    t = traj["t"].to_numpy(dtype=float)
    X, Y, A = (traj[c].to_numpy(dtype=float) for c in (xc, yc, ac))
    with _style():
        fig = _new_figure(_WIDTH, 2.7)
        gs = fig.add_gridspec(1, 3, width_ratios=(1, 1, 1.15))
        ax_q = fig.add_subplot(gs[0])
        ax_a = fig.add_subplot(gs[1])
        ax_s = fig.add_subplot(gs[2])
        for ax in (ax_q, ax_a, ax_s):
            ax.xaxis.set_major_locator(MaxNLocator(5))
            ax.yaxis.set_major_locator(MaxNLocator(5))
        for j, c in enumerate(names[:2]):
            _plot(ax_q, traj, c, max_points, color=_COLORS[j], ls=_LINESTYLES[j], label=_label(c))
        ax_q.set_ylabel("prismatic joints (m)")
        _title(ax_q, "(a) Prismatic joints")
        ax_q.legend(loc="best", ncols=2)
        _plot(ax_a, traj, names[2], max_points, color=_COLORS[2], label=_label(names[2]))
        ax_a.set_ylabel(f"passive angle {_label(names[2])} (rad)")
        _title(ax_a, "(b) Passive joint")
        for ax in (ax_q, ax_a):
            ax.set_xlabel("t (s)")
        # sketch
        n = len(t)
        picks = np.unique(np.linspace(0, n - 1, max(2, instants)).round().astype(int))
        ex, ey = X + link_length * np.cos(A), Y + link_length * np.sin(A)
        xs = np.concatenate([X[picks], ex[picks]])
        ys = np.concatenate([Y[picks], ey[picks]])
        span = max(np.ptp(xs), np.ptp(ys), link_length)
        rail_x = float(np.min(xs)) - 0.15 * span
        ax_s.axvline(rail_x, color="#999999", lw=2.0)
        tx, ty = _decimate(t, X, max_points)[1], _decimate(t, Y, max_points)[1]
        ax_s.plot(tx, ty, color="#bbbbbb", lw=0.8, ls="--", label="carriage path")
        shades = np.linspace(0.35, 1.0, len(picks))
        for k, s in zip(picks, shades, strict=True):
            col = matplotlib.colormaps["Blues"](s)
            ax_s.plot([rail_x, X[k]], [Y[k], Y[k]], color=col, lw=1.0)
            ax_s.plot([X[k], ex[k]], [Y[k], ey[k]], color=col, lw=2.4, solid_capstyle="round")
            ax_s.plot([X[k]], [Y[k]], marker="s", ms=5, color=col)
            ax_s.annotate(f"{t[k]:.3g} s", (ex[k], ey[k]), fontsize=6.5, xytext=(2, 2),
                          textcoords="offset points")
        ax_s.set_aspect("equal", adjustable="datalim")
        ax_s.set_xlabel(f"{_label(xc)} (m)")
        ax_s.set_ylabel(f"{_label(yc)} (m)")
        _title(ax_s, "(c) Arm at a few instants")
        if title:
            fig.suptitle(title, fontsize=9)
        return to_svg(fig)


# --------------------------------------------------------------------------------------------
# Sweeps
# --------------------------------------------------------------------------------------------
def outcome(status: str, settled) -> str:
    """Outcome of one run: its status when it did not complete, else settled / not settled."""
    if status == "failed":
        return "failed"
    if status == "diverged":
        return "diverged"
    if status == "left_domain":
        return "left domain"
    return "settled" if _truthy(settled) else "not settled"


def _truthy(v) -> bool:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return False
    if isinstance(v, str):
        return v.strip().lower() in ("true", "1", "yes")
    try:
        return bool(v) and not pd.isna(v)
    except (TypeError, ValueError):
        return bool(v)


def outcomes(runs: pd.DataFrame) -> pd.Series:
    """:func:`outcome` of every row of a runs table (columns ``status``, ``settled``)."""
    return pd.Series([outcome(s, v) for s, v in zip(runs["status"], runs["settled"],
                                                    strict=True)], index=runs.index)


def settling_histogram(runs: pd.DataFrame, *, bins: int = 20, title: str | None = None) -> str:
    """Histogram of settling times of the settled runs; every other outcome counted beside it.

    A run that did not settle has no settling time: it is counted in the outcome panel, never
    binned as a number.

    Parameters
    ----------
    runs : pandas.DataFrame
        Runs table (``status``, ``settled``, ``settling_s``).
    bins : int
        Histogram bins.
    title : str, optional
        Figure title.

    Returns
    -------
    str
        SVG document.
    """
    out = outcomes(runs)
    settled = runs.loc[out == "settled", "settling_s"].to_numpy(dtype=float)
    counts = [int((out == o).sum()) for o in OUTCOMES]
    with _style():
        fig = _new_figure(_WIDTH, 2.6)
        ax_h, ax_c = fig.subplots(1, 2, width_ratios=(2, 1))
        if len(settled):
            ax_h.hist(settled, bins=bins, color=_OUTCOME_STYLE["settled"][0], edgecolor="white",
                      linewidth=0.5)
        else:
            ax_h.text(0.5, 0.5, "no run settled", ha="center", va="center",
                      transform=ax_h.transAxes)
        ax_h.set_xlabel("settling time (s)")
        ax_h.set_ylabel("runs")
        _title(ax_h, f"(a) Settling time of the {len(settled)} settled runs")
        ax_h.yaxis.set_major_locator(MaxNLocator(5, integer=True))
        y = np.arange(len(OUTCOMES))
        ax_c.barh(y, counts, color=[_OUTCOME_STYLE[o][0] for o in OUTCOMES])
        ax_c.set_yticks(y, OUTCOMES)
        ax_c.invert_yaxis()
        for yi, c in zip(y, counts, strict=True):
            ax_c.annotate(str(c), (c, yi), xytext=(3, 0), textcoords="offset points",
                          va="center", fontsize=7)
        ax_c.set_xlabel("runs")
        _title(ax_c, f"(b) Outcomes of all {len(runs)} runs")
        ax_c.xaxis.set_major_locator(MaxNLocator(4, integer=True))
        ax_c.margins(x=0.2)
        if title:
            fig.suptitle(title, fontsize=9)
        return to_svg(fig)


def success_rate_figure(runs: pd.DataFrame, by: str, *, title: str | None = None) -> str:
    """Share of runs that settled, per value of one column (e.g. controller or fidelity).

    Parameters
    ----------
    runs : pandas.DataFrame
        Runs table (``status``, ``settled`` and ``by``).
    by : str
        Column to group on.
    title : str, optional
        Figure title.

    Returns
    -------
    str
        SVG document.
    """
    if by not in runs.columns:
        raise ValueError(f"success_rate_figure: no column {by!r} in the runs table")
    ok = (outcomes(runs) == "settled").to_numpy()
    keys = runs[by].astype(str).to_numpy()
    groups = sorted(set(keys))
    rate = np.array([ok[keys == g].mean() for g in groups])
    n = np.array([(keys == g).sum() for g in groups])
    with _style():
        fig = _new_figure(_WIDTH, 0.9 + 0.28 * len(groups))
        ax = fig.subplots()
        y = np.arange(len(groups))
        ax.barh(y, 100 * rate, color=_OUTCOME_STYLE["settled"][0])
        ax.set_yticks(y, groups)
        ax.invert_yaxis()
        for yi, r, k in zip(y, rate, n, strict=True):
            ax.annotate(f"{100 * r:.0f}% of {k}", (100 * r, yi), xytext=(3, 0),
                        textcoords="offset points", va="center", fontsize=7)
        ax.set_xlim(0, 118)
        ax.set_xlabel("runs that settled (%)")
        ax.set_ylabel(by)
        _title(ax, f"Success rate by {by}")
        ax.grid(axis="y", visible=False)
        if title:
            fig.suptitle(title, fontsize=9)
        return to_svg(fig)


def roa_scatter(runs: pd.DataFrame, x: str, y: str, *, title: str | None = None) -> str:
    """Region of attraction: two initial-condition coordinates, each run marked by its outcome.

    Parameters
    ----------
    runs : pandas.DataFrame
        Runs table (``status``, ``settled``, ``x``, ``y``).
    x, y : str
        Columns of the runs table (e.g. ``ic_x`` and ``ic_theta``).
    title : str, optional
        Figure title.

    Returns
    -------
    str
        SVG document.
    """
    _require(runs, (x, y), "roa_scatter")
    out = outcomes(runs)
    with _style():
        fig = _new_figure(_WIDTH * 0.75, 3.8)
        ax = fig.subplots()
        for o in OUTCOMES:
            sel = (out == o).to_numpy()
            if sel.any():
                col, mk = _OUTCOME_STYLE[o]
                ax.scatter(runs.loc[sel, x].to_numpy(dtype=float),
                           runs.loc[sel, y].to_numpy(dtype=float), s=16, c=col, marker=mk,
                           label=f"{o} ({int(sel.sum())})", linewidths=0.4)
        ax.set_xlabel(_ic_label(x))
        ax.set_ylabel(_ic_label(y))
        _title(ax, "Region of attraction: outcome by initial condition")
        fig.legend(loc="outside right upper")
        if title:
            fig.suptitle(title, fontsize=9)
        return to_svg(fig)


def _require(runs: pd.DataFrame, cols: Sequence[str], fn: str) -> None:
    for c in cols:
        if c not in runs.columns:
            raise ValueError(f"{fn}: no column {c!r} in the runs table")


_IC_UNITS = {"x": "m", "y": "m", "theta": "rad", "dx": "m/s", "dy": "m/s", "dtheta": "rad/s"}


def _ic_label(col: str) -> str:
    name = col.removeprefix("ic_")
    unit = _IC_UNITS.get(name)
    return f"initial {_label(name)} ({unit})" if col.startswith("ic_") and unit else col


# --------------------------------------------------------------------------------------------
# Sweeps split by group (issue 16): every group on its own, on shared axes
# --------------------------------------------------------------------------------------------
def group_color(i: int) -> str:
    """The colour of the i-th group, the same in every figure of a page."""
    return _COLORS[i % len(_COLORS)]


def settling_ecdf(groups: Sequence[tuple[str, np.ndarray, int]], *,
                  xlim: tuple[float, float] | None = None, title: str | None = None) -> str:
    """Empirical distribution of settling times per group, on shared axes.

    For a group of n runs with settling times t₍₁₎ ≤ … ≤ t₍ₖ₎ of its k settled runs, the step
    curve is F(t) = #{i : t₍ᵢ₎ ≤ t} / n: the share of *all* the group's runs settled by time t
    (settling time as in technical notes §6). A run that did not settle has no time; it keeps the
    curve below 1, which ends at the group's success rate k / n.

    Parameters
    ----------
    groups : sequence of (label, settling times of the settled runs, n)
        One entry per group, in display order.
    xlim : (float, float), optional
        Time axis (shared by several figures); default 0 to the largest time.
    title : str, optional

    Returns
    -------
    str
        SVG document.
    """
    if not groups:
        raise ValueError("settling_ecdf: no groups given")
    with _style():
        fig = _new_figure(_WIDTH, 2.9)
        ax = fig.subplots()
        t_max = max((float(np.max(s)) for _, s, _ in groups if len(s)), default=1.0)
        hi = xlim[1] if xlim else max(t_max * 1.05, 1e-9)
        for i, (lab, st, n) in enumerate(groups):
            st = np.sort(np.asarray(st, dtype=float))
            k = len(st)
            xs = np.concatenate([[0.0], st, [hi]])
            ys = np.concatenate([[0.0], np.arange(1, k + 1) / max(n, 1), [k / max(n, 1)]])
            ax.step(xs, 100 * ys, where="post", color=group_color(i),
                    ls=_LINESTYLES[i // len(_COLORS) % 4],
                    label=f"{lab}: {k} of {n} settled")
        ax.set_xlim(*(xlim or (0.0, hi)))
        ax.set_ylim(0, 102)
        ax.set_xlabel("settling time t (s)")
        ax.set_ylabel("runs settled by t (%)")
        _title(ax, "Settling time by group: share of each group's runs settled by t")
        fig.legend(loc="outside lower center", ncols=_legend_cols([g[0] + " 00 of 000 settled"
                                                                   for g in groups]))
        if title:
            fig.suptitle(title, fontsize=9)
        return to_svg(fig)


def success_interval_figure(frame: pd.DataFrame, *, title: str | None = None) -> str:
    """Success rate per group with its 95 % interval (columns of
    :func:`reports.comparison.comparison_frame`: ``group``, ``settled``, ``n``,
    ``success_rate``, ``ci_low``, ``ci_high``; Clopper–Pearson, :mod:`reports.stats`).

    Returns
    -------
    str
        SVG document.
    """
    if frame.empty:
        raise ValueError("success_interval_figure: no groups given")
    labels = [str(g) for g in frame["group"]]
    rate = 100 * frame["success_rate"].to_numpy(dtype=float)
    lo = 100 * frame["ci_low"].to_numpy(dtype=float)
    hi = 100 * frame["ci_high"].to_numpy(dtype=float)
    with _style():
        fig = _new_figure(_WIDTH, 0.9 + 0.3 * len(labels))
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
        ax.xaxis.set_major_locator(FixedLocator([0, 25, 50, 75, 100]))
        ax.set_xlabel("runs that settled (%), with the exact (Clopper–Pearson) 95% interval")
        _title(ax, "Success rate by group")
        ax.grid(axis="y", visible=False)
        if title:
            fig.suptitle(title, fontsize=9)
        return to_svg(fig)


#: above this many runs the region-of-attraction markers are one embedded image per panel
RASTER_MARKERS = 2000


def roa_panels(runs: pd.DataFrame, labels: pd.Series, x: str, y: str, *,
               order: Sequence[str] | None = None, ncols: int = 3,
               lims: tuple[tuple[float, float], tuple[float, float]] | None = None,
               title: str | None = None) -> str:
    """Region of attraction per group: one panel per group on the same axes, each run marked by
    its outcome, so two laws from the same initial conditions never hide each other.

    Parameters
    ----------
    runs : pandas.DataFrame
        Runs table (``status``, ``settled``, ``x``, ``y``).
    labels : pandas.Series
        Each run's group label, aligned with ``runs``.
    x, y : str
        Initial-condition columns (e.g. ``ic_x``, ``ic_theta``).
    order : sequence of str, optional
        Groups in panel order (default: first appearance).
    ncols : int
        Panels per row.
    lims : ((x0, x1), (y0, y1)), optional
        Axis limits (shared by several figures); default the runs' range.
    title : str, optional

    Returns
    -------
    str
        SVG document.
    """
    _require(runs, (x, y), "roa_panels")
    order = list(order) if order is not None else list(dict.fromkeys(labels))
    out = outcomes(runs)
    xs_all = runs[x].to_numpy(dtype=float)
    ys_all = runs[y].to_numpy(dtype=float)
    if lims is None:
        pad = lambda a: (0.05 * (np.nanmax(a) - np.nanmin(a)) or 0.5)  # noqa: E731
        lims = ((np.nanmin(xs_all) - pad(xs_all), np.nanmax(xs_all) + pad(xs_all)),
                (np.nanmin(ys_all) - pad(ys_all), np.nanmax(ys_all) + pad(ys_all)))
    ncols = max(1, min(ncols, len(order)))
    nrows = math.ceil(len(order) / ncols)
    width = _WIDTH if ncols > 1 else _WIDTH * 0.6
    # thousands of markers as SVG elements weigh ~140 bytes each: draw them as one embedded
    # image instead (axes, ticks and text stay vector)
    raster = len(runs) > RASTER_MARKERS
    with _style():
        fig = _new_figure(width, 0.5 + 2.3 * nrows)
        if raster:
            fig.set_dpi(150)
        axs = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False, sharex=True,
                                         sharey=True)).ravel()
        seen = set()
        for i, (ax, g) in enumerate(zip(axs, order, strict=False)):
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
            _title(ax, f"{_panel_letter(i)} {g}: {k} of {int(in_g.sum())} settled")
            ax.set_xlim(*lims[0])
            ax.set_ylim(*lims[1])
            ax.xaxis.set_major_locator(MaxNLocator(4))
            ax.yaxis.set_major_locator(MaxNLocator(4))
        for ax in axs[len(order):]:
            ax.set_visible(False)
        for k, ax in enumerate(axs[: len(order)]):
            if k % ncols == 0:
                ax.set_ylabel(_ic_label(y))
            if k + ncols >= len(order):
                ax.set_xlabel(_ic_label(x))
        fig.legend(loc="outside lower center", ncols=len(OUTCOMES))
        if title:
            fig.suptitle(title, fontsize=9)
        return to_svg(fig)


def band_figure(bands: pd.DataFrame, *, order: Sequence[str] | None = None,
                channels: Sequence[str] = ("norm_inf", "v1", "v2"),
                title: str | None = None) -> str:
    """Median and 10–90 % band per group against time, one panel per channel.

    ``bands`` is :func:`reports.comparison.trajectory_bands`: per group and time bin the
    quantiles ``<channel>_q10``, ``_q50``, ``_q90`` over the group's runs (computed in the
    store by DuckDB). ‖x‖∞ (notes §6) is drawn on a log scale.

    Returns
    -------
    str
        SVG document.
    """
    if bands.empty:
        raise ValueError("band_figure: no bands given")
    order = list(order) if order is not None else list(dict.fromkeys(bands["group"]))
    channels = [c for c in channels if f"{c}_q50" in bands.columns]
    with _style():
        fig, axs = _figure(1, len(channels), height=2.7)
        for j, (ax, ch) in enumerate(zip(axs, channels, strict=True)):
            for i, g in enumerate(order):
                b = bands[bands["group"] == g]
                if b.empty:
                    continue
                t = b["t"].to_numpy(dtype=float)
                lo, med, hi = (b[f"{ch}_{q}"].to_numpy(dtype=float)
                               for q in ("q10", "q50", "q90"))
                if ch == "norm_inf":
                    lo, med, hi = (np.where(a > 0, a, np.nan) for a in (lo, med, hi))
                ax.fill_between(t, lo, hi, color=group_color(i), alpha=0.18, linewidth=0)
                ax.plot(t, med, color=group_color(i), lw=1.1, label=g if j == 0 else None)
            if ch == "norm_inf":
                _log_axis(ax, "log")
            _title(ax, f"{_panel_letter(j)} {_label(ch)}: median, 10–90%")
            ax.set_ylabel(_ylabel(ch))
        fig.legend(loc="outside lower center", ncols=_legend_cols(order))
        return _finish(axs, fig, title)
