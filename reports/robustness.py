"""Success rates and robustness margins of a robustness study (docs/robustness.md).

A study runs, per row (case × law × family), N draws at every level δ of a grid. This module
turns the stored outcome of each run into the table the report shows: per level the success
rate with its Clopper–Pearson 95 % interval (:func:`reports.stats.clopper_pearson`), and the
row's **margin** — the largest grid level up to which every level's lower bound is at least
:data:`THRESHOLD`, a lower bound when it is the grid's top (:func:`censored`) — or one of
the two values that are not numbers, :data:`FAILS_NOMINALLY` and :data:`TRIVIAL`. It also holds
criterion v2 (docs/robustness.md): what a run's success is (:func:`succeeds`), the thesis's
robustness statements (:data:`STATEMENTS`) and their judgement over each statement's cases and
ICs (:func:`judge`, :func:`judged_rows`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import takewhile

import pandas as pd

from .stats import clopper_pearson

__all__ = ["FAILS_NOMINALLY", "TRIVIAL", "Level", "levels_of", "margin", "margin_table",
           "deterministic_margin", "censored", "margin_text", "Statement", "STATEMENTS",
           "THESIS_WORDS", "statement_of", "ROBUST_MARGIN", "ROBUST_ALPHA", "ULTIMATE_BOUND",
           "TAIL", "ABSOLUTE_EPS_REL", "DISTURBANCE_SOURCE", "OWN_IC", "succeeds", "min_draws",
           "Judgement", "judge", "judged_rows", "JUDGED_COLUMNS", "GROUP_KEYS", "INPUT_GAIN",
           "BELIEF", "DISTURBANCE", "FAMILIES", "per_level_table", "THRESHOLD"]

#: the row's nominal run (δ = 0) does not succeed: no level above it is meaningful
FAILS_NOMINALLY = "fails nominally"
#: the IC is the origin and nothing moves the state: every run "succeeds" without the law
TRIVIAL = "trivial"

#: the lower bound (Clopper–Pearson 95 %) every level up to the margin reaches
THRESHOLD = 0.95
#: the families of a study (the ``family`` column of its per-run frame; docs/robustness.md)
BELIEF, INPUT_GAIN, DISTURBANCE = "belief", "input_gain", "disturbance"
#: the families in the report's order
FAMILIES = (BELIEF, INPUT_GAIN, DISTURBANCE)
#: what one row of a study's margin table is
GROUP_KEYS = ("family", "case", "law", "fidelity", "ic")


@dataclass(frozen=True)
class Statement:
    """One robustness statement of the thesis (docs/robustness.md, "Criterion v2"): the
    sentence closing the simulations of ``section``, about ``law``, in ``cases``; ``robust``
    whether the word asserts robustness."""

    section: str
    law: str
    word: str
    robust: bool
    cases: tuple[str, ...]


#: the thesis's robustness statements, in the thesis's order (docs/robustness.md; thesis
#: §4.2.1 simulations 1–3, §5.1.2 simulations 1–3, §5.1.3; the case presets of technical notes
#: §4 name the laws)
STATEMENTS: tuple[Statement, ...] = (
    Statement("thesis §4.2.1", "backstepping", "not robust", False,
              ("bs_ppr_1", "bs_ppr_2", "bs_ppr_3")),
    Statement("thesis §5.1.2", "asmc", "robust", True, ("asmc_fl_1", "asmc_fl_2", "asmc_fl_3")),
    Statement("thesis §5.1.3", "asmc_bf", "robust … in the presence of external disturbances",
              True, ("asmcbf_fl_1",)),
)
#: the statement each case belongs to (the thesis's word beside a case's own law)
THESIS_WORDS: dict[str, Statement] = {c: st for st in STATEMENTS for c in st.cases}


def statement_of(case: str, law: str) -> Statement | None:
    """The thesis's statement about ``law`` in ``case`` (None: the thesis says nothing of it)."""
    st = THESIS_WORDS.get(case)
    return st if st is not None and st.law == law else None


#: criterion v2: the input-gain margin δ* and the disturbance margin α* a robust law keeps
ROBUST_MARGIN = 0.2
ROBUST_ALPHA = 1.0
#: criterion v2: a run succeeds when it ends ok and ‖x‖∞ stays within ULTIMATE_BOUND over the
#: last TAIL of the horizon (notes §6's absolute floor ε_abs; docs/robustness.md)
ULTIMATE_BOUND = 0.01
TAIL = 0.5
#: ``metrics.eps_rel`` of a study's runs: the settling band max(ε_rel‖x(0)‖∞, ε_abs) becomes
#: ε_abs for every IC (the config refuses 0; ‖x(0)‖∞ ≤ 6 in every case)
ABSOLUTE_EPS_REL = 1e-9
#: where the disturbance family's disturbance comes from (the summary, the table, the report)
DISTURBANCE_SOURCE = ("thesis §5.1.3 (eq. 5.16); the thesis applied it to asmcbf_fl_1 only;"
                      " nhstab applies it to every law to test the word 'robust'")
#: the frame's ``ic`` of a row from the case's own IC (random ICs: ``random_box:<seed>``)
OWN_IC = "own"


def succeeds(status: str, settled: bool, settling_s: float, horizon: float) -> bool:
    """Criterion v2's success of one run from its stored outcome (the study's band is
    absolute, :data:`ABSOLUTE_EPS_REL`): status ``ok``, settled, and settled by
    ``(1 - TAIL)·horizon``, i.e. ‖x‖∞ ≤ :data:`ULTIMATE_BOUND` at every step of the last
    :data:`TAIL` of the horizon."""
    return bool(status == "ok" and settled and settling_s is not None
                and math.isfinite(float(settling_s))
                and float(settling_s) <= (1.0 - TAIL) * float(horizon))


def min_draws() -> int:
    """The fewest draws whose all-success level has a Clopper–Pearson 95 % lower bound >=
    :data:`THRESHOLD` (72: (0.025)^(1/n) >= 0.95): below it every margin is 0."""
    n = 1
    while clopper_pearson(n, n)[0] < THRESHOLD:
        n += 1
    return n


@dataclass(frozen=True)
class Level:
    """One level δ of a row: ``n`` valid draws, ``successes`` of them succeeded, ``rejected``
    draws were invalid plants (counted, not scored); ``lo``/``hi`` bound the rate."""

    delta: float
    n: int
    successes: int
    rejected: int
    lo: float
    hi: float

    @property
    def rate(self) -> float:
        return self.successes / self.n if self.n else math.nan


def levels_of(delta: Sequence[float], success: Sequence[bool],
              valid: Sequence[bool] | None = None) -> list[Level]:
    """Group runs by ``delta`` (sorted): count valid draws, successes and rejected draws, and
    bound the rate (Clopper–Pearson 95 %)."""
    df = pd.DataFrame({"delta": list(delta), "success": list(success)})
    df["valid"] = True if valid is None else list(valid)
    if df["delta"].isna().any():
        raise ValueError("robustness: a run has no level delta")
    out = []
    for d, g in df.groupby("delta", sort=True):
        ok = g[g["valid"]]
        k, n = int(ok["success"].astype(bool).sum()), len(ok)
        lo, hi = clopper_pearson(k, n)
        out.append(Level(float(d), n, k, int((~g["valid"]).sum()), lo, hi))
    return out


def margin(levels: Sequence[Level], *, trivial: bool = False) -> float | str:
    """The row's margin (docs/robustness.md): :data:`TRIVIAL` if ``trivial``;
    :data:`FAILS_NOMINALLY` unless every run of the level δ = 0 succeeds (every draw is the
    belief there, so the level is one deterministic run however many draws it stands for);
    else the largest grid δ > 0 such that every level from the first above 0 up to and
    including it has a lower bound >= :data:`THRESHOLD`, or 0.0 when the first already has not (a
    level with no valid draw ends the levels counted)."""
    if trivial:
        return TRIVIAL
    levels = sorted(levels, key=lambda lv: lv.delta)
    if not levels or levels[0].delta != 0:
        raise ValueError("robustness: a margin needs the nominal level delta = 0")
    nominal = levels[0]
    if nominal.n == 0 or nominal.successes < nominal.n:
        return FAILS_NOMINALLY
    kept = list(takewhile(lambda lv: lv.n > 0 and lv.lo >= THRESHOLD, levels[1:]))
    return kept[-1].delta if kept else 0.0


def deterministic_margin(levels: Sequence[Level]) -> float | str:
    """The margin of a family whose levels are single deterministic runs (the disturbance
    scale α: no draws, so no interval): :data:`FAILS_NOMINALLY` unless the smallest level (0,
    no disturbance) succeeds, else the largest grid level such that every level up to it
    succeeds (0.0 when the first above 0 fails)."""
    levels = sorted(levels, key=lambda lv: lv.delta)
    if not levels:
        raise ValueError("robustness: a margin needs at least one level")
    # a grid without 0: the smallest level stands for it
    kept = list(takewhile(lambda lv: lv.n > 0 and lv.successes == lv.n, levels))
    return kept[-1].delta if kept else FAILS_NOMINALLY


def censored(m: float | str, levels: Sequence[Level]) -> bool:
    """A margin at the top of its grid: the law may keep going beyond it, so the value is a
    lower bound ("≥ δmax"), not the margin."""
    top = max((lv.delta for lv in levels), default=0.0)
    return not isinstance(m, str) and top > 0 and float(m) == top


def margin_text(m: float | str, is_censored: bool, grid: Sequence[float]) -> str:
    """A margin in words: "≥ 0.9" when censored, "< 0.05" when the first level above 0 fails
    (the margin is 0), the word for :data:`FAILS_NOMINALLY` / :data:`TRIVIAL`, else the
    number."""
    if isinstance(m, str):
        return m
    if is_censored:
        return f"≥ {float(m):g} (grid limit)"
    above = sorted(d for d in grid if d > 0)
    if float(m) == 0 and above:
        return f"< {above[0]:g}"
    return f"{float(m):g}"


def margin_table(runs: pd.DataFrame, by: Sequence[str], *, trivial: pd.Series | None = None,
                 deterministic: bool = False) -> pd.DataFrame:
    """One row per group of ``by`` with ``margin``, ``margin_censored`` (:func:`censored`)
    and, per level, ``rate@δ``, ``lo@δ``, ``hi@δ``, ``n@δ`` and ``rejected@δ`` columns.
    ``runs`` needs ``delta``, ``success`` and optionally ``valid`` columns; ``trivial``
    (indexed like the groups) marks trivial rows; ``deterministic``: one run per level
    (:func:`deterministic_margin`)."""
    rows = []
    for key, g in runs.groupby(list(by), sort=True, dropna=False):
        lv = levels_of(g["delta"], g["success"], g.get("valid"))
        label = key if len(key) > 1 else key[0]  # how a Series indexed by the groups names it
        triv = trivial is not None and bool(trivial.get(label, False))
        row = dict(zip(by, key, strict=True))
        row["margin"] = deterministic_margin(lv) if deterministic else margin(lv, trivial=triv)
        row["margin_censored"] = censored(row["margin"], lv)
        for x in lv:
            tag = f"{x.delta:g}"
            row.update({f"rate@{tag}": x.rate, f"lo@{tag}": x.lo, f"hi@{tag}": x.hi,
                        f"n@{tag}": x.n, f"rejected@{tag}": x.rejected})
        rows.append(row)
    return pd.DataFrame(rows)


@dataclass(frozen=True)
class Judgement:
    """A thesis statement judged by criterion v2 (docs/robustness.md) at ``thesis`` fidelity.

    ``delta``: the input-gain margin δ* (the smallest of its non-trivial cases: a grid δ,
    :data:`FAILS_NOMINALLY` or :data:`TRIVIAL`), ``delta_censored`` whether it is a grid limit,
    ``delta_by`` the case that sets it; ``alpha``, ``alpha_censored``, ``alpha_by`` the same of
    the disturbance margin α* over the cases and ICs (``case ic``); ``ics`` the ICs per case,
    ``nominal_fails`` the (case, IC) pairs left out of α* because the law fails there without
    disturbance; ``robust`` whether the criterion holds, ``holds`` whether the thesis's word
    agrees; ``draws`` the valid input-gain draws per level above 0 (the N of the study);
    ``reason`` all of it in words."""

    statement: Statement
    delta: float | str
    delta_censored: bool
    delta_by: str
    alpha: float | str
    alpha_censored: bool
    alpha_by: str
    ics: int
    nominal_fails: tuple[str, ...]
    robust: bool
    holds: bool
    draws: int
    reason: str
    delta_text: str
    alpha_text: str


def _thesis_rows(runs: pd.DataFrame, family: str, cases: Sequence[str], law: str
                 ) -> pd.DataFrame:
    """The runs of ``family``, ``cases`` and ``law`` at thesis fidelity, their IC as ``_ic``."""
    sel = runs[(runs["family"] == family) & (runs["case"].isin(list(cases)))
               & (runs["law"] == law) & (runs["fidelity"] == "thesis")]
    if sel.empty:
        raise ValueError(f"robustness: no {family} runs of {', '.join(cases)} ({law}) at thesis"
                         " fidelity")
    return sel.assign(_ic=sel["ic"].astype(str) if "ic" in sel else OWN_IC)


def judge(runs: pd.DataFrame, statement: Statement) -> Judgement:
    """Judge one thesis statement by criterion v2 over its whole scope (docs/robustness.md).

    The law is **robust** when (1) its input-gain margin δ* — the smallest margin of its
    cases from their own ICs, trivial cases left out — is at least :data:`ROBUST_MARGIN`
    (or every case is :data:`TRIVIAL`), and (2) its disturbance margin α* — the smallest
    deterministic margin (:func:`deterministic_margin`) over its cases and every IC of the
    frame (own and random) from which the undisturbed run succeeds — is at least
    :data:`ROBUST_ALPHA`. The statement holds when its word says what the criterion finds.

    ``runs``: a study's per-run frame (``family``, ``case``, ``law``, ``fidelity``, ``delta``,
    ``success``, optionally ``valid``, ``trivial`` and ``ic``); rows of other cases, laws and
    fidelities are ignored, cases absent from it are not judged. A ValueError if it lacks the
    statement's input-gain or disturbance runs.
    """
    st = statement
    gains = _thesis_rows(runs, INPUT_GAIN, st.cases, st.law)
    gains = gains[gains["_ic"] == OWN_IC]
    per_case, grid, draws = [], set(), 0
    for case in st.cases:
        g = gains[gains["case"] == case]
        if g.empty:
            continue
        lv = levels_of(g["delta"], g["success"], g.get("valid"))
        grid |= {x.delta for x in lv}
        draws = max(draws, max((x.n for x in lv if x.delta > 0), default=0))
        trivial = "trivial" in g and bool(g["trivial"].fillna(False).astype(bool).any())
        m = margin(lv, trivial=trivial)
        per_case.append((case, m, censored(m, lv)))
    if not per_case:
        raise ValueError(f"robustness: no input-gain runs of {st.section} from its own ICs")
    d, d_cens, d_by = _smallest(per_case)
    dist = _thesis_rows(runs, DISTURBANCE, st.cases, st.law)
    per_ic, fails, agrid = [], [], set()
    for (case, ic), g in dist.groupby(["case", "_ic"], sort=False):
        lv = levels_of(g["delta"], g["success"], g.get("valid"))
        agrid |= {x.delta for x in lv}
        m = deterministic_margin(lv)
        if m == FAILS_NOMINALLY:
            fails.append(f"{case} {ic}")
            continue
        per_ic.append((f"{case} {ic}", m, censored(m, lv)))
    a, a_cens, a_by = _smallest(per_ic) if per_ic else (FAILS_NOMINALLY, False, "")
    ics = int(dist.groupby("case")["_ic"].nunique().max())
    first = d == TRIVIAL or (not isinstance(d, str) and d >= ROBUST_MARGIN)
    second = not isinstance(a, str) and a >= ROBUST_ALPHA
    robust = first and second
    d_text = margin_text(d, d_cens, sorted(grid))
    a_text = margin_text(a, a_cens, sorted(agrid))

    def said(head: str, text: str, ok: bool, bound: float, by: str) -> str:
        """The margin in words, compared with the bound where it is a bare number, and the
        case (and IC) that sets it."""
        bare = text.replace(".", "", 1).isdigit()
        return (f"{head} {text}" + (f" {'≥' if ok else '<'} {bound:g}" if bare else "")
                + (f" (set by {by})" if by else ""))

    one = (said("(1) input-gain margin δ*", d_text, first, ROBUST_MARGIN, d_by)
           + ("; every case is trivial (the state never moves): judged by (2) alone"
              if d == TRIVIAL else ""))
    trivial_cases = [c for c, m, _ in per_case if m == TRIVIAL]
    if trivial_cases and d != TRIVIAL:
        one += f"; {', '.join(trivial_cases)} trivial (the state never moves), left out"
    if len(per_case) > 1:  # where each case's law breaks
        one += "; per case: " + ", ".join(f"{c} {margin_text(m, cen, sorted(grid))}"
                                          for c, m, cen in per_case)
    two = (said("(2) disturbance margin α*", a_text, second, ROBUST_ALPHA, a_by)
           + f" over {ics} IC{'s' if ics != 1 else ''} per case")
    if fails:
        two += f"; fails without disturbance from {len(fails)} (case, IC): {', '.join(fails)}"
    found = "robust" if robust else "not robust"
    return Judgement(st, d, d_cens, d_by, a, a_cens, a_by, ics, tuple(fails), robust,
                     robust == st.robust, draws, f"{one}; {two}: {found}", d_text, a_text)


def _smallest(items: list[tuple[str, float | str, bool]]) -> tuple[float | str, bool, str]:
    """(margin, censored, by) of the smallest of (label, margin, censored): a
    :data:`FAILS_NOMINALLY` wins, :data:`TRIVIAL` ones are left out (all trivial: trivial)."""
    for label, m, _ in items:
        if m == FAILS_NOMINALLY:
            return FAILS_NOMINALLY, False, label
    nums = [(float(m), c, label) for label, m, c in items if not isinstance(m, str)]
    if not nums:
        return TRIVIAL, False, ""
    lowest = min(v for v, _, _ in nums)
    at = [(c, label) for v, c, label in nums if v == lowest]
    return lowest, all(c for c, _ in at), at[0][1]


#: columns of :func:`judged_rows`, in order
JUDGED_COLUMNS = ("statement", "controller", "cases", "fidelity", "thesis_word",
                  "input_gain_margin", "input_gain_margin_censored", "input_gain_margin_shown",
                  "disturbance_margin", "disturbance_margin_censored",
                  "disturbance_margin_shown", "ics_per_case", "disturbance_source", "robust",
                  "holds", "draws", "reason")


def judged_rows(runs: pd.DataFrame) -> pd.DataFrame:
    """One judged row per thesis statement of :data:`STATEMENTS` with a case in ``runs``
    (the thesis's order), columns :data:`JUDGED_COLUMNS` (:func:`judge`; ``holds``: the
    thesis's word agrees with the criterion; ``*_shown``: the margin in words, "≥ …" when
    censored). The reproduction table names the verdicts
    (:func:`reports.reproduction.robustness_claims`)."""
    present = set(runs["case"]) if "case" in runs else set()
    rows = []
    for st in STATEMENTS:
        cases = [c for c in st.cases if c in present]
        if not cases:
            continue
        j = judge(runs, st)
        by_d = f" ({j.delta_by})" if j.delta_by else ""
        by_a = f" ({j.alpha_by})" if j.alpha_by else ""
        rows.append({"statement": st.section, "controller": st.law, "cases": " ".join(cases),
                     "fidelity": "thesis", "thesis_word": st.word,
                     "input_gain_margin": j.delta, "input_gain_margin_censored": j.delta_censored,
                     "input_gain_margin_shown": j.delta_text + by_d,
                     "disturbance_margin": j.alpha,
                     "disturbance_margin_censored": j.alpha_censored,
                     "disturbance_margin_shown": j.alpha_text + by_a, "ics_per_case": j.ics,
                     "disturbance_source": DISTURBANCE_SOURCE, "robust": j.robust,
                     "holds": j.holds, "draws": j.draws, "reason": j.reason})
    return pd.DataFrame(rows, columns=list(JUDGED_COLUMNS))


def per_level_table(runs: pd.DataFrame) -> pd.DataFrame:
    """The per-level table of a per-run frame: :func:`margin_table` per :data:`GROUP_KEYS`
    (the disturbance family's by :func:`deterministic_margin`), the runs it took and the
    thesis's word where the thesis has one (:func:`statement_of`) with the statement's
    section."""
    keys = list(GROUP_KEYS)
    if runs.empty:
        return pd.DataFrame(columns=[*keys, "margin", "margin_censored", "thesis_word",
                                     "statement", "runs"])
    rand = runs[runs["family"] != DISTURBANCE]
    parts = []
    if len(rand):
        parts.append(margin_table(rand, keys, trivial=rand.groupby(keys)["trivial"].any()))
    dist = runs[runs["family"] == DISTURBANCE]
    if len(dist):
        parts.append(margin_table(dist, keys, deterministic=True))
    table = pd.concat(parts, ignore_index=True)
    stated = [statement_of(c, law) for c, law in zip(table["case"], table["law"], strict=True)]
    at = table.columns.get_loc("margin_censored") + 1
    table.insert(at, "thesis_word", [st.word if st else "" for st in stated])
    table.insert(at + 1, "statement", [st.section if st else "" for st in stated])
    n = runs.groupby(keys).size().rename("runs").reset_index()
    return table.merge(n, on=keys, how="left")
