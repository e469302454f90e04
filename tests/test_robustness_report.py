"""The robustness report and the judged thesis words (reports/robustness_report.py,
reports/robustness.py; docs/robustness.md), built from planted per-run frames."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest
from reports_store import parse_tables

from reports.reproduction import ROBUSTNESS_COLUMNS, robustness_claims, robustness_lines
from reports.robustness import (
    FAILS_NOMINALLY,
    THESIS_WORDS,
    TRIVIAL,
    judge,
    levels_of,
    margin_table,
)
from reports.robustness_report import render

GRID = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5)
ALPHAS = (0.0, 0.5, 1.0, 2.0, 4.0)


def row_runs(family, case, law, fidelity, successes, *, n=200, rejected=None, trivial=False,
             grid=GRID, seed=0):
    """The runs of one row: one nominal run at level 0 (success iff ``successes[0]``), then
    ``n`` valid draws per level of which the first ``successes[d]`` succeed, plus
    ``rejected[d]`` invalid draws; levels missing from ``successes`` are not run."""
    rng = np.random.default_rng(seed)
    out = []

    def add(d, i, ok, valid=True):
        out.append({"run_id": f"{family}-{case}-{law}-{fidelity}-{d:g}-{i}", "family": family,
                    "case": case, "law": law, "fidelity": fidelity, "delta": d, "seed": i,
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


def planted_study(n=200) -> pd.DataFrame:
    """A study where the thesis's words all come out as the thesis says, but for asmc_fl_3."""
    rows = []
    # input gains at thesis: backstepping breaks at 0.1 (margin 0.05, "not robust": holds)
    rows += row_runs("input_gain", "bs_ppr_1", "backstepping", "thesis",
                     {0: 1, 0.05: n, 0.1: n - 10, 0.2: 0, 0.3: 0, 0.5: 0}, n=n)
    rows += row_runs("input_gain", "bs_ppr_1", "sigma_process", "thesis",
                     {0: 1, **every(n)}, n=n)
    rows += row_runs("input_gain", "asmc_fl_1", "asmc", "thesis",
                     {0: 1, 0.05: n, 0.1: n, 0.2: n - 3, 0.3: n - 20, 0.5: 0}, n=n,
                     rejected={0.3: 4})
    rows += row_runs("input_gain", "asmc_fl_2", "asmc", "thesis", {0: 1}, n=n, trivial=True)
    rows += row_runs("input_gain", "asmc_fl_3", "asmc", "thesis", {0: 0}, n=n)
    rows += row_runs("input_gain", "asmc_fl_1", "asmc", "physical",
                     {0: 1, 0.05: n, 0.1: n - 60, 0.2: 0, 0.3: 0, 0.5: 0}, n=n)
    # belief errors at physical
    rows += row_runs("belief", "asmc_fl_1", "asmc", "physical",
                     {0: 1, 0.05: n, 0.1: n, 0.2: n, 0.3: n - 50, 0.5: 0}, n=n,
                     rejected={0.5: 7})
    rows += row_runs("belief", "bs_ppr_1", "backstepping", "physical", {0: 0}, n=n)
    # the thesis disturbances scaled by alpha: one run per level
    for case, law, ok in (("bs_ppr_1", "backstepping", (1, 1, 1, 0, 0)),
                          ("asmc_fl_1", "asmc", (1, 1, 1, 1, 0)),
                          ("asmc_fl_2", "asmc", (1, 1, 1, 1, 1)),
                          ("asmc_fl_3", "asmc", (1, 1, 0, 0, 0))):
        rows += row_runs("disturbance", case, law, "thesis",
                         {a: int(k) for a, k in zip(ALPHAS, ok, strict=True)}, n=1, grid=ALPHAS)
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


def test_the_margin_tables_show_the_frames_numbers(study, page):
    tables = parse_tables(page)
    expected = margin_table(study, ["family", "case", "law", "fidelity"],
                            trivial=study.groupby(["family", "case", "law", "fidelity"])
                            ["trivial"].any())
    for family in ("input_gain", "belief"):
        t = tables[f"margin-{family}"]
        assert t["keys"][:5] == ["case", "law", "fidelity", "thesis_word", "margin"]
        levels = [float(k.split("@")[1]) for k in t["keys"][5:]]
        assert levels == list(GRID)
        mine = expected[expected["family"] == family]
        assert len(t["rows"]) == len(mine)
        for cells in t["rows"]:
            case, law, fid = (c[1] for c in cells[:3])
            want = mine[(mine["case"] == case) & (mine["law"] == law)
                        & (mine["fidelity"] == fid)].iloc[0]
            m = want["margin"]
            assert cells[4][1] == (m if isinstance(m, str) else f"{m:g}")
            g = study[(study["family"] == family) & (study["case"] == case)
                      & (study["law"] == law) & (study["fidelity"] == fid)]
            lv = {x.delta: x for x in levels_of(g["delta"], g["success"], g["valid"])}
            for d, (value, text) in zip(levels, cells[5:], strict=True):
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
            assert cells[3][1] == (f"“{word.word}”" if word and word.law == law else "—")


def test_words_not_numbers_for_fails_nominally_trivial_and_rejections(page):
    tables = parse_tables(page)
    rows = {(c[0][1], c[1][1], c[2][1]): c for c in tables["margin-input_gain"]["rows"]}
    triv = rows[("asmc_fl_2", "asmc", "thesis")]
    assert triv[4] == ("", TRIVIAL) and triv[6][1] == "not run (trivial)"
    fails = rows[("asmc_fl_3", "asmc", "thesis")]
    assert fails[4] == ("", FAILS_NOMINALLY) and fails[5][1] == "fails"
    assert all(c[1] == "not run (fails nominally)" for c in fails[6:])
    assert rows[("asmc_fl_1", "asmc", "thesis")][4][1] == "0.2"
    assert rows[("bs_ppr_1", "backstepping", "thesis")][4][1] == "0.05"
    # the deterministic family: each level one run, judged in words, no interval
    dist = {c[0][1]: c for c in tables["margin-disturbance"]["rows"]}
    assert dist["asmc_fl_1"][4][1] == "succeeds up to α = 2 (one run per level)"
    assert [c[1] for c in dist["bs_ppr_1"][5:]] == ["succeeds"] * 3 + ["fails"] * 2
    assert "%" not in "".join(c[1] for r in dist.values() for c in r)
    # the rejected draws are counted in the section's note, with their reason
    assert "11 draws were rejected" not in page  # per family, not summed over families
    assert "4 draws were rejected" in page and "7 draws were rejected" in page
    assert "4 × a non-positive mass" in page


def test_the_page_is_self_contained_with_two_figures_per_family(page):
    assert "http://" not in page and "https://" not in page
    assert re.search(r"<script[^>]*\bsrc\s*=", page) is None
    for fam in ("belief", "input_gain", "disturbance"):
        assert f'id="family-{fam}"' in page
    assert page.count("<figure") == 6
    assert page.count("<svg") == 6
    assert "Clopper–Pearson" in page


def test_the_judged_words_on_the_page_follow_the_criterion(page):
    judged = parse_tables(page)["judged-table"]
    got = {c[0][1]: (c[3][1], c[6][1]) for c in judged["rows"]}
    assert got == {"bs_ppr_1": ("0.05", "claim holds"), "asmc_fl_1": ("0.2", "claim holds"),
                   "asmc_fl_2": (TRIVIAL, "claim holds"),
                   "asmc_fl_3": (FAILS_NOMINALLY, "claim fails")}


def test_a_report_of_one_family_only(study, tmp_path):
    one = study[study["family"] == "belief"]
    html = render(one, tmp_path).read_text(encoding="utf-8")
    tables = parse_tables(html)
    assert set(tables) == {"margin-belief", "runs-provenance"}
    assert html.count("<figure") == 2 and 'id="judged"' not in html
    rows = {c[0][1]: c for c in tables["margin-belief"]["rows"]}
    assert rows["bs_ppr_1"][4][1] == FAILS_NOMINALLY and rows["asmc_fl_1"][4][1] == "0.2"


def test_bad_frames_are_refused_naming_the_column(study, tmp_path):
    with pytest.raises(ValueError, match="lack column.*settling_s"):
        render(study.drop(columns="settling_s"), tmp_path)
    with pytest.raises(ValueError, match="no runs"):
        render(study.iloc[:0], tmp_path)


# --------------------------------------------------------------------------------------------
# The judge (docs/robustness.md, "The criterion for the thesis's words")
# --------------------------------------------------------------------------------------------
def test_judge_applies_both_parts_of_the_criterion(study):
    bs = judge(study, "bs_ppr_1")
    assert (bs.margin, bs.disturbed, bs.robust, bs.holds) == (0.05, True, False, True)
    assert bs.draws == 200 and "0.05 < 0.2" in bs.reason
    asmc = judge(study, "asmc_fl_1")
    assert (asmc.margin, asmc.disturbed, asmc.robust, asmc.holds) == (0.2, True, True, True)
    triv = judge(study, "asmc_fl_2")
    assert triv.margin == TRIVIAL and triv.robust and "judged by (2) alone" in triv.reason
    bad = judge(study, "asmc_fl_3")
    assert bad.margin == FAILS_NOMINALLY and not bad.disturbed and not bad.holds


def test_a_reversed_measurement_reverses_the_verdict(study):
    """Plant the opposite measurement: the judge must flip each word's verdict."""
    flip = study.copy()
    # backstepping now keeps every level (margin 0.5): "not robust" fails
    sel = (flip["case"] == "bs_ppr_1") & (flip["family"] == "input_gain") & flip["valid"]
    flip.loc[sel, "success"] = True
    # asmc_fl_1 now fails under the thesis disturbances at alpha = 1: "robust" fails
    at1 = ((flip["case"] == "asmc_fl_1") & (flip["family"] == "disturbance")
           & (flip["delta"] == 1.0))
    flip.loc[at1, "success"] = False
    # asmc_fl_2 (trivial gains): judged by (2) alone, so a failure at alpha = 1 decides
    at1 = ((flip["case"] == "asmc_fl_2") & (flip["family"] == "disturbance")
           & (flip["delta"] == 1.0))
    flip.loc[at1, "success"] = False
    before = robustness_claims(study).set_index("case")["verdict"]
    after = robustness_claims(flip).set_index("case")["verdict"]
    for case in ("bs_ppr_1", "asmc_fl_1", "asmc_fl_2"):
        assert (before[case], after[case]) == ("claim holds", "claim fails"), case
    assert judge(flip, "bs_ppr_1").margin == 0.5
    # a margin just under 0.2 (196 of 200 at 0.2: lower bound 0.9496) is not robust
    edge = study.copy()
    sel = ((edge["case"] == "asmc_fl_1") & (edge["family"] == "input_gain")
           & (edge["fidelity"] == "thesis") & (edge["delta"] == 0.2) & (edge["seed"] == 196))
    assert sel.sum() == 1
    edge.loc[sel, "success"] = False
    j = judge(edge, "asmc_fl_1")
    assert j.margin == 0.1 and not j.robust and not j.holds


def test_judge_reads_only_the_thesis_rows_of_the_cases_own_law(study):
    # the physical input-gain row (margin 0.05) and sigma_process must not enter
    assert judge(study, "asmc_fl_1").margin == 0.2
    other = study[~((study["law"] == "backstepping") & (study["fidelity"] == "thesis"))]
    with pytest.raises(ValueError, match="no input_gain runs of bs_ppr_1"):
        judge(other, "bs_ppr_1")
    with pytest.raises(ValueError, match="no thesis word"):
        judge(study, "my_case")
    rows = robustness_claims(study)
    assert list(rows["case"]) == ["bs_ppr_1", "asmc_fl_1", "asmc_fl_2", "asmc_fl_3"]
    assert set(rows["fidelity"]) == {"thesis"}


# --------------------------------------------------------------------------------------------
# The judged rows beside the reproduction table (reports/reproduction.py, reports/html.py)
# --------------------------------------------------------------------------------------------
def test_the_robustness_line_names_what_holds_and_why_a_word_fails(study):
    claims = robustness_claims(study)
    assert list(claims.columns) == list(ROBUSTNESS_COLUMNS)
    assert robustness_lines(claims) == [
        "thesis robustness words (docs/robustness.md: robust = input-gain margin ≥ 0.2 and"
        " succeeds under the thesis disturbances at α = 1; 200 input-gain draws per level):"
        " 3 of 4 hold (bs_ppr_1, asmc_fl_1 and asmc_fl_2); 1 fails (asmc_fl_3, called"
        " “robust”: not robust, input-gain margin: fails nominally, fails at α = 1)."]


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

    runs = small_store.load_runs(run_ids=small_store.ids)
    table = R.reproduction_table(runs)
    claims = robustness_claims(study)
    csv_path, md_path = R.write_table(table, tmp_path, claims)
    back = pd.read_csv(tmp_path / R.ROBUSTNESS_CSV)
    assert list(back["case"]) == list(claims["case"])
    assert list(back["verdict"]) == list(claims["verdict"])
    assert list(back["input_gain_margin"].astype(str)) == ["0.05", "0.2", TRIVIAL,
                                                          FAILS_NOMINALLY]
    assert R.robustness_lines(back) == R.robustness_lines(claims)  # the CSV reads back
    md = md_path.read_text(encoding="utf-8")
    assert md.startswith(R.to_markdown(table)) and R.robustness_lines(claims)[0] in md
    readme = R.readme_markdown(table, back)
    assert readme.startswith(R.readme_markdown(table))
    assert "| asmc_fl_3 | asmc | robust | fails nominally | no | no | claim fails |" in readme
    # the settling claims' table is unchanged by the words beside it
    assert pd.read_csv(csv_path).columns.tolist() == list(R.COLUMNS)
    html = reports.build_reproduction_report(
        small_store, table, small_store.ids, command="nhstab reproduce",
        out_path=tmp_path / "report.html", claims=claims).read_text(encoding="utf-8")
    shown = parse_tables(html)["robustness-table"]
    assert shown["keys"] == list(R.ROBUSTNESS_COLUMNS)
    col = shown["keys"].index("verdict")
    assert [r[col][1] for r in shown["rows"]] == list(claims["verdict"])
    assert [r[0][1] for r in shown["rows"]] == list(claims["case"])
    assert 'href="#robustness"' in html
    # without judged rows: no section, and a stale CSV of an earlier run is removed
    R.write_table(table, tmp_path)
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
