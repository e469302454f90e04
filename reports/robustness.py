"""Success rates and robustness margins of a robustness study (docs/robustness.md).

A study runs, per row (case × law × family), N draws at every level δ of a grid. This module
turns the stored outcome of each run into the table the report shows: per level the success
rate with its Clopper–Pearson 95 % interval (:func:`reports.stats.clopper_pearson`), and the
row's **margin** — the largest grid level up to which every level's lower bound is at least
``threshold`` (0.95) — or one of the two values that are not numbers, :data:`FAILS_NOMINALLY`
and :data:`TRIVIAL`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import pandas as pd

from .stats import clopper_pearson

__all__ = ["FAILS_NOMINALLY", "TRIVIAL", "Level", "levels_of", "margin", "margin_table",
           "ThesisWord", "THESIS_WORDS", "ROBUST_MARGIN", "Judgement", "judge", "judged_rows",
           "JUDGED_COLUMNS", "GROUP_KEYS", "INPUT_GAIN", "BELIEF", "DISTURBANCE"]

#: the row's nominal run (δ = 0) does not succeed: no level above it is meaningful
FAILS_NOMINALLY = "fails nominally"
#: the IC is the origin and nothing moves the state: every run "succeeds" without the law
TRIVIAL = "trivial"

#: the families of a study (the ``family`` column of its per-run frame; docs/robustness.md)
BELIEF, INPUT_GAIN, DISTURBANCE = "belief", "input_gain", "disturbance"
#: what one row of a study's margin table is
GROUP_KEYS = ("family", "case", "law", "fidelity")


@dataclass(frozen=True)
class ThesisWord:
    """What the thesis says of a case's law (the closing sentence of its simulation) and
    whether that word asserts robustness."""

    law: str
    word: str
    robust: bool
    source: str


_BS = ThesisWord("backstepping", "not robust", False, "thesis §4")
_ASMC = ThesisWord("asmc", "robust", True, "thesis §5.1")
#: the thesis's robustness word per case (docs/robustness.md, "The criterion for the thesis's
#: words"); the case presets of technical notes §4 name the laws
THESIS_WORDS: dict[str, ThesisWord] = {
    "bs_ppr_1": _BS, "bs_ppr_2": _BS, "bs_ppr_3": _BS,
    "asmc_fl_1": _ASMC, "asmc_fl_2": _ASMC, "asmc_fl_3": _ASMC,
    "asmcbf_fl_1": ThesisWord("asmc_bf", "robust … in the presence of external disturbances",
                              True, "thesis §5.1.3"),
}
#: criterion (1) of docs/robustness.md: the input-gain margin a robust law keeps
ROBUST_MARGIN = 0.2
#: the disturbance scale of criterion (2): the thesis's own disturbances
_ALPHA = 1.0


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
              valid: Sequence[bool] | None = None, level: float = 0.95) -> list[Level]:
    """Group runs by ``delta`` (sorted): count valid draws, successes and rejected draws."""
    df = pd.DataFrame({"delta": list(delta), "success": list(success)})
    df["valid"] = True if valid is None else list(valid)
    if df["delta"].isna().any():
        raise ValueError("robustness: a run has no level delta")
    out = []
    for d, g in df.groupby("delta", sort=True):
        ok = g[g["valid"]]
        k, n = int(ok["success"].astype(bool).sum()), len(ok)
        lo, hi = clopper_pearson(k, n, level)
        out.append(Level(float(d), n, k, int((~g["valid"]).sum()), lo, hi))
    return out


def margin(levels: Sequence[Level], *, trivial: bool = False,
           threshold: float = 0.95) -> float | str:
    """The row's margin (docs/robustness.md): :data:`TRIVIAL` if ``trivial``;
    :data:`FAILS_NOMINALLY` unless every run of the level δ = 0 succeeds (every draw is the
    belief there, so the level is one deterministic run however many draws it stands for);
    else the largest grid δ > 0 such that every level from the first above 0 up to and
    including it has a lower bound >= ``threshold``, or 0.0 when the first already has not (a
    level with no valid draw ends the levels counted)."""
    if trivial:
        return TRIVIAL
    levels = sorted(levels, key=lambda lv: lv.delta)
    if not levels or levels[0].delta != 0:
        raise ValueError("robustness: a margin needs the nominal level delta = 0")
    nominal = levels[0]
    if nominal.n == 0 or nominal.successes < nominal.n:
        return FAILS_NOMINALLY
    best = 0.0
    for lv in levels[1:]:
        if lv.n == 0 or not lv.lo >= threshold:
            break
        best = lv.delta
    return best


def margin_table(runs: pd.DataFrame, by: Sequence[str], *, trivial: pd.Series | None = None,
                 threshold: float = 0.95, level: float = 0.95) -> pd.DataFrame:
    """One row per group of ``by`` with ``margin`` and, per level, ``rate@δ``, ``lo@δ``,
    ``hi@δ``, ``n@δ`` and ``rejected@δ`` columns. ``runs`` needs ``delta``, ``success`` and
    optionally ``valid`` columns; ``trivial`` (indexed like the groups) marks trivial rows."""
    rows = []
    for key, g in runs.groupby(list(by), sort=True, dropna=False):
        key = key if isinstance(key, tuple) else (key,)
        lv = levels_of(g["delta"], g["success"], g["valid"] if "valid" in g else None, level)
        label = key if len(key) > 1 else key[0]  # how a Series indexed by the groups names it
        triv = trivial is not None and bool(trivial.get(label, False))
        row = dict(zip(by, key, strict=True))
        row["margin"] = margin(lv, trivial=triv, threshold=threshold)
        for x in lv:
            tag = f"{x.delta:g}"
            row.update({f"rate@{tag}": x.rate, f"lo@{tag}": x.lo, f"hi@{tag}": x.hi,
                        f"n@{tag}": x.n, f"rejected@{tag}": x.rejected})
        rows.append(row)
    return pd.DataFrame(rows)


@dataclass(frozen=True)
class Judgement:
    """A thesis word judged by the criterion of docs/robustness.md at ``thesis`` fidelity.

    ``margin`` is the input-gain margin (a grid δ, :data:`FAILS_NOMINALLY` or :data:`TRIVIAL`),
    ``disturbed`` whether the case's law succeeds under the thesis disturbances at α = 1,
    ``robust`` whether the criterion holds, ``holds`` whether the thesis's word agrees with it,
    ``draws`` the valid input-gain draws per level above 0 (the N of the study) and ``reason``
    the judgement in words."""

    case: str
    law: str
    word: str
    margin: float | str
    disturbed: bool
    robust: bool
    holds: bool
    draws: int
    reason: str


def _rows(runs: pd.DataFrame, family: str, case: str, law: str) -> pd.DataFrame:
    sel = runs[(runs["family"] == family) & (runs["case"] == case) & (runs["law"] == law)
               & (runs["fidelity"] == "thesis")]
    if sel.empty:
        raise ValueError(f"robustness: no {family} runs of {case} ({law}) at thesis fidelity")
    return sel


def _trivial(rows: pd.DataFrame) -> bool:
    return "trivial" in rows and bool(rows["trivial"].fillna(False).astype(bool).any())


def judge(runs: pd.DataFrame, case: str, *, law: str | None = None,
          threshold: float = 0.95, level: float = 0.95) -> Judgement:
    """Judge the thesis's word of ``case`` by the criterion of docs/robustness.md.

    The case's law is **robust** when (1) its input-gain margin at ``thesis`` fidelity is at
    least :data:`ROBUST_MARGIN` (0.2) — or is :data:`TRIVIAL`, when the word is judged by (2)
    alone — and (2) every valid run of the disturbance family at α = 1 succeeds. The word
    (:data:`THESIS_WORDS`) holds when it says what the criterion finds.

    Parameters
    ----------
    runs : pandas.DataFrame
        A study's per-run frame: ``family``, ``case``, ``law``, ``fidelity``, ``delta``,
        ``success``, optionally ``valid`` (a rejected draw is counted, not scored) and
        ``trivial``. Rows of other cases, laws, families and fidelities are ignored.
    case : str
        A case of :data:`THESIS_WORDS`.
    law : str, optional
        The case's law (default: the one the thesis's word is about).

    Raises
    ------
    ValueError
        If the case has no thesis word, or the frame lacks its input-gain runs or its run at
        α = 1.
    """
    if case not in THESIS_WORDS:
        raise ValueError(f"robustness: case {case!r} has no thesis word (known:"
                         f" {', '.join(THESIS_WORDS)})")
    word = THESIS_WORDS[case]
    law = word.law if law is None else law
    gains = _rows(runs, INPUT_GAIN, case, law)
    valid = gains["valid"] if "valid" in gains else None
    lv = levels_of(gains["delta"], gains["success"], valid, level)
    m = margin(lv, trivial=_trivial(gains), threshold=threshold)
    dist = _rows(runs, DISTURBANCE, case, law)
    at1 = dist[dist["delta"].astype(float) == _ALPHA]
    if "valid" in at1:
        at1 = at1[at1["valid"].astype(bool)]
    if at1.empty:
        raise ValueError(f"robustness: no valid run of {case} ({law}) at disturbance scale"
                         f" α = {_ALPHA:g}")
    disturbed = bool(at1["success"].astype(bool).all())
    first = m == TRIVIAL or (not isinstance(m, str) and m >= ROBUST_MARGIN)
    robust = first and disturbed
    if m == TRIVIAL:
        one = "(1) is trivial (the state never leaves the origin): judged by (2) alone"
    elif isinstance(m, str):
        one = f"(1) input-gain margin: {m}"
    else:
        one = f"(1) input-gain margin {m:g} {'≥' if first else '<'} {ROBUST_MARGIN:g}"
    two = (f"(2) {'succeeds' if disturbed else 'does not succeed'} under the thesis"
           f" disturbances at α = {_ALPHA:g}")
    found = "robust" if robust else "not robust"
    draws = max((x.n for x in lv if x.delta > 0), default=0)
    return Judgement(case, law, word.word, m, disturbed, robust, robust == word.robust, draws,
                     f"{one}; {two}: {found}")


#: columns of :func:`judged_rows`, in order
JUDGED_COLUMNS = ("case", "controller", "fidelity", "thesis_word", "input_gain_margin",
                  "succeeds_at_alpha_1", "robust", "holds", "draws", "reason")


def judged_rows(runs: pd.DataFrame) -> pd.DataFrame:
    """One judged row per case of :data:`THESIS_WORDS` in ``runs`` (the thesis's order),
    columns :data:`JUDGED_COLUMNS` (:func:`judge`; ``holds``: the thesis's word agrees with the
    criterion). The reproduction table names the verdicts
    (:func:`reports.reproduction.robustness_claims`)."""
    present = set(runs["case"]) if "case" in runs else set()
    rows = []
    for case in THESIS_WORDS:
        if case not in present:
            continue
        j = judge(runs, case)
        rows.append({"case": case, "controller": j.law, "fidelity": "thesis",
                     "thesis_word": j.word, "input_gain_margin": j.margin,
                     "succeeds_at_alpha_1": j.disturbed, "robust": j.robust, "holds": j.holds,
                     "draws": j.draws, "reason": j.reason})
    return pd.DataFrame(rows, columns=list(JUDGED_COLUMNS))
