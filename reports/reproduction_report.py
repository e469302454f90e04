"""The reproduction report (``nhstab reproduce``): the verdict table, the generated summary and
each case's figures (thesis law at each fidelity beside sigma_process), built with
:mod:`reports.page`; a case's drawn section is reused from :mod:`reports.figure_cache` while
what it is drawn from is unchanged."""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

import nhstab

from . import figures as F
from ._plot import has_channel, same_curves
from .figure_cache import FigureCache
from .page import (
    Figures,
    Section,
    env,
    load_runs,
    render_provenance,
    run_trajectory,
    settling_band,
    write_page,
)
from .reproduction import ADDED_LAWS, KEY_COLUMNS, SAME_IC, robustness_lines, summary_lines
from .tables import format_value, frame_table

__all__ = ["build_reproduction_report"]

#: samples kept per plotted line
MAX_POINTS = 600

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


#: the channels of a case's overlay; two runs whose curves agree on all of them are one curve
_CASE_CHANNELS = ("norm_inf", "x5", "v2")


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


def _case_sections(runs: pd.DataFrame, store, table: pd.DataFrame, figs: Figures,
                   cache: FigureCache) -> list[Section]:
    """Per case: the thesis law at each fidelity — chained also from the chart IC, the IC of
    physical (dash-dot) — overlaid with sigma_process from the same IC (dashed): ‖x‖∞, x₅ and
    v₂; a chattering v₂ as envelope and mean with a zoomed inset; where two adaptations ran,
    fig. 5.13's estimates under each. Curves that coincide are drawn once, their legend entry
    names them all. The thesis form from the chart IC is in the table, not drawn.

    Kept to about 30 axes for the whole page (matplotlib spends ~0.1 s of CPU per axes,
    mostly on ticks): the other channels, surfaces and arm of each run are one
    ``nhstab report`` away. A case's section is drawn only when what it is drawn from changed
    (:mod:`reports.figure_cache`).
    """
    sections = []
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
        summary = table[table["case"] == case]
        key = cache.key("case-section", str(case), summary, rows, MAX_POINTS)
        part = cache.get(key)
        if part is None:
            part = _case_section(case, rows, summary, store)
            cache.put(key, part)
        # the cached section, its figures numbered in this page as when they were drawn
        sec = Section(part["id"], part["title"], part["note"], skipped=list(part["skipped"]))
        sec.figures = [figs.make(f["svg"], f["caption"], f["thesis"]) for f in part["figures"]]
        sections.append(sec)
    return sections


def _case_section(case, rows: pd.DataFrame, summary: pd.DataFrame, store) -> dict:
    """One case's section (:func:`_case_sections`) from its runs and its table rows, as the
    cache keeps it: its figures' SVG, caption and thesis figure, not yet numbered."""
    sec = Section(f"case-{re.sub(r'[^A-Za-z0-9-]', '-', str(case))}", f"Case {case}")
    adapt = rows.get("adaptation", pd.Series("", index=rows.index)).fillna("").astype(str)
    law_rows = rows[~rows["controller"].isin(ADDED_LAWS)]
    several = adapt[law_rows.index].nunique() > 1
    groups = _curve_groups(_shown_rows(rows, law_rows, adapt), store, sec)
    sec.note = _case_note(law_rows, summary)
    if groups:
        sec.figures += _overlay_figures(case, groups, several)
    sec.figures += _estimate_figures(case, law_rows, adapt, store)
    return dataclasses.asdict(sec)


def _shown_rows(rows: pd.DataFrame, law_rows: pd.DataFrame, adapt: pd.Series) -> pd.DataFrame:
    """The rows drawn, by fidelity and the chart IC last: the thesis law's (the leakage
    estimator's where two ran; not the thesis form from the chart IC), then the added law's."""
    rank = {f: i for i, f in enumerate(nhstab.FIDELITIES)}
    main = law_rows[adapt[law_rows.index].isin(["", "leakage"])]
    if main.empty:
        main = law_rows
    main = main[~((main["fidelity"] == "thesis") & (main["ic_mapping"] == "chart"))]
    shown = pd.concat([main, rows[rows["controller"].isin(ADDED_LAWS)]])
    return shown.iloc[np.argsort([2 * rank.get(f, 9) + (m == "chart") for f, m in
                                  zip(shown["fidelity"], shown["ic_mapping"], strict=True)],
                                 kind="stable")]


def _curve_groups(shown: pd.DataFrame, store, sec: Section) -> list[list]:
    """``[[rows...], trajectory, style, band]`` per curve: runs whose curves coincide on
    :data:`_CASE_CHANNELS` are one group; a run without a trajectory is listed as skipped."""
    groups: list[list] = []
    for _, r in shown.iterrows():
        tr = run_trajectory(store, str(r["run_id"]))
        if tr is None:
            sec.skipped.append(f"{r['controller']} · {_repro_fidelity(r)}: no stored trajectory.")
            continue
        for g in groups:
            if same_curves(g[1], tr, _CASE_CHANNELS):
                g[0].append(r)
                break
        else:
            groups.append([[r], tr, _repro_style(r), settling_band(r, tr)])
    return groups


def _case_note(law_rows: pd.DataFrame, summary: pd.DataFrame) -> str:
    """The section's note: what is drawn, the counted verdicts, the surface claim beside what
    was measured."""
    laws = ", ".join(dict.fromkeys(law_rows["controller"].astype(str))) or "the thesis law"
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
    return note


def _overlay_figures(case, groups: list[list], several: bool) -> list:
    """The overlay of ‖x‖∞, x₅ and v₂, and a chattering v₂'s envelope figure."""
    pairs = [(_merged_label(g[0]) + (", leakage estimator" if several and g[0][0].get(
        "controller") not in ADDED_LAWS else ""), g[1]) for g in groups]
    styles, bands = [g[2] for g in groups], [g[3] for g in groups]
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
               + "".join(f" Drawn once: {_merged_label(g[0])}." for g in groups
                         if len(g[0]) > 1)
               + " (x₁ … x₄ obey the same equations with and without w; every channel"
               " of every run is one nhstab report away.)")
    out = [_figure(F.overlay_figure(pairs, channels, styles=styles, band=bands,
                                    max_points=MAX_POINTS),
                   caption, ", ".join(r for r in refs if r) or None)]
    if chatter:
        out.append(_figure(
            F.envelope_figure(pairs, "v2", styles=styles),
            f"Case {case}: the input v₂ switches faster than a line can show, so"
            " (a) draws each run as its envelope (shaded: min–max per bin) and its"
            " mean (line), and (b) the stored samples of a short window.",
            F.THESIS_FIGURES.get(str(case), {}).get("inputs")))
    return out


def _estimate_figures(case, law_rows: pd.DataFrame, adapt: pd.Series, store) -> list:
    """Fig. 5.13: the estimates under each adaptation, at thesis fidelity (notes §4), where
    two adaptations ran."""
    est = law_rows[(law_rows["fidelity"] == "thesis") & (law_rows["ic_mapping"] != "chart")]
    if adapt[est.index].nunique() <= 1:
        return []
    dp = []
    for _, r in est.sort_values("adaptation").iterrows():
        tr = run_trajectory(store, str(r["run_id"]))
        if tr is not None and has_channel(tr, "d1_hat") and has_channel(tr, "d1"):
            dp.append((f"{r['controller']} · thesis, {r['adaptation']} estimator", tr))
    if not dp:
        return []
    t_end = float(dp[0][1]["t"].iloc[-1])
    lo = t_end / 2
    rms = "; ".join(f"{lab.split(', ')[-1]}: " + ", ".join(
        f"{_rms_error(tr, f'd{i}', lo, t_end):.2g}" for i in (1, 2, 3)) for lab, tr in dp)
    return [_figure(
        F.disturbance_figure(dp, max_points=MAX_POINTS),
        "Injected disturbances and their estimates at thesis fidelity under each"
        " estimator (leakage: causal, counted; oracle: the thesis's literal,"
        " non-causal error dynamics; technical notes §4). RMS of d̂ᵢ − dᵢ over"
        f" {lo:g}–{t_end:g} s (i = 1, 2, 3), measured from the stored trajectories:"
        f" {rms}.",
        F.THESIS_FIGURES.get(str(case), {}).get("disturbance"))]


def _figure(svg: str, caption: str, thesis: str | None = None) -> dict:
    """A figure as drawn, numbered by :func:`_case_sections` (and kept so by the cache)."""
    return {"svg": svg, "caption": caption, "thesis": thesis}


def build_reproduction_report(store, table: pd.DataFrame, run_ids: Sequence[str], *,
                              command: str, out_path: str | Path,
                              claims: pd.DataFrame | None = None,
                              figure_cache: str | Path | None = None) -> Path:
    """Write the reproduction report to ``out_path`` and return it: the verdict table
    (:func:`reports.reproduction.reproduction_table` of the stored runs ``run_ids``), the
    generated summary, the per-case figures and, with ``claims``
    (:func:`reports.reproduction.robustness_claims`), the judged robustness words.

    ``figure_cache``: a directory of sections drawn before (:mod:`reports.figure_cache`): a
    section whose runs, rows and renderer are unchanged is taken from it, not drawn; entries
    this page does not use are removed (None: draw everything).
    """
    runs = load_runs(store, run_ids)
    figs = Figures()
    cache = FigureCache(figure_cache)
    sections = _case_sections(runs, store, table, figs, cache)
    cache.prune()
    # the CSV's column order: the key columns first, so that they fit a laptop's width; the
    # rest scroll sideways inside the table's frame
    keys = list(table.columns)
    verdicts = frame_table(table, keys, labels=keys, settled=[bool(v) for v in table["settled"]])
    extra = [c for c in ("case", "controller", "fidelity", "ic_mapping", "adaptation")
             if c in runs.columns]
    html = env().get_template("reproduction.html.j2").render(
        title="nhstab: reproduction of the thesis's simulations", n_runs=len(runs),
        summary=summary_lines(table), verdicts=verdicts, sections=sections,
        robustness=None if claims is None or claims.empty else {
            "lines": robustness_lines(claims),
            "table": frame_table(claims, list(claims.columns),
                                 labels=[k.replace("_", " ") for k in claims.columns])},
        n_key=len([c for c in KEY_COLUMNS if c in keys]),
        provenance=render_provenance(command, runs, extra=extra))
    return write_page(out_path, html)
