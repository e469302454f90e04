"""``nhstab reproduce``: the main job, end to end through the runner, the store and reports."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from nhstab.store import Store
from runner.cli import run as nhstab
from runner.reproduce import CASES, plan


def test_plan_covers_every_case_fidelity_and_the_added_law():
    jobs = plan()
    assert len(jobs) == 7 * 3 + 3 + 7 * 2
    assert sum("controller.adaptation=oracle" in j for j in jobs) == 3
    added = [j for j in jobs if "controller=sigma_process" in j]
    assert {j[0] for j in added} == {f"case={c}" for c in CASES}
    assert all("fidelity=thesis" not in j for j in added)
    assert len(plan(("thesis",))) == 7 + 1


@pytest.mark.slow
def test_reproduce_writes_table_and_report_equal_to_the_store(tmp_path, capsys):
    store_dir, out = tmp_path / "res", tmp_path / "rep"
    assert nhstab(["reproduce", "--store", str(store_dir), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "38 rows" in printed and "report:" in printed
    table = pd.read_csv(out / "reproduction.csv")
    assert len(table) == 38
    assert (out / "reproduction.md").read_text().count("\n| ") >= 38
    html = (out / "report.html").read_text()
    assert "<svg" in html and "holds only with the virtual input" in html

    def row(case, controller, fidelity, adaptation=None):
        sel = (table.case == case) & (table.controller == controller) & \
            (table.fidelity == fidelity)
        if adaptation:
            sel &= table.adaptation == adaptation
        (i,) = table.index[sel]
        return table.loc[i]

    # the thesis's structural flaw, pinned: backstepping settles only with the virtual input
    assert row("bs_ppr_1", "backstepping", "thesis").verdict == "claim holds"
    assert row("bs_ppr_1", "backstepping", "chained").verdict == \
        "holds only with the virtual input"
    assert math.isnan(row("bs_ppr_1", "backstepping", "chained").settling_s)  # empty cell
    assert row("bs_ppr_1", "sigma_process", "physical").verdict == "no claim"
    assert row("bs_ppr_1", "sigma_process", "physical").settled
    assert row("asmcbf_fl_1", "asmc_bf", "thesis", "oracle").verdict == "claim holds"
    assert bool(row("asmc_fl_2", "asmc", "thesis").trivial_ic)
    # every number in the table is the stored one
    runs = Store(store_dir).load_runs()
    key = ["controller", "fidelity", "ic_mapping", "adaptation", "settling_s", "final_norm",
           "max_abs_theta_deg", "peak_v2", "energy"]
    for _, r in table.iterrows():
        match = runs[(runs.controller == r.controller) & (runs.fidelity == r.fidelity)
                     & (runs.ic_mapping == r.ic_mapping)
                     & (runs.final_norm.astype(float).round(12) == round(r.final_norm, 12)
                        if r.final_norm == r.final_norm else runs.final_norm.isna())]
        assert len(match) >= 1, r.to_dict()
        stored = match.iloc[0]
        for col in key[4:]:
            a, b = float(stored[col]), float(r[col]) if r[col] == r[col] else math.inf
            if math.isinf(a):
                assert math.isinf(b) or math.isnan(float(r[col])), (col, r.to_dict())
            else:
                assert a == pytest.approx(b, rel=1e-9, abs=1e-300), (col, r.case, r.fidelity)
    # a second reproduce finds everything stored and gives the same table
    assert nhstab(["reproduce", "--store", str(store_dir), "--out", str(out)]) == 0
    assert "0 run, 36 already stored" in capsys.readouterr().out
    pd.testing.assert_frame_equal(table, pd.read_csv(out / "reproduction.csv"))


@pytest.mark.parametrize(("args", "words"), [
    (["--fidelity", "thesis,quantum"], "--fidelity"),
    (["--horizon", "-1"], "--horizon"),
    (["case=bs_ppr_1"], "case"),
    (["sim.dt=-1"], "sim.dt"),
])
def test_reproduce_bad_input(tmp_path, capsys, args, words):
    code = nhstab(["reproduce", "--store", str(tmp_path / "res"), "--out",
                   str(tmp_path / "rep"), *args])
    assert code == 2
    assert words in capsys.readouterr().err
    assert not (tmp_path / "rep" / "reproduction.csv").exists()
