"""Tests of reports/: figures, tables, verdicts, self-contained HTML (issue 5).

The runs come from ``nhstab.simulate`` written into a real ``nhstab.store.Store``
(tests/reports_store.py); every number a report shows is compared with that store.
"""

from __future__ import annotations

import csv
import math
import re
import time
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest
from cases import case
from reports_store import (
    Spec,
    parse_tables,
    reproduction_specs,
    simulate_into,
    sweep_specs,
)

import reports
from nhstab.store import Store
from reports import figures as F
from reports import reproduction as R
from reports.html import ReportOptions, inline_svg
from reports.tables import format_value

EVIL = "<script>alert(1)</script>"
SWEEP = "test-sweep"
N_SWEEP = 16


# --------------------------------------------------------------------------------------------
# Fixtures: one store for the module
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def store(tmp_path_factory):
    st = Store(tmp_path_factory.mktemp("store"))
    ids = simulate_into(st, reproduction_specs())
    sweep = simulate_into(st, sweep_specs(N_SWEEP), trajectories=False, sweep_id=SWEEP)
    st.write_sweep_manifest(SWEEP, sweep, {"command": "test"})
    st.ids = ids  # the reproduction runs
    st.sweep = sweep
    return st


@pytest.fixture(scope="module")
def runs(store):
    return store.load_runs().set_index("run_id", drop=False)


def _where(**kw) -> str:
    return " AND ".join(f'"{k}" = \'{v}\'' for k, v in kw.items())


def _one(store, **kw) -> str:
    if "fidelity" in kw and "ic_mapping" not in kw:  # the reproduction also runs chart ICs
        kw["ic_mapping"] = "chart" if kw["fidelity"] == "physical" else "positional"
    ids = reports.select_runs(store, where=_where(**kw) + " AND sweep_id IS NULL")
    assert len(ids) == 1, (kw, ids)
    return ids[0]


def _traj(store, **kw) -> pd.DataFrame:
    return store.load_trajectory(_one(store, **kw))


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------
def _check_svg(svg: str) -> ET.Element:
    root = ET.fromstring(svg.encode())
    assert root.tag.endswith("svg")
    assert svg.count("<path") > 10, "a figure without drawn paths"
    assert "dc:date" not in svg and "<dc:date>" not in svg
    return root


def _figure_calls(store):
    bf = _traj(store, case="asmcbf_fl_1", fidelity="thesis", adaptation="leakage")
    bf_oracle = _traj(store, case="asmcbf_fl_1", fidelity="thesis", adaptation="oracle")
    fl_phys = _traj(store, case="asmc_fl_3", controller="asmc", fidelity="physical")
    ppr_phys = _traj(store, case="bs_ppr_1", controller="backstepping", fidelity="physical")
    bs = _traj(store, case="bs_ppr_1", controller="backstepping", fidelity="thesis")
    sweep = store.load_runs(f"sweep_id = '{SWEEP}'")
    return {
        "states": lambda: F.states_figure(bs),
        "inputs": lambda: F.inputs_figure(fl_phys, w_applied=False),
        "surfaces": lambda: F.surfaces_figure(bf),
        "disturbance": lambda: F.disturbance_figure([("leakage", bf), ("oracle", bf_oracle)]),
        "overlay": lambda: F.overlay_figure([("thesis", bs), ("physical", ppr_phys)],
                                            ["norm_inf", "x5", "v2", "w"], band=[0.05, 0.05]),
        "arm_free_link": lambda: F.arm_figure(fl_phys, plant="free_link", link_length=1.0),
        "arm_ppr": lambda: F.arm_figure(ppr_phys, plant="ppr", link_length=0.5),
        "histogram": lambda: F.settling_histogram(sweep),
        "success": lambda: F.success_rate_figure(sweep, "fidelity"),
        "roa": lambda: F.roa_scatter(sweep, "ic_x", "ic_theta"),
    }


def test_every_figure_is_a_nonempty_deterministic_svg(store):
    for name, make in _figure_calls(store).items():
        a, b = make(), make()
        assert a == b, f"{name}: two renderings differ"
        _check_svg(a)
        assert len(a) < 400_000, f"{name}: {len(a)} bytes"


def test_figures_refuse_what_the_run_lacks(store):
    bs = _traj(store, case="bs_ppr_1", controller="backstepping", fidelity="thesis")
    with pytest.raises(ValueError, match="no sliding surface"):
        F.surfaces_figure(bs)
    with pytest.raises(ValueError, match="records no estimate"):
        F.disturbance_figure([("bs", bs)])
    with pytest.raises(ValueError, match="plant coordinates"):
        F.arm_figure(bs, plant="ppr", link_length=0.5)
    with pytest.raises(ValueError, match="no column"):
        F.roa_scatter(store.load_runs(), "ic_x", "nope")


def test_histogram_counts_not_settled_apart(store):
    sweep = store.load_runs(f"sweep_id = '{SWEEP}'")
    n_settled = int((sweep["status"].eq("ok") & sweep["settled"]).sum())
    n_not = int((sweep["status"].eq("ok") & ~sweep["settled"]).sum())
    assert n_settled and n_not, "the test sweep should have both outcomes"
    svg = F.settling_histogram(sweep)
    # matplotlib writes each text as a comment beside its glyph paths
    assert f"of the {n_settled} settled runs" in svg
    assert f"Outcomes of all {len(sweep)} runs" in svg
    assert f"<!-- {n_not} -->" in svg


def test_decimation_keeps_the_envelope():
    t = np.linspace(0, 10, 10_001)
    y = np.sign(np.sin(400 * t)) * (1 + t)  # chattering with a growing envelope
    y[5000] = 50.0
    td, yd = F._decimate(t, y, 600)
    assert len(td) <= 602
    assert yd.max() == 50.0 and yd.min() == y.min()
    assert td[0] == t[0] and td[-1] == t[-1]
    assert np.all(np.diff(td) > 0)
    # every bucket of 33 samples keeps its extremes: the envelope's upper edge is intact
    assert np.max(np.abs(np.interp(t[::500], td, np.maximum.accumulate(yd)) -
                         np.maximum.accumulate(y)[::500])) < 0.2


def test_tick_text_has_no_mathtext():
    assert F._tick_text(1e-3) == "10⁻³"
    assert F._tick_text(0.01) == "0.01"
    assert F._tick_text(-1000) == "−10³"
    assert F._tick_text(0) == "0"


def test_outcome_order_and_statuses():
    assert F.outcome("failed", True) == "failed"
    assert F.outcome("diverged", False) == "diverged"
    assert F.outcome("left_domain", False) == "left domain"
    assert F.outcome("ok", True) == "settled"
    assert F.outcome("ok", False) == "not settled"
    assert F.outcome("ok", float("nan")) == "not settled"


# --------------------------------------------------------------------------------------------
# HTML: self-contained, escaped
# --------------------------------------------------------------------------------------------
def _assert_self_contained(html: str) -> None:
    assert "http://" not in html and "https://" not in html
    assert re.search(r"<script[^>]*\bsrc\s*=", html, re.I) is None
    assert "@import" not in html
    assert re.search(r"<link[^>]*rel=\"?stylesheet", html, re.I) is None
    for attr, value in re.findall(r"\b(src|href|xlink:href|action|poster)\s*=\s*\"([^\"]*)\"",
                                  html, re.I):
        assert value.startswith(("#", "data:")), f"{attr}={value!r} points outside the page"
    for value in re.findall(r"url\(\s*['\"]?([^'\")]*)", html):
        assert value.startswith(("#", "data:")), f"url({value}) points outside the page"
    assert html.count("<script") == 1, "exactly one (inline) script: the table sorter"


def test_comparison_report_is_self_contained(store, tmp_path):
    ids = reports.select_runs(store, where=_where(case="asmc_fl_3") + " AND sweep_id IS NULL")
    out = reports.build_report(store, ids, title="asmc_fl_3 at every fidelity",
                               command="nhstab report --where ...", out_path=tmp_path / "r.html")
    html = out.read_text()
    _assert_self_contained(html)
    assert html.count("<figure") >= 4
    for rid in ids:
        assert rid in html  # provenance lists each run id


def test_svg_inlining_prefixes_ids_and_drops_namespaces(store):
    svg = F.surfaces_figure(_traj(store, case="asmcbf_fl_1", fidelity="thesis",
                                  adaptation="leakage"))
    out = str(inline_svg(svg, "fig7", label='a "quoted" <label>'))
    assert out.startswith("<svg") and "xmlns" not in out and "<metadata" not in out
    ids = re.findall(r'\bid="([^"]+)"', out)
    assert ids and all(i.startswith("fig7-") for i in ids)
    refs = re.findall(r'href="#([^"]+)"', out) + re.findall(r"url\(#([^)]+)\)", out)
    assert refs and all(r in ids for r in refs), "every reference points at a prefixed id"
    assert 'aria-label="a &#34;quoted&#34; &lt;label&gt;"' in out
    with pytest.raises(ValueError, match="prefix"):
        inline_svg(svg, "1bad")


def test_autoescape(tmp_path):
    st = Store(tmp_path / "evil")
    c = case("asmc_fl_3")
    ids = simulate_into(st, [
        Spec(c, c.law, "thesis", "leakage", c.ic, extra=(("case", EVIL), ("note", EVIL))),
    ])
    out = reports.build_report(st, ids, title=f"title {EVIL}", command=f"nhstab report {EVIL}",
                               out_path=tmp_path / "evil.html")
    html = out.read_text()
    assert EVIL not in html
    # in the summary table, the "common to all runs" line and the run's section title
    assert html.count("&lt;script&gt;alert(1)&lt;/script&gt;") >= 3
    assert html.count("<script") == 1
    _assert_self_contained(html)


# --------------------------------------------------------------------------------------------
# Numbers in the page equal those in the store
# --------------------------------------------------------------------------------------------
def _check_cells_against(keys, rows, stored: pd.DataFrame, id_col: str = "run_id"):
    """Each cell's exact value (data-value) and its text agree with the stored row."""
    assert id_col in keys
    checked = 0
    for row in rows:
        cells = dict(zip(keys, row, strict=True))
        rec = stored.loc[cells[id_col][0]]
        for key, (value, text) in cells.items():
            v = rec[key]
            if key == "settling_s" and not bool(rec["settled"]):
                assert text == "not settled" and value == ""
                continue
            if isinstance(v, bool | np.bool_):
                assert value == ("1" if v else "0")
            elif isinstance(v, float | np.floating):
                if math.isnan(v) or math.isinf(v):
                    assert value == "", (key, value, v)
                else:
                    assert float(value) == float(v), (key, value, v)
                    checked += 1
            elif v is not None and not (isinstance(v, float) and math.isnan(v)):
                assert value == str(v)
            assert text == format_value(key, v), (key, text, v)
    return checked


def test_summary_table_numbers_equal_the_store(store, runs, tmp_path):
    ids = reports.select_runs(store, where=_where(case="asmc_fl_1") + " AND sweep_id IS NULL")
    assert len(ids) == 7  # 3 fidelities + thesis and chained from the chart IC + 2 sigma_process
    html = reports.build_report(store, ids, title="t", command="c",
                                out_path=tmp_path / "s.html").read_text()
    t = parse_tables(html)["summary-table"]
    assert len(t["rows"]) == len(ids)
    assert {"settling_s", "final_norm", "peak_v2", "status", "fidelity"} <= set(t["keys"])
    checked = _check_cells_against(t["keys"], t["rows"], runs)
    assert checked >= 5 * 5
    shown = [dict(zip(t["keys"], r, strict=True))["run_id"][0] for r in t["rows"]]
    assert shown == ids


def test_sweep_report_statistics_and_table(store, runs, tmp_path):
    ids = reports.select_runs(store, sweep=SWEEP)
    assert ids == store.sweep_run_ids(SWEEP)
    out = reports.build_report(store, ids, title="sweep", command="nhstab report --sweep",
                               out_path=tmp_path / "sw.html", sweep_id=SWEEP,
                               options={"sweep_threshold": 10, "roa_axes": ["ic_x", "ic_y"]})
    html = out.read_text()
    _assert_self_contained(html)
    assert html.count("<figure") == 3  # histogram, success rate, region of attraction
    t = parse_tables(html)["summary-table"]
    assert len(t["rows"]) == N_SWEEP
    _check_cells_against(t["keys"], t["rows"], runs)
    # below the threshold the same runs get trajectory figures instead: none is stored here
    few = reports.build_report(store, ids[:2], title="few", command="c",
                               out_path=tmp_path / "few.html").read_text()
    assert few.count("no trajectory is stored") == 2 and "<figure" not in few


def test_figures_follow_what_the_runs_have(store, tmp_path):
    def page(**kw):
        ids = reports.select_runs(store, where=_where(**kw) + " AND sweep_id IS NULL")
        return reports.build_report(store, ids, title="t", command="c",
                                    out_path=tmp_path / "p.html").read_text()

    bs = page(case="bs_ppr_1", controller="backstepping", fidelity="thesis")
    assert "Sliding surfaces" not in bs and "arm&#39;s motion" not in bs
    assert "Cf. thesis fig. 4.2" in bs and "Cf. thesis fig. 4.3" in bs
    sm = page(case="asmc_fl_1", controller="asmc", fidelity="thesis")
    assert "Sliding surfaces" in sm and "Cf. thesis fig. 5.3" in sm
    phys = page(case="asmc_fl_1", controller="asmc", fidelity="physical")
    assert "arm&#39;s motion" in phys and "link length 2d = 1 m" in phys


def test_select_runs(store):
    every = reports.select_runs(store)
    assert len(every) == len(store.ids) + N_SWEEP
    phys = reports.select_runs(store, where="fidelity = 'physical'")
    assert phys and set(phys) < set(every)
    both = reports.select_runs(store, sweep=SWEEP, where="fidelity = 'thesis'")
    assert both and set(both) < set(store.sweep) and len(both) < N_SWEEP
    picked = reports.select_runs(store, run_ids=[every[3], every[1]])
    assert picked == [every[3], every[1]]
    assert reports.select_runs(store, run_ids=[every[0]], where="fidelity = 'nope'") == []
    with pytest.raises(ValueError, match="not in the store"):
        reports.select_runs(store, run_ids=["0123456789abcdef"])
    with pytest.raises(ValueError, match="not in the store"):
        reports.build_report(store, ["0123456789abcdef"], title="t", command="c",
                             out_path="/nonexistent/never.html")
    with pytest.raises(ValueError, match="empty"):
        reports.build_report(store, [], title="t", command="c", out_path="/nonexistent/x")


def test_report_options_are_validated():
    assert ReportOptions.from_mapping(None) == ReportOptions()
    assert ReportOptions.from_mapping({"sweep_threshold": 5}).sweep_threshold == 5
    with pytest.raises(ValueError, match="unknown report option"):
        ReportOptions.from_mapping({"sweep_treshold": 5})
    with pytest.raises(ValueError, match="integer"):
        ReportOptions.from_mapping({"detail_runs": "2"})
    with pytest.raises(ValueError, match="two column names"):
        ReportOptions.from_mapping({"roa_axes": "ic_x"})


# --------------------------------------------------------------------------------------------
# Verdict rules (issue 5), every branch
# --------------------------------------------------------------------------------------------
def _row(**kw):
    base = dict(status="ok", controller="asmc", fidelity="thesis", settled=True,
                settling_s=4.0, claimed_settling_s=7.0)
    base.update(kw)
    return base


#: reference rows: one that meets the claim, one that does not, one that diverged
_MEETS, _MISSES = _row(settling_s=5.0), _row(settled=False, settling_s=math.inf)
_DIVERGED = _row(status="diverged", settled=False, settling_s=math.inf)

#: (row, thesis reference, chained(chart) reference, expected verdict)
VERDICT_CASES = [
    # status first, whatever the numbers say
    (_row(status="failed"), None, None, "failed"),
    (_row(status="failed", controller="sigma_process"), None, None, "failed"),
    (_row(status="diverged", settled=False, settling_s=math.inf), None, None, "diverged"),
    (_row(status="left_domain", fidelity="physical"), _MEETS, _MEETS, "left domain"),
    # the added law; a row the runner marked; no claimed time
    (_row(controller="sigma_process", fidelity="chained"), _MEETS, None, "no claim"),
    (_row(controller="sigma_process", settled=False, settling_s=math.inf), None, None,
     "no claim"),
    (_row(no_claim_reason="horizon 6 s is shorter than the claimed 7 s"), None, None,
     "no claim"),
    (_row(claimed_settling_s=math.nan), None, None, "no claim"),
    # thesis rows
    (_row(), None, None, "claim holds"),
    (_row(settling_s=7.0), None, None, "claim holds"),  # "settles < 7 s" read as <=
    (_row(settling_s=7.001), None, None, "claim fails"),
    (_row(settled=False, settling_s=math.inf), None, None, "claim fails"),
    (_row(settled=False, settling_s=3.0), None, None, "claim fails"),  # the flag decides
    # chained(M) against thesis(M)
    (_row(fidelity="chained"), _MISSES, None, "claim holds"),
    (_row(fidelity="chained", settled=False, settling_s=math.inf), _MEETS, None,
     "holds only with the virtual input"),
    (_row(fidelity="chained", settled=False, settling_s=math.inf), _MISSES, None,
     "claim fails"),
    (_row(fidelity="chained", settled=False, settling_s=math.inf), None, None, "claim fails"),
    # physical against chained(chart), then thesis(chart)
    (_row(fidelity="physical", settling_s=6.5), _MISSES, _MISSES, "claim holds"),
    (_row(fidelity="physical", settling_s=9.0), _MEETS, _MEETS, "fails on the plant"),
    (_row(fidelity="physical", settling_s=9.0), _MISSES, _MEETS, "fails on the plant"),
    (_row(fidelity="physical", settling_s=9.0), _MEETS, _MISSES,
     "holds only with the virtual input"),
    (_row(fidelity="physical", settled=False, settling_s=math.inf), _MISSES, _MISSES,
     "claim fails"),
    (_row(fidelity="physical", settled=False, settling_s=math.inf), None, None, "claim fails"),
    (_row(fidelity="physical", settled=False, settling_s=math.inf), _DIVERGED, _DIVERGED,
     "claim fails"),
]


@pytest.mark.parametrize(("row", "thesis", "chained", "expected"), VERDICT_CASES)
def test_verdict_rules(row, thesis, chained, expected):
    assert R.verdict(row, thesis, chained) == expected
    assert R.verdict(pd.Series(row), thesis and pd.Series(thesis), chained) == expected


def test_verdict_rejects_an_unknown_fidelity():
    with pytest.raises(ValueError, match="fidelity"):
        R.verdict(_row(fidelity="chained-ish"), None)


def _synthetic(rows):
    base = dict(plant="free_link", ic_mapping="positional", adaptation="leakage",
                trivial_ic=False, claimed_surface_s=5.0, surface_settling_s=2.0,
                final_norm=0.001, max_abs_theta_deg=10.0, peak_v1=1.0, peak_v2=2.0,
                peak_force=math.nan, force_energy=math.nan, energy=3.0, chattering_tv_v2=4.0,
                disturbance="none")
    return pd.DataFrame([{**base, "run_id": f"r{i}", **r} for i, r in enumerate(rows)])


def _trow(case, fidelity, mapping, settling, claimed, controller="asmc", status="ok", **kw):
    return dict(case=case, controller=controller, fidelity=fidelity, ic_mapping=mapping,
                status=status, settled=math.isfinite(settling), settling_s=settling,
                claimed_settling_s=claimed, **kw)


def test_reproduction_verdicts_compare_like_with_like():
    """Issue 9: chained(M) against thesis(M); physical against chained(chart), then
    thesis(chart); literal verdicts, in the table's order (case, law, adaptation, mapping,
    fidelity)."""
    inf = math.inf
    df = _synthetic([
        # physical fails where chained(chart) holds: the plant's fault
        _trow("c_plant", "physical", "chart", inf, 6.0),
        _trow("c_plant", "thesis", "positional", 5.0, 6.0),
        _trow("c_plant", "chained", "positional", inf, 6.0),
        _trow("c_plant", "thesis", "chart", 5.0, 6.0),
        _trow("c_plant", "chained", "chart", 5.5, 6.0),
        # thesis(chart) holds, chained(chart) does not: only with w, although thesis(pos) fails
        _trow("c_virtual", "thesis", "positional", 7.0, 6.0),
        _trow("c_virtual", "chained", "positional", inf, 6.0),
        _trow("c_virtual", "thesis", "chart", 5.0, 6.0),
        _trow("c_virtual", "chained", "chart", inf, 6.0),
        _trow("c_virtual", "physical", "chart", inf, 6.0),
        # thesis(pos) holds but thesis(chart) does not: physical and chained(chart) fail
        _trow("c_fails", "thesis", "positional", 5.0, 6.0),
        _trow("c_fails", "chained", "positional", inf, 6.0),
        _trow("c_fails", "thesis", "chart", 7.8, 6.0),
        _trow("c_fails", "chained", "chart", inf, 6.0),
        _trow("c_fails", "physical", "chart", inf, 6.0),
        # one row for both mappings is the reference of either; a diverged physical run
        _trow("c_same", "thesis", "positional = chart", 0.0, 5.0, trivial_ic=True),
        _trow("c_same", "chained", "positional = chart", inf, 5.0, trivial_ic=True,
             disturbance="thesis"),
        _trow("c_same", "physical", "chart", inf, 5.0, status="diverged", trivial_ic=True),
        _trow("c_same", "chained", "positional", 5.9, 5.0, controller="sigma_process",
             adaptation=None),
        # a row the runner marked (an override changed the case)
        _trow("c_over", "thesis", "positional", 1.0, 6.0, no_claim_reason="the override"
             " plant.m=2 changes what the case preset sets"),
    ])
    t = R.reproduction_table(df)
    assert list(t.columns) == list(R.COLUMNS)
    got = [(r.case, r.controller, r.fidelity, r.ic_mapping, r.verdict, r.counted)
           for r in t.itertuples()]
    assert got == [
        ("c_fails", "asmc", "thesis", "positional", "claim holds", True),
        ("c_fails", "asmc", "chained", "positional", "holds only with the virtual input", True),
        ("c_fails", "asmc", "thesis", "chart", "claim fails", False),
        ("c_fails", "asmc", "chained", "chart", "claim fails", False),
        ("c_fails", "asmc", "physical", "chart", "claim fails", True),
        ("c_over", "asmc", "thesis", "positional", "no claim", True),
        ("c_plant", "asmc", "thesis", "positional", "claim holds", True),
        ("c_plant", "asmc", "chained", "positional", "holds only with the virtual input", True),
        ("c_plant", "asmc", "thesis", "chart", "claim holds", False),
        ("c_plant", "asmc", "chained", "chart", "claim holds", False),
        ("c_plant", "asmc", "physical", "chart", "fails on the plant", True),
        ("c_same", "asmc", "thesis", "positional = chart", "claim holds", True),
        ("c_same", "asmc", "chained", "positional = chart", "holds only with the virtual input",
         True),
        ("c_same", "asmc", "physical", "chart", "diverged", True),
        ("c_same", "sigma_process", "chained", "positional", "no claim", False),
        ("c_virtual", "asmc", "thesis", "positional", "claim fails", True),
        ("c_virtual", "asmc", "chained", "positional", "claim fails", True),
        ("c_virtual", "asmc", "thesis", "chart", "claim holds", False),
        ("c_virtual", "asmc", "chained", "chart", "holds only with the virtual input", False),
        ("c_virtual", "asmc", "physical", "chart", "holds only with the virtual input", True),
    ]
    notes = dict(zip(zip(t.case, t.fidelity, t.ic_mapping, strict=True), t.note, strict=True))
    assert t.loc[t.case == "c_over", "no_claim_reason"].tolist() == [
        "the override plant.m=2 changes what the case preset sets"]
    assert set(t.loc[t.case != "c_over", "no_claim_reason"].fillna("")) == {""}
    assert notes[("c_same", "thesis", "positional = chart")] == (
        "both IC mappings give this chained state: one row for both; starts at the origin and"
        " never leaves the settling band")
    assert notes[("c_same", "chained", "positional = chart")] == (
        "both IC mappings give this chained state: one row for both; starts at the origin and"
        " is pushed out of the settling band by the thesis disturbance")
    assert notes[("c_plant", "thesis", "chart")] == (
        "reference for chained and physical from the chart IC; not counted")
    # not settled: empty, never a number
    assert t.loc[~t["settled"], "settling_s"].isna().all()
    assert t.loc[t["settled"], "settling_s"].notna().all()


def test_reproduction_summary_counts_cases_in_plain_words():
    inf = math.inf
    df = _synthetic([
        _trow("a", "thesis", "positional", 5.0, 6.0),
        _trow("a", "chained", "positional", inf, 6.0),
        _trow("a", "physical", "chart", inf, 6.0),
        _trow("a", "thesis", "chart", 5.0, 6.0),
        _trow("a", "chained", "chart", 5.0, 6.0),
        _trow("b", "thesis", "positional = chart", 0.0, 5.0, trivial_ic=True,
             disturbance="thesis"),
        _trow("b", "chained", "positional = chart", inf, 5.0, trivial_ic=True,
             disturbance="thesis"),
        _trow("b", "physical", "chart", inf, 5.0, trivial_ic=True, disturbance="thesis"),
        _trow("b", "thesis", "positional = chart", 0.0, 5.0, trivial_ic=True,
             disturbance="thesis", adaptation="oracle"),
        _trow("a", "chained", "positional", 4.0, 6.0, controller="sigma_process",
             adaptation=None, run_id="s1"),
        _trow("b", "chained", "positional", 0.0, 5.0, controller="sigma_process",
             adaptation=None, trivial_ic=True, run_id="s0"),
        _trow("c", "chained", "positional", 0.0, 5.0, controller="sigma_process",
             adaptation=None, trivial_ic=True, run_id="s0"),
    ])
    t = R.reproduction_table(df)
    assert R.summary_lines(t) == [
        "thesis: 2 of 2 thesis claims hold (1 trivially, starting at the origin and never"
        " leaving the settling band: b).",
        "chained: 0 of 2 thesis claims hold; 2 claims hold only with the virtual input (a; b,"
        " which starts at the origin and is pushed out of the settling band by the thesis"
        " disturbance).",
        "physical: 0 of 2 thesis claims hold; 1 claim holds only with the virtual input (b,"
        " which starts at the origin and is pushed out of the settling band by the thesis"
        " disturbance); 1 claim fails on the plant (a).",
        "Not counted: from the chart IC (the IC of physical) the thesis form meets the claim in"
        " 1 of 1 case where it differs from the positional IC; in b both IC mappings give"
        " the same chained state, so one row stands for both.",
        "Not counted: b with the oracle estimator (non-causal, notes §4): thesis (positional ="
        " chart IC): claim holds.",
        "sigma_process (added law, no thesis claim; run without disturbance) settled in 2 of 2"
        " distinct runs at chained; 1 of these starts at the origin, trivial for it too (b and"
        " c share one run).",
    ]


def test_reproduction_table_rejects_bad_input():
    df = _synthetic([dict(case="a", controller="asmc", fidelity="thesis", status="ok",
                          settled=True, settling_s=1.0, claimed_settling_s=2.0)] * 2)
    with pytest.raises(ValueError, match="two runs for one row"):
        R.reproduction_table(df)
    with pytest.raises(ValueError, match="claimed_settling_s"):
        R.reproduction_table(df.drop(columns=["claimed_settling_s"]).iloc[:1])


# --------------------------------------------------------------------------------------------
# The reproduction table, CSV and report against the store
# --------------------------------------------------------------------------------------------
_KEY = ("case", "controller", "fidelity", "ic_mapping", "adaptation")


def _key_of(get) -> tuple:
    return tuple("" if get(k) is None or (isinstance(get(k), float) and math.isnan(get(k)))
                 else str(get(k)) for k in _KEY)


@pytest.fixture(scope="module")
def repro(store, tmp_path_factory):
    runs = store.load_runs(where="run_id IN (" + ", ".join(f"'{r}'" for r in store.ids) + ")")
    table = R.reproduction_table(runs)
    out = tmp_path_factory.mktemp("repro")
    csv_path, md_path = R.write_table(table, out)
    t0, c0 = time.perf_counter(), time.process_time()
    html_path = reports.build_reproduction_report(store, table, store.ids,
                                                  command="nhstab reproduce",
                                                  out_path=out / "report.html")
    times = (time.perf_counter() - t0, time.process_time() - c0)
    return runs, table, csv_path, md_path, html_path, times


def test_reproduction_csv_equals_the_store(repro):
    runs, table, csv_path, md_path, _, _ = repro
    with csv_path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == list(R.COLUMNS)
    # 7 cases x (3 fidelities + 2 chart) + 5 oracle + 7 x 2 sigma
    assert len(rows) == len(runs) == 54
    stored = {_key_of(r.get): r for _, r in runs.iterrows()}
    assert len(stored) == len(runs)
    for row in rows:
        rec = stored[_key_of(lambda k, row=row: row[k] or None)]
        for col in R.COLUMNS:
            if col in ("verdict", "counted", "note", "no_claim_reason"):  # derived
                continue
            v, cell = rec[col], row[col]
            if col == "settling_s" and not rec["settled"]:
                assert cell == "", "a run that did not settle has no settling time"
            elif isinstance(v, bool | np.bool_):
                assert cell == str(bool(v))
            elif isinstance(v, float | np.floating):
                if math.isfinite(v):
                    assert float(cell) == float(v), (col, cell, v)
                else:
                    assert cell == "", (col, cell, v)
            elif v is None:
                assert cell == ""
            else:
                assert cell == str(v)
    md = [[c.strip() for c in line.strip("|").split(" | ")]
          for line in md_path.read_text().splitlines()]
    assert len(md) == 2 + len(rows) and md[0] == list(R.COLUMNS)
    col = md[0].index("settling_s")
    for line, row in zip(md[2:], rows, strict=True):
        assert (line[col] == "not settled") == (row["settled"] == "False")
        if row["settled"] == "True":
            assert line[col] == format_value("settling_s", float(row["settling_s"]))


def test_reproduction_verdicts_follow_the_rules(repro):
    _, table, *_ = repro
    ref = {(r.case, r.controller, r.adaptation, r.fidelity, r.ic_mapping): r._asdict()
           for r in table.itertuples()}
    for r in table.itertuples():
        m = "chart" if r.fidelity == "physical" else r.ic_mapping
        thesis = ref.get((r.case, r.controller, r.adaptation, "thesis", m))
        chained = (ref.get((r.case, r.controller, r.adaptation, "chained", "chart"))
                   if r.fidelity == "physical" else None)
        assert r.verdict == R.verdict(r._asdict(), thesis, chained)
    assert set(table.loc[table["controller"] == "sigma_process", "verdict"]) <= {
        "no claim", "diverged", "left domain", "failed"}
    assert set(table.loc[table["trivial_ic"], "case"]) == {"asmc_fl_2", "asmcbf_fl_1"}
    assert not table.loc[~table["case"].isin(["asmc_fl_2", "asmcbf_fl_1"]), "trivial_ic"].any()
    # one counted row per case and fidelity: the thesis law, leakage, positional (physical: chart)
    counted = table[table["counted"]]
    assert len(counted) == 7 * 3
    assert set(counted["adaptation"]) == {"leakage"}
    assert set(counted.loc[counted["fidelity"] != "physical", "ic_mapping"]) == {"positional"}


def test_reproduction_report_matches_table_and_store(repro):
    runs, table, _, _, html_path, times = repro
    html = html_path.read_text()
    _assert_self_contained(html)
    t = parse_tables(html)["verdict-table"]
    assert sorted(t["keys"]) == sorted(R.COLUMNS)
    assert len(t["rows"]) == len(table)
    stored = {_key_of(r.get): r for _, r in runs.iterrows()}
    for row, (_, trow) in zip(t["rows"], table.iterrows(), strict=True):
        cells = dict(zip(t["keys"], row, strict=True))
        assert tuple(cells[k][1] if cells[k][1] != "—" else "" for k in _KEY) == _key_of(
            trow.get)
        assert cells["verdict"][1] == trow["verdict"]
        rec = stored[_key_of(trow.get)]
        for col in ("final_norm", "max_abs_theta_deg", "peak_v1", "peak_v2", "energy",
                    "chattering_tv_v2", "claimed_settling_s"):
            v = float(rec[col])
            assert (cells[col][0] == "") if not math.isfinite(v) else float(cells[col][0]) == v
        if rec["settled"]:
            assert float(cells["settling_s"][0]) == float(rec["settling_s"])
        else:
            assert cells["settling_s"] == ("", "not settled")
    for line in R.summary_lines(table):
        assert line.replace("'", "&#39;") in html
    counts = R.verdict_counts(table)
    holds = table[(table["verdict"] == "claim holds") & table["counted"]]
    assert counts["claim holds"].sum() == len(holds)
    for fid in ("thesis", "chained", "physical"):
        n = int(((holds["fidelity"] == fid)).sum())
        assert any(line.startswith(f"{fid}: {n} of 7 ") for line in R.summary_lines(table))
    # 7 per-case figures, the chattering v2 of asmcbf_fl_1 and fig. 5.13 (leakage vs oracle)
    assert html.count("<figure") == 9  # + the envelope of asmcbf_fl_1's chattering v2
    assert "Cf. thesis fig. 5.13" in html
    for rid in runs["run_id"]:
        assert rid in html
    wall, cpu = times
    assert cpu < 20, f"the reproduction report took {cpu:.1f} s of CPU ({wall:.1f} s wall)"


def test_reports_imports_nhstab_only():
    """Layering (docs/architecture.md): reports stands on nhstab, never on runner or Hydra."""
    import subprocess
    import sys

    code = ("import sys, reports, reports.html, reports.figures, reports.reproduction;"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in"
            " ('runner', 'hydra', 'omegaconf', 'hydra_plugins'));"
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120)
    assert out.stdout.strip() == ""


def _repro_traj(store, table, case, controller, fidelity, mapping):
    sel = table[(table.case == case) & (table.controller == controller)
                & (table.fidelity == fidelity) & (table.ic_mapping == mapping)
                & table.adaptation.fillna("leakage").eq("leakage")]
    (rid,) = sel["run_id"]
    return sel.iloc[0], store.load_trajectory(rid).sort_values("t").reset_index(drop=True)


def test_reproduction_figures_say_what_they_draw(store, repro):
    """Issue 9: coinciding curves are one legend entry naming them all; the chained run from
    the chart IC is drawn (dash-dot); a case that stays at 0 gets no log axis; a chattering
    input is drawn as envelope and mean; fig. 5.13 names each curve's estimator."""
    from reports import html as H

    _, table, _, _, html_path, _ = repro
    rows = {}
    for fid, m in (("thesis", "positional"), ("chained", "positional"), ("physical", "chart"),
                   ("chained", "chart")):
        rows[fid, m] = _repro_traj(store, table, "bs_ppr_2", "backstepping", fid, m)
    (r0, t0), (r1, t1) = rows["thesis", "positional"], rows["physical", "chart"]
    assert H._same_curves(t0, t1)  # bs_ppr_2: w stays 0, the plant follows the chained form
    assert H._merged_label([r0, rows["chained", "chart"][0], r1]) == (
        "backstepping · thesis = chained (chart IC) = physical (curves coincide)")
    (_, a), (rc, b) = (_repro_traj(store, table, "bs_ppr_1", "backstepping", f, m)
                       for f, m in (("thesis", "positional"), ("chained", "chart")))
    assert not H._same_curves(a, b)
    assert H._repro_style(rc)["ls"] == "-." and H._repro_label(rc) == (
        "backstepping · chained (chart IC)")
    _, v = _repro_traj(store, table, "asmcbf_fl_1", "asmc_bf", "physical", "chart")
    assert F.chatters(v, "v2") and not F.chatters(a, "v2")
    svg = F.envelope_figure([("physical", v)], "v2")
    assert svg.count("<g id=\"axes_") == 2
    page = html_path.read_text()
    sections = {m.group(1): m.group(2) for m in re.finditer(
        r'<section id="(case-[^"]+)" class="figs">(.*?)</section>', page, flags=re.S)}
    assert "no log axis" in sections["case-asmc-fl-2"]
    assert "no log axis" not in sections["case-bs-ppr-1"]
    assert "envelope" in sections["case-asmcbf-fl-1"]
    assert "envelope" not in sections["case-bs-ppr-1"]
    assert "leakage estimator: 0." in sections["case-asmcbf-fl-1"]  # RMS error per estimator
    assert "oracle estimator: " in sections["case-asmcbf-fl-1"]
