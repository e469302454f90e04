"""Success rates, intervals and margins of robustness studies (reports/robustness.py,
docs/robustness.md)."""

import pandas as pd
import pytest

from reports.robustness import FAILS_NOMINALLY, TRIVIAL, levels_of, margin, margin_table
from reports.stats import clopper_pearson

GRID = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5)


def study(successes: dict[float, int], n: int = 200, rejected: dict[float, int] | None = None):
    """Runs of one row: at delta 0 one nominal run; elsewhere n valid draws of which
    ``successes[d]`` succeed, plus ``rejected[d]`` invalid draws."""
    rows = []
    for d in GRID:
        if d == 0:
            rows.append((0.0, successes[0] > 0, True))
            continue
        k = successes[d]
        rows += [(d, i < k, True) for i in range(n)]
        rows += [(d, False, False) for _ in range((rejected or {}).get(d, 0))]
    return pd.DataFrame(rows, columns=["delta", "success", "valid"])


def test_the_margin_is_the_last_level_of_an_unbroken_run_of_lower_bounds_at_095():
    # 197/200 is the least count whose lower bound reaches 0.95 (196 gives 0.9496)
    assert clopper_pearson(197, 200)[0] >= 0.95 > clopper_pearson(196, 200)[0]
    runs = study({0: 1, 0.05: 200, 0.1: 197, 0.2: 196, 0.3: 200, 0.5: 10})
    lv = levels_of(runs.delta, runs.success, runs.valid)
    assert [x.delta for x in lv] == list(GRID) and lv[0].n == 1
    assert margin(lv) == 0.1  # 0.3 passes again, but 0.2 broke the run


def test_the_nominal_level_is_one_run_judged_by_itself():
    def levels(successes):
        runs = study(successes)
        return levels_of(runs.delta, runs.success, runs.valid)

    assert margin(levels({0: 1, 0.05: 150, 0.1: 0, 0.2: 0, 0.3: 0, 0.5: 0})) == 0.0
    every = {d: 200 for d in GRID[1:]}
    assert margin(levels({0: 0, **every})) == FAILS_NOMINALLY
    assert margin(levels({0: 1, **every})) == 0.5
    assert margin([], trivial=True) == TRIVIAL
    with pytest.raises(ValueError, match="nominal level"):
        margin(levels_of([0.1], [True]))


def test_rejected_draws_are_counted_not_scored():
    runs = study({0: 1, 0.05: 200, 0.1: 200, 0.2: 197, 0.3: 190, 0.5: 0}, rejected={0.2: 50})
    t = margin_table(runs.assign(case="c", law="l"), ["case", "law"])
    assert t.loc[0, "margin"] == 0.2
    assert t.loc[0, "n@0.2"] == 200 and t.loc[0, "rejected@0.2"] == 50
    assert t.loc[0, "rate@0.2"] == pytest.approx(197 / 200)
    assert (t.loc[0, "lo@0.2"], t.loc[0, "hi@0.2"]) == pytest.approx(clopper_pearson(197, 200))


def test_a_table_has_one_row_per_group_and_marks_trivial_rows():
    a = study({0: 1, 0.05: 200, 0.1: 200, 0.2: 200, 0.3: 200, 0.5: 200}).assign(case="a")
    b = study({0: 1, 0.05: 200, 0.1: 200, 0.2: 200, 0.3: 200, 0.5: 200}).assign(case="b")
    t = margin_table(pd.concat([a, b]), ["case"], trivial=pd.Series({"b": True}))
    assert list(t["case"]) == ["a", "b"] and list(t["margin"]) == [0.5, TRIVIAL]
