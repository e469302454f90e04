"""Self-contained HTML reports of stored runs (issue 5): comparison and reproduction.

A report is one file: inline SVG figures (:mod:`reports.figures`), inline CSS, a tiny inline
script that sorts tables, and nothing else: no request to the network or to any other file.
Templates are Jinja2 with autoescape on, so config values and run names are escaped. Reports
read the store (``Store.load_runs``, ``Store.load_trajectory``, ``Store.sweep_run_ids``) and
never simulate.

Which figures a comparison report shows depends on what the runs have
(:class:`ReportOptions` holds the thresholds):

* fewer runs than ``sweep_threshold``: overlays of all runs on shared axes (‖x‖∞, positions,
  inputs; surfaces when a run has them; disturbance estimates when a run has them), and, for a
  selection of at most ``detail_runs`` runs, the thesis-style figures of each run (positions and
  velocities, inputs and forces, sliding surfaces for sliding-mode laws, disturbance against
  estimate, and the arm's motion at ``physical`` fidelity);
* ``sweep_threshold`` runs or more: sweep statistics from the runs table alone (settling-time
  histogram with the other outcomes counted beside it, success rate by group, and a
  region-of-attraction scatter over two initial-condition coordinates).
"""

from __future__ import annotations

import base64
import gzip
import io
import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from functools import lru_cache
from pathlib import Path
from typing import Any

import jinja2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pa_csv
from markupsafe import Markup

import nhstab

from . import comparison as C
from . import figures as F
from .figure_cache import FigureCache
from .reproduction import ADDED_LAWS, KEY_COLUMNS, SAME_IC, robustness_lines, summary_lines
from .tables import (
    SETTLING_COLUMNS,
    Cell,
    Table,
    cell,
    config_columns,
    format_value,
    frame_table,
    label,
    summary_keys,
    summary_table,
    varying_columns,
)

__all__ = ["build_report", "build_compare_report", "build_reproduction_report", "select_runs",
           "ReportOptions", "inline_svg", "render_provenance", "provenance_groups"]

#: provenance columns of a run, shown in the report when the store has them
_RUN_PROVENANCE = ("nhstab_version", "version", "source_hash", "git_sha", "git_dirty",
                   "experiment_hash")
_IC_COLUMNS = ("ic_x", "ic_y", "ic_theta", "ic_dx", "ic_dy", "ic_dtheta")
_GROUP_PREFERENCE = ("controller", "fidelity", "plant", "case", "adaptation", "ic_mapping",
                     "switch", "method", "control")


# --------------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReportOptions:
    """What a comparison report shows; pass as a mapping ``options={"sweep_threshold": 50}``.

    Attributes
    ----------
    sweep_threshold : int
        From this many runs on, the report shows sweep statistics instead of trajectories
        (default 12).
    detail_runs : int
        Per-run thesis-style figures when the selection has at most this many runs (default 2).
    max_points : int
        Samples kept per plotted line (min/max per bucket; default 600).
    arm_instants : int
        Instants drawn in the arm sketch (default 5).
    histogram_bins : int
        Bins of the settling-time histogram (default 20).
    group_by : sequence of str, str or None
        Columns the sweep statistics group the runs by (``"controller,fidelity"`` or a list;
        ``[]``: one group of all runs). Default: the keys the selection varies other than
        initial conditions and seeds (:func:`reports.comparison.group_keys`).
    roa_axes : (str, str) or None
        Two columns for the region-of-attraction panels (default: the two ``ic_*`` columns
        with the most distinct values).
    page_size : int
        Rows per page of a sweep's per-run table (default 50).
    """

    sweep_threshold: int = 12
    detail_runs: int = 2
    max_points: int = 600
    arm_instants: int = 5
    histogram_bins: int = 20
    group_by: tuple[str, ...] | None = None
    roa_axes: tuple[str, str] | None = None
    page_size: int = 50

    @classmethod
    def from_mapping(cls, options: Mapping | ReportOptions | None) -> ReportOptions:
        """Validate a plain mapping of options (unknown keys and bad values are errors)."""
        if options is None:
            return cls()
        if isinstance(options, ReportOptions):
            return options
        if not isinstance(options, Mapping):
            raise ValueError(f"report options must be a mapping, got {options!r}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"unknown report option(s) {', '.join(unknown)}"
                             f" (known: {', '.join(sorted(known))})")
        kw = dict(options)
        for key in ("sweep_threshold", "detail_runs", "max_points", "arm_instants",
                    "histogram_bins", "page_size"):
            if key in kw:
                v = kw[key]
                if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
                    raise ValueError(f"report option {key} must be an integer >= 0, got {v!r}")
                kw[key] = int(v)
        if kw.get("group_by") is not None:
            kw["group_by"] = _group_by(kw["group_by"])
        if kw.get("page_size", 1) < 1:
            raise ValueError(f"report option page_size must be >= 1, got {kw['page_size']!r}")
        if kw.get("roa_axes") is not None:
            ax = kw["roa_axes"]
            if (isinstance(ax, str) or not isinstance(ax, Sequence) or len(ax) != 2
                    or not all(isinstance(a, str) for a in ax)):
                raise ValueError(f"report option roa_axes must be two column names, got {ax!r}")
            kw["roa_axes"] = (ax[0], ax[1])
        return cls(**kw)


def _group_by(v) -> tuple[str, ...]:
    """``"controller, fidelity"`` or ``["controller", "fidelity"]`` -> a tuple of names."""
    if isinstance(v, str):
        return tuple(p.strip() for p in v.split(",") if p.strip())
    if isinstance(v, Sequence) and all(isinstance(p, str) and p.strip() for p in v):
        return tuple(p.strip() for p in v)
    raise ValueError(f"report option group_by must be column names (a list, or one string"
                     f" separated by commas), got {v!r}")


# --------------------------------------------------------------------------------------------
# Selection and loading
# --------------------------------------------------------------------------------------------
def _load_runs(store, run_ids: Sequence[str]) -> pd.DataFrame:
    """Rows of ``store.load_runs`` for ``run_ids``, in that order; unknown ids are an error."""
    run_ids = list(dict.fromkeys(str(r) for r in run_ids))
    if not run_ids:
        raise ValueError("no runs selected (the selection is empty)")
    runs = store.load_runs(run_ids=run_ids)
    runs = runs.drop_duplicates("run_id", keep="last").set_index("run_id", drop=False)
    missing = [r for r in run_ids if r not in runs.index]
    if missing:
        raise ValueError(f"run id(s) not in the store: {', '.join(missing[:10])}"
                         + (f" and {len(missing) - 10} more" if len(missing) > 10 else ""))
    return runs.loc[run_ids].reset_index(drop=True)


def _ordered(runs: pd.DataFrame) -> pd.DataFrame:
    """Runs sorted by case, law, fidelity (thesis, chained, physical), mapping, adaptation, id."""
    fid = {f: i for i, f in enumerate(nhstab.FIDELITIES)}
    keys = pd.DataFrame({
        "case": runs["case"].fillna("").astype(str) if "case" in runs else "",
        "added": runs["controller"].isin(ADDED_LAWS) if "controller" in runs else False,
        "controller": runs["controller"].fillna("").astype(str) if "controller" in runs else "",
        "fidelity": runs["fidelity"].map(fid).fillna(9) if "fidelity" in runs else 0,
        "ic_mapping": runs["ic_mapping"].fillna("").astype(str) if "ic_mapping" in runs else "",
        "adaptation": runs["adaptation"].fillna("").astype(str) if "adaptation" in runs else "",
        "run_id": runs["run_id"].astype(str),
    }, index=runs.index)
    order = keys.sort_values(list(keys.columns), kind="stable").index
    return runs.loc[order]


_ORDER_COLUMNS = ("run_id", "case", "controller", "fidelity", "ic_mapping", "adaptation")


def _order_columns(store, where: str | None) -> pd.DataFrame:
    """The runs meeting ``where``, with only the columns :func:`_ordered` sorts by (a sweep of
    10,000 runs has ~100 columns; reading them all cost more than the rest of the selection)."""
    have = set(store.query("SELECT * FROM runs LIMIT 0").columns)
    cols = ", ".join(f'"{c}"' for c in _ORDER_COLUMNS if c in have)
    cond = f" WHERE ({where})" if where else ""
    return store.query(f"SELECT {cols} FROM runs{cond} ORDER BY run_id")


def select_runs(store, *, sweep: str | None = None, where: str | None = None,
                run_ids: Sequence[str] | None = None) -> list[str]:
    """Run ids of a selection: a sweep, an SQL condition on the ``runs`` view, explicit ids.

    Criteria combine (a run must meet all that are given); none selects every stored run.

    Parameters
    ----------
    store : nhstab.store.Store
        The results store.
    sweep : str, optional
        A sweep id (``store.sweep_run_ids``); its order is kept.
    where : str, optional
        SQL condition on the ``runs`` view, e.g. ``"fidelity = 'physical' AND settled"``.
    run_ids : sequence of str, optional
        Explicit ids; their order is kept. An id not in the store is an error.

    Returns
    -------
    list of str
        The selected ids (order: ``run_ids``, else the sweep's, else by case, law, fidelity,
        IC mapping, adaptation and run id).

    Raises
    ------
    ValueError
        If an explicit id is not stored.
    """
    runs = _order_columns(store, where)
    ids = list(dict.fromkeys(_ordered(runs)["run_id"].astype(str)))
    if sweep is not None:
        allowed = set(ids)
        ids = [r for r in dict.fromkeys(map(str, store.sweep_run_ids(sweep))) if r in allowed]
    if run_ids is not None:
        run_ids = list(dict.fromkeys(map(str, run_ids)))
        if where is None and sweep is None:
            missing = [r for r in run_ids if r not in set(ids)]
            if missing:
                raise ValueError(f"run id(s) not in the store: {', '.join(missing[:10])}")
        allowed = set(ids)
        ids = [r for r in run_ids if r in allowed]
    return ids


def _trajectory(store, run_id: str) -> pd.DataFrame | None:
    try:
        traj = store.load_trajectory(run_id)
    except (KeyError, LookupError, FileNotFoundError):
        return None
    if traj is None or len(traj) == 0 or "t" not in traj.columns:
        return None
    return traj.sort_values("t", kind="stable").reset_index(drop=True)


# --------------------------------------------------------------------------------------------
# Provenance
# --------------------------------------------------------------------------------------------
def _git_sha() -> str:
    """HEAD of the checkout holding nhstab (``+dirty`` with tracked changes)."""
    from nhstab._provenance import git_revision

    sha, dirty = git_revision()
    return sha + ("+dirty" if dirty else "") if sha else "unknown (not a git checkout)"


def provenance_groups(runs: pd.DataFrame) -> Table:
    """Each distinct stored provenance (version, source hash, git SHA, dirty flag) of the
    runs with its run count, most runs first (the per-run ids are in the runs table)."""
    cols = [c for c in _RUN_PROVENANCE if c in runs.columns and c != "experiment_hash"]
    if not cols:
        df = pd.DataFrame({"runs": [len(runs)]})
    else:
        keyed = runs[cols].astype(object).where(runs[cols].notna(), "—").astype(str)
        df = (keyed.groupby(cols, sort=True, dropna=False).size().rename("runs")
              .reset_index().sort_values("runs", ascending=False, kind="stable"))
    keys = [*cols, "runs"]
    return frame_table(df.reset_index(drop=True), keys, labels=[label(k) for k in keys])


def render_provenance(command: str, runs: pd.DataFrame, *, sweep_id: str | None = None,
                      extra: Sequence[str] = (), grouped: bool = False) -> dict[str, Any]:
    """The provenance block: package version, source hash, git SHA, command, runs' ids.

    Parameters
    ----------
    command : str
        The command line that made the report.
    runs : pandas.DataFrame
        The selected runs; their ids and stored provenance columns are listed.
    sweep_id : str, optional
        The sweep the runs come from.
    extra : sequence of str
        Further columns to list beside each id (e.g. case, fidelity).
    grouped : bool
        List each distinct stored provenance once with its run count
        (:func:`provenance_groups`) instead of one row per run.

    Returns
    -------
    dict
        Template context.
    """
    out = {
        "nhstab_version": nhstab.__version__,
        "source_hash": nhstab.source_hash(),
        "git_sha": _git_sha(),
        "command": command,
        "sweep_id": sweep_id,
        "n_runs": len(runs),
    }
    if grouped:
        return {**out, "runs": provenance_groups(runs),
                "caption": "Code that produced the runs: each distinct stored provenance and"
                " its number of runs",
                "note": "The code the runs were stored with, each distinct version, source hash"
                " and git SHA once with its number of runs (each run's id is in the runs table"
                " and its download):"}
    cols = [c for c in extra if c in runs.columns]
    cols += [c for c in _RUN_PROVENANCE if c in runs.columns and c not in cols]
    keys = ["run_id", *cols]
    return {**out, "runs": frame_table(runs, keys, labels=[label(k) for k in keys]),
            "caption": "Stored runs and their provenance",
            "note": "Each run's id and the code that produced it, as stored with the run:"}


# --------------------------------------------------------------------------------------------
# SVG inlining
# --------------------------------------------------------------------------------------------
_ROOT_SVG = re.compile(r"<svg\b[^>]*>")


def inline_svg(svg: str, prefix: str, *, label: str = "") -> Markup:
    """A standalone matplotlib SVG made safe to inline in an HTML page.

    Drops the XML prolog, DOCTYPE, metadata, comments and namespace declarations (the HTML
    parser knows SVG; the namespace URIs would be the page's only ``http://`` strings), drops
    the global ``<style>`` (the page's CSS scopes it to figures), prefixes every element id with
    ``prefix`` so several figures never share one, and keeps the size and ``viewBox`` (the
    figure shows at its natural size and shrinks with the page).

    Parameters
    ----------
    svg : str
        Output of a :mod:`reports.figures` function.
    prefix : str
        Unique per figure on the page (``[A-Za-z][A-Za-z0-9-]*``).
    label : str
        Accessible name of the figure (escaped).

    Returns
    -------
    markupsafe.Markup
    """
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9-]*", prefix):
        raise ValueError(f"inline_svg: bad id prefix {prefix!r}")
    start = svg.find("<svg")
    if start < 0:
        raise ValueError("inline_svg: not an SVG document")
    s = svg[start:]
    s = re.sub(r"<metadata>.*?</metadata>\s*", "", s, flags=re.S)
    s = re.sub(r"<!--.*?-->\s*", "", s, flags=re.S)
    s = re.sub(r"<style[^>]*>.*?</style>\s*", "", s, flags=re.S)
    s = re.sub(r"<defs>\s*</defs>\s*", "", s)
    root = _ROOT_SVG.match(s)
    if root is None:  # pragma: no cover - find() above found it
        raise ValueError("inline_svg: not an SVG document")
    attrs = ""
    for name in ("width", "height", "viewBox"):
        m = re.search(rf'\s{name}="([^"]+)"', root.group(0))
        if m:
            attrs += f' {name}="{m.group(1)}"'
    w = re.search(r'\swidth="([\d.]+)pt"', root.group(0))
    if w:  # shown at 1.25x its natural size (8 pt text reads as 10 pt), shrinking with the page
        attrs += f' style="width: {float(w.group(1)) * 4 / 3 * 1.25:.0f}px"'
    aria = str(Markup.escape(label))
    s = f'<svg{attrs} role="img" aria-label="{aria}">' + s[root.end():]
    s = re.sub(r'\bid="([^"]+)"', lambda m: f'id="{prefix}-{m.group(1)}"', s)
    s = re.sub(r'((?:xlink:)?href)="#([^"]+)"', lambda m: f'{m.group(1)}="#{prefix}-{m.group(2)}"',
               s)
    s = re.sub(r"url\(#([^)]+)\)", lambda m: f"url(#{prefix}-{m.group(1)})", s)
    return Markup(s.strip())


# --------------------------------------------------------------------------------------------
# Figure plumbing
# --------------------------------------------------------------------------------------------
@dataclass
class _Section:
    id: str
    title: str
    note: str = ""
    figures: list[dict] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)


class _Figures:
    """Numbers figure ids across a page and inlines their SVG."""

    def __init__(self) -> None:
        self.n = 0

    def make(self, svg: str, caption: str, thesis: str | None = None) -> dict:
        self.n += 1
        fid = f"fig{self.n}"
        return {"id": fid, "svg": inline_svg(svg, fid, label=caption), "caption": caption,
                "thesis": thesis}


_LABEL_PREFERENCE = ("case", "controller", "fidelity", "plant", "adaptation", "ic_mapping")


def _run_labels(runs: pd.DataFrame, vary: Sequence[str] | None = None) -> list[str]:
    """A legend label per run: up to three config values that differ within ``runs``.

    Identity columns (case, controller, fidelity, ...) come first; a value the run does not
    have (a gain of another law) is left out of its label.
    """
    vary = list(varying_columns(runs) if vary is None else vary)
    vary = ([c for c in _LABEL_PREFERENCE if c in vary]
            + [c for c in vary if c not in _LABEL_PREFERENCE])
    labels = []
    for _, r in runs.iterrows():
        parts = [f"{c}={format_value(c, r[c])}" for c in vary
                 if not isinstance(r[c], list | dict | np.ndarray) and not pd.isna(r[c])][:3]
        text = ", ".join(parts) if parts else str(r["run_id"])[:10]
        labels.append(text if len(text) <= 70 else text[:67] + "…")
    if len(set(labels)) < len(labels):  # still ambiguous: say which run
        labels = [f"{lab} [{str(r)[:8]}]" for lab, r in zip(labels, runs["run_id"], strict=True)]
    return labels


def _band(row) -> tuple[float, float]:
    """(eps_rel, eps_abs) of the run's settling band, from its stored config (notes §6;
    the simulator's defaults 0.02 and 0.01 when the record has neither)."""
    cfg = _config(row)
    metrics = cfg.get("metrics", {}) if isinstance(cfg.get("metrics"), dict) else {}
    eps_rel = _num(metrics.get("eps_rel", row.get("metrics_eps_rel")), 0.02)
    eps_abs = _num(metrics.get("eps_abs", row.get("metrics_eps_abs")), 0.01)
    return eps_rel, eps_abs


def _num(v, default: float) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return default
    return f if math.isfinite(f) else default


def _config(row) -> dict:
    cfg = row.get("config") if hasattr(row, "get") else None
    if isinstance(cfg, dict):
        return cfg
    if isinstance(cfg, str) and cfg:
        try:
            out = json.loads(cfg)
        except ValueError:
            return {}
        return out if isinstance(out, dict) else {}
    return {}


def _band_of(row, traj: pd.DataFrame) -> float:
    eps_rel, eps_abs = _band(row)
    x0 = float(F.norm_inf(traj.iloc[:1])[0]) if len(traj) else 0.0
    return max(eps_rel * x0, eps_abs)


def _plant_param(row, name: str) -> float | None:
    cfg = _config(row)
    plant = cfg.get("plant") if isinstance(cfg.get("plant"), dict) else {}
    for v in (plant.get(name), plant.get("params", {}).get(name)
              if isinstance(plant.get("params"), dict) else None,
              row.get(f"plant_{name}"), row.get(f"plant.{name}"), row.get(name)):
        f = _num(v, math.nan)
        if math.isfinite(f):
            return f
    return None


def _link_length(row) -> tuple[float, str]:
    """Drawn passive-link length: 2d (free link) or l3 (PPR), from the run's config."""
    plant = str(row.get("plant"))
    if plant == "free_link":
        d = _plant_param(row, "d")
        if d is not None:
            return 2 * d, f"link length 2d = {2 * d:.3g} m"
        d = nhstab.FreeLink().d
        return 2 * d, f"link length 2d = {2 * d:.3g} m (illustrative default; not in the record)"
    l3 = _plant_param(row, "l3")
    if l3 is not None:
        return l3, f"link length l3 = {l3:.3g} m"
    l3 = nhstab.PPR().l3
    return l3, f"link length l3 = {l3:.3g} m (illustrative default; not in the record)"


def _thesis_ref(runs: pd.DataFrame, kind: str) -> str | None:
    if "case" not in runs.columns:
        return None
    refs = [F.THESIS_FIGURES.get(str(c), {}).get(kind) for c in dict.fromkeys(runs["case"])]
    refs = [r for r in refs if r]
    return ", ".join(refs) if refs else None


def _has(traj: pd.DataFrame | None, ch: str) -> bool:
    return traj is not None and ch in traj.columns and bool(
        np.isfinite(traj[ch].to_numpy(dtype=float)).any())


# --------------------------------------------------------------------------------------------
# Comparison report
# --------------------------------------------------------------------------------------------
def _overlay_sections(runs, trajs, opts, figs) -> list[_Section]:
    have = [i for i, tr in enumerate(trajs) if tr is not None]
    sec = _Section("overlays", "Runs overlaid",
                   note="All selected runs on shared axes; the legend names what differs.")
    if len(have) < 2:
        return []
    sub = runs.iloc[have].reset_index(drop=True)
    labs = _run_labels(sub)
    pairs = [(lab, trajs[i]) for lab, i in zip(labs, have, strict=True)]
    bands = [_band_of(sub.iloc[k], trajs[i]) for k, i in enumerate(have)]
    mp = opts.max_points
    sec.figures.append(figs.make(
        F.overlay_figure(pairs, ["norm_inf", "x1", "x3", "x5"], ncols=2, band=bands,
                         max_points=mp),
        "‖x‖∞ (log scale; dotted: each run's settling band) and the positions x₁, x₃, x₅.",
        _thesis_ref(sub, "states")))
    chans = ["v1", "v2"] + (["w"] if any(_has(trajs[i], "w") for i in have) else [])
    sec.figures.append(figs.make(
        F.overlay_figure(pairs, chans, max_points=mp),
        "Control inputs (w: the virtual third input, applied only at thesis fidelity).",
        _thesis_ref(sub, "inputs")))
    surf = [c for c in ("s1", "s2", "s3") if any(_has(trajs[i], c) for i in have)]
    if surf:
        sp = [p for p, i in zip(pairs, have, strict=True) if _has(trajs[i], "s1")]
        sec.figures.append(figs.make(F.overlay_figure(sp, surf, max_points=mp),
                                     "Sliding surfaces of the sliding-mode runs.",
                                     _thesis_ref(sub, "surfaces")))
    fp = [p for p, i in zip(pairs, have, strict=True)
          if any(_has(trajs[i], c) for c in ("f_x", "F_x"))]
    if fp:
        sec.figures.append(figs.make(
            F.overlay_figure(fp, ["force_x", "force_y"], max_points=mp),
            "Actuator forces of the physical-fidelity runs (free link: f_x, f_y on the prismatic"
            " joints; PPR: F_x, F_y at the end effector)."))
    dist = [p for p, i in zip(pairs, have, strict=True) if _has(trajs[i], "d1_hat")]
    if dist and any(_has(tr, "d1") for _, tr in dist):
        sec.figures.append(figs.make(
            F.disturbance_figure(dist, max_points=mp),
            "Injected disturbances (from the first run) and each run's estimate.",
            _thesis_ref(sub, "disturbance")))
    return [sec]


def _detail_sections(runs, trajs, opts, figs) -> list[_Section]:
    out = []
    mp = opts.max_points
    for k, (_, row) in enumerate(runs.iterrows()):
        traj = trajs[k]
        rid = str(row["run_id"])
        name = ", ".join(f"{c} {row[c]}" for c in ("case", "controller", "fidelity")
                         if c in row.index and not pd.isna(row[c]))
        sec = _Section(f"run-{k + 1}", f"Run {k + 1}: {name or rid}",
                       note=f"Run id {rid}; status {row.get('status')}"
                       + (f" ({row.get('message')})" if row.get("message") else "") + ".")
        out.append(sec)
        if traj is None:
            sec.skipped.append("no trajectory is stored for this run (a metrics-only run).")
            continue
        one = runs.iloc[[k]]
        fid = row.get("fidelity")
        sec.figures.append(figs.make(F.states_figure(traj, max_points=mp),
                                     "(a) Positions x₁, x₃, x₅ and (b) velocities x₂, x₄, x₆"
                                     " of the chained state.", _thesis_ref(one, "states")))
        sec.figures.append(figs.make(
            F.inputs_figure(traj, w_applied=(fid == "thesis"), max_points=mp),
            "Control inputs u₁ = v₁, u₂ = v₂ (chained), the virtual input w where the law"
            " computes it, and the actuator forces at physical fidelity.",
            _thesis_ref(one, "inputs")))
        if _has(traj, "s1"):
            sec.figures.append(figs.make(F.surfaces_figure(traj, max_points=mp),
                                         "Sliding surfaces.", _thesis_ref(one, "surfaces")))
        if _has(traj, "d1_hat") and _has(traj, "d1"):
            sec.figures.append(figs.make(
                F.disturbance_figure([(f"{row.get('adaptation', '')}".strip() or "estimate",
                                       traj)], max_points=mp),
                "Injected disturbances d₁, d₂, d₃ and the law's estimates.",
                _thesis_ref(one, "disturbance")))
        plant = str(row.get("plant"))
        coords = nhstab.FreeLink.coord_names if plant == "free_link" else nhstab.PPR.coord_names
        if plant in ("free_link", "ppr") and all(_has(traj, c) for c in coords):
            length, note = _link_length(row)
            sec.figures.append(figs.make(
                F.arm_figure(traj, plant=plant, link_length=length, instants=opts.arm_instants,
                             max_points=mp),
                f"The arm's motion: joint coordinates against time and the arm at"
                f" {opts.arm_instants} instants ({note}; later instants darker)."))
    return out


def _auto_roa(runs: pd.DataFrame) -> tuple[str, str] | None:
    cand = [(runs[c].nunique(), -i, c) for i, c in enumerate(_IC_COLUMNS)
            if c in runs.columns and runs[c].nunique() > 1]
    cand.sort(reverse=True)
    return (cand[0][2], cand[1][2]) if len(cand) >= 2 else None


@dataclass
class _Grouped:
    """One selection split into groups: keys, each run's label, the comparison rows."""

    runs: pd.DataFrame
    keys: list[str]
    labels: pd.Series
    frame: pd.DataFrame

    @property
    def order(self) -> list[str]:
        return list(self.frame["group"])

    def settling(self) -> list[tuple[str, np.ndarray, int]]:
        ok = (F.outcomes(self.runs) == "settled").to_numpy()
        st = self.runs["settling_s"].to_numpy(dtype=float)
        out = []
        for g in self.order:
            sel = (self.labels == g).to_numpy()
            v = st[sel & ok]
            out.append((g, v[np.isfinite(v)], int(sel.sum())))
        return out


def _grouped(runs: pd.DataFrame, opts: ReportOptions) -> _Grouped:
    keys = C.group_keys(runs, opts.group_by)
    return _Grouped(runs, keys, C.group_labels(runs, keys), C.comparison_frame(runs, keys))


def _pct(v: float) -> str:
    return "—" if not np.isfinite(v) else f"{100 * v:.1f}%"


#: comparison-table columns after the group keys: (frame column, header)
_COMPARISON_COLUMNS = (
    ("n", "n"), ("settled", "settled"), ("success_rate", "success rate"),
    ("ci", "95% interval"), ("settling_median", "settling median (s)"),
    ("settling_iqr", "settling IQR (s)"), ("settling_p95", "settling p95 (s)"),
    ("max_abs_theta_deg_median", "max |θ| median (deg)"),
    ("max_abs_theta_deg_max", "max |θ| worst (deg)"), ("peak_v1_median", "peak |v₁| median"),
    ("peak_v2_median", "peak |v₂| median"), ("peak_force_median", "peak force median (N)"),
    ("peak_force_max", "peak force worst (N)"), ("chattering_tv_v2_median", "TV(v₂) median"),
)


def _comparison_table(frame: pd.DataFrame, keys: Sequence[str], *,
                      highlight: Mapping[tuple[str, str], str] | None = None) -> Table:
    """The comparison table's cells: group keys, counts, success rate with its interval,
    settling statistics, per-run peaks (columns that are NaN for every group left out; an
    outcome other than settled / not settled shown when some run had it)."""
    cols = [(k, label(k)) for k in keys] if keys else [("group", "group")]
    for name, head in _COMPARISON_COLUMNS:
        if name == "settled":
            cols.append((name, head))
            cols += [(o, o) for o in F.OUTCOMES[1:] if o in frame and
                     (o == "not settled" or frame[o].sum() > 0)]
            continue
        if name == "ci" or name in frame.columns and frame[name].notna().any():
            cols.append((name, head))
    rows = []
    hl = highlight or {}
    for _, r in frame.iterrows():
        cells = []
        for name, _head in cols:
            if name == "success_rate":
                c = Cell(_pct(r[name]), repr(float(r[name])), "num")
            elif name == "ci":
                c = Cell(f"{_pct(r['ci_low'])} – {_pct(r['ci_high'])}",
                         repr(float(r["ci_low"])), "num")
            elif name.startswith("settling_") and not np.isfinite(r[name]):
                c = Cell("none settled", "", "ns")
            else:
                c = cell(name, r[name])
            cls = hl.get((str(r["group"]), name))
            if cls:
                c = Cell(c.text, c.value, f"{c.cls} {cls}".strip())
            cells.append(c)
        rows.append(tuple(cells))
    numeric = tuple(n not in (*keys, "group") for n, _ in cols)
    return Table(tuple(n for n, _ in cols), tuple(h for _, h in cols), tuple(rows), numeric)


def _group_sections(g: _Grouped, store, opts: ReportOptions, figs: _Figures, *,
                    suffix: str = "", xlim=None, roa_lims=None) -> list[_Section]:
    """Figures of a grouped selection: settling ECDFs, success rates with intervals, region
    of attraction per group, and (where trajectories are stored) bands per group."""
    by = ", ".join(g.keys) if g.keys else "nothing (one group of all runs)"
    sec = _Section(f"groups{suffix}", "Figures by group",
                   note=f"Runs grouped by {by}; every figure shows each group on its own, on"
                   " shared axes, in the colours of the comparison table's order. A run that"
                   " did not settle has no settling time: it keeps its group's curve below"
                   " 100%, never as a number.")
    sec.figures.append(figs.make(F.settling_ecdf(g.settling(), xlim=xlim),
                                 "Share of each group's runs settled by time t (settling time"
                                 " as in technical notes §6); each curve ends at the group's"
                                 " success rate."))
    sec.figures.append(figs.make(F.success_interval_figure(g.frame),
                                 "Success rate per group with its exact (Clopper–Pearson) 95%"
                                 " interval."))
    axes = opts.roa_axes or _auto_roa(g.runs)
    if axes is not None:
        for a in axes:
            if a not in g.runs.columns:
                raise ValueError(f"report option roa_axes: no column {a!r} in the runs")
        sec.figures.append(figs.make(
            F.roa_panels(g.runs, g.labels, *axes, order=g.order, lims=roa_lims),
            f"Region of attraction per group: outcome of each run by its initial {axes[0]}"
            f" and {axes[1]} (thesis notation [x, y, θ, x', y', θ']; the other coordinates"
            " may vary too), one panel per group on the same axes."))
    else:
        sec.skipped.append("region of attraction: fewer than two initial-condition coordinates"
                           " vary.")
    bands = C.trajectory_bands(store, g.runs, g.labels, max_points=opts.max_points)
    if not bands.empty:
        sec.figures.append(figs.make(
            F.band_figure(bands, order=g.order),
            "Median (line) and 10–90% band of ‖x‖∞ (log scale) and of the inputs v₁, v₂ per"
            " group against time, over the group's runs with a stored trajectory (quantiles"
            " computed by DuckDB in the store; a run that stopped early counts up to its last"
            " sample)."))
    else:
        sec.skipped.append("bands of ‖x‖∞ and of the inputs: no run of the selection has a"
                           " stored trajectory (sim.store_trajectory=false).")
    return [sec]


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", str(text)).strip("-").lower()[:60] or "runs"


def _runs_download(runs: pd.DataFrame, keys: Sequence[str], name: str) -> dict:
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
    numeric = [bool(len(runs)) and pd.api.types.is_numeric_dtype(runs[k].dtype)
               and not pd.api.types.is_bool_dtype(runs[k].dtype) for k in keys]
    settling = [k in SETTLING_COLUMNS for k in keys]
    return {"columns": list(keys), "labels": [label(k) for k in keys], "numeric": numeric,
            "settling": settling, "n": len(runs)}


def _constant_config(runs: pd.DataFrame) -> list[tuple[str, str]]:
    vary = set(varying_columns(runs))
    out = []
    for c in config_columns(runs):
        if c in vary or c == "run_id":
            continue
        v = runs[c].iloc[0]
        if isinstance(v, float) and math.isnan(v):
            continue
        if v is None:
            continue
        out.append((c, format_value(c, v)))
    return out


@lru_cache(maxsize=1)
def _env() -> jinja2.Environment:
    return jinja2.Environment(
        loader=jinja2.PackageLoader("reports", "templates"),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
    )


def _write(out_path: str | Path, html: str) -> Path:
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    tmp.write_text(html, encoding="utf-8")
    tmp.replace(out)
    return out


def build_report(store, run_ids: Sequence[str], *, title: str, command: str,
                 out_path: str | Path, sweep_id: str | None = None,
                 options: Mapping | ReportOptions | None = None) -> Path:
    """Write a self-contained comparison report of stored runs.

    Parameters
    ----------
    store : nhstab.store.Store
        The results store the runs are read from (never re-simulated).
    run_ids : sequence of str
        The runs, in display order (see :func:`select_runs`).
    title : str
        Page title (escaped).
    command : str
        The command that made the report, shown in the provenance block.
    out_path : str or pathlib.Path
        The HTML file to write (parent directories are created; written atomically).
    sweep_id : str, optional
        The sweep the runs belong to, for the provenance block.
    options : mapping or ReportOptions, optional
        See :class:`ReportOptions` (e.g. ``{"sweep_threshold": 50, "roa_axes": ["ic_x",
        "ic_theta"]}``).

    Returns
    -------
    pathlib.Path
        ``out_path``.

    Raises
    ------
    ValueError
        If the selection is empty, an id is not stored, or an option is invalid.
    """
    opts = ReportOptions.from_mapping(options)
    runs = _load_runs(store, run_ids)
    figs = _Figures()
    n = len(runs)
    extra = [c for c in ("case",) if c in runs.columns and runs[c].notna().any()]
    ctx: dict[str, Any] = {"title": title, "n_runs": n, "constant": _constant_config(runs),
                           "provenance": render_provenance(command, runs, sweep_id=sweep_id,
                                                           grouped=True)}
    if n >= max(opts.sweep_threshold, 1):
        g = _grouped(runs, opts)
        keys = summary_keys(runs, extra=extra)
        ctx.update(sweep=_sweep_context(g, keys, title, opts),
                   sections=_group_sections(g, store, opts, figs), summary=None)
    else:
        trajs = [_trajectory(store, str(r)) for r in runs["run_id"]]
        sections = _overlay_sections(runs, trajs, opts, figs)
        if n <= opts.detail_runs:
            sections += _detail_sections(runs, trajs, opts, figs)
        ctx.update(sweep=None, sections=sections, summary=summary_table(runs, extra=extra))
    html = _env().get_template("report.html.j2").render(**ctx)
    return _write(out_path, html)


def _sweep_context(g: _Grouped, keys: Sequence[str], name: str, opts: ReportOptions, *,
                   highlight=None, suffix: str = "") -> dict:
    """Template context of one grouped selection: comparison table, group keys, the other
    keys one could group by, the runs' download and the paged per-run table."""
    others = C.other_group_keys(g.runs, g.keys)
    config = set(config_columns(g.runs))
    fixed = C.per_group_constants(g.runs, g.keys, [k for k in keys if k in config])
    keys = [k for k in keys if k not in fixed]
    return {"comparison": _comparison_table(g.frame, g.keys, highlight=highlight),
            "group_keys": g.keys, "other_keys": others, "n_groups": len(g.frame),
            "group_config": _group_config(g, fixed),
            "download": _runs_download(g.runs, keys, _slug(name) + "-runs"),
            "paged": _paged_table(g.runs, keys), "page_size": opts.page_size,
            "suffix": suffix}


def _group_config(g: _Grouped, columns: Sequence[str]) -> list[tuple[str, str]]:
    """Per group, the configuration that follows from it (one value in the group; missing
    values left out): ``[(group, "k1 = 1; k2 = 2.1"), ...]``."""
    out = []
    for lab in g.order:
        rows = g.runs.loc[(g.labels == lab).to_numpy()]
        parts = [f"{c} = {format_value(c, rows[c].iloc[0])}" for c in columns
                 if len(rows) and not _missing(rows[c].iloc[0])]
        if parts:
            out.append((lab, "; ".join(parts)))
    return out


def _missing(v) -> bool:
    if isinstance(v, list | dict | np.ndarray):
        return False
    return v is None or bool(pd.isna(v))


#: a relative difference of a statistic beyond which the side-by-side view highlights it
DIFFERENCE_RTOL = 0.10

#: statistics compared between two selections: (frame column, header)
_DIFF_COLUMNS = (("success_rate", "success rate"), ("settling_median", "settling median (s)"),
                 ("settling_p95", "settling p95 (s)"),
                 ("max_abs_theta_deg_max", "max |θ| worst (deg)"),
                 ("peak_v2_median", "peak |v₂| median"),
                 ("peak_force_median", "peak force median (N)"))


def _differences(fa: pd.DataFrame, fb: pd.DataFrame, names: tuple[str, str]):
    """Table of the groups both selections have: each statistic in A, in B and B − A.

    A success rate differs when the two 95 % intervals are disjoint; another statistic when
    it changed by more than :data:`DIFFERENCE_RTOL` of the larger magnitude (or one side has
    it and the other not). Returns the table and the cells to highlight on each side.
    """
    a = fa.set_index("group")
    b = fb.set_index("group")
    common = [gr for gr in a.index if gr in b.index]
    cols = [(c, h) for c, h in _DIFF_COLUMNS if c in a.columns and c in b.columns
            and (a.loc[common, c].notna().any() or b.loc[common, c].notna().any())]
    keys = ["group"]
    labels = ["group"]
    for c, h in cols:
        keys += [f"{c}_a", f"{c}_b", f"{c}_delta"]
        labels += [f"{h}: {names[0]}", f"{h}: {names[1]}", f"{h}: change"]
    rows, hl = [], {}
    for gr in common:
        ra, rb = a.loc[gr], b.loc[gr]
        cells = [Cell(str(gr), str(gr))]
        for c, _h in cols:
            va, vb = float(ra[c]), float(rb[c])
            if c == "success_rate":
                differs = ra["ci_high"] < rb["ci_low"] or rb["ci_high"] < ra["ci_low"]
                ta, tb = Cell(_pct(va), repr(va), "num"), Cell(_pct(vb), repr(vb), "num")
                d = vb - va
                td = Cell(f"{100 * d:+.1f} pp", repr(d), "num")
            else:
                fa_, fb_ = np.isfinite(va), np.isfinite(vb)
                big = max(abs(va) if fa_ else 0.0, abs(vb) if fb_ else 0.0)
                differs = (fa_ != fb_) or (fa_ and fb_ and abs(vb - va) > DIFFERENCE_RTOL * big)
                ta = cell(c, va) if fa_ else Cell("none", "", "na")
                tb = cell(c, vb) if fb_ else Cell("none", "", "na")
                td = (Cell(f"{vb - va:+.4g}", repr(vb - va), "num") if fa_ and fb_
                      else Cell("—", "", "na"))
            if differs:
                td = Cell(td.text, td.value, f"{td.cls} differs")
                hl[(str(gr), c)] = "differs"
            cells += [ta, tb, td]
        rows.append(tuple(cells))
    numeric = tuple(k != "group" for k in keys)
    only = ([f"{names[0]} only: {gr}" for gr in a.index if gr not in b.index]
            + [f"{names[1]} only: {gr}" for gr in b.index if gr not in a.index])
    return Table(tuple(keys), tuple(labels), tuple(rows), numeric), hl, only


def build_compare_report(store, selections: Sequence[tuple[str, Sequence[str]]], *,
                         title: str, command: str, out_path: str | Path,
                         options: Mapping | ReportOptions | None = None) -> Path:
    """Write a report of two selections side by side, differences highlighted.

    Both selections are grouped by the same keys (``group_by``, else the union of the keys
    each varies, :func:`reports.comparison.group_keys`); a table of the groups they share
    lists each statistic in both and its change; then each selection's comparison table and
    figures stand next to each other on shared axes (settling time, region of attraction).

    Parameters
    ----------
    store : nhstab.store.Store
    selections : two (name, run ids) pairs
        E.g. ``[("sweep A", ids_a), ("fidelity = 'physical'", ids_b)]``.
    title, command, out_path, options
        As :func:`build_report`.

    Returns
    -------
    pathlib.Path
        ``out_path``.

    Raises
    ------
    ValueError
        Not two selections, an empty selection, an id not stored, or a bad option.
    """
    if len(selections) != 2:
        raise ValueError(f"compare: need two selections, got {len(selections)}")
    opts = ReportOptions.from_mapping(options)
    names = (str(selections[0][0]), str(selections[1][0]))
    if names[0] == names[1]:
        names = (names[0] + " (A)", names[1] + " (B)")
    loaded = []
    for nm, ids in selections:
        try:
            loaded.append(_load_runs(store, ids))
        except ValueError as exc:
            raise ValueError(f"selection {nm}: {exc}") from None
    if opts.group_by is not None:
        keys = list(opts.group_by)
    else:
        keys = list(dict.fromkeys(k for r in loaded for k in C.group_keys(r)))
    grouped = []
    for r in loaded:
        ks = C.group_keys(r, keys)
        grouped.append(_Grouped(r, ks, C.group_labels(r, ks), C.comparison_frame(r, ks)))
    both = pd.concat(loaded, ignore_index=True)
    st = [v for g in grouped for _, v, _ in g.settling() if len(v)]
    t_max = max((float(np.max(v)) for v in st), default=1.0)
    xlim = (0.0, t_max * 1.05)
    axes = opts.roa_axes or _auto_roa(both)
    roa_lims = None
    if axes is not None and all(a in both.columns for a in axes):
        roa_lims = tuple(_padded(both[a].to_numpy(dtype=float)) for a in axes)
        opts = ReportOptions(**{**{f.name: getattr(opts, f.name) for f in fields(opts)},
                                "roa_axes": axes})
    diff, hl, only = _differences(grouped[0].frame, grouped[1].frame, names)
    figs = _Figures()
    sides = []
    for i, (nm, g) in enumerate(zip(names, grouped, strict=True)):
        extra = [c for c in ("case",) if c in g.runs.columns and g.runs[c].notna().any()]
        sk = summary_keys(g.runs, extra=extra)
        suffix = "-" + "ab"[i]
        sides.append({"name": nm, "n_runs": len(g.runs),
                      "sweep": _sweep_context(g, sk, f"{title} {nm}", opts, highlight=hl,
                                              suffix=suffix),
                      "sections": _group_sections(g, store, opts, figs, suffix=suffix,
                                                  xlim=xlim, roa_lims=roa_lims)})
    html = _env().get_template("compare.html.j2").render(
        title=title, n_runs=len(both), names=names, sides=sides, diff=diff, only=only,
        group_keys=keys, rtol=DIFFERENCE_RTOL,
        provenance=render_provenance(command, both.drop_duplicates("run_id"), grouped=True))
    return _write(out_path, html)


def _padded(a: np.ndarray) -> tuple[float, float]:
    a = a[np.isfinite(a)]
    if not len(a):
        return (-1.0, 1.0)
    pad = 0.05 * (a.max() - a.min()) or 0.5
    return (float(a.min() - pad), float(a.max() + pad))


# --------------------------------------------------------------------------------------------
# Reproduction report
# --------------------------------------------------------------------------------------------
_FID_COLOR = {"thesis": "#1f77b4", "chained": "#ff7f0e", "physical": "#2ca02c"}


def _repro_style(row) -> dict:
    color = _FID_COLOR.get(str(row.get("fidelity")), "#7f7f7f")
    added = row.get("controller") in ADDED_LAWS
    chart_at_chained = row.get("fidelity") == "chained" and row.get("ic_mapping") == "chart"
    ls = "--" if added else ("-." if chart_at_chained else "-")
    return {"color": color, "ls": ls, "lw": 1.0 if added else 1.2}


def _repro_fidelity(row) -> str:
    """The fidelity as the legend names it, with the IC where it is not the fidelity's own."""
    fid = str(row.get("fidelity"))
    mapping = row.get("ic_mapping")
    if fid != "physical" and mapping == "chart":
        return f"{fid} (chart IC)"
    if mapping == SAME_IC and row.get("controller") not in ADDED_LAWS:
        return f"{fid} (either IC)"
    return fid


def _repro_label(row, with_adaptation: bool = False) -> str:
    lab = f"{row.get('controller')} · {_repro_fidelity(row)}"
    if with_adaptation and not pd.isna(row.get("adaptation")):
        lab += f", {row.get('adaptation')} estimator"
    return lab


#: the channels of a case's overlay; two runs whose curves agree on all of them are one curve
_CASE_CHANNELS = ("norm_inf", "x5", "v2")


def _same_curves(a: pd.DataFrame, b: pd.DataFrame) -> bool:
    """The plotted channels agree to 1e-9 of their scale (e.g. bs_ppr_2: w stays 0, so thesis,
    chained and physical give one trajectory)."""
    if len(a) != len(b) or not np.array_equal(a["t"].to_numpy(), b["t"].to_numpy()):
        return False
    for ch in _CASE_CHANNELS:
        if ch == "norm_inf":
            ya, yb = F.norm_inf(a), F.norm_inf(b)
        elif ch in a.columns and ch in b.columns:
            ya, yb = a[ch].to_numpy(dtype=float), b[ch].to_numpy(dtype=float)
        else:
            return False
        scale = max(1.0, float(np.nanmax(np.abs(ya))) if np.isfinite(ya).any() else 1.0)
        if not np.allclose(ya, yb, rtol=0, atol=1e-9 * scale, equal_nan=True):
            return False
    return True


def _merged_label(members: list) -> str:
    """``backstepping · thesis = chained = physical``: curves that coincide, one legend entry."""
    by_law: dict[str, list[str]] = {}
    for r in members:
        by_law.setdefault(str(r.get("controller")), []).append(_repro_fidelity(r))
    text = " = ".join(f"{law} · {' = '.join(f)}" for law, f in by_law.items())
    return text + (" (curves coincide)" if len(members) > 1 else "")


def _rms_error(traj: pd.DataFrame, ch: str, lo: float, hi: float) -> float:
    t = traj["t"].to_numpy(dtype=float)
    sel = (t >= lo) & (t <= hi)
    e = traj[f"{ch}_hat"].to_numpy(dtype=float)[sel] - traj[ch].to_numpy(dtype=float)[sel]
    return float(np.sqrt(np.mean(e * e))) if sel.any() else math.nan


def _case_sections(runs: pd.DataFrame, store, table: pd.DataFrame, figs: _Figures,
                   max_points: int, cache: FigureCache | None = None) -> list[_Section]:
    """Per case: the thesis law at each fidelity — chained also from the chart IC, the IC of
    physical (dash-dot) — overlaid with sigma_process from the same IC (dashed): ‖x‖∞, x₅ and
    v₂; a chattering v₂ as envelope and mean with a zoomed inset; where two adaptations ran,
    fig. 5.13's estimates under each. Curves that coincide are drawn once, their legend entry
    names them all. The thesis form from the chart IC is in the table, not drawn.

    Kept to about 30 axes for the whole page (matplotlib spends ~0.1 s of CPU per axes,
    mostly on ticks): the other channels, surfaces and arm of each run are one
    ``nhstab report`` away. With a ``cache`` a case's section is drawn only when what it
    is drawn from changed (:mod:`reports.figure_cache`).
    """
    cache = cache if cache is not None else FigureCache(None)
    sections = []
    rank = {f: i for i, f in enumerate(nhstab.FIDELITIES)}
    by_id = runs.drop_duplicates("run_id").set_index("run_id", drop=False)
    for case in dict.fromkeys(table["case"]):
        # the table's rows, not the store's: a run shared by two cases (sigma_process from the
        # origin) is stored with its first writer's case, and a row standing for both IC
        # mappings says so in the table only
        mine = table[(table["case"] == case) & table["run_id"].isin(by_id.index)]
        if mine.empty:
            continue
        rows = by_id.loc[mine["run_id"]].reset_index(drop=True)
        rows["case"], rows["ic_mapping"] = case, mine["ic_mapping"].to_numpy()
        key = cache.key("case-section", str(case), table[table["case"] == case], rows,
                        max_points)
        hit = cache.get(key)
        if hit is not None:
            sections.append(_replay(hit, figs))
            continue
        sec = _Section(f"case-{re.sub(r'[^A-Za-z0-9-]', '-', str(case))}", f"Case {case}")
        sections.append(sec)
        rec = _Recording(figs)  # what this section draws, kept for the cache
        adapt = (rows["adaptation"].fillna("").astype(str) if "adaptation" in rows.columns
                 else pd.Series("", index=rows.index))
        law_rows = rows[~rows["controller"].isin(ADDED_LAWS)]
        several = adapt[law_rows.index].nunique() > 1
        main = law_rows[adapt[law_rows.index].isin(["", "leakage"])]
        if main.empty:
            main = law_rows
        main = main[~((main["fidelity"] == "thesis") & (main["ic_mapping"] == "chart"))]
        shown = pd.concat([main, rows[rows["controller"].isin(ADDED_LAWS)]])
        shown = shown.iloc[np.argsort([2 * rank.get(f, 9) + (m == "chart") for f, m in
                                       zip(shown["fidelity"], shown["ic_mapping"],
                                           strict=True)], kind="stable")]
        groups: list[list] = []  # [[rows...], trajectory, style, band]
        for _, r in shown.iterrows():
            tr = _trajectory(store, str(r["run_id"]))
            if tr is None:
                sec.skipped.append(f"{_repro_label(r)}: no stored trajectory.")
                continue
            for g in groups:
                if _same_curves(g[1], tr):
                    g[0].append(r)
                    break
            else:
                groups.append([[r], tr, _repro_style(r), _band_of(r, tr)])
        pairs = [(_merged_label(g[0]) + (", leakage estimator" if several and g[0][0].get(
            "controller") not in ADDED_LAWS else ""), g[1]) for g in groups]
        styles, bands = [g[2] for g in groups], [g[3] for g in groups]
        laws = ", ".join(dict.fromkeys(law_rows["controller"].astype(str))) or "the thesis law"
        summary = table[table["case"] == case]
        judged = summary[summary["counted"].astype(bool)]
        verdicts = "; ".join(f"{r.fidelity}: {r.verdict}" for r in judged.itertuples())
        note = (f"{laws} at each fidelity (solid; dash-dot: the chained form from the chart IC,"
                " the IC of physical) and sigma_process from the same initial condition"
                " (dashed); the thesis form from the chart IC is in the table.")
        if verdicts:
            note += f" Counted verdicts: {verdicts}."
        claimed = judged["claimed_surface_s"].dropna()
        if len(claimed):
            measured = ", ".join(
                f"{r.fidelity} {format_value('surface_settling_s', r.surface_settling_s)}"
                + (" s" if np.isfinite(r.surface_settling_s) else "")
                for r in judged.itertuples() if not pd.isna(r.surface_settling_s))
            note += (f" The thesis says the sliding surfaces reach 0 in about"
                     f" {claimed.iloc[0]:g} s (shown, not judged); measured: {measured}.")
        sec.note = note
        if pairs:
            refs = [F.THESIS_FIGURES.get(str(case), {}).get(k) for k in ("states", "inputs")]
            still = all(not np.any(F.norm_inf(tr)) for _, tr in pairs)
            chatter = [i for i, (_, tr) in enumerate(pairs) if F.chatters(tr, "v2")]
            channels = [c for c in _CASE_CHANNELS if not (c == "norm_inf" and still)
                        and not (c == "v2" and chatter)]
            caption = (f"Case {case}: " + ("‖x‖∞ (log scale; dotted: each run's settling"
                                            " band), " if not still else "")
                       + "the position x₅ that only the virtual input w regulates"
                       + (", and the input v₂," if "v2" in channels else ",")
                       + " at each fidelity, sigma_process beside the thesis law."
                       + (" Every run stays at the origin (‖x‖∞ = 0 throughout: no log"
                          " axis)." if still else "")
                       + " (x₁ … x₄ obey the same equations with and without w; every channel"
                       " of every run is one `nhstab report` away.)")
            sec.figures.append(rec.make(
                F.overlay_figure(pairs, channels, styles=styles, band=bands,
                                 max_points=max_points),
                caption, ", ".join(r for r in refs if r) or None))
            if chatter:
                sec.figures.append(rec.make(
                    F.envelope_figure(pairs, "v2", styles=styles),
                    f"Case {case}: the input v₂ switches faster than a line can show, so"
                    " (a) draws each run as its envelope (shaded: min–max per bin) and its"
                    " mean (line), and (b) the stored samples of a short window.",
                    F.THESIS_FIGURES.get(str(case), {}).get("inputs")))
        # fig. 5.13: the estimates under each adaptation, at thesis fidelity (notes §4)
        est = law_rows[(law_rows["fidelity"] == "thesis") & (law_rows["ic_mapping"] != "chart")]
        if adapt[est.index].nunique() > 1:
            dp = []
            for _, r in est.sort_values("adaptation").iterrows():
                tr = _trajectory(store, str(r["run_id"]))
                if tr is not None and _has(tr, "d1_hat") and _has(tr, "d1"):
                    dp.append((f"{r['controller']} · thesis, {r['adaptation']} estimator", tr))
            if dp:
                t_end = float(dp[0][1]["t"].iloc[-1])
                lo = t_end / 2
                rms = "; ".join(
                    f"{lab.split(', ')[-1]}: " + ", ".join(
                        f"{_rms_error(tr, f'd{i}', lo, t_end):.2g}" for i in (1, 2, 3))
                    for lab, tr in dp)
                sec.figures.append(rec.make(
                    F.disturbance_figure(dp, max_points=max_points),
                    "Injected disturbances and their estimates at thesis fidelity under each"
                    " estimator (leakage: causal, counted; oracle: the thesis's literal,"
                    " non-causal error dynamics; technical notes §4). RMS of d̂ᵢ − dᵢ over"
                    f" {lo:g}–{t_end:g} s (i = 1, 2, 3), measured from the stored trajectories:"
                    f" {rms}.",
                    F.THESIS_FIGURES.get(str(case), {}).get("disturbance")))
        cache.put(key, {"id": sec.id, "title": sec.title, "note": sec.note,
                        "skipped": sec.skipped, "figures": rec.made})
    return sections


class _Recording:
    """A :class:`_Figures` that also keeps what each figure was made from (for the cache)."""

    def __init__(self, figs: _Figures) -> None:
        self.figs, self.made = figs, []

    def make(self, svg: str, caption: str, thesis: str | None = None) -> dict:
        self.made.append({"svg": svg, "caption": caption, "thesis": thesis})
        return self.figs.make(svg, caption, thesis)


def _replay(part: dict, figs: _Figures) -> _Section:
    """A cached section, its figures numbered in this page as when they were drawn."""
    sec = _Section(part["id"], part["title"], part["note"], skipped=list(part["skipped"]))
    sec.figures = [figs.make(f["svg"], f["caption"], f["thesis"]) for f in part["figures"]]
    return sec


def build_reproduction_report(store, table: pd.DataFrame, run_ids: Sequence[str], *,
                              command: str, out_path: str | Path,
                              claims: pd.DataFrame | None = None,
                              figure_cache: str | Path | None = None) -> Path:
    """Write the reproduction report: verdict table, generated summary, per-case figures.

    Parameters
    ----------
    store : nhstab.store.Store
        The results store holding the runs (read only).
    table : pandas.DataFrame
        :func:`reports.reproduction.reproduction_table` of those runs.
    run_ids : sequence of str
        The runs the table was made from (figures and provenance).
    command : str
        The command that made the report.
    out_path : str or pathlib.Path
        The HTML file to write.
    claims : pandas.DataFrame, optional
        :func:`reports.reproduction.robustness_claims`: the thesis's robustness words,
        judged, shown in a table of their own.
    figure_cache : str or pathlib.Path, optional
        A directory of sections drawn before (:mod:`reports.figure_cache`): a section whose
        runs, rows and renderer are unchanged is taken from it, not drawn; entries this page
        does not use are removed. None: draw everything.

    Returns
    -------
    pathlib.Path
        ``out_path``.
    """
    runs = _load_runs(store, run_ids)
    figs = _Figures()
    cache = FigureCache(figure_cache)
    sections = _case_sections(runs, store, table, figs, ReportOptions().max_points, cache)
    cache.prune()
    # the CSV's column order: the key columns first, so that they fit a laptop's width; the
    # rest scroll sideways inside the table's frame
    keys = list(table.columns)
    verdicts = frame_table(table, keys, labels=keys,
                           settled=[bool(v) for v in table["settled"]])
    extra = [c for c in ("case", "controller", "fidelity", "ic_mapping", "adaptation")
             if c in runs.columns]
    html = _env().get_template("reproduction.html.j2").render(
        title="nhstab: reproduction of the thesis's simulations", n_runs=len(runs),
        summary=summary_lines(table), verdicts=verdicts, sections=sections,
        robustness=_robustness_context(claims),
        n_key=len([c for c in KEY_COLUMNS if c in keys]),
        provenance=render_provenance(command, runs, extra=extra))
    return _write(out_path, html)


def _robustness_context(claims: pd.DataFrame | None) -> dict | None:
    """The robustness words' section of the reproduction report (None: not judged)."""
    if claims is None or claims.empty:
        return None
    keys = list(claims.columns)
    return {"lines": robustness_lines(claims),
            "table": frame_table(claims, keys, labels=[k.replace("_", " ") for k in keys])}
