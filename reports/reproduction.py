"""The reproduction table: each thesis claim against the measurement, with a verdict (issue 9).

One row per (case, law, fidelity, IC mapping, adaptation) of the stored runs. The claim values
(``claimed_settling_s``, ``claimed_surface_s``, ``trivial_ic``) are metadata the runner stores
beside each run, from the case presets of technical notes §4; nothing here knows the thesis's
numbers. Like is compared with like (technical notes §1); the verdict rules (:func:`verdict`),
the counted rows and "no claim" are docs/reports.md, "Verdict rules" and "No claim"; the added
law makes no claim (notes §5), the ``oracle`` estimator is non-causal (notes §4). The thesis's
robustness statements (thesis §4.2.1, §5.1.2, §5.1.3) have a table of their own
(:func:`robustness_claims`, :data:`ROBUSTNESS_CSV`), judged by criterion v2 of
docs/robustness.md (:func:`reports.robustness.judge`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

import nhstab

from ._cells import _flag, _missing, _rank, _text
from .figures import THESIS_FIGURES
from .robustness import (
    DISTURBANCE_SOURCE,
    JUDGED_COLUMNS,
    ROBUST_ALPHA,
    ROBUST_MARGIN,
    TAIL,
    ULTIMATE_BOUND,
    judged_rows,
    min_draws,
)
from .sweep_figures import STATUS_OUTCOME
from .tables import format_value, key_metrics

__all__ = ["COLUMNS", "KEY_COLUMNS", "ROW_KEY", "VERDICTS", "JUDGED", "ADDED_LAWS", "SAME_IC",
           "verdict", "passes", "reproduction_table", "verdict_counts", "summary_lines",
           "ROBUSTNESS_COLUMNS", "ROBUSTNESS_CSV", "robustness_claims", "robustness_lines"]

#: the columns a reader needs first (case, law, fidelity, IC mapping, claim, measurement,
#: verdict), then what tells rows apart and why; then every other measurement
KEY_COLUMNS = ("case", "controller", "fidelity", "ic_mapping", "claimed_settling_s",
               "settling_s", "verdict")
#: columns of the reproduction table, in order (CSV, Markdown and the report's table); its
#: measurements are the metrics declared ``summary`` (nhstab.metrics), in the order compared
COLUMNS = (
    *KEY_COLUMNS, "adaptation", "disturbance", "counted", "trivial_ic", "note",
    "no_claim_reason",
    "claimed_surface_s", "surface_settling_s", "final_norm", "max_abs_theta_deg", "peak_force",
    "peak_v1", "peak_v2", "force_energy", "energy", "chattering_tv_v2", "settled", "plant",
    "status", "run_id",
)

HOLDS = "claim holds"
FAILS = "claim fails"
VIRTUAL = "holds only with the virtual input"
PLANT = "fails on the plant"
NO_CLAIM = "no claim"

#: every verdict, in display order
VERDICTS = (HOLDS, VIRTUAL, PLANT, FAILS, NO_CLAIM, "diverged", "left domain", "failed")
#: verdicts that judge a claim (the rest say why none was judged)
JUDGED = (HOLDS, VIRTUAL, PLANT, FAILS)

#: laws the project adds beyond the thesis: they make no claim (notes §5)
ADDED_LAWS = frozenset({"sigma_process"})
#: ``ic_mapping`` of a row that stands for both mappings (they give the same chained state)
SAME_IC = "positional = chart"

_MAPPING_ORDER = ("positional", SAME_IC, "chart")
#: the causal estimator first (counted); ``oracle`` is non-causal, shown beside (notes §4)
_ADAPTATION_ORDER = ("leakage", "oracle")
#: why a row makes no claim although its law makes one (runner-supplied, optional input
#: column; empty where the claim applies)
NO_CLAIM_REASON = "no_claim_reason"
#: how the summary names a number of rows with each verdict (one, several)
_PHRASES = {
    HOLDS: ("claim holds", "claims hold"),
    VIRTUAL: ("claim holds only with the virtual input", "claims hold only with the virtual input"),
    PLANT: ("claim fails on the plant", "claims fail on the plant"),
    FAILS: ("claim fails", "claims fail"),
    NO_CLAIM: ("row makes no claim", "rows make no claim"),
    "diverged": ("run diverged", "runs diverged"),
    "left domain": ("run left the chart domain", "runs left the chart domain"),
    "failed": ("run failed", "runs failed"),
}


def passes(row: Mapping) -> bool:
    """The claim test of a row (``settled``, ``settling_s``, ``claimed_settling_s``): the run
    settled and ``settling_s <= claimed_settling_s`` (False when either time is missing)."""
    s, c = row.get("settling_s"), row.get("claimed_settling_s")
    return (_flag(row.get("settled")) and not _missing(s) and not _missing(c)
            and math.isfinite(float(s)) and float(s) <= float(c))


def verdict(row: Mapping, thesis: Mapping | None = None,
            chained: Mapping | None = None) -> str:
    """The verdict of one row (one of :data:`VERDICTS`) by docs/reports.md's "Verdict rules", in
    their order; a ValueError if its ``fidelity`` is not one of ``nhstab.FIDELITIES``.

    ``row``: a run's ``status``, ``controller``, ``fidelity``, ``settled``, ``settling_s``,
    ``claimed_settling_s`` and optionally ``no_claim_reason``. ``thesis``: the same case's,
    law's and adaptation's ``thesis`` row from the same IC mapping (for a ``physical`` row:
    from the chart IC); ``chained``: for a ``physical`` row, the ``chained`` row from the chart
    IC (None: there is no such row).
    """
    status = row.get("status")
    if status in STATUS_OUTCOME:
        return STATUS_OUTCOME[status]
    if row.get("controller") in ADDED_LAWS:
        return NO_CLAIM
    fidelity = row.get("fidelity")
    if fidelity not in nhstab.FIDELITIES:
        raise ValueError(f"reproduction row: fidelity must be one of"
                         f" {', '.join(nhstab.FIDELITIES)}, got {fidelity!r}")
    if _text(row.get(NO_CLAIM_REASON)) or _missing(row.get("claimed_settling_s")):
        return NO_CLAIM
    if passes(row):
        return HOLDS
    if fidelity == "thesis":
        return FAILS
    if fidelity == "physical" and chained is not None and passes(chained):
        return PLANT
    return VIRTUAL if thesis is not None and passes(thesis) else FAILS


def _stays(row: Mapping) -> bool:
    """Starts at the origin and never leaves the settling band."""
    return (_flag(row.get("trivial_ic")) and _flag(row.get("settled"))
            and not _missing(row.get("settling_s")) and float(row.get("settling_s")) == 0.0)


def _disturbed(row: Mapping) -> bool:
    return _text(row.get("disturbance")) not in ("", "none")


def _never_left(row: Mapping) -> bool:
    """Trivial: the state never moves (it starts at the origin and no disturbance acts on it),
    so the claim holds without the law doing anything. A run from the origin that a law holds
    in the band against a disturbance is the law working, not trivial (asmcbf_fl_1)."""
    return _stays(row) and not _disturbed(row)


def _origin_note(row: Mapping) -> str:
    """What happened to a run that starts at the origin ("trivially" must be true)."""
    dist = _text(row.get("disturbance"))
    if _never_left(row):
        return "starts at the origin and nothing moves it"
    if _stays(row):
        return (f"starts at the origin and its law holds it within the settling band against"
                f" the {dist} disturbance")
    by = f" by the {dist} disturbance" if _disturbed(row) else ""
    if _flag(row.get("settled")):
        return (f"starts at the origin, is pushed out of the settling band{by} and is back"
                f" in it from {format_value('settling_s', row.get('settling_s'))} s")
    return f"starts at the origin and is pushed out of the settling band{by}"


#: the ``adaptation`` of a row whose law runs without an estimator or with the causal one
#: (notes §4)
_CAUSAL = ("", _ADAPTATION_ORDER[0])


def _causal(row: Mapping) -> bool:
    return _text(row.get("adaptation")) in _CAUSAL


def _counted(row: Mapping) -> bool:
    """The row the summary counts for its case at its fidelity (docs/reports.md, "Verdict
    rules")."""
    if row.get("controller") in ADDED_LAWS or not _causal(row):
        return False
    mapping = _text(row.get("ic_mapping"))
    return mapping == "chart" if row.get("fidelity") == "physical" else mapping in (
        "positional", SAME_IC)


def _note(row: Mapping) -> str:
    parts = []
    if row.get("controller") in ADDED_LAWS:
        parts.append("added law (notes §5)")
    mapping, fidelity = _text(row.get("ic_mapping")), row.get("fidelity")
    if mapping == SAME_IC:
        parts.append("both IC mappings give this chained state: one row for both")
    elif mapping == "chart" and fidelity == "thesis":
        parts.append("reference for chained and physical from the chart IC")
    elif mapping == "chart" and fidelity == "chained":
        parts.append("same IC and inputs as physical")
    if not _causal(row):
        parts.append(f"{row.get('adaptation')} estimator (non-causal, notes §4)")
    if _flag(row.get("trivial_ic")):
        parts.append(_origin_note(row))
    if row.get("controller") not in ADDED_LAWS and not _counted(row):
        parts.append("not counted")
    return "; ".join(parts)


#: what tells the table's rows apart
ROW_KEY = ("case", "controller", "fidelity", "ic_mapping", "adaptation")
#: columns the table derives (the rest come from the runs)
_DERIVED = ("verdict", "counted", "note", NO_CLAIM_REASON)


def reproduction_table(runs: pd.DataFrame) -> pd.DataFrame:
    """The reproduction table (columns :data:`COLUMNS`) of ``runs``, one row per reproduction
    job (``Store.load_runs`` rows holding every column of :data:`COLUMNS` but the derived
    ones; ``no_claim_reason`` optional; ``ic_mapping`` may be :data:`SAME_IC`).

    One row per (case, controller, fidelity, ic_mapping, adaptation), ordered by case (the
    thesis's order), law (thesis law first), adaptation, mapping (positional, both, chart) and
    fidelity, so that each compared pair is adjacent. ``settling_s`` is empty (NaN) when the
    run did not settle, never a made-up number; ``surface_settling_s`` keeps ``inf`` for
    surfaces that never settled (NaN: the law has none). A ValueError if a column is missing or
    two runs share one row's key.
    """
    need = [c for c in COLUMNS if c not in _DERIVED]
    missing = [c for c in need if c not in runs.columns]
    if missing:
        raise ValueError(
            f"reproduction_table: the runs lack column(s) {', '.join(missing)} (the runner"
            " stores the claim metadata claimed_settling_s, claimed_surface_s, trivial_ic"
            " and disturbance beside each run of a case preset)")
    df = runs[need].copy().reset_index(drop=True)
    df[NO_CLAIM_REASON] = (runs[NO_CLAIM_REASON].map(_text).to_numpy()
                           if NO_CLAIM_REASON in runs.columns else "")
    keys = [tuple(map(_text, k)) for k in df[list(ROW_KEY)].itertuples(index=False)]
    if len(set(keys)) < len(keys):
        raise ValueError(
            f"reproduction_table: two runs for one row ({', '.join(ROW_KEY)})"
            f" = {next(k for k in keys if keys.count(k) > 1)}: select one run per row")
    df["settled"] = [_flag(v) for v in df["settled"]]
    df["trivial_ic"] = [_flag(v) for v in df["trivial_ic"]]
    summary = key_metrics()  # the measurements: declared numbers, as the claimed times
    for c in (c for c in need if c.startswith("claimed_") or c in summary):
        df[c] = pd.to_numeric(df[c], errors="coerce").astype(float)
    # not settled: empty, never a number (issue 5)
    df.loc[~df["settled"], "settling_s"] = np.nan
    # the reference rows by (case, law, adaptation, fidelity, mapping); one row for both
    # mappings is the reference of either
    ref: dict[tuple, Mapping] = {}
    for k, (_, r) in zip(keys, df.iterrows(), strict=True):
        for m in (("positional", "chart") if k[3] == SAME_IC else (k[3],)):
            ref[(k[0], k[1], k[4], k[2], m)] = r
    verdicts = []
    for k, (_, r) in zip(keys, df.iterrows(), strict=True):
        physical = r["fidelity"] == "physical"
        m = "chart" if physical else "positional" if k[3] == SAME_IC else k[3]
        verdicts.append(verdict(r, ref.get((k[0], k[1], k[4], "thesis", m)),
                                ref.get((k[0], k[1], k[4], "chained", "chart")) if physical
                                else None))
    df["verdict"] = verdicts
    df["counted"] = [_counted(r) for _, r in df.iterrows()]
    df["note"] = [_note(r) for _, r in df.iterrows()]
    case_order = tuple(THESIS_FIGURES)
    order = sorted(range(len(df)), key=lambda i: (
        _rank(df.at[i, "case"], case_order),
        (1 if df.at[i, "controller"] in ADDED_LAWS else 0, str(df.at[i, "controller"])),
        _rank(df.at[i, "adaptation"], _ADAPTATION_ORDER),
        _rank(df.at[i, "ic_mapping"], _MAPPING_ORDER),
        _rank(df.at[i, "fidelity"], nhstab.FIDELITIES),
    ))
    return df.loc[order, list(COLUMNS)].reset_index(drop=True)


def _counted_rows(table: pd.DataFrame) -> pd.DataFrame:
    return table[[_flag(v) for v in table["counted"]]]


def verdict_counts(table: pd.DataFrame) -> pd.DataFrame:
    """Counts of each verdict among the counted rows (one per case) per fidelity.

    Rows: fidelities in order; columns: :data:`VERDICTS`.
    """
    counted = _counted_rows(table)
    fids = [f for f in nhstab.FIDELITIES if (counted["fidelity"] == f).any()]
    return pd.crosstab(counted["fidelity"], counted["verdict"]).reindex(
        index=fids, columns=list(VERDICTS), fill_value=0).rename_axis(columns=None)


def _and(items: Sequence[str]) -> str:
    items = list(items)
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _fidelity_line(fid: str, rows: pd.DataFrame) -> str:
    n = rows["case"].nunique()
    holds = rows[rows["verdict"] == HOLDS]
    trivial = [str(r["case"]) for _, r in holds.iterrows() if _never_left(r)]
    head = f"{fid}: {len(holds)} of {n} thesis claims {'holds' if len(holds) == 1 else 'hold'}"
    notes = [f"{len(trivial)} trivially, starting at the origin with nothing acting on the"
             f" state: {_and(trivial)}"] if trivial else []
    notes += [f"{r['case']} {_origin_note(r)}" for _, r in holds.iterrows()
              if _stays(r) and not _never_left(r)]
    if notes:
        head += f" ({'; '.join(notes)})"
    parts = [head]
    for v in VERDICTS:
        sel = rows[rows["verdict"] == v]
        if v == HOLDS or sel.empty:
            continue
        cases = [str(r["case"]) + (f", which {_origin_note(r)}"
                                   if _flag(r["trivial_ic"]) and v in JUDGED else "")
                 for _, r in sel.iterrows()]
        one, many = _PHRASES[v]
        text = f"{len(sel)} {one if len(sel) == 1 else many} ({'; '.join(cases)})"
        if v == NO_CLAIM:
            reasons = [_text(r.get(NO_CLAIM_REASON)) for _, r in sel.iterrows()]
            reasons = [x for x in dict.fromkeys(reasons) if x]
            if reasons:
                text += ": " + "; ".join(reasons)
        parts.append(text)
    return "; ".join(parts) + "."


def _reference_lines(table: pd.DataFrame) -> list[str]:
    """The uncounted rows of the thesis law: the chart IC's references, the rows standing for
    both mappings and each non-causal estimator's rows."""
    law = ~table["controller"].isin(ADDED_LAWS)
    causal = table["adaptation"].fillna("").isin(_CAUSAL)
    at_thesis = law & causal & (table["fidelity"] == "thesis")
    ref = table[at_thesis & (table["ic_mapping"] == "chart") & ~table["counted"].astype(bool)]
    same = table[at_thesis & (table["ic_mapping"] == SAME_IC)]
    parts = []
    judged = ref[ref["verdict"].isin(JUDGED)]
    if n := len(judged):
        fails = [str(r["case"]) for _, r in judged.iterrows() if not passes(r)]
        parts.append(f"from the chart IC (the IC of physical) the thesis form meets the"
                     f" claim in {n - len(fails)} of {n} case{'' if n == 1 else 's'}"
                     f" where it differs from the positional IC"
                     + (f" (not in {_and(fails)})" if fails else ""))
    if len(same):
        parts.append(f"in {_and(list(dict.fromkeys(same['case'].astype(str))))} both IC"
                     f" mappings give the same chained state, so one row stands for both")
    lines = ["Not counted: " + "; ".join(parts) + "."] if parts else []
    for (case, adaptation), rows in table[law & ~causal].groupby(["case", "adaptation"],
                                                                  sort=False):
        per = "; ".join(f"{r['fidelity']}" + (f" ({r['ic_mapping']} IC)"
                                              if r["fidelity"] != "physical" else "")
                        + f": {r['verdict']}" for _, r in rows.iterrows())
        lines.append(f"Not counted: {case} with the {adaptation} estimator (non-causal,"
                     f" notes §4): {per}.")
    return lines


def _added_law_line(law: str, rows: pd.DataFrame) -> str:
    dists = [d for d in dict.fromkeys(rows["disturbance"].map(_text)) if d]
    run_with = ("without disturbance" if dists == ["none"]
                else "with disturbance " + ", ".join(dists) if dists else "")
    per_fid, groups = [], []
    for fid in nhstab.FIDELITIES:
        r = rows[rows["fidelity"] == fid]
        if r.empty:
            continue
        distinct = r.drop_duplicates("run_id")
        per_fid.append(f"{int(distinct['settled'].sum())} of {len(distinct)} distinct runs"
                       f" at {fid}")
        # the runs from the origin, as the first fidelity that has one groups them
        groups = groups or [list(grp["case"].astype(str)) for _, grp in
                            r[[_flag(v) for v in r["trivial_ic"]]].groupby("run_id", sort=False)]
    text = f"{law} (added law, no thesis claim; run {run_with}) settled in " + ", ".join(per_fid)
    if groups:
        desc = "; ".join(_and(g) + (" share one run" if len(g) > 1 else "") for g in groups)
        n = len(groups)
        each = "at each fidelity " if len(per_fid) > 1 else ""
        text += (f"; {each}{n} of these {'starts' if n == 1 else 'start'} at the"
                 f" origin, trivial for it too ({desc})")
    return text + "."


def summary_lines(table: pd.DataFrame) -> list[str]:
    """The summary of a :func:`reproduction_table` (or its CSV read back) in plain language:
    one sentence per fidelity counting *cases* (the counted rows), naming the cases behind each
    verdict and what happened to runs that start at the origin; then the uncounted rows; then
    one per added law (distinct runs counted once)."""
    counted = _counted_rows(table)
    lines = [_fidelity_line(fid, counted[counted["fidelity"] == fid])
             for fid in nhstab.FIDELITIES if (counted["fidelity"] == fid).any()]
    lines += _reference_lines(table)
    added = table[table["controller"].isin(ADDED_LAWS)]
    return lines + [_added_law_line(law, rows) for law, rows in added.groupby("controller")]


# --------------------------------------------------------------------------------------------
# The thesis's robustness words (docs/robustness.md)
# --------------------------------------------------------------------------------------------
#: columns of :func:`robustness_claims`, in order (its CSV, Markdown and the report's table)
ROBUSTNESS_COLUMNS = tuple("verdict" if c == "holds" else c for c in JUDGED_COLUMNS)
#: the file the robustness statements' table is written to
#: (:func:`reports.reproduction_files.write_table`)
ROBUSTNESS_CSV = "robustness_claims.csv"


def robustness_claims(study_runs: pd.DataFrame) -> pd.DataFrame:
    """One judged row per thesis robustness statement (thesis §4.2.1, §5.1.2, §5.1.3) of a
    robustness study's per-run frame (:func:`reports.robustness.judge` says what it reads):
    verdict :data:`HOLDS` when the word says what criterion v2 finds, else :data:`FAILS`
    (columns :data:`ROBUSTNESS_COLUMNS`)."""
    j = judged_rows(study_runs)
    j["holds"] = [HOLDS if h else FAILS for h in j["holds"]]
    return j.rename(columns={"holds": "verdict"})[list(ROBUSTNESS_COLUMNS)]


def robustness_lines(claims: pd.DataFrame) -> list[str]:
    """:func:`robustness_claims` (or its CSV read back) in plain language: how many hold,
    what was applied, and what the criterion found for each."""
    if claims.empty:
        return []
    holds = claims[claims["verdict"] == HOLDS]
    draws = sorted({int(d) for d in claims["draws"] if not _missing(d) and int(d) > 0})
    n = (f"{_and([str(d) for d in draws])} input-gain draws per level" if draws
         else "no input-gain draw above the nominal level")
    if draws and min(draws) < min_draws():
        n += (f" (below {min_draws()} draws no level's lower bound can reach 0.95, so every"
              " input-gain margin is the grid's first step or less)")
    ics = sorted({int(v) for v in claims["ics_per_case"] if not _missing(v)})
    head = (f"thesis robustness statements (docs/robustness.md, criterion v2: robust = input-gain"
            f" margin δ* ≥ {ROBUST_MARGIN:g} and disturbance margin α* ≥ {ROBUST_ALPHA:g}, a run"
            f" succeeding when ‖x‖∞ stays within {ULTIMATE_BOUND:g} over the last"
            f" {TAIL:.0%} of the horizon; {n}; the disturbance: {DISTURBANCE_SOURCE}; α* over"
            f" {_and([str(i) for i in ics]) or 0} ICs per case, its own and random ones):"
            f" {len(holds)} of {len(claims)} thesis robustness statements"
            f" {'holds' if len(holds) == 1 else 'hold'}")
    each = "; ".join(
        f"{r['statement']} ({r['controller']}, {r['cases']}), “{r['thesis_word']}”:"
        f" {'holds' if r['verdict'] == HOLDS else 'fails'},"
        f" {'robust' if _flag(r['robust']) else 'not robust'} with δ*"
        f" {r['input_gain_margin_shown']} and α* {r['disturbance_margin_shown']}"
        for _, r in claims.iterrows())
    return [f"{head} ({each})."]
