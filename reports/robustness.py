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

__all__ = ["FAILS_NOMINALLY", "TRIVIAL", "Level", "levels_of", "margin", "margin_table"]

#: the row's nominal run (δ = 0) does not succeed: no level above it is meaningful
FAILS_NOMINALLY = "fails nominally"
#: the IC is the origin and nothing moves the state: every run "succeeds" without the law
TRIVIAL = "trivial"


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
