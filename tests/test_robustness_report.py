"""The robustness report and the judged thesis statements (reports/robustness_report.py,
reports/robustness.py; docs/robustness.md, criterion v2), built from planted per-run frames."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest
from reports_store import parse_tables

from reports.reproduction import ROBUSTNESS_COLUMNS, robustness_claims, robustness_lines
from reports.robustness import (
    FAILS_NOMINALLY,
    STATEMENTS,
    THESIS_WORDS,
    TRIVIAL,
    judge,
    levels_of,
    margin_table,
)
from reports.robustness_report import render

GRID = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9)
ALPHAS = (0.0, 0.1, 0.2, 0.5, 1.0, 2.0, 4.0)
BS, ASMC, ASMCBF = STATEMENTS


def row_runs(family, case, law, fidelity, successes, *, n=200, rejected=None, trivial=False,
             grid=GRID, seed=0, ic="own"):
    """The runs of one row: one nominal run at level 0 (success iff ``successes[0]``), then
    ``n`` valid draws per level of which the first ``successes[d]`` succeed, plus
    ``rejected[d]`` invalid draws; levels missing from ``successes`` are not run."""
    rng = np.random.default_rng(seed)
    out = []

    def add(d, i, ok, valid=True):
        out.append({"run_id": f"{family}-{case}-{law}-{fidelity}-{ic}-{d:g}-{i}",
                    "family": family, "case": case, "law": law, "fidelity": fidelity,
                    "ic": ic, "delta": d, "seed": i,
                    "valid": valid, "reason": "" if valid else "a non-positive mass",
                    "success": ok and valid,
                    "status": "ok" if valid else "rejected",
                    "settling_s": float(rng.uniform(2, 6) + 4 * d) if ok and valid else np.inf,
                    "trivial": trivial})

    for d in grid:
        if d not in successes:
            continue
        if d == 0:
            add(0.0, 0, bool(successes[0]))
            continue
        for i in range(n):
            add(d, i, i < successes[d])
        for i in range((rejected or {}).get(d, 0)):
            add(d, n + i, False, valid=False)
    return out


def every(k, grid=GRID):
    return {d: k for d in grid if d > 0}


def alphas(up_to: float | None) -> dict[float, int]:
    """One run per α: success up to and including ``up_to`` (None: fails without
    disturbance too)."""
    return {a: int(up_to is not None and a <= up_to) for a in ALPHAS}


def planted_study(n=200) -> pd.DataFrame:
    """Three statements: §4.2.1 (backstepping, "not robust") holds, δ* = 0.05 set by bs_ppr_1;
    §5.1.2 (asmc, "robust") holds, δ* = 0.2 set by asmc_fl_1 (asmc_fl_2 trivial, asmc_fl_3
    censored at 0.9), α* = 2 set by asmc_fl_1's own IC; §5.1.3 (asmc_bf) fails: it fails
    nominally under input-gain errors."""
    rows = []
    rows += row_runs("input_gain", "bs_ppr_1", "backstepping", "thesis",
                     {0: 1, 0.05: n, 0.1: n - 10, **{d: 0 for d in GRID[3:]}}, n=n)
    rows += row_runs("input_gain", "bs_ppr_2", "backstepping", "thesis", {0: 1, **every(n)},
                     n=n)
    rows += row_runs("input_gain", "bs_ppr_1", "sigma_process", "thesis",
                     {0: 1, **every(n)}, n=n)
    rows += row_runs("input_gain", "asmc_fl_1", "asmc", "thesis",
                     {0: 1, 0.05: n, 0.1: n, 0.2: n - 3, 0.3: n - 20,
                      **{d: 0 for d in GRID[5:]}}, n=n, rejected={0.3: 4})
    rows += row_runs("input_gain", "asmc_fl_2", "asmc", "thesis", {0: 1}, n=n, trivial=True)
    rows += row_runs("input_gain", "asmc_fl_3", "asmc", "thesis", {0: 1, **every(n)}, n=n)
    rows += row_runs("input_gain", "asmcbf_fl_1", "asmc_bf", "thesis", {0: 0}, n=n)
    rows += row_runs("input_gain", "asmc_fl_1", "asmc", "physical",
                     {0: 1, 0.05: n, 0.1: n - 60, **{d: 0 for d in GRID[3:]}}, n=n)
    # belief errors at physical
    rows += row_runs("belief", "asmc_fl_1", "asmc", "physical",
                     {0: 1, 0.05: n, 0.1: n, 0.2: n, 0.3: n - 50, **{d: 0 for d in GRID[5:]}},
                     n=n, rejected={0.5: 7})
    rows += row_runs("belief", "bs_ppr_1", "backstepping", "physical", {0: 0}, n=n)
    # the thesis disturbances scaled by α: one run per level, own IC and two random ICs
    for case, law, per_ic in (
            ("bs_ppr_1", "backstepping", {"own": 0.5, "random_box:0": None,
                                          "random_box:1": 0.2}),
            ("bs_ppr_2", "backstepping", {"own": 0.5, "random_box:0": 0.5,
                                          "random_box:1": 0.5}),
            ("asmc_fl_1", "asmc", {"own": 2.0, "random_box:0": 4.0, "random_box:1": 4.0}),
            ("asmc_fl_2", "asmc", {"own": 4.0, "random_box:0": 4.0, "random_box:1": 4.0}),
            ("asmc_fl_3", "asmc", {"own": 4.0, "random_box:0": 4.0, "random_box:1": 4.0}),
            ("asmcbf_fl_1", "asmc_bf", {"own": 4.0, "random_box:0": 4.0,
                                        "random_box:1": 4.0})):
        for ic, up in per_ic.items():
            rows += row_runs("disturbance", case, law, "thesis", alphas(up), n=1, grid=ALPHAS,
                             ic=ic)
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def study():
    return planted_study()


@pytest.fixture(scope="module")
def page(study, tmp_path_factory):
    out = render(study, tmp_path_factory.mktemp("rob"), command="nhstab robustness --n 200")
    return out.read_text(encoding="utf-8")


def _pct(v):
    return f"{100 * v:.1f}%"


KEYS = ["family", "case", "law", "fidelity", "ic"]


def test_the_margin_tables_show_the_frames_numbers(study, page):
    tables = parse_tables(page)
    expected = margin_table(study, KEYS, trivial=study.groupby(KEYS)["trivial"].any())
    for family in ("input_gain", "belief"):
        t = tables[f"margin-{family}"]
        assert t["keys"][:7] == ["case", "law", "fidelity", "ic", "thesis_word", "margin",
                                 "margin_censored"]
        levels = [float(k.split("@")[1]) for k in t["keys"][7:]]
        assert levels == list(GRID)
        mine = expected[expected["family"] == family]
        assert len(t["rows"]) == len(mine)
        for cells in t["rows"]:
            case, law, fid, ic = (c[1] for c in cells[:4])
            want = mine[(mine["case"] == case) & (mine["law"] == law)
                        & (mine["fidelity"] == fid) & (mine["ic"] == ic)].iloc[0]
            m = want["margin"]
            if isinstance(m, str):
                assert cells[5][1] == m
            elif want["margin_censored"]:
                assert cells[5][1] == f"≥ {m:g} (grid limit)" and cells[6][1] == "yes"
            else:
                assert cells[5][1] == (f"< {GRID[1]:g}" if m == 0 else f"{m:g}")
                assert cells[6][1] == "no"
            g = study[(study["family"] == family) & (study["case"] == case)
                      & (study["law"] == law) & (study["fidelity"] == fid)]
            lv = {x.delta: x for x in levels_of(g["delta"], g["success"], g["valid"])}
            for d, (value, text) in zip(levels, cells[7:], strict=True):
                if d not in lv:
                    assert text.startswith("not run"), text
                    continue
                x = lv[d]
                if d == 0:
                    assert text.startswith("succeeds" if x.successes == x.n else "fails")
                    continue
                assert text.startswith(f"{x.successes} of {x.n} · {_pct(x.rate)}"
                                       f" ({_pct(x.lo)}–{_pct(x.hi)})"), text
                assert float(value) == x.rate
                if x.rejected:
                    assert text.endswith(f"{x.rejected} draws rejected")
            word = THESIS_WORDS.get(case)
            assert cells[4][1] == (f"“{word.word}”" if word and word.law == law else "—")


def test_words_not_numbers_for_fails_nominally_trivial_censored_and_rejections(page):
    tables = parse_tables(page)
    rows = {(c[0][1], c[1][1], c[2][1]): c for c in tables["margin-input_gain"]["rows"]}
    triv = rows[("asmc_fl_2", "asmc", "thesis")]
    assert triv[5] == ("", TRIVIAL) and triv[8][1] == "not run (trivial)"
    fails = rows[("asmcbf_fl_1", "asmc_bf", "thesis")]
    assert fails[5] == ("", FAILS_NOMINALLY) and fails[7][1] == "fails"
    assert all(c[1] == "not run (fails nominally)" for c in fails[8:])
    assert rows[("asmc_fl_1", "asmc", "thesis")][5][1] == "0.2"
    assert rows[("bs_ppr_1", "backstepping", "thesis")][5][1] == "0.05"
    # every level of the grid passes: a lower bound, in words and in its own column
    assert rows[("asmc_fl_3", "asmc", "thesis")][5:7] == [("0.9", "≥ 0.9 (grid limit)"),
                                                           ("1", "yes")]
    # the deterministic family: each level one run, judged in words, no interval; one row
    # per IC
    dist = {(c[0][1], c[3][1]): c for c in tables["margin-disturbance"]["rows"]}
    assert dist[("asmc_fl_1", "own")][5][1] == "2"
    assert dist[("asmc_fl_1", "random_box:0")][5][1] == "≥ 4 (grid limit)"
    assert dist[("bs_ppr_2", "own")][5][1] == "0.5"
    assert dist[("bs_ppr_1", "random_box:0")][5][1] == FAILS_NOMINALLY
    assert [c[1] for c in dist[("bs_ppr_1", "own")][7:]] == ["succeeds"] * 4 + ["fails"] * 3
    assert "%" not in "".join(c[1] for r in dist.values() for c in r[7:])
    # the rejected draws are counted in the section's note, with their reason
    assert "11 draws were rejected" not in page  # per family, not summed over families
    assert "4 draws were rejected" in page and "7 draws were rejected" in page
    assert "4 × a non-positive mass" in page
    # where the disturbance comes from
    assert "the thesis applied it to asmcbf_fl_1 only" in page


def test_the_page_is_self_contained_with_two_figures_per_family(page, study):
    assert "http://" not in page and "https://" not in page
    assert re.search(r"<script[^>]*\bsrc\s*=", page) is None
    for fam in ("belief", "input_gain", "disturbance"):
        assert f'id="family-{fam}"' in page
    assert page.count("<figure") == 6
    assert page.count("<svg") == 6
    assert "Clopper–Pearson" in page
    # the header counts distinct stored runs, as the CLI and the provenance block do
    assert f"{study['run_id'].nunique()} stored runs" in page
    assert "1 valid draws" not in page


def test_few_draws_say_that_every_margin_is_zero(tmp_path):
    few = pd.DataFrame(row_runs("input_gain", "asmc_fl_1", "asmc", "thesis",
                                {0: 1, **every(20)}, n=20))
    html = render(few, tmp_path).read_text(encoding="utf-8")
    assert re.search(r"With 20 draws per level \(&lt; 72\) no level(&#39;|')s lower bound can"
                     r" reach 0.95", html)
    html = render(pd.DataFrame(row_runs("input_gain", "asmc_fl_1", "asmc", "thesis",
                                        {0: 1, **every(80)}, n=80)), tmp_path / "b"
                  ).read_text(encoding="utf-8")
    assert "lower bound can reach" not in html


def test_the_legend_is_outside_every_panel(study):
    """The legend covers no curve, band or point: it lies below every axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    import reports.robustness_report as rr

    made = []
    real = Figure.legend

    def spy(self, *a, **k):
        made.append(self)
        return real(self, *a, **k)

    Figure.legend = spy
    try:
        for fam in ("input_gain", "disturbance"):
            rr.success_figure(study[study["family"] == fam], fam)
            rr.settling_figure(study[study["family"] == fam], fam)
    finally:
        Figure.legend = real
    assert len(made) == 4
    for fig in made:
        renderer = FigureCanvasAgg(fig).get_renderer()
        fig.draw(renderer)  # the constrained layout places the legend
        legs = fig.legends
        assert len(legs) == 1 and all(ax.get_legend() is None for ax in fig.axes)
        box = legs[0].get_window_extent(renderer)
        for ax in fig.axes:
            if ax.get_visible():
                assert not box.overlaps(ax.get_window_extent(renderer)), ax.get_title()


def test_the_judged_statements_on_the_page_follow_the_criterion(page):
    judged = parse_tables(page)["judged-table"]
    got = {c[0][1]: (c[4][1], c[5][1], c[7][1]) for c in judged["rows"]}
    assert got == {
        "thesis §4.2.1": ("0.05 (bs_ppr_1)", "0.2 (bs_ppr_1 random_box:1)", "claim holds"),
        "thesis §5.1.2": ("0.2 (asmc_fl_1)", "2 (asmc_fl_1 own)", "claim holds"),
        "thesis §5.1.3": (f"{FAILS_NOMINALLY} (asmcbf_fl_1)", "≥ 4 (grid limit) (asmcbf_fl_1 own)",
                          "claim fails")}
    # why, per statement, below the table
    assert "<li>thesis §4.2.1: (1) input-gain margin δ* 0.05 ≥ 0.2" not in page
    assert "<li>thesis §4.2.1: (1) input-gain margin δ* 0.05 &lt; 0.2 (set by bs_ppr_1)" in page


def test_a_report_of_one_family_only(study, tmp_path):
    one = study[study["family"] == "belief"]
    html = render(one, tmp_path).read_text(encoding="utf-8")
    tables = parse_tables(html)
    assert set(tables) == {"margin-belief", "runs-provenance"}
    assert html.count("<figure") == 2 and 'id="judged"' not in html
    rows = {c[0][1]: c for c in tables["margin-belief"]["rows"]}
    assert rows["bs_ppr_1"][5][1] == FAILS_NOMINALLY and rows["asmc_fl_1"][5][1] == "0.2"


def test_bad_frames_are_refused_naming_the_column(study, tmp_path):
    with pytest.raises(ValueError, match="lack column.*settling_s"):
        render(study.drop(columns="settling_s"), tmp_path)
    with pytest.raises(ValueError, match="no runs"):
        render(study.iloc[:0], tmp_path)


# --------------------------------------------------------------------------------------------
# The judge (docs/robustness.md, "Criterion v2")
# --------------------------------------------------------------------------------------------
def test_judge_applies_both_measures_over_the_statements_scope(study):
    bs = judge(study, BS)
    assert (bs.delta, bs.delta_by, bs.robust, bs.holds) == (0.05, "bs_ppr_1", False, True)
    # α*: the smallest over the cases and ICs; an IC that fails undisturbed is left out
    assert (bs.alpha, bs.alpha_by, bs.nominal_fails) == (0.2, "bs_ppr_1 random_box:1",
                                                          ("bs_ppr_1 random_box:0",))
    assert bs.draws == 200 and "0.05 < 0.2" in bs.reason and bs.ics == 3
    asmc = judge(study, ASMC)
    assert (asmc.delta, asmc.delta_censored, asmc.alpha, asmc.robust, asmc.holds) == (
        0.2, False, 2.0, True, True)
    assert "asmc_fl_2 trivial (the state never moves), left out" in asmc.reason
    bf = judge(study, ASMCBF)
    assert bf.delta == FAILS_NOMINALLY and not bf.robust and not bf.holds
    assert (bf.alpha, bf.alpha_censored, bf.alpha_text) == (4.0, True, "≥ 4 (grid limit)")


def test_a_censored_margin_is_a_lower_bound_everywhere(study):
    """asmc_fl_3 alone: every level up to δ = 0.9 passes, so δ* is "≥ 0.9", flagged."""
    only = study[study["case"] != "asmc_fl_1"]
    j = judge(only, ASMC)
    assert (j.delta, j.delta_censored, j.delta_text) == (0.9, True, "≥ 0.9 (grid limit)")
    claims = robustness_claims(only)
    row = claims.set_index("statement").loc["thesis §5.1.2"]
    assert bool(row["input_gain_margin_censored"]) and row["input_gain_margin"] == 0.9
    assert row["input_gain_margin_shown"].startswith("≥ 0.9")
    assert "δ* ≥ 0.9 (grid limit)" in robustness_lines(claims)[0]
    t = margin_table(only[only["family"] == "input_gain"], KEYS)
    assert t.set_index("case").loc["asmc_fl_3", "margin_censored"]


def test_a_reversed_measurement_reverses_the_verdict(study):
    """Plant the opposite measurement: the judge must flip each statement's verdict."""
    flip = study.copy()
    # backstepping now keeps every level in bs_ppr_1 too, and rejects the disturbance to
    # α = 1 from every IC: "not robust" fails
    sel = (flip["case"] == "bs_ppr_1") & (flip["family"] == "input_gain") & flip["valid"]
    flip.loc[sel, "success"] = True
    sel = ((flip["law"] == "backstepping") & (flip["family"] == "disturbance")
           & (flip["delta"] <= 1.0)
           & ~((flip["case"] == "bs_ppr_1") & (flip["ic"] == "random_box:0")))
    flip.loc[sel, "success"] = True
    # asmc_fl_1 now fails under the thesis disturbances at α = 1 from a random IC
    at1 = ((flip["case"] == "asmc_fl_1") & (flip["family"] == "disturbance")
           & (flip["delta"] == 1.0) & (flip["ic"] == "random_box:1"))
    flip.loc[at1, "success"] = False
    # asmc_bf now succeeds nominally and keeps every level
    sel = (flip["case"] == "asmcbf_fl_1") & (flip["family"] == "input_gain")
    flip.loc[sel, "success"] = True
    extra = pd.DataFrame(row_runs("input_gain", "asmcbf_fl_1", "asmc_bf", "thesis",
                                  every(200)))
    flip = pd.concat([flip, extra], ignore_index=True)
    before = robustness_claims(study).set_index("statement")["verdict"]
    after = robustness_claims(flip).set_index("statement")["verdict"]
    assert list(before) == ["claim holds", "claim holds", "claim fails"]
    assert list(after) == ["claim fails", "claim fails", "claim holds"]
    assert judge(flip, BS).delta == 0.9 and judge(flip, ASMC).alpha == 0.5
    # a margin just under 0.2 (196 of 200 at 0.2: lower bound 0.9496) is not robust
    edge = study.copy()
    sel = ((edge["case"] == "asmc_fl_1") & (edge["family"] == "input_gain")
           & (edge["fidelity"] == "thesis") & (edge["delta"] == 0.2) & (edge["seed"] == 196))
    assert sel.sum() == 1
    edge.loc[sel, "success"] = False
    j = judge(edge, ASMC)
    assert j.delta == 0.1 and not j.robust and not j.holds


def test_judge_reads_only_the_thesis_rows_of_the_statements_law(study):
    # the physical input-gain row (margin 0.05) and sigma_process must not enter
    assert judge(study, ASMC).delta == 0.2
    other = study[~((study["law"] == "backstepping") & (study["fidelity"] == "thesis"))]
    with pytest.raises(ValueError, match="no input_gain runs of bs_ppr_1"):
        judge(other, BS)
    rows = robustness_claims(study)
    assert list(rows["statement"]) == ["thesis §4.2.1", "thesis §5.1.2", "thesis §5.1.3"]
    assert list(rows["cases"]) == ["bs_ppr_1 bs_ppr_2", "asmc_fl_1 asmc_fl_2 asmc_fl_3",
                                   "asmcbf_fl_1"]
    assert set(rows["fidelity"]) == {"thesis"}


# --------------------------------------------------------------------------------------------
# The judged rows beside the reproduction table (reports/reproduction.py, reports/html.py)
# --------------------------------------------------------------------------------------------
def test_the_robustness_line_counts_statements_and_says_what_was_applied(study):
    claims = robustness_claims(study)
    assert list(claims.columns) == list(ROBUSTNESS_COLUMNS)
    (line,) = robustness_lines(claims)
    assert ": 2 of 3 thesis robustness statements hold (" in line
    assert ("the disturbance: thesis §5.1.3 (eq. 5.16); the thesis applied it to asmcbf_fl_1"
            " only; nhstab applies it to every law to test the word 'robust'") in line
    assert ("thesis §4.2.1 (backstepping, bs_ppr_1 bs_ppr_2), “not robust”: holds, not robust"
            " with δ* 0.05 (bs_ppr_1) and α* 0.2 (bs_ppr_1 random_box:1)") in line
    assert ("thesis §5.1.3 (asmc_bf, asmcbf_fl_1), “robust … in the presence of external"
            " disturbances”: fails, not robust with δ* fails nominally (asmcbf_fl_1)") in line
    assert "200 input-gain draws per level;" in line


@pytest.fixture(scope="module")
def small_store(tmp_path_factory):
    from reports_store import reproduction_specs, simulate_into

    from nhstab.store import Store

    st = Store(tmp_path_factory.mktemp("store"))
    st.ids = simulate_into(st, reproduction_specs(["bs_ppr_2"]))
    return st


def test_the_judged_rows_are_written_and_shown_beside_the_claims(study, small_store, tmp_path):
    import reports
    from reports import reproduction as R
    from reports import reproduction_files as RF

    runs = small_store.load_runs(run_ids=small_store.ids)
    table = R.reproduction_table(runs)
    claims = robustness_claims(study)
    csv_path, md_path = RF.write_table(table, tmp_path, claims)
    back = pd.read_csv(tmp_path / R.ROBUSTNESS_CSV)
    assert list(back["statement"]) == list(claims["statement"])
    assert list(back["verdict"]) == list(claims["verdict"])
    assert list(back["input_gain_margin"].astype(str)) == ["0.05", "0.2", FAILS_NOMINALLY]
    assert list(back["disturbance_margin_censored"]) == [False, False, True]
    assert R.robustness_lines(back) == R.robustness_lines(claims)  # the CSV reads back
    md = md_path.read_text(encoding="utf-8")
    assert md.startswith(RF.to_markdown(table)) and R.robustness_lines(claims)[0] in md
    readme = RF.readme_markdown(table, back)
    assert readme.startswith(RF.readme_markdown(table))
    assert ("| thesis §5.1.3 | asmc_bf | robust … in the presence of external disturbances |"
            " fails nominally (asmcbf_fl_1) | ≥ 4 (grid limit) (asmcbf_fl_1 own) | no |"
            " claim fails |") in readme
    # the settling claims' table is unchanged by the words beside it
    assert pd.read_csv(csv_path).columns.tolist() == list(R.COLUMNS)
    html = reports.build_reproduction_report(
        small_store, table, small_store.ids, command="nhstab reproduce",
        out_path=tmp_path / "report.html", claims=claims).read_text(encoding="utf-8")
    shown = parse_tables(html)["robustness-table"]
    assert shown["keys"] == list(R.ROBUSTNESS_COLUMNS)
    col = shown["keys"].index("verdict")
    assert [r[col][1] for r in shown["rows"]] == list(claims["verdict"])
    assert [r[0][1] for r in shown["rows"]] == list(claims["statement"])
    assert 'href="#robustness"' in html
    # without judged rows: no section, and a stale CSV of an earlier run is removed
    RF.write_table(table, tmp_path)
    assert not (tmp_path / R.ROBUSTNESS_CSV).exists()
    html = reports.build_reproduction_report(
        small_store, table, small_store.ids, command="nhstab reproduce",
        out_path=tmp_path / "report.html").read_text(encoding="utf-8")
    assert 'id="robustness"' not in html


def test_figures_are_reused_while_what_they_draw_is_unchanged(study, tmp_path, monkeypatch):
    """``render(figure_cache=...)`` (what ``nhstab robustness`` passes: ``<out>/.figures``)
    draws a figure again only when the runs it is drawn from change; the page is the same."""
    import reports.robustness_report as rr

    one = study[study["family"] == "belief"]
    cache = tmp_path / ".figures"
    first = render(one, tmp_path / "a", figure_cache=cache).read_text(encoding="utf-8")
    assert len(list(cache.glob("*.json"))) == 2
    drawn = []
    for name in ("success_figure", "settling_figure"):
        real = getattr(rr, name)
        monkeypatch.setattr(rr, name, lambda *a, real=real, name=name, **k: (
            drawn.append(name), real(*a, **k))[1])
    again = render(one, tmp_path / "b", figure_cache=cache).read_text(encoding="utf-8")
    assert drawn == [] and again == first
    # one run's outcome changes: both figures of its family are drawn again, the old entries
    # removed
    changed = one.copy()
    i = changed.index[(changed["delta"] == 0.3)][0]
    changed.loc[i, "success"] = not changed.loc[i, "success"]
    render(changed, tmp_path / "c", figure_cache=cache)
    assert drawn == ["success_figure", "settling_figure"]
    assert len(list(cache.glob("*.json"))) == 2


def test_the_verdict_follows_from_the_two_numbers_in_the_table(study):
    """A reader predicts "robust" from the table alone: δ* ≥ 0.2 (or trivial) and α* ≥ 1."""
    from reports.robustness import ROBUST_ALPHA, ROBUST_MARGIN

    for claims in (robustness_claims(study),
                   robustness_claims(study[study["case"] != "asmc_fl_1"])):
        for _, r in claims.iterrows():
            d, a = r["input_gain_margin"], r["disturbance_margin"]
            first = d == TRIVIAL or (not isinstance(d, str) and d >= ROBUST_MARGIN)
            second = not isinstance(a, str) and a >= ROBUST_ALPHA
            assert r["robust"] == (first and second), r["statement"]
            word = {st.section: st.robust for st in STATEMENTS}[r["statement"]]
            assert (r["verdict"] == "claim holds") == (r["robust"] == word)


def test_one_run_is_one_run(tmp_path):
    """A family of one run (a law that fails nominally is not run above δ = 0) said "1 runs"."""
    one = pd.DataFrame(row_runs("input_gain", "asmc_fl_1", "asmc", "thesis", {0: 0}))
    html = render(one, tmp_path).read_text(encoding="utf-8")
    assert " 1 run, at most 1 valid draw per level and IC." in html and "1 runs" not in html
