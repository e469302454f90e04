"""Success rates, intervals and margins of robustness studies (reports/robustness.py,
docs/robustness.md)."""

import pandas as pd
import pytest

from reports.robustness import (
    FAILS_NOMINALLY,
    TRIVIAL,
    censored,
    deterministic_margin,
    levels_of,
    margin,
    margin_table,
    margin_text,
    succeeds,
)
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
    top = levels({0: 1, **every})
    # every level passes: 0.5 is the grid's limit, a lower bound of the margin, not the margin
    assert margin(top) == 0.5 and censored(margin(top), top)
    assert margin_text(margin(top), True, GRID) == "≥ 0.5 (grid limit)"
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


def test_a_censored_margin_is_flagged_and_written_as_a_lower_bound():
    every = {d: 200 for d in GRID[1:]}
    runs = study({0: 1, **every}).assign(case="a")
    broken = study({0: 1, **every, 0.5: 196}).assign(case="b")
    t = margin_table(pd.concat([runs, broken]), ["case"]).set_index("case")
    assert (t.loc["a", "margin"], bool(t.loc["a", "margin_censored"])) == (0.5, True)
    assert (t.loc["b", "margin"], bool(t.loc["b", "margin_censored"])) == (0.3, False)
    lv = levels_of(broken.delta, broken.success, broken.valid)
    assert margin_text(0.3, censored(0.3, lv), GRID) == "0.3"
    assert margin_text(0.0, False, GRID) == "< 0.05"  # the first level above 0 fails
    assert not censored(FAILS_NOMINALLY, lv) and not censored(TRIVIAL, lv)


def test_a_deterministic_family_has_no_interval_only_the_last_success():
    grid = (0.0, 0.1, 0.5, 1.0)
    lv = levels_of(grid, [True, True, False, True])
    assert deterministic_margin(lv) == 0.1 and not censored(0.1, lv)
    lv = levels_of(grid, [True] * 4)
    assert deterministic_margin(lv) == 1.0 and censored(1.0, lv)
    assert deterministic_margin(levels_of(grid, [False, True, True, True])) == FAILS_NOMINALLY
    assert deterministic_margin(levels_of(grid, [True, False, True, True])) == 0.0


def test_success_is_an_absolute_ultimate_bound_over_the_second_half():
    """Criterion v2: status ok and settled into the absolute band by T/2 (docs/robustness.md);
    nothing of it reads the IC."""
    assert succeeds("ok", True, 10.0, 20.0) and succeeds("ok", True, 0.0, 20.0)
    assert not succeeds("ok", True, 10.001, 20.0)
    assert not succeeds("ok", False, 3.0, 20.0)
    assert not succeeds("diverged", True, 3.0, 20.0)
    assert not succeeds("ok", True, float("inf"), 20.0)
