"""Tests of reports/: figures, tables, verdicts, self-contained HTML (issue 5).

The runs come from ``nhstab.simulate`` written into a real ``nhstab.store.Store``
(tests/reports_store.py); every number a report shows is compared with that store.
"""

from __future__ import annotations

import base64
import csv
import gzip
import io
import math
import re
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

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
from reports import _plot
from reports import figures as F
from reports import reproduction as R
from reports import reproduction_files as RF
from reports import sweep_figures as S
from reports._groups import grouped
from reports.comparison import comparison_frame, group_keys, group_labels, trajectory_bands
from reports.page import inline_svg
from reports.stats import clopper_pearson
from reports.sweep_report import ReportOptions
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
    by_fidelity = grouped(sweep, ReportOptions.from_mapping({"group_by": ["fidelity"]}))
    return {
        "states": lambda: F.states_figure(bs),
        "inputs": lambda: F.inputs_figure(fl_phys, w_applied=False),
        "surfaces": lambda: F.surfaces_figure(bf),
        "disturbance": lambda: F.disturbance_figure([("leakage", bf), ("oracle", bf_oracle)]),
        "overlay": lambda: F.overlay_figure([("thesis", bs), ("physical", ppr_phys)],
                                            ["norm_inf", "x5", "v2", "w"], band=[0.05, 0.05]),
        "arm_free_link": lambda: F.arm_figure(fl_phys, plant="free_link", link_length=1.0),
        "arm_ppr": lambda: F.arm_figure(ppr_phys, plant="ppr", link_length=0.5),
        "ecdf": lambda: S.settling_ecdf(by_fidelity.settling()),
        "success": lambda: S.success_interval_figure(by_fidelity.frame),
        "roa": lambda: S.roa_panels(sweep, by_fidelity.labels, "ic_x", "ic_theta"),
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
    runs = store.load_runs()
    with pytest.raises(ValueError, match="no column"):
        S.roa_panels(runs, pd.Series("all", index=runs.index), "ic_x", "nope")


def test_the_settling_ecdf_counts_not_settled_runs_in_n_never_as_a_time(store):
    sweep = store.load_runs(f"sweep_id = '{SWEEP}'")
    g = grouped(sweep, ReportOptions.from_mapping({"group_by": ["fidelity"]}))
    svg = S.settling_ecdf(g.settling())
    assert not sweep["settled"].all(), "the test sweep should have both outcomes"
    for fid, part in sweep.groupby("fidelity"):
        n_settled = int((part["status"].eq("ok") & part["settled"]).sum())
        # matplotlib writes each text as a comment beside its glyph paths
        assert f"<!-- {fid}: {n_settled} of {len(part)} settled -->" in svg


def test_decimation_keeps_the_envelope():
    t = np.linspace(0, 10, 10_001)
    y = np.sign(np.sin(400 * t)) * (1 + t)  # chattering with a growing envelope
    y[5000] = 50.0
    td, yd = _plot.decimate(t, y, 600)
    assert len(td) <= 602
    assert yd.max() == 50.0 and yd.min() == y.min()
    assert td[0] == t[0] and td[-1] == t[-1]
    assert np.all(np.diff(td) > 0)
    # every bucket of 33 samples keeps its extremes: the envelope's upper edge is intact
    assert np.max(np.abs(np.interp(t[::500], td, np.maximum.accumulate(yd)) -
                         np.maximum.accumulate(y)[::500])) < 0.2


def test_tick_text_has_no_mathtext():
    assert _plot.tick_text(1e-3) == "10⁻³"
    assert _plot.tick_text(0.01) == "0.01"
    assert _plot.tick_text(-1000) == "−10³"
    assert _plot.tick_text(0) == "0"


def test_outcome_order_and_statuses():
    assert S.outcome("failed", True) == "failed"
    assert S.outcome("diverged", False) == "diverged"
    assert S.outcome("left_domain", False) == "left domain"
    assert S.outcome("ok", True) == "settled"
    assert S.outcome("ok", False) == "not settled"
    assert S.outcome("ok", float("nan")) == "not settled"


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
    scripts = html.count("<script")
    assert scripts in (1, 2), "inline scripts only: the table sorter (and the sweep's pager)"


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


def test_summary_table_of_runs_without_a_settled_column(runs):
    """A runs table from another writer may lack ``settled``: a finite settling time is then a
    settled run, and the settling cells read the same as with the column."""
    from reports.tables import summary_table

    some = runs.head(6)
    with_col = summary_table(some)
    without = summary_table(some.drop(columns="settled"))
    assert len(without.rows) == len(some)
    col = without.keys.index("settling_s")
    assert [r[col] for r in without.rows] == [r[with_col.keys.index("settling_s")]
                                              for r in with_col.rows]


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


def _runs_csv(html: str, suffix: str = "") -> pd.DataFrame:
    """The runs download embedded in a sweep page (gzip CSV in a data URI)."""
    m = re.search(rf'id="runs-download{suffix}" href="data:application/gzip;base64,([^"]+)"',
                  html)
    assert m, "no embedded runs download"
    return _read_exact(gzip.decompress(base64.b64decode(m.group(1))))


def _read_exact(data: bytes) -> pd.DataFrame:
    """Read a runs download back exactly: pandas 3.0's default float parser is 1 ulp off, so it
    needs ``float_precision="round_trip"``; 3.1 parses exactly by default and deprecates the
    argument (Pandas4Warning), as docs/reports.md says."""
    if tuple(int(p) for p in pd.__version__.split(".")[:2]) < (3, 1):
        return pd.read_csv(io.BytesIO(data), float_precision="round_trip")
    return pd.read_csv(io.BytesIO(data))


def test_sweep_report_groups_compares_and_embeds_the_runs(store, runs, tmp_path):
    ids = reports.select_runs(store, sweep=SWEEP)
    assert ids == store.sweep_run_ids(SWEEP)
    out = reports.build_report(store, ids, title="sweep", command="nhstab report --sweep",
                               out_path=tmp_path / "sw.html", sweep_id=SWEEP,
                               options={"sweep_threshold": 10, "roa_axes": ["ic_x", "ic_y"]})
    html = out.read_text()
    _assert_self_contained(html)
    # settling ECDF, success rate with intervals, region of attraction per group; no bands
    # (this sweep stored no trajectory), and the page says so
    assert html.count("<figure") == 3
    assert "no run of the selection has a stored trajectory" in html
    # issue 25: the runs settled within the horizon, not a region of attraction
    assert "Region of attraction" not in html and "settled within 10 s" in html
    # it opens with the comparison: one row per group (the sweep varies the fidelity; the ICs
    # are its Monte Carlo axis), numbers equal to comparison_frame of the stored runs
    assert html.index('id="comparison"') < html.index('id="groups"') < html.index('id="runs"')
    t = parse_tables(html)["comparison-table"]
    sw = runs.loc[ids]
    frame = comparison_frame(sw, ["fidelity"])
    assert [r[0][1] for r in t["rows"]] == ["thesis", "chained"] == list(frame["fidelity"])
    for row, (_, exp) in zip(t["rows"], frame.iterrows(), strict=True):
        cells = dict(zip(t["keys"], row, strict=True))
        assert int(cells["n"][0]) == exp["n"] == N_SWEEP // 2
        assert float(cells["success_rate"][0]) == exp["success_rate"]
        assert float(cells["ci"][0]) == exp["ci_low"]
        if exp["settled"]:
            assert float(cells["settling_median"][0]) == exp["settling_median"]
    # no per-run HTML rows: the runs are embedded once, as a download the page's table reads
    assert "summary-table" not in html and html.count("<tr>") < 20
    got = _runs_csv(html).set_index("run_id")
    assert list(got.index) == ids
    for col in ("settling_s", "final_norm", "peak_v2", "ic_x", "ic_y"):
        exp = sw[col].to_numpy(dtype=float)
        have = got[col].to_numpy(dtype=float)
        assert np.array_equal(have, exp, equal_nan=True), col  # exact, inf kept
    assert list(got["settled"]) == [bool(v) for v in sw["settled"]]
    # provenance: each distinct stored version / source hash once, with its run count
    prov = parse_tables(html)["runs-provenance"]
    counts = [int(dict(zip(prov["keys"], r, strict=True))["runs"][0]) for r in prov["rows"]]
    assert sum(counts) == N_SWEEP and len(prov["rows"]) == 1
    # the same runs give the same bytes
    again = reports.build_report(store, ids, title="sweep", command="nhstab report --sweep",
                                 out_path=tmp_path / "sw2.html", sweep_id=SWEEP,
                                 options={"sweep_threshold": 10, "roa_axes": ["ic_x", "ic_y"]})
    assert again.read_text() == html
    # below the threshold the same runs get trajectory figures instead: none is stored here
    few = reports.build_report(store, ids[:2], title="few", command="c",
                               out_path=tmp_path / "few.html").read_text()
    assert few.count("no trajectory is stored") == 2 and "<figure" not in few


def test_runs_download_reads_back_exactly_with_mixed_columns():
    from reports._groups import runs_download

    df = pd.DataFrame({"run_id": ["a", "b", "c", "d"],
                       "mixed": [1, "x,y", None, 2.5],
                       "poles": [[-2.0, -2.5], None, [-1.0], [0.1]],
                       "flag": [True, None, False, True],
                       "settling_s": [0.1 + 0.2, math.inf, math.nan, 1e-300],
                       "settled": [True, False, False, True]})
    d = runs_download(df, list(df.columns), "t")
    back = _read_exact(gzip.decompress(base64.b64decode(d["href"].split(",")[1])))
    assert list(back["mixed"].fillna("")) == ["1", "x,y", "", "2.5"]
    assert back["poles"][0] == "[-2.0, -2.5]" and pd.isna(back["poles"][1])
    assert [None if pd.isna(v) else bool(v) for v in back["flag"]] == [True, None, False, True]
    np.testing.assert_array_equal(back["settling_s"].to_numpy(), df["settling_s"].to_numpy())
    assert list(back["settled"]) == [True, False, False, True]
    assert d["rows"] == 4 and runs_download(df, list(df.columns), "t") == d


def test_group_by_option_and_one_group(store, tmp_path):
    ids = reports.select_runs(store, sweep=SWEEP)
    one = reports.build_report(store, ids, title="s", command="c", out_path=tmp_path / "a.html",
                               options={"sweep_threshold": 10, "group_by": []}).read_text()
    rows = parse_tables(one)["comparison-table"]["rows"]
    assert [r[0][1] for r in rows] == ["all runs"]
    two = reports.build_report(store, ids, title="s", command="c", out_path=tmp_path / "b.html",
                               options={"sweep_threshold": 10,
                                        "group_by": "fidelity, controller"}).read_text()
    t = parse_tables(two)["comparison-table"]
    assert t["keys"][:2] == ["fidelity", "controller"] and len(t["rows"]) == 2
    with pytest.raises(ValueError, match="group_by: no column 'nope'"):
        reports.build_report(store, ids, title="s", command="c", out_path=tmp_path / "c.html",
                             options={"sweep_threshold": 10, "group_by": ["nope"]})
    assert not (tmp_path / "c.html").exists()


def test_clopper_pearson_is_the_exact_interval():
    from scipy.stats import binomtest

    for k, n in [(0, 1), (1, 1), (0, 10), (3, 10), (10, 10), (194, 200), (1, 200), (50, 51)]:
        ci = binomtest(k, n).proportion_ci(0.95, method="exact")
        lo, hi = clopper_pearson(k, n)
        assert lo == pytest.approx(ci.low, abs=1e-12) and hi == pytest.approx(ci.high, abs=1e-12)
        assert 0 <= lo <= k / n <= hi <= 1
    assert clopper_pearson(0, 5)[0] == 0.0 and clopper_pearson(5, 5)[1] == 1.0
    assert all(math.isnan(v) for v in clopper_pearson(0, 0))
    lo90, hi90 = clopper_pearson(3, 10, 0.90)
    lo95, hi95 = clopper_pearson(3, 10)
    assert lo95 < lo90 < hi90 < hi95
    for bad in [(-1, 3), (4, 3), (1, -1)]:
        with pytest.raises(ValueError):
            clopper_pearson(*bad)
    with pytest.raises(ValueError, match="level"):
        clopper_pearson(1, 2, 1.0)


def _two_law_runs() -> pd.DataFrame:
    """Two laws from the same ICs (the issue's example): per-law gains are NaN for the other."""
    rng = np.random.default_rng(3)
    n = 40
    ics = rng.uniform(-1, 1, size=(n // 2, 2))
    rows = []
    for law, every in (("sigma_process", 10), ("backstepping", 4)):
        for i, (x, th) in enumerate(ics):
            settled = (i % every != 0) if law == "sigma_process" else (i % every == 0)
            rows.append({"run_id": f"{law[:2]}{i:014d}", "status": "ok", "controller": law,
                         "fidelity": "physical", "ic_mapping": "chart", "seed": i,
                         "ic_x": x, "ic_theta": th,
                         "k1": 2.0 if law == "backstepping" else math.nan,
                         "lam": 1.5 if law == "sigma_process" else math.nan,
                         "settled": settled,
                         "settling_s": rng.uniform(4, 9) if settled else math.inf,
                         "max_abs_theta_deg": rng.uniform(0, 80), "peak_v2": rng.uniform(1, 9)})
    return pd.DataFrame(rows)


def test_group_keys_leave_out_the_monte_carlo_axis_and_dependent_keys():
    runs = _two_law_runs()
    # ICs and seeds are the Monte Carlo axis; the gains and the mapping follow from the law
    assert group_keys(runs) == ["controller"]
    assert group_keys(runs, ["fidelity", "controller"]) == ["fidelity", "controller"]
    swept = runs.assign(k1=np.where(runs["controller"] == "backstepping",
                                    np.tile([1.0, 2.0], len(runs) // 2), math.nan))
    assert group_keys(swept) == ["controller", "k1"]  # a swept gain of one law is a key
    assert group_keys(runs[runs["controller"] == "backstepping"]) == []  # one law, MC only
    frame = comparison_frame(runs, ["controller"])
    assert list(frame["group"]) == ["backstepping", "sigma_process"]  # alphabetical
    for _, r in frame.iterrows():
        g = runs[runs["controller"] == r["group"]]
        st = g.loc[g["settled"], "settling_s"].to_numpy()
        assert r["n"] == len(g) == 20 and r["settled"] == len(st)
        assert r["not settled"] == len(g) - len(st)
        assert r["success_rate"] == len(st) / len(g)
        assert (r["ci_low"], r["ci_high"]) == clopper_pearson(len(st), len(g))
        assert r["settling_median"] == np.median(st)
        assert r["settling_p95"] == np.quantile(st, 0.95)
        assert r["settling_iqr"] == np.quantile(st, 0.75) - np.quantile(st, 0.25)
        assert r["max_abs_theta_deg_max"] == g["max_abs_theta_deg"].max()


def test_roa_panels_draw_each_group_on_its_own():
    runs = _two_law_runs()
    labels = group_labels(runs, ["controller"])
    svg = S.roa_panels(runs, labels, "ic_x", "ic_theta", order=["backstepping", "sigma_process"])
    _check_svg(svg)
    assert svg == S.roa_panels(runs, labels, "ic_x", "ic_theta",
                               order=["backstepping", "sigma_process"])
    # one panel (axes) per group: matplotlib names each axes' group "axes_<n>"
    assert len(re.findall(r'<g id="axes_\d+"', svg)) == 2


def test_trajectory_bands_equal_quantiles_of_the_stored_trajectories(store, runs):
    ids = [r for r in store.ids if runs.loc[r, "fidelity"] == "chained"]
    sel = runs.loc[ids].reset_index(drop=True)
    labels = group_labels(sel, ["controller"])
    bands = trajectory_bands(store, sel, labels, max_points=50)
    assert set(bands["group"]) == set(labels)
    width = float(sel["t_end"].max()) / 50
    for g in dict.fromkeys(labels):
        frames = [store.load_trajectory(r) for r in sel.loc[labels == g, "run_id"]]
        tr = pd.concat(frames, ignore_index=True)
        b = np.minimum(np.floor(tr["t"].to_numpy() / width), 49)
        norm = np.abs(tr[list(F.STATE_CHANNELS)].to_numpy()).max(axis=1)
        got = bands[bands["group"] == g].reset_index(drop=True)
        assert len(got) == len(np.unique(b))
        for k in (0, 10, 49):
            row = got.iloc[k]
            assert row["t"] == pytest.approx((k + 0.5) * width)
            for q, name in ((0.1, "q10"), (0.5, "q50"), (0.9, "q90")):
                np.testing.assert_allclose(row[f"norm_inf_{name}"], np.quantile(norm[b == k], q),
                                           rtol=1e-12)
                np.testing.assert_allclose(row[f"v2_{name}"],
                                           np.quantile(tr["v2"].to_numpy()[b == k], q),
                                           rtol=1e-12, atol=1e-300)
            assert row["samples"] == int((b == k).sum())


def test_grouped_report_with_trajectories_has_bands(store, tmp_path):
    ids = [r for r in store.ids]
    html = reports.build_report(store, ids, title="t", command="c", out_path=tmp_path / "g.html",
                                options={"sweep_threshold": 10, "group_by": ["controller"]}
                                ).read_text()
    assert "Median (line) and 10–90% band" in html
    rows = parse_tables(html)["comparison-table"]["rows"]
    assert [r[0][1] for r in rows] == ["asmc", "asmc_bf", "backstepping", "sigma_process"]
    # what follows from the group (sigma_process's gains: one value in its group, NaN in the
    # others) is listed once per group, not in every run's row; what varies within a group (a
    # law's gains differ between cases) stays a per-run column
    got = _runs_csv(html)
    runs = store.load_runs().set_index("run_id").loc[ids]
    sig = runs[runs["controller"] == "sigma_process"]
    fixed = [c for c in ("lam", "kp", "kd") if c in runs.columns]
    assert fixed and all(sig[c].nunique() == 1 for c in fixed)
    assert not set(fixed) & set(got.columns)
    assert "k1" in got.columns and "fidelity" in got.columns
    for c in fixed:
        assert re.search(rf"<strong>sigma_process</strong>: <code>[^<]*\b{c} = ", html), c


def test_roa_panels_draw_thousands_of_markers_as_one_image():
    rng = np.random.default_rng(0)
    n = 3000
    runs = pd.DataFrame({"status": "ok", "settled": rng.random(n) < 0.5,
                         "ic_x": rng.uniform(-1, 1, n), "ic_theta": rng.uniform(-1, 1, n),
                         "controller": np.where(np.arange(n) % 2, "a", "b")})
    labels = group_labels(runs, ["controller"])
    big = S.roa_panels(runs, labels, "ic_x", "ic_theta")
    assert big.count("<image") == 2 and len(big) < 400_000  # one raster per panel
    assert big == S.roa_panels(runs, labels, "ic_x", "ic_theta")  # still deterministic
    small = S.roa_panels(runs.iloc[:200], labels.iloc[:200], "ic_x", "ic_theta")
    assert "<image" not in small


def test_compare_report_puts_two_selections_side_by_side(store, tmp_path):
    a = reports.select_runs(store, where="sweep_id IS NULL AND fidelity = 'thesis'")
    b = reports.select_runs(store, where="sweep_id IS NULL AND fidelity = 'physical'")
    out = reports.build_compare_report(store, [("thesis", a), ("physical", b)], title="t vs p",
                                       command="nhstab report --compare", out_path=tmp_path /
                                       "cmp.html", options={"group_by": ["controller"]})
    html = out.read_text()
    _assert_self_contained(html)
    tables = parse_tables(html)
    assert {"difference-table", "comparison-table-a", "comparison-table-b"} <= set(tables)
    diff = tables["difference-table"]  # a row per group and statistic: five columns
    assert diff["keys"] == ["group", "statistic", "a", "b", "delta"]
    rates = [dict(zip(diff["keys"], row, strict=True)) for row in diff["rows"]
             if row[1][0] == "success_rate"]
    assert [r["group"][1] for r in rates] == ["asmc", "asmc_bf", "backstepping"]
    runs = store.load_runs().set_index("run_id")
    for cells in rates:
        law = cells["group"][1]
        ra = runs.loc[[r for r in a if runs.loc[r, "controller"] == law]]
        rb = runs.loc[[r for r in b if runs.loc[r, "controller"] == law]]
        sa, sb = ra["settled"].mean(), rb["settled"].mean()
        assert float(cells["a"][0]) == sa
        assert float(cells["b"][0]) == sb
        assert float(cells["delta"][0]) == sb - sa
    # sigma_process ran at chained and physical only: it is on one side, and the page says so
    assert "physical only: sigma_process" in html
    # a change is highlighted in the difference table and in the side's comparison table
    assert 'class="num differs"' in html
    assert html.count('<section id="groups-a"') == 1 and html.count('<section id="groups-b"') == 1
    with pytest.raises(ValueError, match="two selections"):
        reports.build_compare_report(store, [("a", a)], title="t", command="c",
                                     out_path=tmp_path / "x.html")


def test_report_command_group_by_and_compare(store, tmp_path, capsys):
    from runner.cli import run as main

    root = str(store.root)
    out = tmp_path / "g.html"
    assert main(["report", "--sweep", SWEEP, "--group-by", "fidelity", "--options",
                 '{"sweep_threshold": 10}', "-o", str(out), "--store", root]) == 0
    assert "16 runs" in capsys.readouterr().out
    assert parse_tables(out.read_text())["comparison-table"]["keys"][0] == "fidelity"
    assert main(["report", "--sweep", SWEEP, "--group-by", "nope", "--options",
                 '{"sweep_threshold": 10}', "-o", str(out), "--store", root]) == 2
    assert "group_by: no column 'nope'" in capsys.readouterr().err
    cmp_out = tmp_path / "c.html"
    assert main(["report", "--compare", SWEEP, "sweep_id IS NULL AND fidelity = 'thesis'",
                 "--group-by", "controller", "-o", str(cmp_out), "--store", root]) == 0
    html = cmp_out.read_text()
    assert f"sweep {SWEEP}" in html and "difference-table" in html
    assert main(["report", "--compare", SWEEP, "fidelity = 'nope'", "-o", str(cmp_out),
                 "--store", root]) == 2
    assert "selects no run" in capsys.readouterr().err
    assert main(["report", "--compare", SWEEP, "no such column = 1", "-o", str(cmp_out),
                 "--store", root]) == 2
    err = capsys.readouterr().err
    assert "query failed" in err and "Traceback" not in err
    assert main(["report", "--sweep", SWEEP, "--options", "{bad", "-o", str(cmp_out),
                 "--store", root]) == 2
    assert "not JSON" in capsys.readouterr().err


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
    assert ReportOptions.from_mapping({"group_by": "controller, fidelity"}).group_by == (
        "controller", "fidelity")
    assert ReportOptions.from_mapping({"group_by": ["fidelity"]}).group_by == ("fidelity",)
    assert ReportOptions.from_mapping({"group_by": ""}).group_by == ()
    with pytest.raises(ValueError, match="group_by must be column names"):
        ReportOptions.from_mapping({"group_by": 3})
    with pytest.raises(ValueError, match="page_size must be >= 1"):
        ReportOptions.from_mapping({"page_size": 0})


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
        _trow("c_same", "thesis", "positional = chart", 0.0, 5.0, trivial_ic=True,
             disturbance="thesis"),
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
        " its law holds it within the settling band against the thesis disturbance")
    assert notes[("c_same", "chained", "positional = chart")] == (
        "both IC mappings give this chained state: one row for both; starts at the origin and"
        " is pushed out of the settling band by the thesis disturbance")
    assert notes[("c_plant", "thesis", "chart")] == (
        "reference for chained and physical from the chart IC; not counted")
    # not settled: empty, never a number
    assert t.loc[~t["settled"], "settling_s"].isna().all()
    assert t.loc[t["settled"], "settling_s"].notna().all()


def test_reproduction_summary_says_nothing_of_unjudged_references():
    # a chart reference with no claim to judge, and no row standing for both mappings: no
    # "Not counted" line at all (it was a bare "Not counted: .")
    inf = math.inf
    df = _synthetic([
        _trow("a", "thesis", "positional", 5.0, math.nan),
        _trow("a", "chained", "positional", inf, math.nan),
        _trow("a", "physical", "chart", inf, math.nan),
        _trow("a", "thesis", "chart", 5.0, math.nan),
        _trow("a", "chained", "chart", 5.0, math.nan),
    ])
    lines = R.summary_lines(R.reproduction_table(df))
    assert lines and not any(line.startswith("Not counted") for line in lines), lines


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
        "thesis: 2 of 2 thesis claims hold (b starts at the origin and its law holds it within"
        " the settling band against the thesis disturbance).",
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
    csv_path, md_path = RF.write_table(table, out)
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

    code = ("import sys, reports, reports.tune, reports.robustness_report, reports.figures;"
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
    from reports import reproduction_report as H

    _, table, _, _, html_path, _ = repro
    rows = {}
    for fid, m in (("thesis", "positional"), ("chained", "positional"), ("physical", "chart"),
                   ("chained", "chart")):
        rows[fid, m] = _repro_traj(store, table, "bs_ppr_2", "backstepping", fid, m)
    (r0, t0), (r1, t1) = rows["thesis", "positional"], rows["physical", "chart"]
    # bs_ppr_2: w stays 0, the plant follows the chained form
    assert _plot.same_curves(t0, t1, H._CASE_CHANNELS)
    assert H._merged_label([r0, rows["chained", "chart"][0], r1]) == (
        "backstepping · thesis = chained (chart IC) = physical (curves coincide)")
    (_, a), (rc, b) = (_repro_traj(store, table, "bs_ppr_1", "backstepping", f, m)
                       for f, m in (("thesis", "positional"), ("chained", "chart")))
    assert not _plot.same_curves(a, b, H._CASE_CHANNELS)
    assert H._repro_style(rc)["ls"] == "-." and H._merged_label([rc]) == (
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


def test_readme_markdown_shows_the_settling_time_of_a_settled_row():
    """The README's column subset leaves ``settled`` out; a settled row still shows its time."""
    row = {c: None for c in RF.README_COLUMNS}
    settled = {**row, "case": "bs_ppr_2", "settling_s": 1.968, "settled": True, "status": "ok"}
    unsettled = {**row, "case": "bs_ppr_1", "settling_s": np.nan, "settled": False,
                 "status": "ok"}
    md = RF.to_markdown(pd.DataFrame([settled, unsettled]), RF.README_COLUMNS)
    lines = md.splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert "settled" not in header
    i = header.index("settling_s")
    assert lines[2].strip("|").split("|")[i].strip() == "1.968"
    assert lines[3].strip("|").split("|")[i].strip() == "not settled"


def test_import_reports_loads_no_numba_nor_matplotlib():
    """Issue 26: ``import reports`` loads neither numba nor matplotlib; a figure does."""
    import subprocess
    import sys

    code = ("import sys, reports, reports.tune, reports.robustness_report\n"
            "print(sorted(m for m in ('numba', 'matplotlib', 'scipy') if m in sys.modules))\n"
            "from reports import sweep_figures\n"
            "sweep_figures.settling_ecdf([('a', [1.0], 1)])\n"
            "print('matplotlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120).stdout.split()
    assert out == ["[]", "True"], out


def test_reports_modules_import_no_private_name_of_a_public_module():
    """Issue 26: a ``_name`` stays in its module; helpers shared in reports/ live in a
    ``_module`` (public names there); no module of reports/ is over 600 lines."""
    import ast
    from pathlib import Path

    root = Path(reports.__file__).parent
    bad = []
    for path in sorted(root.glob("*.py")):
        text = path.read_text()
        assert len(text.splitlines()) <= 600, f"{path.name}: {len(text.splitlines())} lines"
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ImportFrom) and node.module not in (None, "__future__"):
                mod = (node.module or "").split(".")[-1]
                bad += [f"{path.name}: {mod}.{a.name}" for a in node.names
                        if a.name.startswith("_") and not mod.startswith("_")]
            if (isinstance(node, ast.Attribute) and node.attr.startswith("_")
                    and not node.attr.startswith("__") and isinstance(node.value, ast.Name)
                    and node.value.id in ("F", "S", "P", "C", "figures", "html")):
                bad.append(f"{path.name}: {node.value.id}.{node.attr}")
    assert not bad, bad


def test_every_report_kind_on_a_store_without_trajectories(tmp_path):
    """Issue 25: a sweep stored with ``sim.store_trajectory=false`` (no trajectory segment in
    the store at all) gave ``Binder Error: Values list "tr" does not have a column named "t"``.
    The sweep report, the side-by-side comparison, a few runs' report and the reproduction
    report say what is missing instead."""
    st = Store(tmp_path / "st")
    ids = simulate_into(st, sweep_specs(N_SWEEP), trajectories=False, sweep_id=SWEEP)
    st.write_sweep_manifest(SWEEP, ids, {"command": "test"})
    repro_ids = simulate_into(st, reproduction_specs(["bs_ppr_1"]), trajectories=False)
    out = reports.build_report(st, ids, title="t", command="c", out_path=tmp_path / "s.html")
    assert "sim.store_trajectory=false" in out.read_text()
    reports.build_compare_report(st, [("a", ids[:8]), ("b", ids[8:])], title="t", command="c",
                                 out_path=tmp_path / "c.html")
    few = reports.build_report(st, ids[:2], title="t", command="c", out_path=tmp_path / "f.html")
    assert "no trajectory is stored" in few.read_text()
    table = R.reproduction_table(st.load_runs(run_ids=repro_ids))
    rep = reports.build_reproduction_report(st, table, repro_ids, command="c",
                                            out_path=tmp_path / "r.html")
    assert "no stored trajectory" in rep.read_text()


def test_tune_importance_chart_labels_every_bar():
    """Issue 25: 5 bars and 4 tick labels (the axes' 4-tick locator thinned the categories),
    so a bar could be read as another gain's."""
    from reports.tune import importance_figure

    imp = {"settling_s": {"controller.k1": 0.4, "controller.k2": 0.25, "controller.k3": 0.2,
                          "controller.k4": 0.1, "controller.k5": 0.05}}
    svg = importance_figure(imp)
    assert len(re.findall(r'<g id="ytick_\d+"', svg)) == 5
    assert len(re.findall(r'<g id="xtick_\d+"', svg)) >= 2


def _figures_of(html: str) -> dict[str, str]:
    """Each figure's caption -> its inline SVG."""
    out = {}
    for part in html.split("<figure")[1:]:
        cap = re.search(r"<figcaption[^>]*>(.*?)</figcaption>", part, re.S)
        out[re.sub(r"<[^>]+>", "", cap.group(1)).strip() if cap else str(len(out))] = part
    return out


def _stroke_colours(svg: str) -> set[str]:
    return set(re.findall(r"stroke: (#[0-9a-f]{6})", svg)) - {"#000000", "#b0b0b0", "#ffffff",
                                                              "#444444"}


def test_one_run_has_one_colour_across_a_pages_figures(store, tmp_path):
    """Issue 25: the force figure coloured its runs by their place among the runs that have
    forces (the physical run drawn blue), every other figure by their place on the page."""
    ids = [_one(store, case="bs_ppr_1", controller="backstepping", fidelity=f)
           for f in ("thesis", "chained", "physical")]
    html = reports.build_report(store, ids, title="t", command="c",
                                out_path=tmp_path / "c.html").read_text()
    figs = _figures_of(html)
    states = next(v for k, v in figs.items() if k.startswith("‖x‖∞"))
    forces = next(v for k, v in figs.items() if k.startswith("Actuator forces"))
    assert {"#1f77b4", "#ff7f0e", "#2ca02c"} <= _stroke_colours(states)
    assert _stroke_colours(forces) == {"#2ca02c"}  # the physical run's colour, as elsewhere


@pytest.mark.parametrize("case, merged", [
    ("asmc_fl_1", "asmc · chained (chart IC) = physical"),
    ("asmc_fl_3", "asmc · chained (chart IC) = physical"),
    ("asmcbf_fl_1", "asmc_bf · chained = chained (chart IC) = physical")])
def test_curves_that_coincide_on_the_page_say_so(store, repro, case, merged):
    """Issue 25: asmc's chained run from the chart IC and its physical run end 3e-7 of the
    scale apart; the dash-dot line was hidden under the solid one without the "(curves
    coincide)" note bs_ppr_1 has (asmcbf_fl_1 starts at the origin: both ICs are one)."""
    page = repro[4].read_text()
    section = re.search(rf'<section id="case-{case.replace("_", "-")}" class="figs">(.*?)'
                        "</section>", page, flags=re.S).group(1)
    assert f"Drawn once: {merged} (curves coincide)." in section


def test_a_few_runs_report_says_which_curves_coincide(store, tmp_path):
    """Issue 25: asmc_fl_1's chained run from the chart IC and its physical run give equal
    curves; the overlays drew one over the other with nothing to say the hidden one is there.
    Runs whose curves differ (thesis) get no such note."""
    ids = [_one(store, case="asmc_fl_1", controller="asmc", fidelity="chained",
                ic_mapping="chart"),
           _one(store, case="asmc_fl_1", controller="asmc", fidelity="physical"),
           _one(store, case="asmc_fl_1", controller="asmc", fidelity="thesis",
                ic_mapping="chart")]
    html = reports.build_report(store, ids, title="t", command="c",
                                out_path=tmp_path / "c.html").read_text()
    hidden = "fidelity=physical coincides with fidelity=chained (drawn over it)."
    caps = [k for k in _figures_of(html) if "coincides" in k]
    assert [c.split(" ")[0] for c in caps] == ["‖x‖∞", "Control", "Sliding"]
    assert all(hidden in c for c in caps)  # not the thesis run, not the forces (one run)
    trajs = [store.load_trajectory(r) for r in ids]
    svg = F.overlay_figure([("a", trajs[0]), ("b", trajs[1]), ("c", trajs[2])], ["x5", "v2"])
    assert "<!-- b (coincides with a) -->" in svg and "<!-- c -->" in svg  # the legend
    assert _plot.same_curves(trajs[0], trajs[1], ["norm_inf", "x5", "v2", "force_x"]) is False
    assert _plot.same_curves(trajs[0], trajs[1], ["norm_inf", "x1", "x3", "x5", "v1", "v2"])
    assert not _plot.same_curves(trajs[0], trajs[2], ["norm_inf", "x5"])


@pytest.mark.slow
def test_the_sweep_example_of_docs_reports_is_what_the_command_gives(tmp_path):
    """docs/reports.md's 400-run example (its paragraph) and the table of its screenshot
    (docs/img/sweep_report.png's digest) are what the command gives now: the tool runs it into
    a temporary store and writes nothing tracked. Fix: ``python tools/sweep_screenshot.py``."""
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.run([sys.executable, str(root / "tools" / "sweep_screenshot.py"), "--check",
                           "--store", str(tmp_path / "res")], cwd=tmp_path, capture_output=True,
                          text=True, timeout=1800)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    assert len(Store(tmp_path / "res").load_runs()) == 400


def test_run_labels_name_what_differs_not_which_channels_a_fidelity_has():
    """A chained and a physical run have input gains on different channels (one is NaN where
    the other has 1): the legend named them all ("fidelity=physical, sim_input_gain_f_x=1,
    sim_input_gain_f_y=1") though only the fidelity and k1 differ."""
    from reports.sweep_report import _run_labels

    runs = pd.DataFrame({"run_id": ["a", "b"], "fidelity": ["chained", "physical"],
                         "sim_input_gain_v1": [1.0, np.nan], "sim_input_gain_f_x": [np.nan, 1.0],
                         "k1": [1.0, 2.0]})
    assert _run_labels(runs) == ["fidelity=chained, k1=1", "fidelity=physical, k1=2"]


@pytest.mark.parametrize("norm", [0.0, 0.5])
def test_band_figure_of_runs_that_all_start_at_the_origin_draws(norm):
    """‖x‖∞'s panel is on a log scale only where something is positive: groups whose every run
    starts at the origin (all zeros) drew a traceback from matplotlib's log scale."""
    from reports.sweep_figures import band_figure

    t = np.linspace(0.0, 1.0, 5)
    bands = pd.DataFrame({"group": ["a"] * 5 + ["b"] * 5, "t": np.tile(t, 2)})
    for ch in _plot.BAND_CHANNELS:
        for q in _plot.BAND_QUANTILES:
            bands[f"{ch}_{q}"] = norm if ch == "norm_inf" else 0.1
    svg = band_figure(bands)
    assert "<svg" in svg and svg.rstrip().endswith("</svg>")
