"""The figures' shared plumbing: rc settings, figure and axes helpers, channel names and units,
thinning of long lines, SVG output (:mod:`reports.figures`, :mod:`reports.sweep_figures` and the
study reports draw with these).

matplotlib is imported on the first figure drawn, not with :mod:`reports` (``import reports``
stays light for commands that only read the store).
"""

from __future__ import annotations

import io
import math
import re
from collections.abc import Sequence
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from nhstab.layout import CHAINED_NAMES

if TYPE_CHECKING:
    from matplotlib.figure import Figure

STATE_CHANNELS = CHAINED_NAMES
#: trajectory channels of the per-group bands (``norm_inf`` is ‖x‖∞, notes §6)
BAND_CHANNELS = ("norm_inf", "v1", "v2")
#: the bands' quantiles, by the column suffix that holds each
BAND_QUANTILES = {"q10": 0.1, "q50": 0.5, "q90": 0.9}


@lru_cache(maxsize=1)
def mpl():
    """matplotlib, imported on first use."""
    import matplotlib
    import matplotlib.figure
    import matplotlib.ticker

    return matplotlib


_SUB = str.maketrans("0123456789", "₀₁₂₃₄₅₆₇₈₉")
LINESTYLES = ("-", "--", ":", "-.")
COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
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

WIDTH = 7.2  # inches: a laptop column and an A4 page both fit it


def grid_figure(nrows: int, ncols: int, *, height: float | None = None, width: float = WIDTH,
                sharex: bool = False, sharey: bool = False, base: float = 0.4,
                per_row: float = 2.1):
    """A figure of ``nrows`` x ``ncols`` axes, ``base + per_row * nrows`` inches high unless
    ``height`` is given."""
    fig = new_figure(width, height if height is not None else base + per_row * nrows)
    axs = fig.subplots(nrows, ncols, sharex=sharex, sharey=sharey, squeeze=False).ravel()
    for ax in axs:  # few ticks: tick artists are most of matplotlib's rendering time
        ax.xaxis.set_major_locator(mpl().ticker.MaxNLocator(4))
        ax.yaxis.set_major_locator(mpl().ticker.MaxNLocator(4))
    return fig, axs


def panel_grid(n: int, ncols: int = 3, **kw):
    """``n`` panels, at most ``ncols`` a row (:func:`grid_figure`'s keywords): the figure and
    the ``n`` axes, the grid's axes after them hidden."""
    ncols = max(1, min(n, ncols))
    fig, axs = grid_figure(math.ceil(n / ncols), ncols, **kw)
    for ax in axs[n:]:
        ax.set_visible(False)
    return fig, axs[:n]


def line_styles(n: int) -> list[dict]:
    """Line properties of ``n`` runs: ten colours, then the next line style."""
    return [dict(color=COLORS[i % len(COLORS)], ls=LINESTYLES[i // len(COLORS) % 4])
            for i in range(n)]


def new_figure(width: float, height: float) -> Figure:
    fig = mpl().figure.Figure(figsize=(width, height), layout="constrained")
    fig.get_layout_engine().set(w_pad=0.06, h_pad=0.05)  # inches; room for edge glyphs
    return fig


def style():
    """The figures' rc settings, as a context manager: build a figure inside it."""
    return mpl().rc_context(_RC)


def to_svg(fig: Figure) -> str:
    """A figure (built inside :func:`style`) as a deterministic standalone SVG document: fixed
    hash salt for element ids, no date."""
    buf = io.StringIO()
    with style():
        fig.savefig(buf, format="svg", metadata={"Date": None})
    return buf.getvalue()


def channel_label(ch: str) -> str:
    """``x1`` -> ``x₁``, ``d2_hat`` -> ``d̂₂`` (unicode, no mathtext: cheaper and deterministic)."""
    if ch.endswith("_hat"):
        base = ch[:-4]
        return base[0] + "\u0302" + base[1:].translate(_SUB)
    if ch == "norm_inf":
        return "‖x‖∞"
    if m := re.fullmatch(r"([a-zA-Z]+)(\d+)", ch):
        return m.group(1) + m.group(2).translate(_SUB)
    return {"theta": "θ", "dtheta": "θ'", "dx": "x'", "dy": "y'", "force_x": "force along x",
            "force_y": "force along y"}.get(ch, ch)


#: each channel's unit (the chained state's positions and velocities from its layout)
UNITS = {
    **dict.fromkeys((*CHAINED_NAMES[::2], "s1", "s2", "s3"), "chained units"),
    **dict.fromkeys(CHAINED_NAMES[1::2], "chained units/s"),
    **dict.fromkeys(("v1", "v2", "w", "d1", "d2", "d3"), "chained units/s²"),
    "norm_inf": "log scale",
    **dict.fromkeys(("x", "y", "q1", "q2"), "m"), **dict.fromkeys(("theta", "q3"), "rad"),
    **dict.fromkeys(("dx", "dy", "dq1", "dq2"), "m/s"), "dtheta": "rad/s", "dq3": "rad/s",
    **dict.fromkeys(("f_x", "f_y", "F_x", "F_y", "force_x", "force_y"), "N"),
}


def channel_ylabel(ch: str) -> str:
    unit = UNITS.get(ch.removesuffix("_hat"))
    return f"{channel_label(ch)} ({unit})" if unit else channel_label(ch)


def decimate(t: np.ndarray, y: np.ndarray, max_points: int) -> tuple[np.ndarray, np.ndarray]:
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


def has_channel(traj: pd.DataFrame, ch: str) -> bool:
    if ch in FORCE_ALIASES:
        return any(has_channel(traj, c) for c in FORCE_ALIASES[ch])
    return ch in traj.columns and bool(np.isfinite(traj[ch].to_numpy(dtype=float)).any())


def norm_inf(traj: pd.DataFrame) -> np.ndarray:
    """‖x(t)‖∞ over the six chained states (the quantity settling is defined on, notes §6)."""
    return np.abs(traj[list(STATE_CHANNELS)].to_numpy(dtype=float)).max(axis=1)


#: plant-independent names of the force channels (free link f_x/f_y, PPR F_x/F_y)
FORCE_ALIASES = {"force_x": ("f_x", "F_x"), "force_y": ("f_y", "F_y")}


def series(traj: pd.DataFrame, ch: str) -> np.ndarray:
    if ch == "norm_inf":
        return norm_inf(traj)
    for name in FORCE_ALIASES.get(ch, ()):
        if name in traj.columns:
            return traj[name].to_numpy(dtype=float)
    return traj[ch].to_numpy(dtype=float)


def same_curves(a: pd.DataFrame, b: pd.DataFrame, channels: Sequence[str]) -> bool:
    """Two runs' curves of ``channels`` agree to drawing precision: on the same time samples,
    within 1e-4 of the larger peak (a hundredth of a pixel of a 150 px panel; ‖x‖∞, on its log
    axis, within 1e-4 of its value). A channel one run draws and the other does not differs.
    Compared on every stored sample, so the thinned lines as drawn coincide too."""
    if len(a) != len(b) or not np.array_equal(a["t"].to_numpy(), b["t"].to_numpy()):
        return False
    for ch in channels:
        has_a, has_b = (ch == "norm_inf" or has_channel(x, ch) for x in (a, b))
        if has_a != has_b:
            return False
        if not has_a:
            continue
        ya, yb = series(a, ch), series(b, ch)
        peak = np.abs(np.concatenate([ya, yb]))
        scale = max(1.0, float(np.nanmax(peak)) if np.isfinite(peak).any() else 1.0)
        log = ch == "norm_inf"
        if not np.allclose(ya, yb, rtol=1e-4 if log else 0.0, atol=(1e-9 if log else 1e-4) * scale,
                           equal_nan=True):
            return False
    return True


def coinciding(runs: Sequence[tuple[str, pd.DataFrame]], channels: Sequence[str]) -> dict:
    """``{label: earlier label}`` of each run whose curves are an earlier run's (drawn later,
    it hides them): the first such earlier run, by :func:`same_curves` on ``channels``."""
    out = {}
    for k, (lab, traj) in enumerate(runs):
        same = next((a for a, tr in runs[:k] if same_curves(tr, traj, channels)), None)
        if same is not None:
            out[lab] = out.get(same, same)
    return out


def plot_channel(ax, traj: pd.DataFrame, ch: str, max_points: int, **kw) -> None:
    t, y = decimate(traj["t"].to_numpy(dtype=float), series(traj, ch), max_points)
    if ch == "norm_inf":
        y = np.where(y > 0, y, np.nan)  # log axis
    ax.plot(t, y, **kw)


def finish(axs, fig: Figure) -> str:
    # time label under each column's lowest used panel (a hidden panel may sit below one)
    n = len(axs)
    for ax in axs:
        ss = ax.get_subplotspec()
        if ss.num1 + ss.get_gridspec().ncols >= n:
            ax.set_xlabel("t (s)")
    return to_svg(fig)


_SUP = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def tick_text(v: float, _pos=None) -> str:
    """Tick label without mathtext (matplotlib's log formatter parses TeX for every label,
    which was half the cost of a log-scale figure): 10⁻², 0.5, 100, −10³."""
    if v == 0 or not math.isfinite(v):
        return "0" if v == 0 else ""
    e = math.log10(abs(v))
    if abs(e - round(e)) < 1e-9 and abs(round(e)) >= 3:
        return ("−" if v < 0 else "") + "10" + str(int(round(e))).translate(_SUP)
    return f"{v:g}".replace("-", "−")


def log_axis(ax, kind: str, **kw) -> None:
    # no minor ticks: each is a full Tick artist, and a log axis over ten decades has ~80
    ax.set_yscale(kind, **kw)
    if kind == "log":
        ax.yaxis.set_major_locator(mpl().ticker.LogLocator(numticks=6))
    ax.yaxis.set_minor_locator(mpl().ticker.NullLocator())
    ax.yaxis.set_major_formatter(mpl().ticker.FuncFormatter(tick_text))


def axes_title(ax, text: str) -> None:
    # an explicit y turns off matplotlib's automatic title placement, which measures every
    # tick label of the axes (a fifth of a figure's rendering time); y = 1 is where it ends up
    ax.set_title(text, y=1.0)


def panel_letter(i: int) -> str:
    return f"({chr(ord('a') + i)})"


def padded_range(a, share: float = 0.05, least: float = 0.5) -> tuple[float, float]:
    """The finite values' range widened by ``share`` of it on each side (``least`` when every
    value is the same); (-1, 1) without a finite value."""
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if not len(a):
        return (-1.0, 1.0)
    pad = share * (a.max() - a.min()) or least
    return (float(a.min() - pad), float(a.max() + pad))


def legend_below(fig: Figure, axs, max_cols: int | None = None, **kw) -> None:
    """One legend for the panels ``axs``, below them (outside every axes: it covers no curve,
    band or point); each label once, in the order first drawn; as many columns as fit
    (:func:`legend_cols`), at most ``max_cols``. ``kw``: further ``Figure.legend`` keywords."""
    seen: dict[str, object] = {}
    for ax in axs:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            seen.setdefault(lab, h)
    if seen:
        ncols = min(len(seen), max_cols) if max_cols else legend_cols(list(seen))
        fig.legend(list(seen.values()), list(seen), loc="outside lower center", ncols=ncols, **kw)


def legend_cols(labels: Sequence[str], width_chars: int = 120) -> int:
    """Legend columns that fit the figure's width (~120 characters of 7 pt text)."""
    longest = max((len(lab) for lab in labels), default=1)
    return max(1, min(len(labels), width_chars // (longest + 8)))
