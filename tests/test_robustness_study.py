"""``nhstab robustness`` and :mod:`runner.studies.robustness`: the planned study, its frame and
table, resume, bad options (issue 13, docs/robustness.md)."""

from __future__ import annotations

import signal

import pytest
from runner_util import NHSTAB, kill_then_resume, run, warm_kernel

from nhstab.store import Store
from reports.robustness import (
    ABSOLUTE_EPS_REL,
    FAILS_NOMINALLY,
    TRIVIAL,
    ULTIMATE_BOUND,
    succeeds,
)
from runner.schema import ConfigError
from runner.studies.robustness import (
    ALPHAS,
    FRAME_COLUMNS,
    Options,
    laws_of_interest,
    run_study,
)

SMALL = Options(cases=("bs_ppr_2", "asmc_fl_2"), laws=("own", "sigma_process"),
                deltas=(0.0, 0.1, 0.5), draws=4, random_ics=1,
                horizon=8.0)
#: what the study adds to every run's overrides (criterion v2's absolute band)
V2 = [f"metrics.eps_rel={ABSOLUTE_EPS_REL!r}", f"metrics.eps_abs={ULTIMATE_BOUND!r}"]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("study") / "res"
    return root, run_study(root, SMALL)


def test_the_frame_has_one_row_per_run_with_common_random_numbers(study):
    root, res = study
    runs = res.runs
    assert tuple(runs.columns) == FRAME_COLUMNS
    draws = runs[(runs["family"] == "belief") & (runs["delta"] > 0)]
    # the same seeds at every level; each (row, level, seed) its own run
    by_level = draws.groupby(["case", "law", "delta"])["seed"].apply(lambda s: sorted(s))
    assert {tuple(v) for v in by_level} == {(0, 1, 2, 3)}
    assert draws["run_id"].is_unique
    # success is the store's outcome: status ok and settled in the absolute band by T/2
    # (docs/robustness.md, criterion v2)
    stored = Store(root).load_runs(run_ids=list(runs["run_id"])).set_index("run_id")
    assert (stored["metrics_eps_rel"] == ABSOLUTE_EPS_REL).all() if "metrics_eps_rel" in \
        stored else True
    for _, r in runs.iterrows():
        s = stored.loc[r["run_id"]]
        assert r["success"] == (s["status"] == "ok" and bool(s["settled"])
                                and s["settling_s"] <= SMALL.horizon / 2)
        assert r["success"] == succeeds(s["status"], bool(s["settled"]), s["settling_s"],
                                        SMALL.horizon)
        assert r["status"] == s["status"]
    # the draws are stored with their true and believed parameters, or their gains
    d = stored.loc[list(draws["run_id"])]
    assert (d["uncertainty_kind"] == "random").all() and (d["plant_a1"] != d["belief_a1"]).all()
    g = runs[(runs["family"] == "input_gain") & (runs["delta"] > 0)]
    gs = stored.loc[list(g["run_id"])]
    assert gs["uncertainty_gain_v1"].notna().any() and (gs["plant_a1"] == gs["belief_a1"]).all()


def test_rows_that_fail_nominally_or_are_trivial_are_not_run_above_zero(study):
    _, res = study
    t = res.table[res.table["ic"] == "own"].set_index(["family", "case", "law", "fidelity"])
    # asmc_fl_2 starts at the origin with no disturbance: trivial, one run only
    assert t.loc[("belief", "asmc_fl_2", "asmc", "physical"), "margin"] == TRIVIAL
    assert t.loc[("belief", "asmc_fl_2", "asmc", "physical"), "runs"] == 1
    assert "belief asmc_fl_2 asmc physical own: trivial" in res.gated
    assert res.table["margin_censored"].dtype == bool
    for key, row in t.iterrows():
        if key[0] == "disturbance":
            continue
        if row["margin"] in (FAILS_NOMINALLY, TRIVIAL):
            assert row["runs"] == 1
        else:
            assert row["runs"] == 1 + 2 * SMALL.draws
    # the thesis's word beside the case's own law, nothing beside the others
    assert t.loc[("belief", "bs_ppr_2", "backstepping", "physical"), "thesis_word"] == \
        "not robust"
    assert t.loc[("belief", "bs_ppr_2", "sigma_process", "physical"), "thesis_word"] == ""
    # every family at its fidelities; the nominal run of belief and input_gain at physical is
    # one run
    fams = res.runs.groupby("family")["fidelity"].apply(lambda f: sorted(set(f))).to_dict()
    assert fams == {"belief": ["physical"], "input_gain": ["physical", "thesis"],
                    "disturbance": ["thesis"]}
    nom = res.runs[(res.runs["delta"] == 0) & (res.runs["fidelity"] == "physical")]
    assert nom.groupby(["case", "law"])["run_id"].nunique().eq(1).all()
    # the disturbance family: the α grid at thesis fidelity, one run each, from the case's own
    # IC and the common random ones; the other families from the own IC only
    dist = res.runs[res.runs["family"] == "disturbance"]
    assert set(dist["fidelity"]) == {"thesis"}
    assert sorted(set(dist["delta"])) == list(ALPHAS)
    assert dist.groupby(["case", "law", "ic"]).size().eq(len(ALPHAS)).all()
    assert set(dist["ic"]) == {"own", "random_box:0"}
    assert set(res.runs.loc[res.runs["family"] != "disturbance", "ic"]) == {"own"}


def test_a_repeated_study_runs_nothing_and_gives_the_same_table(study):
    root, res = study
    again = run_study(root, SMALL)
    assert again.ran == 0 and again.skipped == res.n_runs == again.n_runs
    assert again.table.astype(str).equals(res.table.astype(str))


def test_a_fidelity_option_plans_only_those_fidelities(tmp_path):
    """``nhstab reproduce`` judges the thesis's words at thesis fidelity only: its study must
    not run the input-gain family at physical as well."""
    from runner.studies.robustness import plan

    both, _ = plan(Options(cases=("bs_ppr_2",), laws=("own",), families=("input_gain",)),
                   tmp_path)
    thesis, _ = plan(Options(cases=("bs_ppr_2",), laws=("own",), families=("input_gain",),
                             fidelities=("thesis",)), tmp_path)
    assert sorted(r.fidelity for r in both) == ["physical", "thesis"]
    assert [r.fidelity for r in thesis] == ["thesis"]


def test_min_draws_is_where_all_successes_can_clear_the_threshold():
    from reports.robustness import min_draws
    from reports.stats import clopper_pearson

    n = min_draws()
    assert n == 72 and clopper_pearson(n, n)[0] >= 0.95 > clopper_pearson(n - 1, n - 1)[0]


def test_laws_of_interest_are_the_cases_sigma_process_and_every_plug_in():
    pytest.importorskip("nhstab_supertwisting", reason="needs the example plug-in: "
                        "pip install -e examples/nhstab-supertwisting")
    laws = laws_of_interest("asmc")
    assert laws[:2] == ("asmc", "sigma_process") and "super_twisting" in laws
    assert len(laws) == len(set(laws))


@pytest.mark.parametrize(("kw", "words"), [
    ({"draws": 0}, "draws = 0"), ({"deltas": (0.1, 0.2)}, "the nominal level 0"),
    ({"deltas": (0.0, 1.0)}, "levels below 1"), ({"alphas": (1.0,)}, "alphas = [1.0]"),
    ({"cases": ("bs_ppr_9",)}, "bs_ppr_9"),
    ({"families": ("mass",)}, "families = ['mass']"), ({"seed": -1}, "seed = -1"),
    ({"overrides": ("uncertainty.delta=0.1",)}, "override 'uncertainty.delta=0.1'"),
    ({"fidelities": ("chained",)}, "fidelities = ['chained']"),
    ({"families": ("belief",), "fidelities": ("thesis",)}, "fidelities = ['thesis']"),
])
def test_bad_options_name_the_option(kw, words):
    with pytest.raises(ConfigError, match=None) as info:
        Options(**kw).check()
    assert words in str(info.value)


def test_the_command_refuses_bad_input_with_one_line_and_exit_2(tmp_path):
    res = run([*NHSTAB, "robustness", "--store", str(tmp_path / "r"), "--draws", "0"], tmp_path)
    err = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(err) == 1, res.stderr
    assert "--draws 0: expected an integer >= 1" in err[0] and not (tmp_path / "r").exists()


@pytest.mark.slow
def test_ctrl_c_then_resume_and_the_outputs(tmp_path):
    """Ctrl-C during a study: exit 130, one line, no claim held; the same command resumes,
    runs only what is missing, and writes robustness.csv and the report."""
    warm_kernel()
    root, out = tmp_path / "res", tmp_path / "out"
    cmd = [*NHSTAB, "robustness", "--store", str(root), "--out", str(out), "--cases",
           "bs_ppr_2", "--laws", "backstepping", "--families", "belief", "--deltas",
           "0,0.1,0.2", "--draws", "20", "--chunk", "4", "--horizon", "200"]
    kill_then_resume(cmd, tmp_path, root, n_runs=41, kill_at=6, timeout=300,
                     sig=signal.SIGINT, resumed="({todo} run, {done} already stored)")
    import pandas as pd

    table = pd.read_csv(out / "robustness.csv")
    assert list(table[["family", "case", "law", "fidelity"]].iloc[0]) == [
        "belief", "bs_ppr_2", "backstepping", "physical"]
    assert table["runs"].iloc[0] == 41 and (out / "robustness.html").exists()


def test_the_disturbance_margin_is_the_largest_alpha_up_to_which_every_level_succeeds(study):
    from reports.robustness import per_level_table

    _, res = study
    runs = res.runs
    dist = runs[runs["family"] == "disturbance"]
    t = res.table[res.table["family"] == "disturbance"].set_index(["case", "law", "ic"])
    for (case, law, ic), g in dist.groupby(["case", "law", "ic"]):
        ok = g.sort_values("delta")["success"].tolist()
        n_ok = ok.index(False) if False in ok else len(ok)
        want = FAILS_NOMINALLY if n_ok == 0 else sorted(g["delta"])[n_ok - 1]
        assert t.loc[(case, law, ic), "margin"] == want
        assert t.loc[(case, law, ic), "margin_censored"] == (n_ok == len(ok))
    # a grid without α = 0 (only the thesis's own disturbances) is a table too
    only1 = runs[(runs["family"] != "disturbance") | (runs["delta"] == 1.0)]
    t1 = per_level_table(only1)
    assert set(t1.loc[t1["family"] == "disturbance", "n@1"]) == {1}


@pytest.mark.slow
def test_a_rows_nominal_experiment_is_the_composed_one(tmp_path):
    """The study composes each case and law once and edits fidelity and disturbance as plain
    data: the nominal runs have the ids `nhstab-run case=... fidelity=...` gives."""
    from runner.compose import compose_job, experiment_from_config, hydra_context
    from runner.experiment import experiment_id
    from runner.studies.robustness import plan

    opts = Options(cases=("asmc_fl_1",), laws=("own", "sigma_process"), horizon=8.0,
                   random_ics=2)
    rows, _ = plan(opts, tmp_path)
    base = ["sim.horizon=8.0", "sim.store_trajectory=false", *V2, f"store.root={tmp_path}"]
    with hydra_context():
        # a random IC's row is its own IC's row with the ic section of `ic=random_box ic.seed=k`
        own = {(r.family, r.law, r.fidelity): r for r in rows if r.ic == "own"}
        randoms = [r for r in rows if r.ic != "own"]
        assert [r.ic for r in randoms] == ["random_box:0", "random_box:1"] * 2
        for r in randoms:
            k = int(r.ic.split(":")[1])
            ic = experiment_from_config(compose_job(["ic=random_box", f"ic.seed={k}",
                                                     *base]))[0]["ic"]
            assert r.experiment == dict(own[(r.family, r.law, r.fidelity)].experiment, ic=ic)
        for row in rows:
            if row.ic != "own":
                continue
            ov = [f"case={row.case}", f"fidelity={row.fidelity}", *base]
            ov += [] if row.law == "asmc" else [f"controller={row.law}"]
            ov += ["disturbance=thesis"] if row.family == "disturbance" else []
            want = experiment_from_config(compose_job(ov))[0]
            assert experiment_id(row.experiment) == experiment_id(want), row.family


def test_outcomes_and_provenance_are_read_back_as_stored(study):
    """The study reads back only the columns it needs (runner.studies.robustness.OUTCOME_COLUMNS and
    the report's provenance columns) in one read: the same values as the stored rows."""
    from reports.robustness_report import PROVENANCE_COLUMNS

    root, res = study
    ids = list(dict.fromkeys(res.runs["run_id"]))
    stored = Store(root).load_runs(run_ids=ids)
    cols = [c for c in PROVENANCE_COLUMNS if c in stored.columns]
    assert cols and "source_hash" in cols
    prov = res.provenance.sort_values("run_id").reset_index(drop=True)
    assert list(prov["run_id"]) == sorted(ids)
    assert prov[["run_id", *cols]].astype(str).equals(stored[["run_id", *cols]].astype(str))
    by_id = stored.set_index("run_id")
    for col in ("settling_s", "peak_v1", "peak_force"):
        want = by_id.loc[list(res.runs["run_id"]), col].to_numpy()
        got = res.runs[col].to_numpy(dtype=float)
        assert ((got == want) | (got != got) & (want != want)).all(), col


@pytest.mark.slow
def test_every_planned_run_has_the_id_of_its_own_composition(tmp_path):
    """The study composes once per case (and once more per other law and for the thesis
    disturbances, shared by the cases), edits the rest as plain data and normalizes a stage's
    experiments together: every run, nominal or drawn, has the id its own composition
    (`nhstab-run case=... controller=... fidelity=... uncertainty=random ...`) gives."""
    from reports.robustness import BELIEF, DISTURBANCE
    from runner.compose import compose_job, experiment_from_config, hydra_context
    from runner.experiment import experiment_id, experiment_ids, normalize_many
    from runner.studies.robustness import _draw, plan

    opts = Options(cases=("bs_ppr_2", "asmc_fl_3", "asmcbf_fl_1"),
                   laws=("own", "sigma_process"), horizon=8.0, random_ics=0)
    rows, _ = plan(opts, tmp_path)
    assert {(r.case, r.law) for r in rows} == {
        ("bs_ppr_2", "backstepping"), ("bs_ppr_2", "sigma_process"), ("asmc_fl_3", "asmc"),
        ("asmc_fl_3", "sigma_process"), ("asmcbf_fl_1", "asmc_bf"),
        ("asmcbf_fl_1", "sigma_process")}
    base = ["sim.horizon=8.0", "sim.store_trajectory=false", *V2, f"store.root={tmp_path}"]
    exps, want = [], []
    with hydra_context():
        for row in rows:
            ov = [f"case={row.case}", f"controller={row.law}", f"fidelity={row.fidelity}",
                  *base]
            if row.family == DISTURBANCE:
                ov += ["disturbance=thesis", "disturbance.scale=2.0"]
                exps += [_draw(row, 2.0, None)]
            else:
                target = "plant" if row.family == BELIEF else "input_gain"
                ov += ["uncertainty=random", "uncertainty.delta=0.1", "uncertainty.seed=7",
                       f"uncertainty.perturb=[{target}]"]
                exps += [_draw(row, 0.1, 7)]
            want.append(experiment_id(experiment_from_config(compose_job(ov))[0]))
    assert experiment_ids(normalize_many(exps)) == want  # as plan_sweep normalizes a stage
    assert len(set(want)) == len(want)


def test_two_cases_whose_law_leaves_the_same_residual_get_the_same_verdict(tmp_path):
    """Backstepping under the thesis disturbances keeps ‖x‖∞ at about 0.06 from bs_ppr_1's and
    bs_ppr_2's ICs alike; v1's band relative to ‖x(0)‖∞ (0.063 and 0.010) judged it robust from
    one and not from the other. v2's absolute bound gives both the same outcome and margin."""
    res = run_study(tmp_path / "res", Options(
        cases=("bs_ppr_1", "bs_ppr_2"), laws=("own",), families=("disturbance",),
        alphas=(0.0, 1.0), random_ics=0))
    runs = res.runs.set_index(["case", "delta"])
    stored = Store(tmp_path / "res").load_runs(run_ids=list(res.runs["run_id"])).set_index(
        "run_id")
    final = {c: float(stored.loc[runs.loc[(c, 1.0), "run_id"], "final_norm"])
             for c in ("bs_ppr_1", "bs_ppr_2")}
    # the same residual (within 20 %), well above the bound in both
    assert abs(final["bs_ppr_1"] - final["bs_ppr_2"]) < 0.2 * final["bs_ppr_2"]
    assert min(final.values()) > ULTIMATE_BOUND
    assert runs.loc[("bs_ppr_1", 1.0), "success"] == runs.loc[("bs_ppr_2", 1.0), "success"]
    t = res.table.set_index("case")["margin"]
    assert t["bs_ppr_1"] == t["bs_ppr_2"] == 0.0
