"""``nhstab reproduce``: the main job, end to end through the runner, the store and reports.

The verdicts and the summary of the thesis cases are pinned to literal text (issue 9): they are
what the thesis's claims meet on this code, and a change of any of them must be deliberate.
"""

from __future__ import annotations

import math
import re
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from runner_util import NHSTAB_RUN

from nhstab.store import Store
from runner.cli import run as nhstab
from runner.studies.reproduce import CASES, _no_claim_reason, plan

ROOT = Path(__file__).resolve().parent.parent

H, V, F, N = ("claim holds", "holds only with the virtual input", "claim fails", "no claim")
POS, CHART, BOTH = "positional", "chart", "positional = chart"

#: (case, law, fidelity, IC mapping, adaptation, verdict) of every row, in the table's order
PINNED_ROWS = [
    ('bs_ppr_1', 'backstepping', 'thesis', POS, 'leakage', H),
    ('bs_ppr_1', 'backstepping', 'chained', POS, 'leakage', V),
    ('bs_ppr_1', 'backstepping', 'thesis', CHART, 'leakage', H),
    ('bs_ppr_1', 'backstepping', 'chained', CHART, 'leakage', V),
    ('bs_ppr_1', 'backstepping', 'physical', CHART, 'leakage', V),
    ('bs_ppr_1', 'sigma_process', 'chained', POS, None, N),
    ('bs_ppr_1', 'sigma_process', 'physical', CHART, None, N),
    ('bs_ppr_2', 'backstepping', 'thesis', BOTH, 'leakage', H),
    ('bs_ppr_2', 'backstepping', 'chained', BOTH, 'leakage', H),
    ('bs_ppr_2', 'backstepping', 'physical', CHART, 'leakage', H),
    ('bs_ppr_2', 'sigma_process', 'chained', POS, None, N),
    ('bs_ppr_2', 'sigma_process', 'physical', CHART, None, N),
    ('bs_ppr_3', 'backstepping', 'thesis', POS, 'leakage', H),
    ('bs_ppr_3', 'backstepping', 'chained', POS, 'leakage', V),
    ('bs_ppr_3', 'backstepping', 'thesis', CHART, 'leakage', H),
    ('bs_ppr_3', 'backstepping', 'chained', CHART, 'leakage', V),
    ('bs_ppr_3', 'backstepping', 'physical', CHART, 'leakage', V),
    ('bs_ppr_3', 'sigma_process', 'chained', POS, None, N),
    ('bs_ppr_3', 'sigma_process', 'physical', CHART, None, N),
    ('asmc_fl_1', 'asmc', 'thesis', POS, 'leakage', F),
    ('asmc_fl_1', 'asmc', 'chained', POS, 'leakage', F),
    ('asmc_fl_1', 'asmc', 'thesis', CHART, 'leakage', F),
    ('asmc_fl_1', 'asmc', 'chained', CHART, 'leakage', F),
    ('asmc_fl_1', 'asmc', 'physical', CHART, 'leakage', F),
    ('asmc_fl_1', 'sigma_process', 'chained', POS, None, N),
    ('asmc_fl_1', 'sigma_process', 'physical', CHART, None, N),
    ('asmc_fl_2', 'asmc', 'thesis', BOTH, 'leakage', H),
    ('asmc_fl_2', 'asmc', 'chained', BOTH, 'leakage', H),
    ('asmc_fl_2', 'asmc', 'physical', CHART, 'leakage', H),
    ('asmc_fl_2', 'sigma_process', 'chained', POS, None, N),
    ('asmc_fl_2', 'sigma_process', 'physical', CHART, None, N),
    ('asmc_fl_3', 'asmc', 'thesis', POS, 'leakage', H),
    ('asmc_fl_3', 'asmc', 'chained', POS, 'leakage', V),
    ('asmc_fl_3', 'asmc', 'thesis', CHART, 'leakage', F),
    ('asmc_fl_3', 'asmc', 'chained', CHART, 'leakage', F),
    ('asmc_fl_3', 'asmc', 'physical', CHART, 'leakage', F),
    ('asmc_fl_3', 'sigma_process', 'chained', POS, None, N),
    ('asmc_fl_3', 'sigma_process', 'physical', CHART, None, N),
    ('asmcbf_fl_1', 'asmc_bf', 'thesis', BOTH, 'leakage', H),
    ('asmcbf_fl_1', 'asmc_bf', 'chained', BOTH, 'leakage', V),
    ('asmcbf_fl_1', 'asmc_bf', 'physical', CHART, 'leakage', V),
    ('asmcbf_fl_1', 'asmc_bf', 'thesis', BOTH, 'oracle', H),
    ('asmcbf_fl_1', 'asmc_bf', 'chained', BOTH, 'oracle', V),
    ('asmcbf_fl_1', 'asmc_bf', 'physical', CHART, 'oracle', V),
    ('asmcbf_fl_1', 'sigma_process', 'chained', POS, None, N),
    ('asmcbf_fl_1', 'sigma_process', 'physical', CHART, None, N),
]

PINNED_SUMMARY = [
    "thesis: 6 of 7 thesis claims hold (1 trivially, starting at the origin with nothing acting"
    " on the state: asmc_fl_2; asmcbf_fl_1 starts at the origin and its law holds it within the"
    " settling band against the thesis disturbance); 1 claim fails (asmc_fl_1).",
    "chained: 2 of 7 thesis claims hold (1 trivially, starting at the origin with nothing acting"
    " on the state: asmc_fl_2); 4 claims hold only with the virtual input (bs_ppr_1;"
    " bs_ppr_3; asmc_fl_3; asmcbf_fl_1, which starts at the origin and is pushed out of the"
    " settling band by the thesis disturbance); 1 claim fails (asmc_fl_1).",
    "physical: 2 of 7 thesis claims hold (1 trivially, starting at the origin with nothing"
    " acting on the state: asmc_fl_2); 3 claims hold only with the virtual input (bs_ppr_1;"
    " bs_ppr_3; asmcbf_fl_1, which starts at the origin and is pushed out of the settling band"
    " by the thesis disturbance); 2 claims fail (asmc_fl_1; asmc_fl_3).",
    "Not counted: from the chart IC (the IC of physical) the thesis form meets the claim in 2"
    " of 4 cases where it differs from the positional IC (not in asmc_fl_1 and asmc_fl_3); in"
    " bs_ppr_2, asmc_fl_2 and asmcbf_fl_1 both IC mappings give the same chained state, so one"
    " row stands for both.",
    "Not counted: asmcbf_fl_1 with the oracle estimator (non-causal, notes §4): thesis"
    " (positional = chart IC): claim holds; chained (positional = chart IC): holds only with"
    " the virtual input; physical: holds only with the virtual input.",
    "sigma_process (added law, no thesis claim; run without disturbance) settled in 6 of 6"
    " distinct runs at chained, 6 of 6 distinct runs at physical; at each fidelity 1 of these"
    " starts at the origin, trivial for it too (asmc_fl_2 and asmcbf_fl_1 share one run).",
]


def test_plan_covers_every_case_fidelity_mapping_and_the_added_law():
    jobs = plan()
    # per case: thesis and chained from both mappings, physical; the oracle beside asmcbf_fl_1
    assert len(jobs) == 7 * 5 + 5 + 7 * 2
    assert sum("controller.adaptation=oracle" in j for j in jobs) == 5
    assert sum("ic.mapping=chart" in j for j in jobs) == 7 * 2 + 2
    assert not any("ic.mapping=chart" in j and "fidelity=physical" in j for j in jobs)
    added = [j for j in jobs if "controller=sigma_process" in j]
    assert {j[0] for j in added} == {f"case={c}" for c in CASES}
    assert all("fidelity=thesis" not in j for j in added)
    assert len(plan(("thesis",))) == 7 * 2 + 2


def _exp(horizon=20.0):
    return {"sim": {"horizon": horizon}}


@pytest.mark.parametrize(("extra", "horizon", "reason"), [
    ([], 20.0, ""),
    (["sim.dt=0.0005", "sim.method=heun"], 20.0, ""),  # numerics only: the claim stands
    (["plant.m=2"], 20.0, "the override plant.m=2 changes what the case preset sets"),
    (["+controller.k1=3", "disturbance=none"], 20.0,
     "the overrides +controller.k1=3, disturbance=none change what the case preset sets"),
    (["ic.values=[0,0,0,0,0,0]"], 20.0,
     "the override ic.values=[0,0,0,0,0,0] changes what the case preset sets"),
    (["gains=none"], 20.0, "the override gains=none changes what the case preset sets"),
    ([], 6.0, "horizon 6 s is shorter than the claimed 8 s"),
    ([], 8.0, ""),
])
def test_overrides_of_the_case_make_no_claim(extra, horizon, reason):
    meta = {"case": {"name": "bs_ppr_1", "claimed_settling_s": 8.0}}
    assert _no_claim_reason(_exp(horizon), meta, extra) == reason


@pytest.mark.slow
def test_reproduce_with_a_case_override_labels_no_claim(tmp_path, capsys):
    args = ["reproduce", "--store", str(tmp_path / "res"), "--out", str(tmp_path / "rep"),
            "--fidelity", "thesis", "--horizon", "6", "--robustness-draws", "1"]
    assert nhstab([*args, "sim.dt=0.002", "--robustness-draws", "0"]) == 0
    assert "robustness words" not in capsys.readouterr().out
    assert not (tmp_path / "rep" / "robustness_claims.csv").exists()
    table = pd.read_csv(tmp_path / "rep" / "reproduction.csv")
    judged = table[table.verdict != N]
    # horizon 6 s: only the claims of at most 6 s are judged
    assert sorted(set(judged.case)) == ["asmc_fl_3", "asmcbf_fl_1", "bs_ppr_3"]
    reasons = set(table.loc[table.case == "bs_ppr_1", "no_claim_reason"])
    assert reasons == {"horizon 6 s is shorter than the claimed 8 s"}
    capsys.readouterr()
    assert nhstab([*args, "disturbance=none"]) == 0
    printed = capsys.readouterr().out
    table = pd.read_csv(tmp_path / "rep" / "reproduction.csv")
    assert set(table.verdict) == {N}
    assert ("thesis: 0 of 7 thesis claims hold; 7 rows make no claim (bs_ppr_1; bs_ppr_2;"
            " bs_ppr_3; asmc_fl_1; asmc_fl_2; asmc_fl_3; asmcbf_fl_1): the override"
            " disturbance=none changes what the case preset sets.") in printed
    # nor are the robustness words judged: the override changes the case
    assert ("thesis robustness words: not judged (the override disturbance=none changes what"
            " the case preset or the study sets).") in printed
    assert not (tmp_path / "rep" / "robustness_claims.csv").exists()


#: input-gain draws per level of the tests' judged robustness words (the command's default,
#: 200, costs ~7,000 runs: tests/test_robustness_report.py judges planted frames of that size)
DRAWS = 3


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """One real ``nhstab reproduce`` (cold kernel cache in CI: ~1 min of compile)."""
    import contextlib
    import io

    root = tmp_path_factory.mktemp("reproduce")
    store_dir, out = root / "res", root / "rep"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = nhstab(["reproduce", "--store", str(store_dir), "--out", str(out),
                       "--robustness-draws", str(DRAWS)])
    assert code == 0
    return store_dir, out, buf.getvalue()


@pytest.mark.slow
def test_reproduce_verdicts_and_summary_are_the_pinned_text(reproduced):
    from reports.reproduction import robustness_lines, summary_lines

    _, out, printed = reproduced
    table = pd.read_csv(out / "reproduction.csv")
    got = [(r.case, r.controller, r.fidelity, r.ic_mapping,
            r.adaptation if isinstance(r.adaptation, str) else None, r.verdict)
           for r in table.itertuples()]
    assert got == PINNED_ROWS
    assert summary_lines(table) == PINNED_SUMMARY
    # the terminal prints the same lines, in the same (fidelity) order
    lines = [ln[4:] for ln in printed.splitlines() if ln.startswith("  - ")]
    assert lines[:len(PINNED_SUMMARY)] == PINNED_SUMMARY
    # then, apart, the line of the judged robustness words
    claims = pd.read_csv(out / "robustness_claims.csv")
    assert lines[len(PINNED_SUMMARY):] == robustness_lines(claims)
    html = (out / "report.html").read_text()
    for line in PINNED_SUMMARY:
        assert line.replace("'", "&#39;") in html


@pytest.mark.slow
def test_reproduce_writes_table_and_report_equal_to_the_store(reproduced, capsys):
    store_dir, out, printed = reproduced
    assert "46 rows (44 run, 0 already stored)" in printed and "report:" in printed
    table = pd.read_csv(out / "reproduction.csv")
    assert (out / "reproduction.md").read_text().count("\n| ") >= len(table)
    html = (out / "report.html").read_text()
    assert "<svg" in html and "holds only with the virtual input" in html
    sel = (table.case == "bs_ppr_1") & (table.fidelity == "chained") & (table.ic_mapping == POS)
    assert math.isnan(table.loc[sel & (table.controller == "backstepping"),
                                "settling_s"].item())  # empty cell
    # every number in the table is the stored one (the run id names the run)
    runs = Store(store_dir).load_runs().set_index("run_id")
    for _, r in table.iterrows():
        stored = runs.loc[r.run_id]
        assert (stored.controller, stored.fidelity) == (r.controller, r.fidelity)
        assert stored.ic_mapping == (POS if r.ic_mapping == BOTH else r.ic_mapping)
        for col in ("settling_s", "final_norm", "max_abs_theta_deg", "peak_v2", "energy"):
            a, b = float(stored[col]), float(r[col])
            if math.isinf(a):
                assert math.isnan(b), (col, r.to_dict())
            else:
                assert a == pytest.approx(b, rel=1e-12, abs=1e-300), (col, r.case, r.fidelity)
    # a second reproduce finds everything stored and gives the same table
    assert nhstab(["reproduce", "--store", str(store_dir), "--out", str(out / "again"),
                   "--robustness-draws", str(DRAWS)]) == 0
    again = capsys.readouterr().out
    assert "0 run, 44 already stored" in again
    pd.testing.assert_frame_equal(table, pd.read_csv(out / "again" / "reproduction.csv"))
    # the robustness words' runs are stored too: a warm reproduce re-simulates none of them
    n = int(re.search(r"robustness words: (\d+) runs", printed).group(1))
    assert f"robustness words: {n} runs (0 run, {n} already stored)" in again
    pd.testing.assert_frame_equal(pd.read_csv(out / "robustness_claims.csv"),
                                  pd.read_csv(out / "again" / "robustness_claims.csv"))


@pytest.mark.slow
def test_reproduce_judges_the_robustness_statements_from_the_stored_study(reproduced):
    """One judged row per thesis statement at thesis fidelity: the criterion applied to the
    study's stored runs (the same study again finds every run stored); shown beside, not
    inside, the settling claims."""
    from reports.reproduction import (
        COLUMNS,
        ROBUSTNESS_COLUMNS,
        robustness_claims,
        robustness_lines,
    )
    from reports.robustness import STATEMENTS
    from runner.studies.robustness import DELTAS, OWN_LAW, Options, run_study

    store_dir, out, printed = reproduced
    claims = pd.read_csv(out / "robustness_claims.csv")
    assert list(claims.columns) == list(ROBUSTNESS_COLUMNS)
    assert list(claims.statement) == [st.section for st in STATEMENTS]
    assert set(claims.fidelity) == {"thesis"}
    assert list(claims.controller) == [st.law for st in STATEMENTS]
    assert list(pd.read_csv(out / "reproduction.csv").columns) == list(COLUMNS)
    study = run_study(Store(store_dir), Options(
        laws=(OWN_LAW,), families=("input_gain", "disturbance"), fidelities=("thesis",),
        draws=DRAWS))
    assert study.ran == 0
    assert set(study.runs.fidelity) == {"thesis"}  # reproduce runs no physical draws
    frame = study.runs
    want = robustness_claims(frame)
    assert list(claims.verdict) == list(want.verdict)
    assert list(claims.input_gain_margin_shown) == list(want.input_gain_margin_shown)
    assert list(claims.disturbance_margin_censored) == list(want.disturbance_margin_censored)
    # the draws are stored runs of the case's own law at each level above 0
    runs = Store(store_dir).load_runs(run_ids=list(frame.run_id.unique()))
    gains = runs[runs.uncertainty_delta.fillna(0) > 0]
    levels = len(DELTAS) - 1
    for _, r in claims.iterrows():
        n = len(gains[gains.case.isin(r.cases.split()) & (gains.fidelity == "thesis")])
        assert n % (levels * DRAWS) == 0 and (n > 0) == (r.draws == DRAWS), (r.statement, n)
    # the draws do perturb the loop: each of bs_ppr_2's draws has its own input energy, and
    # its gains lie within 1 ± δ (a study whose gains were not applied judged the nominal run
    # N times per level)
    bs = gains[(gains.case == "bs_ppr_2") & (gains.fidelity == "thesis")]
    assert (bs.groupby("uncertainty_delta").energy.nunique() == DRAWS).all()
    for ch in ("v1", "v2", "w"):
        off = (bs[f"uncertainty_gain_{ch}"] - 1).abs()
        assert (off <= bs.uncertainty_delta + 1e-12).all() and (off > 0).all(), ch
    # the random ICs of the disturbance family are stored with their seeds
    rand = runs[runs.ic_kind == "random_box"]
    assert sorted(set(rand.seed.astype(int))) == list(range(10))
    assert robustness_lines(claims)[0] in printed
    html = (out / "report.html").read_text()
    assert 'id="robustness-table"' in html
    from markupsafe import escape

    assert str(escape(robustness_lines(claims)[0])) in html  # as the template escapes it
    assert "## The thesis's robustness" in (out / "reproduction.md").read_text()


# --------------------------------------------------------------------------------------------
# The robustness verdicts at the default N, against a reference computed from the stored runs
# without reports/robustness.py (docs/robustness.md, criterion v2)
# --------------------------------------------------------------------------------------------
#: statement -> (its cases, whether the word asserts robustness); thesis §4.2.1, §5.1.2, §5.1.3
REFERENCE_STATEMENTS = {
    "thesis §4.2.1": (("bs_ppr_1", "bs_ppr_2", "bs_ppr_3"), False),
    "thesis §5.1.2": (("asmc_fl_1", "asmc_fl_2", "asmc_fl_3"), True),
    "thesis §5.1.3": (("asmcbf_fl_1",), True),
}
#: what reproduce's study measured at the default N (200 draws per level; docs/robustness.md)
PINNED_ROBUSTNESS = {
    "thesis §4.2.1": "claim holds", "thesis §5.1.2": "claim fails",
    "thesis §5.1.3": "claim holds",
}


def _reference_claims(store_dir) -> dict[str, dict]:
    """Criterion v2 from the stored runs alone: success = ok, settled into the absolute band
    (eps_rel 1e-9, eps_abs 0.01) by T/2; input-gain margin from exact binomial bounds
    (scipy.stats.binomtest); disturbance margin per IC; the smallest over each scope."""
    from scipy.stats import binomtest

    runs = Store(store_dir).load_runs()
    runs = runs[(runs.metrics_eps_rel < 1e-6) & (runs.fidelity == "thesis")].copy()
    assert (runs.metrics_eps_abs == 0.01).all()
    runs["ok"] = ((runs.status == "ok") & runs.settled.fillna(False).astype(bool)
                  & (runs.settling_s <= runs.sim_horizon / 2))
    drawn = runs.uncertainty_kind.fillna("none") == "random"
    fixed = runs.ic_kind == "fixed"
    out = {}
    for section, (cases, word_robust) in REFERENCE_STATEMENTS.items():
        gains, alphas = [], []
        for case in cases:
            mine = runs[runs.case == case]
            own_dist = "thesis" if case == "asmcbf_fl_1" else "none"
            nominal = mine[fixed[mine.index] & ~drawn[mine.index]
                           & (mine.disturbance == own_dist) & (mine.disturbance_scale == 1.0)]
            assert len(nominal) == 1, (case, len(nominal))
            nom = nominal.iloc[0]
            at_origin = all(nom[f"ic_{k}"] == 0 for k in ("x", "y", "theta", "dx", "dy",
                                                         "dtheta"))
            if at_origin and own_dist == "none":
                continue  # trivial: the state never moves
            if not nom.ok:
                gains.append(-1.0)  # fails nominally
            else:
                m = 0.0
                draws = mine[drawn[mine.index] & (mine.status != "rejected")]
                for delta, g in sorted(draws.groupby("uncertainty_delta")):
                    lo = binomtest(int(g.ok.sum()), len(g)).proportion_ci(
                        confidence_level=0.95, method="exact").low
                    if lo < 0.95:
                        break
                    m = float(delta)
                gains.append(m)
            dist = mine[(mine.disturbance == "thesis") & ~drawn[mine.index]]
            for _, g in dist.groupby(["ic_kind", dist.seed.fillna(-1)]):
                ok = g.sort_values("disturbance_scale")
                if not ok.ok.iloc[0]:
                    continue  # fails without disturbance from this IC: left out
                a = 0.0
                for scale, good in zip(ok.disturbance_scale, ok.ok, strict=True):
                    if not good:
                        break
                    a = float(scale)
                alphas.append(a)
        delta = -1.0 if -1.0 in gains else min(gains)
        robust = delta >= 0.2 and min(alphas) >= 1.0
        out[section] = {"delta": delta, "alpha": min(alphas),
                        "verdict": "claim holds" if robust == word_robust else "claim fails"}
    return out


@pytest.fixture(scope="module")
def reproduced_default_n(tmp_path_factory):
    """``nhstab reproduce --fidelity thesis`` at the default number of draws (200): 7,545
    study runs, a few minutes."""
    import contextlib
    import io

    root = tmp_path_factory.mktemp("reproduce-default-n")
    store_dir, out = root / "res", root / "rep"
    with contextlib.redirect_stdout(io.StringIO()):
        assert nhstab(["reproduce", "--store", str(store_dir), "--out", str(out),
                       "--fidelity", "thesis"]) == 0
    return store_dir, out


@pytest.mark.slow
def test_robustness_verdicts_at_the_default_n_match_an_independent_reference(
        reproduced_default_n):
    store_dir, out = reproduced_default_n
    claims = pd.read_csv(out / "robustness_claims.csv").set_index("statement")
    ref = _reference_claims(store_dir)
    assert set(claims.index) == set(ref) == set(PINNED_ROBUSTNESS)
    for section, want in ref.items():
        row = claims.loc[section]
        assert row.verdict == want["verdict"] == PINNED_ROBUSTNESS[section], section
        got = row.input_gain_margin
        assert (got == "fails nominally") if want["delta"] < 0 else \
            float(got) == want["delta"], (section, got, want)
        assert float(row.disturbance_margin) == want["alpha"], section
        assert int(row.draws) == 200 or want["delta"] < 0


@pytest.mark.parametrize(("args", "words"), [
    (["--fidelity", "thesis,quantum"], "--fidelity"),
    (["--horizon", "-1"], "--horizon"),
    (["case=bs_ppr_1"], "case"),
    (["ic.mapping=chart"], "ic.mapping"),
    (["fidelity=thesis"], "fidelity"),
    (["sim.dt=-1"], "sim.dt"),
])
def test_reproduce_bad_input(tmp_path, capsys, args, words):
    code = nhstab(["reproduce", "--store", str(tmp_path / "res"), "--out",
                   str(tmp_path / "rep"), *args])
    assert code == 2
    assert words in capsys.readouterr().err
    assert not (tmp_path / "rep" / "reproduction.csv").exists()


def test_physical_and_chained_from_the_chart_agree_to_rk4_accuracy():
    """Same IC (chart), same two inputs: physical and chained differ only by the plant's own
    numerics until the chart's edge (issue 9). Backstepping from bs_ppr_1's chart IC over the
    whole 20 s (|θ| peaks at 70°; rows from where |θ| first reaches 80° on would be left out).
    Measured max |Δx| (states up to 109): 4.4e-9 at dt = 2 ms, 2.8e-10 at 1 ms (16x, RK4's
    order); bounds about 10x that."""
    import nhstab

    ic = np.array([math.pi, 1.8, -1.2, 1.0, 0.5, -0.5])
    ctrl = nhstab.Backstepping(k1=1, k2=2.1, k3=2, k4=2.7, k5=1.2, k6=1, k7=1.2)
    plant = nhstab.PPR()
    diffs = []
    for dt in (2e-3, 1e-3):
        frames = {}
        for fid in ("chained", "physical"):
            model = nhstab.Model(plant, fid)
            x0 = model.initial_state(ic[None, :], "chart")
            res = nhstab.simulate(model, [ctrl], x0, horizon=20.0, dt=dt, output_dt=0.01)
            frames[fid] = res.to_frame(0)
        ch, ph = frames["chained"], frames["physical"]
        theta = np.degrees(np.arctan(ch["x3"].to_numpy() / plant.a5))
        inside = np.cumprod(np.abs(theta) < 80.0).astype(bool)
        assert inside.all()
        names = [f"x{i}" for i in range(1, 7)]
        d = np.abs(ch[names].to_numpy()[inside] - ph[names].to_numpy()[inside]).max()
        diffs.append(d)
    assert diffs[1] < 3e-9, diffs
    assert diffs[0] / diffs[1] > 12, diffs  # 4th order: ~16x


def _block(path: Path, name: str) -> str:
    text = path.read_text(encoding="utf-8")
    start, end = f"<!-- {name}:start -->\n", f"<!-- {name}:end -->"
    assert text.count(start) == 1 and text.count(end) == 1, (path, name)
    return text.split(start)[1].split(end)[0]


@pytest.mark.slow
def test_readme_docs_and_screenshot_show_what_reproduce_produces_now(reproduced):
    """Drift (issue 9): README's summary and table, docs/cli.md's quoted output and the
    screenshot's table digest are what ``nhstab reproduce`` produces on this code. Values are
    compared, not run ids, times or the stamp. Fix: ``python tools/readme_table.py`` and
    ``python tools/screenshot.py``."""
    from reports.reproduction import readme_markdown, summary_lines, table_digest
    from runner.studies.robustness import DRAWS as DEFAULT_DRAWS

    _, out, _ = reproduced
    table = pd.read_csv(out / "reproduction.csv")
    stamp, body = _block(ROOT / "README.md", "reproduction-table").split("\n\n", 1)
    assert "nhstab source hash" in stamp
    # the settling claims exactly; then the robustness words, which the README shows at the
    # command's default N (this module judges them with DRAWS draws: their own test is above)
    settling = readme_markdown(table)
    assert body.startswith(settling), "README.md differs: python tools/readme_table.py"
    words = body[len(settling):]
    assert f"; {DEFAULT_DRAWS} input-gain draws per level)" in words, \
        "README.md differs: python tools/readme_table.py"
    assert all(f"\n| {c} | " in words for c in CASES)
    cli = _block(ROOT / "docs" / "cli.md", "reproduce-output")
    quoted = [ln[len("      - "):] for ln in cli.splitlines() if ln.startswith("      - ")]
    n = len(summary_lines(table))
    assert quoted[:n] == summary_lines(table), \
        "docs/cli.md differs: python tools/readme_table.py"
    assert [q.split(" (")[0] for q in quoted[n:]] == ["thesis robustness words"]
    assert re.search(r"reproduce: (\d+) rows", cli).group(1) == str(len(table))
    digest = (ROOT / "docs" / "img" / "report.table-sha256").read_text().split()[0]
    assert digest == table_digest(table), "docs/img/report.png shows another table:" \
        " python tools/screenshot.py"


@pytest.mark.slow
def test_the_single_run_example_of_docs_cli_is_measured(tmp_path):
    """docs/cli.md quotes ``nhstab-run case=bs_ppr_2``'s settling time: run it."""
    cli = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    m = re.search(r"\$ nhstab-run case=bs_ppr_2\n\s+run \S+: ok \(settling_s = ([\d.]+) s\)",
                  cli)
    assert m, "docs/cli.md: the nhstab-run case=bs_ppr_2 example is gone"
    res = subprocess.run([*NHSTAB_RUN, "case=bs_ppr_2", f"store.root={tmp_path / 'res'}"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    got = re.search(r"settling_s = ([\d.]+) s", res.stdout)
    assert got and got.group(1) == m.group(1), (res.stdout, m.group(1))


@pytest.mark.slow
@pytest.mark.parametrize("extra", [[], ["sim.dt=0.002", "disturbance=thesis"]])
def test_grouped_composition_equals_one_composition_per_job(extra):
    """reproduce composes once per combination of the overrides outside PLAIN_KEYS and sets
    those on copies: every job's experiment and metadata are what its own composition gives
    (fails if a fidelity option sets more than ``fidelity``, or a deferred value would land
    differently)."""
    from runner.compose import compose_job, experiment_from_config, hydra_context
    from runner.studies.reproduce import _compose_jobs

    jobs = plan(extra=extra)
    with hydra_context():
        assert _compose_jobs(jobs) == [experiment_from_config(compose_job(j)) for j in jobs]


def test_grouped_composition_refuses_what_a_composition_refuses():
    """A deferred value the law does not have (sigma_process has no adaptation) stops the
    grouped composition as it stops Hydra's, with a composition error naming the key."""
    from runner.compose import COMPOSE_ERRORS, describe_error, hydra_context
    from runner.studies.reproduce import _compose_jobs

    job = ["case=bs_ppr_1", "controller=sigma_process", "fidelity=chained",
           "controller.adaptation=oracle"]
    with hydra_context(), pytest.raises(COMPOSE_ERRORS) as exc:
        _compose_jobs([job])
    assert "adaptation" in describe_error(exc.value)


@pytest.mark.slow
def test_a_warm_reproduce_draws_only_what_changed_and_writes_the_same_report(reproduced,
                                                                             monkeypatch):
    """The second reproduce into the same --out takes every case's section from the figure
    cache beside the report (nothing drawn) and writes the cold report byte for byte; a
    section whose entry is gone or unreadable is drawn again, the report still the same."""
    from reports import figures as F
    from runner.studies.reproduce import FIGURE_CACHE

    store_dir, out, _ = reproduced
    cold = (out / "report.html").read_bytes()
    entries = sorted((out / FIGURE_CACHE).glob("*.json"))
    assert len(entries) == len(CASES)
    drawn = []
    for name in ("overlay_figure", "envelope_figure", "disturbance_figure"):
        real = getattr(F, name)
        monkeypatch.setattr(F, name, lambda *a, _r=real, _n=name, **k: drawn.append(_n)
                            or _r(*a, **k))
    args = ["reproduce", "--store", str(store_dir), "--out", str(out), "--robustness-draws",
            str(DRAWS)]
    assert nhstab(args) == 0
    assert drawn == []
    assert (out / "report.html").read_bytes() == cold
    entries[0].unlink()
    entries[1].write_text("{truncated")
    assert nhstab(args) == 0
    assert drawn.count("overlay_figure") == 2
    assert (out / "report.html").read_bytes() == cold
    assert len(list((out / FIGURE_CACHE).glob("*.json"))) == len(CASES)
