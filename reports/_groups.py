"""A sweep's runs split into groups (issue 16): the comparison table, the figures by group,
the runs' download and the paged per-run table, shared by the sweep report and the side-by-side
comparison (:mod:`reports.sweep_report`)."""

from __future__ import annotations

import base64
import gzip
import io
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pa_csv

from nhstab.vocabulary import IC_NAMES

from . import comparison as C
from . import sweep_figures as S
from . import tables as T
from ._cells import _missing
from .page import Figures, Section

if TYPE_CHECKING:
    from .sweep_report import ReportOptions

_IC_COLUMNS = tuple(f"ic_{name}" for name in IC_NAMES)


def auto_roa(runs: pd.DataFrame) -> tuple[str, str] | None:
    """The two ``ic_*`` columns with the most distinct values (None: fewer than two vary)."""
    cand = sorted(((runs[c].nunique(), -i, c) for i, c in enumerate(_IC_COLUMNS)
                   if c in runs.columns and runs[c].nunique() > 1), reverse=True)
    return (cand[0][2], cand[1][2]) if len(cand) >= 2 else None


@dataclass
class Grouped:
    """One selection split into groups: keys, each run's label, the comparison rows."""

    runs: pd.DataFrame
    keys: list[str]
    labels: pd.Series
    frame: pd.DataFrame

    @property
    def order(self) -> list[str]:
        return list(self.frame["group"])

    def settling(self) -> list[tuple[str, np.ndarray, int]]:
        """Per group: its label, the settling times of its settled runs, its number of runs."""
        ok = (S.outcomes(self.runs) == "settled").to_numpy()
        st = np.where(ok, self.runs["settling_s"].to_numpy(dtype=float), np.nan)
        sel = [(g, (self.labels == g).to_numpy()) for g in self.order]
        return [(g, st[s][np.isfinite(st[s])], int(s.sum())) for g, s in sel]


def within(runs: pd.DataFrame) -> str:
    """``within 10 s``: the horizon the runs' ``settled`` flag refers to (``sim_horizon``,
    else the latest ``t_end``)."""
    col = next((c for c in ("sim_horizon", "t_end") if c in runs.columns), None)
    v = runs[col].to_numpy(dtype=float) if col else np.array([])
    v = v[np.isfinite(v)]
    if not len(v):
        return "within the horizon"
    if col == "sim_horizon" and len(set(v)) > 1:
        return f"within their horizons ({v.min():g} to {v.max():g} s)"
    return f"within {v.max():g} s"


def grouped(runs: pd.DataFrame, opts: ReportOptions) -> Grouped:
    keys = C.group_keys(runs, opts.group_by)
    return Grouped(runs, keys, C.group_labels(runs, keys), C.comparison_frame(runs, keys))


def pct(v: float) -> str:
    return "—" if not np.isfinite(v) else f"{100 * v:.1f}%"


#: comparison-table columns after the group keys: (frame column, header)
_COMPARISON_COLUMNS = (
    ("n", "n"), ("settled", "settled"), ("success_rate", "success rate"),
    ("ci", "95% interval"), ("settling_median", "settling median (s)"),
    ("settling_iqr", "settling IQR (s)"), ("settling_p95", "settling p95 (s)"),
)


def comparison_columns() -> tuple[tuple[str, str], ...]:
    """(frame column, header) of the comparison table after the group keys: its counts and
    settling statistics, then each declared per-group metric
    (:func:`reports.comparison.group_metrics`)."""
    return (*_COMPARISON_COLUMNS, *((f"{c}_{stat}", h) for c, stat, h in C.group_metrics()))


def _comparison_table(frame: pd.DataFrame, keys: Sequence[str], *,
                      highlight: Mapping[tuple[str, str], str] | None = None) -> T.Table:
    """The comparison table's cells: group keys, counts, success rate with its interval,
    settling statistics, per-run peaks (columns that are NaN for every group left out; an
    outcome other than settled / not settled shown when some run had it)."""
    cols = [(k, T.label(k)) for k in keys] if keys else [("group", "group")]
    for name, head in comparison_columns():
        if name == "ci" or name in frame.columns and frame[name].notna().any():
            cols.append((name, head))
        if name == "settled":  # every outcome is a column of the frame
            cols += [(o, o) for o in S.OUTCOMES[1:] if o == "not settled" or frame[o].sum() > 0]
    rows = []
    hl = highlight or {}
    for _, r in frame.iterrows():
        cells = []
        for name, _head in cols:
            if name == "success_rate":
                c = T.Cell(pct(r[name]), repr(float(r[name])), "num")
            elif name == "ci":
                c = T.Cell(f"{pct(r['ci_low'])} – {pct(r['ci_high'])}",
                           repr(float(r["ci_low"])), "num")
            elif name.startswith("settling_") and not np.isfinite(r[name]):
                c = T.Cell("none settled", "", "ns")
            else:
                c = T.cell(name, r[name])
            if cls := hl.get((str(r["group"]), name)):
                c = T.Cell(c.text, c.value, f"{c.cls} {cls}".strip())
            cells.append(c)
        rows.append(tuple(cells))
    numeric = tuple(n not in (*keys, "group") for n, _ in cols)
    return T.Table(tuple(n for n, _ in cols), tuple(h for _, h in cols), tuple(rows), numeric)


def group_sections(g: Grouped, store, opts: ReportOptions, figs: Figures, *,
                    suffix: str = "", xlim=None, roa_lims=None) -> list[Section]:
    """Figures of a grouped selection: settling ECDFs, success rates with intervals, region
    of attraction per group, and (where trajectories are stored) bands per group."""
    by = ", ".join(g.keys) if g.keys else "nothing (one group of all runs)"
    sec = Section(f"groups{suffix}", "Figures by group",
                  note=f"Runs grouped by {by}; every figure shows each group on its own, on"
                  " shared axes, in the colours of the comparison table's order. A run that"
                  " did not settle has no settling time: it keeps its group's curve below"
                  " 100%, never as a number.")
    figs.add(sec, S.settling_ecdf(g.settling(), xlim=xlim), "Share of each group's runs settled"
             " by time t (settling time as in technical notes §6); each curve ends at the"
             " group's success rate.")
    figs.add(sec, S.success_interval_figure(g.frame), "Success rate per group with its exact"
             " (Clopper–Pearson) 95% interval.")
    axes = opts.roa_axes or auto_roa(g.runs)
    if axes is not None:
        for a in axes:
            if a not in g.runs.columns:
                raise ValueError(f"report option roa_axes: no column {a!r} in the runs")
        figs.add(sec, S.roa_panels(g.runs, g.labels, *axes, order=g.order, lims=roa_lims),
                 f"Runs that settled {within(g.runs)}, per group, by their initial {axes[0]} and"
                 f" {axes[1]} (thesis notation [x, y, θ, x', y', θ']; the other coordinates may"
                 " vary too), one panel per group on the same axes. Not a measured region of"
                 " attraction: a run that had not settled when the horizon ended may still"
                 " converge.")
    else:
        sec.skipped.append("settled by initial condition: fewer than two initial-condition"
                           " coordinates vary.")
    bands = C.trajectory_bands(store, g.runs, g.labels, max_points=opts.max_points)
    if not bands.empty:
        figs.add(sec, S.band_figure(bands, order=g.order), "Median (line) and 10–90% band of ‖x‖∞"
                 " (log scale) and of the inputs v₁, v₂ per group against time, over the group's"
                 " runs with a stored trajectory (quantiles computed by DuckDB in the store; a"
                 " run that stopped early counts up to its last sample).")
    else:
        sec.skipped.append("bands of ‖x‖∞ and of the inputs: no run of the selection has a"
                           " stored trajectory (sim.store_trajectory=false).")
    return [sec]


def sweep_context(g: Grouped, name: str, opts: ReportOptions, *, highlight=None,
                  suffix: str = "") -> dict:
    """Template context of one grouped selection: comparison table, group keys, the other
    keys one could group by, the runs' download and the paged per-run table."""
    keys, config = T.summary_keys(g.runs), set(T.config_columns(g.runs))
    fixed = C.per_group_constants(g.runs, g.keys, [k for k in keys if k in config])
    keys = [k for k in keys if k not in fixed]
    return {"comparison": _comparison_table(g.frame, g.keys, highlight=highlight),
            "group_keys": g.keys, "other_keys": C.other_group_keys(g.runs, g.keys),
            "n_groups": len(g.frame), "group_config": _group_config(g, fixed),
            "download": runs_download(g.runs, keys, slug(name) + "-runs"),
            "paged": _paged_table(g.runs, keys), "page_size": opts.page_size,
            "suffix": suffix}


def _group_config(g: Grouped, columns: Sequence[str]) -> list[tuple[str, str]]:
    """Per group, the configuration that follows from it (one value in the group; missing
    values left out): ``[(group, "k1 = 1; k2 = 2.1"), ...]``."""
    out = []
    for lab in g.order:
        rows = g.runs.loc[(g.labels == lab).to_numpy()]
        parts = [f"{c} = {T.format_value(c, rows[c].iloc[0])}" for c in columns
                 if len(rows) and not _missing(rows[c].iloc[0])]
        if parts:
            out.append((lab, "; ".join(parts)))
    return out


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", str(text)).strip("-").lower()[:60] or "runs"


def runs_download(runs: pd.DataFrame, keys: Sequence[str], name: str) -> dict:
    """The selection's runs table (the per-run table's columns and ``settled``) as gzip CSV in
    a data URI: embedded once, the download link and the paged table's source.

    Floats are written at full precision (the shortest text that reads back exactly),
    ``inf`` as ``inf`` (a run that did not settle), NaN and missing values as empty fields,
    booleans as ``true``/``false``. Gzip with mtime 0: the same runs give the same bytes.
    """
    cols = list(dict.fromkeys([*keys, *(["settled"] if "settled" in runs.columns else [])]))
    df = runs[cols].copy()
    for c in df.columns:
        if df[c].dtype == object:  # mixed Python values: one text column Arrow can write
            df[c] = df[c].map(_csv_text).astype("string")
    buf = io.BytesIO()  # Arrow's writer: shortest round-trip floats, ~10x pandas' to_csv
    pa_csv.write_csv(pa.Table.from_pandas(df, preserve_index=False), buf,
                     pa_csv.WriteOptions(quoting_style="needed"))
    data = gzip.compress(buf.getvalue(), compresslevel=6, mtime=0)
    return {"href": "data:application/gzip;base64," + base64.b64encode(data).decode("ascii"),
            "filename": f"{name}.csv.gz", "bytes": len(data), "rows": len(df)}


def _csv_text(v) -> str | None:
    """A value of a mixed (object) column as CSV text: lists and dicts as JSON, booleans as
    ``true``/``false`` like Arrow's bool columns, numbers exactly, missing as empty."""
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, list | dict):
        return json.dumps(v)
    if _missing(v):
        return None
    if isinstance(v, bool | np.bool_):
        return "true" if v else "false"
    if isinstance(v, float | np.floating):
        return repr(float(v))
    return str(v)


def _paged_table(runs: pd.DataFrame, keys: Sequence[str]) -> dict:
    """Header of a per-run table that the page fills, sorts, filters and pages from its
    embedded download (``paged.js.j2``)."""
    return {"columns": list(keys), "labels": [T.label(k) for k in keys],
            "numeric": [T.numeric_column(runs, k) for k in keys],
            "settling": [T.is_settling(k) for k in keys], "n": len(runs)}


def constant_config(runs: pd.DataFrame) -> list[tuple[str, str]]:
    """``(column, value)`` of each configuration column with one value in every run."""
    vary = set(T.varying_columns(runs))
    return [(c, T.format_value(c, runs[c].iloc[0])) for c in T.config_columns(runs)
            if c not in vary and c != "run_id" and not _missing(runs[c].iloc[0])]
