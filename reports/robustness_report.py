"""The HTML report of a robustness study (issue 13; docs/robustness.md, "Reading the report").

Input is the study's per-run frame, one row per run (``runner.studies.robustness.run_study``):
``run_id, family, case, law, fidelity, delta, seed, valid, reason, success, status,
settling_s`` and optionally ``trivial``. Per family (belief errors, input-gain errors, the
thesis disturbances scaled by α) the page shows

* the success rate against δ of each case's laws with its Clopper–Pearson 95 % band
  (:func:`reports.stats.clopper_pearson`) and the 0.95 line of the margin;
* the settling times of the successful runs against δ: median and 10–90 % band;
* the margin table (:func:`reports.robustness.margin_table`) with the thesis's word beside
  each case's own law (:data:`reports.robustness.THESIS_WORDS`).

"fails nominally", "trivial", levels not run and rejected draws are shown in words, never as
rates. A level with a single run (the nominal level, and every level of a deterministic family
such as the disturbance scale) says "succeeds" or "fails": an interval of one run says nothing.
One self-contained file like every report (:mod:`reports.page`); nothing is re-simulated.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd

from . import _plot as P
from . import figures as F
from . import robustness as R
from ._cells import _rank
from ._groups import pct
from .figure_cache import FigureCache
from .page import RUN_PROVENANCE, Figures, Section, env, render_provenance, write_page
from .reproduction import robustness_claims
from .sweep_figures import group_color
from .tables import Cell, Table, frame_table

__all__ = ["render", "REQUIRED", "FAMILY_TEXT", "success_figure", "settling_figure",
           "family_table", "PROVENANCE_COLUMNS"]

#: the per-run frame's columns the report reads (``trivial`` and ``reason`` are optional)
REQUIRED = ("run_id", "family", "case", "law", "fidelity", "delta", "valid", "success",
            "status", "settling_s")

#: the stored provenance columns the report's provenance block counts (``render``'s
#: ``provenance``: :func:`reports.page.provenance_groups` groups the runs by them)
PROVENANCE_COLUMNS = tuple(c for c in RUN_PROVENANCE if c != "experiment_hash")

#: title, what the level means (axis label) and what the family perturbs, per family
FAMILY_TEXT = {
    R.BELIEF: ("Belief errors", "δ",
               "The controller believes the nominal plant; each true physical parameter is the"
               " belief times 1 + δ·u with u uniform on [−1, 1] (common random numbers:"
               " the same u at every δ). Physical fidelity only."),
    R.INPUT_GAIN: ("Input-gain errors", "δ",
                   "Every input channel the loop applies is multiplied by its own gain"
                   " 1 + δ·u, u uniform on [−1, 1] (the same u at every δ)."),
    R.DISTURBANCE: ("Disturbance scale", "α",
                    "The thesis disturbances d₁…d₃ (thesis eq. 5.16, technical notes §4)"
                    f" multiplied by α; nominal gains and inputs. Source: "
                    f"{R.DISTURBANCE_SOURCE}. One deterministic run per case, law, IC and α;"
                    " the ICs are each case's own and the common random ICs (ic=random_box)."),
}
_CASES = tuple(F.THESIS_FIGURES)  # the thesis's order
_FID_STYLE = {"thesis": "-", "chained": "--", "physical": ":"}
_QUANTILES = (0.1, 0.5, 0.9)


def _symbol(family: str) -> str:
    """What a family's level is called: δ, or α for the disturbance scale."""
    return FAMILY_TEXT[family][1] if family in FAMILY_TEXT else "δ"


def _check(runs: pd.DataFrame) -> pd.DataFrame:
    missing = [c for c in REQUIRED if c not in runs.columns]
    if missing:
        raise ValueError(f"robustness report: the runs lack column(s) {', '.join(missing)}")
    if runs.empty:
        raise ValueError("robustness report: no runs given")
    df = runs.copy()
    df["delta"] = pd.to_numeric(df["delta"], errors="raise").astype(float)
    df["valid"] = df["valid"].fillna(False).astype(bool)
    df["success"] = df["success"].fillna(False).astype(bool) & df["valid"]
    df["settling_s"] = pd.to_numeric(df["settling_s"], errors="coerce").astype(float)
    df["trivial"] = df["trivial"].fillna(False).astype(bool) if "trivial" in df else False
    df["ic"] = df["ic"].fillna(R.OWN_IC).astype(str) if "ic" in df else R.OWN_IC
    return df


def _families(df: pd.DataFrame) -> list[str]:
    have = list(dict.fromkeys(df["family"].astype(str)))
    return [f for f in R.FAMILIES if f in have] + [f for f in have if f not in R.FAMILIES]


def _table(df: pd.DataFrame) -> pd.DataFrame:
    """:func:`reports.robustness.per_level_table` of every row (family, case, law, fidelity,
    IC), in the page's order: family, case, the thesis's own law first, law, fidelity, IC."""
    t = R.per_level_table(df)
    families = _families(df)  # once: it reads every run (it was once per sort key)
    order = sorted(range(len(t)), key=lambda i: (
        families.index(t.at[i, "family"]), _rank(t.at[i, "case"], _CASES),
        not t.at[i, "thesis_word"], t.at[i, "law"], t.at[i, "fidelity"],
        _ic_rank(t.at[i, "ic"])))
    return t.loc[order].reset_index(drop=True)


def _ic_rank(ic: str) -> tuple:
    """The case's own IC first, then the random ICs by seed."""
    if ic == R.OWN_IC:
        return (0, 0, "")
    seed = ic.rpartition(":")[2]
    return (1, int(seed), "") if seed.isdigit() else (2, 0, ic)


def _level_cell(x, single: bool) -> Cell:
    """One level of a row: ``k of n (95% CI lo–hi)``; one run: succeeds / fails; rejected
    draws named as such."""
    rej = f"; {x.rejected} draw{'s' if x.rejected != 1 else ''} rejected" if x.rejected else ""
    if x.n == 0:
        return Cell(f"no valid draw{rej}", "", "na")
    if x.delta == 0 or single or x.n == 1:
        ok = x.successes == x.n
        n = f" ({x.n} identical draws)" if x.n > 1 and x.delta == 0 else ""
        return Cell(("succeeds" if ok else "fails") + n + rej, "1" if ok else "0", "")
    return Cell(f"{x.successes} of {x.n} · {pct(x.rate)} ({pct(x.lo)}–{pct(x.hi)})" + rej,
                repr(float(x.rate)), "num")


def _margin_cell(m, is_censored: bool, levels) -> Cell:
    """The margin in words: "≥ δmax (grid limit)" when censored, "< δ₁" when the first level
    above 0 fails (a deterministic family's section says that each level is one run)."""
    if m in (R.FAILS_NOMINALLY, R.TRIVIAL):
        return Cell(str(m), "", "ns")
    return Cell(R.margin_text(m, is_censored, sorted(x.delta for x in levels)),
                repr(float(m)), "num")


def family_table(df: pd.DataFrame, table: pd.DataFrame, family: str) -> Table:
    """The margin table of one family as cells: case, law, fidelity, the thesis's word, the
    margin, then one column per grid level (a level a row did not run: "not run")."""
    sub = df[df["family"] == family]
    grid = sorted(set(sub["delta"]))
    keys = ["case", "law", "fidelity", "ic", "thesis_word", "margin", "margin_censored",
            *[f"level@{d:g}" for d in grid]]
    labels = ["case", "law", "fidelity", "IC", "thesis's word", "margin", "margin censored",
              *[f"{_symbol(family)} = {d:g}" for d in grid]]
    rows = []
    for _, r in table[table["family"] == family].iterrows():
        g = sub[(sub["case"] == r["case"]) & (sub["law"] == r["law"])
                & (sub["fidelity"] == r["fidelity"]) & (sub["ic"] == r["ic"])]
        lv = {x.delta: x for x in R.levels_of(g["delta"], g["success"], g["valid"])}
        single = all(x.n <= 1 for x in lv.values() if x.delta > 0)  # a deterministic family
        word = r["thesis_word"]
        cells = [*(Cell(str(r[k]), str(r[k])) for k in keys[:4]),
                 Cell(f"“{word}”" if word else "—", word or "", "" if word else "na"),
                 _margin_cell(r["margin"], bool(r["margin_censored"]), lv.values()),
                 Cell("yes" if r["margin_censored"] else "no",
                      "1" if r["margin_censored"] else "0", "")]
        why = {R.FAILS_NOMINALLY: "not run (fails nominally)",
               R.TRIVIAL: "not run (trivial)"}.get(r["margin"], "not run")
        cells += [_level_cell(lv[d], single) if d in lv else Cell(why, "", "na") for d in grid]
        rows.append(tuple(cells))
    numeric = tuple(k in ("margin", "margin_censored") or k.startswith("level@") for k in keys)
    return Table(tuple(keys), tuple(labels), tuple(rows), numeric)


def _curves(sub: pd.DataFrame, case: str):
    """(law, fidelity, rows) of one case in a family, the thesis's law first."""
    g = sub[sub["case"] == case]
    pairs = list(dict.fromkeys(zip(g["law"], g["fidelity"], strict=True)))
    pairs.sort(key=lambda p: (R.statement_of(case, p[0]) is None, p[0], p[1]))
    return [(law, fid, g[(g["law"] == law) & (g["fidelity"] == fid)]) for law, fid in pairs]


def _panels_of(sub: pd.DataFrame, family: str, ylabel: str):
    """What both figures of a family share (call inside ``P.style()``): the cases in
    the thesis's order, one panel each, a colour per law (the thesis's laws first), and on
    every panel the case, the family's grid (a row run at level 0 only included), the level's
    symbol and ``ylabel``."""
    cases = sorted(set(sub["case"]), key=lambda c: _rank(c, _CASES))
    words = {w.law for w in R.THESIS_WORDS.values()}
    laws = sorted(set(sub["law"].astype(str)), key=lambda law: (law not in words, law))
    fig, axs = P.panel_grid(len(cases), base=0.7, per_row=2.0)
    for i, (ax, case) in enumerate(zip(axs, cases, strict=True)):
        ax.set_xlim(*P.padded_range(sub["delta"], 0.04, 0.05))
        ax.set_xlabel(_symbol(family))
        P.axes_title(ax, f"{P.panel_letter(i)} {case}")
        ax.set_ylabel(ylabel)
    return cases, {law: group_color(i) for i, law in enumerate(laws)}, fig, axs


def _curve(ax, color: str, fidelity, x, lo, mid, hi, label: str) -> None:
    """A (law, fidelity) of a panel: its band shaded, its line in the fidelity's style."""
    ax.fill_between(x, lo, hi, color=color, alpha=0.15, lw=0)
    ax.plot(x, mid, color=color, ls=_FID_STYLE.get(str(fidelity), "-."), marker="o", ms=2.5,
            label=label)


def success_figure(sub: pd.DataFrame, family: str) -> str:
    """Success rate against the level, one panel per case, one curve per (law, fidelity) with
    its Clopper–Pearson 95 % band (shaded) and the margin's line
    (:data:`reports.robustness.THRESHOLD`)."""
    with P.style():
        cases, colors, fig, axs = _panels_of(sub, family, "success rate")
        for i, (ax, case) in enumerate(zip(axs, cases, strict=True)):
            ax.axhline(R.THRESHOLD, color="#555555", lw=0.8, ls="--",
                       label=f"{R.THRESHOLD:g} (margin)" if i == 0 else None)
            for law, fid, g in _curves(sub, case):
                lv = [x for x in R.levels_of(g["delta"], g["success"], g["valid"]) if x.n]
                d = np.array([x.delta for x in lv])
                rate = np.array([x.rate for x in lv])
                # an interval of one run (the nominal level; a deterministic family) says
                # nothing: no band there; nor over the ICs of the disturbance family (its own
                # IC is no random draw)
                banded = family != R.DISTURBANCE
                lo = np.array([x.lo if x.n > 1 and banded else np.nan for x in lv])
                hi = np.array([x.hi if x.n > 1 and banded else np.nan for x in lv])
                fails = len(lv) == 1 and lv[0].delta == 0 and lv[0].successes < lv[0].n
                note = (f" ({R.TRIVIAL})" if bool(g["trivial"].any())
                        else f" ({R.FAILS_NOMINALLY})" if fails else "")
                _curve(ax, colors[str(law)], fid, d, lo, rate, hi, f"{law} · {fid}{note}")
            ax.set_ylim(-0.03, 1.03)
        P.legend_below(fig, axs, max_cols=3, fontsize=6, frameon=False)
        return P.to_svg(fig)


def settling_figure(sub: pd.DataFrame, family: str) -> str:
    """Settling time of the successful runs against the level, one panel per case: median
    (line) and 10–90 % band (shaded) per (law, fidelity); a level without a success is not
    drawn."""
    with P.style():
        cases, colors, fig, axs = _panels_of(sub, family, "settling time (s)")
        for ax, case in zip(axs, cases, strict=True):
            drawn = False
            for law, fid, g in _curves(sub, case):
                ok = g[g["success"] & np.isfinite(g["settling_s"])]
                if ok.empty:
                    continue
                q = ok.groupby("delta")["settling_s"].quantile(list(_QUANTILES)).unstack()
                _curve(ax, colors[str(law)], fid, q.index, q[0.1], q[0.5], q[0.9], f"{law} · {fid}")
                drawn = True
            if not drawn:
                ax.text(0.5, 0.5, "no run succeeded", transform=ax.transAxes, ha="center",
                        va="center", fontsize=7)
        P.legend_below(fig, axs, max_cols=3, fontsize=6, frameon=False)
        return P.to_svg(fig)


#: the per-run columns the figures of a family are drawn from (the key of a cached figure)
_DRAWN = ("case", "law", "fidelity", "delta", "valid", "success", "settling_s", "trivial")


def _drawn(cache: FigureCache, kind: str, sub: pd.DataFrame, family: str) -> str:
    """A family's ``kind`` figure (``success`` or ``settling``): the SVG cached for exactly
    what it is drawn from (the runs' :data:`_DRAWN` columns, the family, the threshold and the
    reports code, :mod:`reports.figure_cache`), or drawn now and cached."""
    key = cache.key("robustness", kind, family, R.THRESHOLD,
                    sub[list(_DRAWN)].reset_index(drop=True))
    hit = cache.get(key)
    if hit is not None and isinstance(hit.get("svg"), str):
        return hit["svg"]
    svg = {"success": success_figure, "settling": settling_figure}[kind](sub, family)
    cache.put(key, {"svg": svg})
    return svg


#: criterion v2 in one paragraph (docs/robustness.md), above the judged statements
CRITERION_TEXT = (
    f"At thesis fidelity, each statement's law over all of its cases: a run succeeds when it ends"
    f" ok and ‖x‖∞ stays within {R.ULTIMATE_BOUND:g} over the last {R.TAIL:.0%} of the horizon (the"
    f" same absolute bound from every IC). Robust when (1) the input-gain margin δ* (the"
    f" smallest of the cases' margins from their own ICs; trivial cases, whose state never"
    f" moves, left out) is at least {R.ROBUST_MARGIN:g} and (2) the disturbance margin α* (the"
    f" smallest over the cases and their own and common random ICs) is at least"
    f" {R.ROBUST_ALPHA:g}. A margin at the top of its grid is a lower bound: “≥ …”. The"
    f" disturbance: {R.DISTURBANCE_SOURCE}. The statement holds when its word says what the"
    f" criterion finds (docs/robustness.md, criterion v2, fixed before it was measured).")


def _judged(df: pd.DataFrame) -> tuple[Table, list[str]] | None:
    """The thesis's robustness statements judged (docs/robustness.md, criterion v2), those
    whose cases the study has in both families at thesis fidelity for their own law: the
    table and, per statement, why (a list below it: a long text column would not fit)."""
    have = df[df["fidelity"] == "thesis"].groupby(["case", "law"])["family"].agg(set)
    ok = [case for st in R.STATEMENTS for case in st.cases
          if {R.INPUT_GAIN, R.DISTURBANCE} <= have.get((case, st.law), set())]
    if not ok:
        return None
    j = robustness_claims(df[df["case"].isin(ok)])
    keys = ["statement", "controller", "cases", "thesis_word", "input_gain_margin_shown",
            "disturbance_margin_shown", "robust", "verdict"]
    labels = ["statement", "law", "cases", "thesis's word", "input-gain margin δ*",
              "disturbance margin α*", "robust by the criterion", "verdict"]
    why = [f"{r['statement']}: {r['reason']}" for _, r in j.iterrows()]
    return frame_table(j, keys, labels=labels), why


def _rejections(sub: pd.DataFrame) -> str:
    bad = sub[~sub["valid"]]
    if bad.empty:
        return ""
    reasons = bad.get("reason", pd.Series("", index=bad.index)).fillna("").astype(str)
    counts = reasons.replace("", "no reason recorded").value_counts()
    text = "; ".join(f"{n} × {why}" for why, n in counts.items())
    return (f" {len(bad)} draw{'s were' if len(bad) != 1 else ' was'} rejected (an invalid"
            f" plant, counted and not scored): {text}.")


def _few_draws(n: int, family: str) -> str:
    """The CLI's note: below :func:`~reports.robustness.min_draws` draws no level's lower
    bound can reach 0.95, so every margin is 0 (a family of single runs has no interval)."""
    if family == R.DISTURBANCE or n <= 1 or n >= R.min_draws():
        return ""
    return (f" With {n} draws per level (< {R.min_draws()}) no level's lower bound can reach"
            " 0.95, so every margin above “fails nominally”/“trivial” is 0.")


def render(runs: pd.DataFrame, out_dir: str | Path, *, command: str = "nhstab robustness",
           provenance: pd.DataFrame | None = None,
           figure_cache: str | Path | None = None) -> Path:
    """Write the robustness report of a study's per-run frame ``runs`` (the columns
    :data:`REQUIRED`, optionally ``trivial`` and ``reason``) as ``out_dir/robustness.html`` and
    return its path; a ValueError if a required column is missing or ``runs`` is empty.

    ``command`` goes in the provenance block, which counts the version, source hash and git
    SHA of ``provenance`` (the runs' stored rows; default ``runs``). ``figure_cache``: a directory
    where each figure is kept under a key of exactly what it is drawn from
    (:mod:`reports.figure_cache`) and reused while that is unchanged; entries this report did
    not use are removed (None: every figure drawn).
    """
    df = _check(runs)
    table = _table(df)
    figs = Figures()
    cache = FigureCache(figure_cache)
    families = []
    for fam in _families(df):
        name, symbol, what = FAMILY_TEXT.get(fam, (fam, _symbol(fam), ""))
        slug = re.sub(r"[^A-Za-z0-9_-]", "-", fam)
        sub = df[df["family"] == fam]
        fid = ", ".join(dict.fromkeys(sub["fidelity"].astype(str)))
        n = int(sub[sub["valid"]].groupby(["case", "law", "fidelity", "ic", "delta"]).size()
                .max()) if sub["valid"].any() else 0
        n_ics = int(sub.groupby(["case", "law", "fidelity"])["ic"].nunique().max())
        band = (f"one run per level and IC: no interval; dashed grey: {R.THRESHOLD:g}"
                if n <= 1 or fam == R.DISTURBANCE else
                f"shaded: the exact (Clopper–Pearson) 95% interval of each level of more than"
                f" one run; dashed grey: {R.THRESHOLD:g}, which every level's lower bound must"
                f" reach up to the margin")
        sec = Section(f"family-{slug}", f"{name} ({fid})",
                       note=(f"{what} {len(sub)} run{'s' * (len(sub) != 1)}, at most {n} valid"
                             f" draw{'s' * (n != 1)} per level and IC."
                             + _few_draws(n, fam) + _rejections(sub)).strip())
        figs.add(
            sec, _drawn(cache, "success", sub, fam),
            f"{name}: the share of runs that succeed (status ok and ‖x‖∞ within"
            f" {R.ULTIMATE_BOUND:g} over the last {R.TAIL:.0%} of the horizon) against {symbol},"
            f" per law and fidelity (solid thesis, dashed chained, dotted physical)"
            + (f", over the {n_ics} ICs of each case" if n_ics > 1 else "")
            + f"; {band}. The level {symbol} = 0 is the nominal run"
            + (" of each IC." if n_ics > 1 else "."))
        figs.add(
            sec, _drawn(cache, "settling", sub, fam),
            f"{name}: settling time of the successful runs against {symbol}: median (line)"
            " and 10–90% band (shaded); levels where no run succeeded are not drawn.")
        families.append({"section": sec, "table": family_table(df, table, fam),
                         "id": f"margin-{slug}", "name": name})
    cache.prune()
    judged = _judged(df)
    prov = provenance if provenance is not None else df
    html = env().get_template("robustness.html.j2").render(
        title="nhstab: robustness study", n_runs=int(df["run_id"].nunique()), families=families,
        judged=judged[0] if judged else None, why=judged[1] if judged else [],
        criterion=CRITERION_TEXT,
        threshold=R.THRESHOLD, provenance=render_provenance(command, prov, grouped=True))
    return write_page(Path(out_dir) / "robustness.html", html)

