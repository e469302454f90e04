"""The sweep report of stored runs (``nhstab report``, issue 5) and two selections side by
side (``nhstab report --compare``); pages built with :mod:`reports.page`. Which figures a page
shows follows what the runs have and :class:`ReportOptions`' thresholds (docs/reports.md):
overlays and per-run figures for a few runs, the runs in groups (:mod:`reports._groups`) from
``sweep_threshold`` runs on.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

import nhstab

from . import _groups as G
from . import comparison as C
from . import figures as F
from . import page
from ._plot import coinciding, has_channel, line_styles, padded_range
from .reproduction import ADDED_LAWS
from .tables import Cell, Table, cell, format_value, summary_table, varying_columns

__all__ = ["ReportOptions", "select_runs", "build_report", "build_compare_report",
           "DIFFERENCE_RTOL"]


@dataclass(frozen=True)
class ReportOptions:
    """What a comparison report shows; pass as a mapping ``options={"sweep_threshold": 50}``."""

    #: from this many runs on, sweep statistics instead of trajectories
    sweep_threshold: int = 12
    #: per-run thesis-style figures when the selection has at most this many runs
    detail_runs: int = 2
    #: samples kept per plotted line (min/max per bucket)
    max_points: int = 600
    #: instants drawn in the arm sketch
    arm_instants: int = 5
    #: columns the sweep statistics group the runs by (``"controller,fidelity"`` or a list;
    #: ``[]``: one group of all runs); None: the keys the selection varies other than initial
    #: conditions and seeds (:func:`reports.comparison.group_keys`)
    group_by: tuple[str, ...] | None = None
    #: two columns for the region-of-attraction panels; None: the two ``ic_*`` columns with
    #: the most distinct values
    roa_axes: tuple[str, str] | None = None
    #: rows per page of a sweep's per-run table
    page_size: int = 50

    @classmethod
    def from_mapping(cls, options: Mapping | ReportOptions | None) -> ReportOptions:
        """Validate a plain mapping of options (unknown keys and bad values are errors)."""
        if options is None or isinstance(options, ReportOptions):
            return options or cls()
        if not isinstance(options, Mapping):
            raise ValueError(f"report options must be a mapping, got {options!r}")
        types = {f.name: f.type for f in fields(cls)}
        unknown = sorted(set(options) - set(types))
        if unknown:
            raise ValueError(f"unknown report option(s) {', '.join(unknown)}"
                             f" (known: {', '.join(sorted(types))})")
        kw = dict(options)
        for key in (k for k, t in types.items() if t == "int" and k in kw):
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


#: the columns a selection is ordered by, in that order (the thesis's laws before the added)
_ORDER_COLUMNS = ("case", "controller", "fidelity", "ic_mapping", "adaptation", "run_id")


def _ordered_ids(store, where: str | None) -> list[str]:
    """Ids of the runs meeting ``where``, sorted by :data:`_ORDER_COLUMNS` (fidelity as thesis,
    chained, physical). Only those columns are read: a sweep of 10,000 runs has ~100 columns;
    reading them all cost more than the rest of the selection."""
    have = set(store.query("SELECT * FROM runs LIMIT 0").columns)
    cols = ", ".join(f'"{c}"' for c in _ORDER_COLUMNS if c in have)
    runs = store.query(f"SELECT {cols} FROM runs" + (f" WHERE ({where})" if where else "")
                       + " ORDER BY run_id")
    fid = {f: i for i, f in enumerate(nhstab.FIDELITIES)}
    keys = pd.DataFrame(index=runs.index)
    for c in (c for c in _ORDER_COLUMNS if c in runs):
        if c == "controller":
            keys["added"] = runs[c].isin(ADDED_LAWS)
        keys[c] = runs[c].map(fid).fillna(9) if c == "fidelity" else runs[c].fillna("").astype(str)
    order = keys.sort_values(list(keys.columns), kind="stable").index
    return list(dict.fromkeys(runs.loc[order, "run_id"].astype(str)))


def select_runs(store, *, sweep: str | None = None, where: str | None = None,
                run_ids: Sequence[str] | None = None) -> list[str]:
    """Run ids of a selection: a ``sweep`` id, a ``where`` SQL condition on the ``runs`` view
    (e.g. ``"fidelity = 'physical' AND settled"``), explicit ``run_ids``.

    Criteria combine (a run must meet all that are given); none selects every stored run. The
    order is that of ``run_ids``, else the sweep's, else by case, law, fidelity, IC mapping,
    adaptation and run id. An explicit id not in the store is a ValueError.
    """
    ids = _ordered_ids(store, where)
    if sweep is not None:
        allowed = set(ids)
        ids = [r for r in dict.fromkeys(map(str, store.sweep_run_ids(sweep))) if r in allowed]
    if run_ids is not None:
        run_ids = list(dict.fromkeys(map(str, run_ids)))
        allowed = set(ids)
        missing = [r for r in run_ids if r not in allowed]
        if missing and where is None and sweep is None:
            raise ValueError(f"run id(s) not in the store: {', '.join(missing[:10])}")
        ids = [r for r in run_ids if r in allowed]
    return ids


_LABEL_PREFERENCE = ("case", "controller", "fidelity", "plant", "adaptation", "ic_mapping")


def _run_labels(runs: pd.DataFrame) -> list[str]:
    """A legend label per run: up to three config values that differ within ``runs``.

    Identity columns (case, controller, fidelity, ...) come first; a value the run does not
    have (a gain of another law) is left out of its label, and a column whose values differ
    only that way (the input gains of each fidelity's channels) names no run.
    """
    vary = varying_columns(runs)
    vary = ([c for c in _LABEL_PREFERENCE if c in vary]
            + [c for c in vary if c not in _LABEL_PREFERENCE
               and runs[c].dropna().astype(str).nunique() > 1])
    labels = []
    for _, r in runs.iterrows():
        parts = [f"{c}={format_value(c, r[c])}" for c in vary
                 if not isinstance(r[c], list | dict | np.ndarray) and not pd.isna(r[c])][:3]
        text = ", ".join(parts) if parts else str(r["run_id"])[:10]
        labels.append(text if len(text) <= 70 else text[:67] + "…")
    if len(set(labels)) < len(labels):  # still ambiguous: say which run
        labels = [f"{lab} [{str(r)[:8]}]" for lab, r in zip(labels, runs["run_id"], strict=True)]
    return labels


def _thesis_ref(runs: pd.DataFrame, kind: str) -> str | None:
    """The thesis figures of ``kind`` of the runs' cases (``figures.THESIS_FIGURES``)."""
    cases = dict.fromkeys(runs["case"]) if "case" in runs.columns else ()
    refs = [F.THESIS_FIGURES.get(str(c), {}).get(kind) for c in cases]
    return ", ".join(r for r in refs if r) or None


def _overlay_sections(runs, trajs, opts, figs) -> list[page.Section]:
    have = [i for i, tr in enumerate(trajs) if tr is not None]
    if len(have) < 2:
        return []
    sec = page.Section("overlays", "Runs overlaid",
                       note="All selected runs on shared axes; the legend names what differs.")
    sub = runs.iloc[have].reset_index(drop=True)
    pairs = list(zip(_run_labels(sub), (trajs[i] for i in have), strict=True))
    styles = line_styles(len(have))
    bands = [page.settling_band(sub.iloc[k], tr) for k, (_, tr) in enumerate(pairs)]
    mp = opts.max_points

    def having(*channels: str) -> dict:  # the runs with a channel, each in its page colour
        ks = [k for k, (_, tr) in enumerate(pairs) if any(has_channel(tr, c) for c in channels)]
        return {"runs": [pairs[k] for k in ks], "styles": [styles[k] for k in ks]}

    def overlay(channels, caption, kind=None, chosen=None, **kw) -> None:
        chosen = chosen or {"runs": pairs, "styles": styles}
        hidden = coinciding(chosen["runs"], channels)  # the legend says so too
        caption += "".join(f" {a} coincides with {b} (drawn over it)." for a, b in hidden.items())
        figs.add(sec, F.overlay_figure(channels=channels, max_points=mp, **chosen, **kw), caption,
                 _thesis_ref(sub, kind) if kind else None)

    overlay(["norm_inf", "x1", "x3", "x5"],
            "‖x‖∞ (log scale; dotted: each run's settling band) and the positions x₁, x₃, x₅.",
            "states", ncols=2, band=bands)
    overlay(["v1", "v2"] + (["w"] if having("w")["runs"] else []),
            "Control inputs (w: the virtual third input, applied only at thesis fidelity).",
            "inputs")
    surf = [c for c in ("s1", "s2", "s3") if having(c)["runs"]]
    if surf:
        overlay(surf, "Sliding surfaces of the sliding-mode runs.", "surfaces", having("s1"))
    if having("f_x", "F_x")["runs"]:
        overlay(["force_x", "force_y"], "Actuator forces of the physical-fidelity runs (free"
                " link: f_x, f_y on the prismatic joints; PPR: F_x, F_y at the end effector).",
                None, having("f_x", "F_x"))
    dist = having("d1_hat")
    if dist["runs"] and any(has_channel(tr, "d1") for _, tr in dist["runs"]):
        figs.add(sec, F.disturbance_figure(max_points=mp, **dist), "Injected disturbances (from"
                 " the first run) and each run's estimate.", _thesis_ref(sub, "disturbance"))
    return [sec]


def _detail_sections(runs, trajs, opts, figs) -> list[page.Section]:
    out = []
    mp = opts.max_points
    for k, ((_, row), traj) in enumerate(zip(runs.iterrows(), trajs, strict=True)):
        rid = str(row["run_id"])
        name = ", ".join(f"{c} {row[c]}" for c in ("case", "controller", "fidelity")
                         if c in row.index and not pd.isna(row[c]))
        sec = page.Section(f"run-{k + 1}", f"Run {k + 1}: {name or rid}",
                           note=f"Run id {rid}; status {row.get('status')}"
                           + (f" ({row.get('message')})" if row.get("message") else "") + ".")
        out.append(sec)
        if traj is None:
            sec.skipped.append("no trajectory is stored for this run (a metrics-only run).")
            continue
        refs = F.THESIS_FIGURES.get(str(row.get("case")), {})  # this run's case's figures
        figs.add(sec, F.states_figure(traj, max_points=mp), "(a) Positions x₁, x₃, x₅ and (b)"
                 " velocities x₂, x₄, x₆ of the chained state.", refs.get("states"))
        figs.add(sec, F.inputs_figure(traj, w_applied=(row.get("fidelity") == "thesis"),
                                      max_points=mp),
                 "Control inputs u₁ = v₁, u₂ = v₂ (chained), the virtual input w where the law"
                 " computes it, and the actuator forces at physical fidelity.", refs.get("inputs"))
        if has_channel(traj, "s1"):
            figs.add(sec, F.surfaces_figure(traj, max_points=mp), "Sliding surfaces.",
                     refs.get("surfaces"))
        if has_channel(traj, "d1_hat") and has_channel(traj, "d1"):
            estimate = f"{row.get('adaptation', '')}".strip() or "estimate"
            figs.add(sec, F.disturbance_figure([(estimate, traj)], max_points=mp), "Injected"
                     " disturbances d₁, d₂, d₃ and the law's estimates.", refs.get("disturbance"))
        plant = str(row.get("plant"))
        coords = getattr(nhstab, F.ARMS[plant][0]).coord_names if plant in F.ARMS else ()
        if coords and all(has_channel(traj, c) for c in coords):
            length, note = page.link_length(row)
            figs.add(sec, F.arm_figure(traj, plant=plant, link_length=length,
                                       instants=opts.arm_instants, max_points=mp),
                     f"The arm's motion: joint coordinates against time and the arm at"
                     f" {opts.arm_instants} instants ({note}; later instants darker).")
    return out


def build_report(store, run_ids: Sequence[str], *, title: str, command: str,
                 out_path: str | Path, sweep_id: str | None = None,
                 options: Mapping | ReportOptions | None = None) -> Path:
    """Write a self-contained comparison report of the stored runs ``run_ids`` (in display
    order, :func:`select_runs`; never re-simulated) to ``out_path`` (written atomically) and
    return that path.

    ``title`` is the page title, ``command`` and ``sweep_id`` are shown in the provenance
    block; ``options``: see :class:`ReportOptions` (e.g. ``{"sweep_threshold": 50,
    "roa_axes": ["ic_x", "ic_theta"]}``). An empty selection, an id not stored or an invalid
    option is a ValueError.
    """
    opts = ReportOptions.from_mapping(options)
    runs = page.load_runs(store, run_ids)
    if opts.group_by:  # a misspelled key is an error whatever the page shows
        C.group_keys(runs, opts.group_by)
    figs = page.Figures()
    n = len(runs)
    ctx: dict[str, Any] = {"title": title, "n_runs": n, "constant": G.constant_config(runs),
                           "provenance": page.render_provenance(command, runs,
                                                                sweep_id=sweep_id, grouped=True)}
    if n >= max(opts.sweep_threshold, 1):
        g = G.grouped(runs, opts)
        ctx.update(sweep=G.sweep_context(g, title, opts),
                   sections=G.group_sections(g, store, opts, figs), summary=None)
    else:
        trajs = [page.run_trajectory(store, str(r)) for r in runs["run_id"]]
        sections = _overlay_sections(runs, trajs, opts, figs)
        if n <= opts.detail_runs:
            sections += _detail_sections(runs, trajs, opts, figs)
        ctx.update(sweep=None, sections=sections, summary=summary_table(runs))
    html = page.env().get_template("report.html.j2").render(**ctx)
    return page.write_page(out_path, html)


#: a relative difference of a statistic beyond which the side-by-side view highlights it
DIFFERENCE_RTOL = 0.10


#: the comparison-table columns compared between two selections (headers: the table's)
_DIFF_COLUMNS = ("success_rate", "settling_median", "settling_p95", "max_abs_theta_deg_max",
                 "peak_v2_median", "peak_force_median")


def _differences(fa: pd.DataFrame, fb: pd.DataFrame, names: tuple[str, str]):
    """Table of the groups both selections have: a row per group and statistic, its value in
    A, in B and B − A (five columns, whatever the selections' names and the statistics).

    A success rate differs when the two 95 % intervals are disjoint; another statistic when
    it changed by more than :data:`DIFFERENCE_RTOL` of the larger magnitude (or one side has
    it and the other not). Returns the table and the cells to highlight on each side.
    """
    a = fa.set_index("group")
    b = fb.set_index("group")
    common = [gr for gr in a.index if gr in b.index]
    heads = dict(G.comparison_columns())
    cols = [(c, heads[c]) for c in _DIFF_COLUMNS if c in a.columns and c in b.columns
            and (a.loc[common, c].notna().any() or b.loc[common, c].notna().any())]
    rows, hl = [], {}
    for gr in common:
        ra, rb = a.loc[gr], b.loc[gr]
        for c, h in cols:
            va, vb = float(ra[c]), float(rb[c])
            if c == "success_rate":
                differs = ra["ci_high"] < rb["ci_low"] or rb["ci_high"] < ra["ci_low"]
                ta, tb = (Cell(G.pct(v), repr(v), "num") for v in (va, vb))
                td = Cell(f"{100 * (vb - va):+.1f} pp", repr(vb - va), "num")
            else:
                fa_, fb_ = np.isfinite(va), np.isfinite(vb)
                big = max(abs(va), abs(vb))  # used only where both are finite
                differs = (fa_ != fb_) or (fa_ and fb_ and abs(vb - va) > DIFFERENCE_RTOL * big)
                ta, tb = (cell(c, v) if np.isfinite(v) else Cell("none", "", "na")
                          for v in (va, vb))
                td = (Cell(f"{vb - va:+.4g}", repr(vb - va), "num") if fa_ and fb_
                      else Cell("—", "", "na"))
            if differs:
                td = Cell(td.text, td.value, f"{td.cls} differs")
                hl[(str(gr), c)] = "differs"
            rows.append((Cell(str(gr), str(gr)), Cell(h, c), ta, tb, td))
    only = ([f"{names[0]} only: {gr}" for gr in a.index if gr not in b.index]
            + [f"{names[1]} only: {gr}" for gr in b.index if gr not in a.index])
    return Table(("group", "statistic", "a", "b", "delta"),
                 ("group", "statistic", "A", "B", "B − A"), tuple(rows),
                 (False, False, True, True, True)), hl, only


def build_compare_report(store, selections: Sequence[tuple[str, Sequence[str]]], *,
                         title: str, command: str, out_path: str | Path,
                         options: Mapping | ReportOptions | None = None) -> Path:
    """Write a report of two selections side by side, differences highlighted.

    Both selections are grouped by the same keys (``group_by``, else the union of the keys
    each varies, :func:`reports.comparison.group_keys`); a table of the groups they share
    lists each statistic in both and its change; then each selection's comparison table and
    figures stand next to each other on shared axes (settling time, outcome by initial condition).

    ``selections`` are two (name, run ids) pairs, e.g. ``[("sweep A", ids_a), ("fidelity =
    'physical'", ids_b)]``; the rest as :func:`build_report`, and so are the errors (and not
    two selections).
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
            loaded.append(page.load_runs(store, ids))
        except ValueError as exc:
            raise ValueError(f"selection {nm}: {exc}") from None
    keys = list(opts.group_by if opts.group_by is not None
                else dict.fromkeys(k for r in loaded for k in C.group_keys(r)))
    sides_g = [G.grouped(r, replace(opts, group_by=tuple(keys))) for r in loaded]
    both = pd.concat(loaded, ignore_index=True)
    t_max = max((float(np.max(v)) for g in sides_g for _, v, _ in g.settling() if len(v)),
                default=1.0)
    xlim = (0.0, t_max * 1.05)
    axes = opts.roa_axes or G.auto_roa(both)
    roa_lims = None
    if axes is not None and all(a in both.columns for a in axes):
        roa_lims = tuple(padded_range(both[a]) for a in axes)
        opts = replace(opts, roa_axes=axes)
    diff, hl, only = _differences(sides_g[0].frame, sides_g[1].frame, names)
    figs = page.Figures()
    sides = []
    for nm, g, suffix in zip(names, sides_g, ("-a", "-b"), strict=True):
        sides.append({"name": nm, "n_runs": len(g.runs),
                      "sweep": G.sweep_context(g, f"{title} {nm}", opts, highlight=hl,
                                               suffix=suffix),
                      "sections": G.group_sections(g, store, opts, figs, suffix=suffix,
                                                   xlim=xlim, roa_lims=roa_lims)})
    html = page.env().get_template("compare.html.j2").render(
        title=title, n_runs=len(both), names=names, sides=sides, diff=diff, only=only,
        group_keys=keys, rtol=DIFFERENCE_RTOL,
        provenance=page.render_provenance(command, both.drop_duplicates("run_id"), grouped=True))
    return page.write_page(out_path, html)
