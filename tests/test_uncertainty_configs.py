"""The ``belief`` and ``uncertainty`` config groups: what they perturb, run identity, stored
columns, validation (issue 13, docs/robustness.md)."""

from __future__ import annotations

import numpy as np
import pytest
from runner_util import NHSTAB_RUN, run

import nhstab
from nhstab.uncertainty import PHYSICAL, unit_vector
from runner.compose import compose_job, experiment_from_config, hydra_context
from runner.execute import run_and_store, run_experiments
from runner.experiment import (
    Realized,
    experiment_id,
    normalize_experiment,
    prepare,
    realize,
)
from runner.schema import ConfigError

PHYS = ("case=asmc_fl_1", "fidelity=physical", "sim.horizon=0.2")


@pytest.fixture(scope="module")
def hydra():
    with hydra_context():
        yield


def exp(*overrides):
    return experiment_from_config(compose_job(list(overrides)))[0]


def random(delta, seed, *more):
    return exp(*PHYS, "uncertainty=random", f"uncertainty.delta={delta}",
               f"uncertainty.seed={seed}", *more)


def test_the_draw_of_a_seed_is_the_same_unit_vector_at_every_delta(hydra):
    nominal = np.array([1.0, 0.1, 0.5])  # conf/plant/free_link.yaml: m, I, d
    units = []
    for delta in (0.05, 0.2, 0.5):
        plant = realize(normalize_experiment(random(delta, 7))).plant
        drawn = np.array([plant[k] for k in PHYSICAL["free_link"]])
        units.append((drawn / nominal - 1) / delta)
    np.testing.assert_allclose(units[0], units[1], rtol=1e-12)
    np.testing.assert_allclose(units[0], units[2], rtol=1e-12)
    np.testing.assert_allclose(units[0], unit_vector(7, 3, "plant"), rtol=1e-12)
    assert np.all(np.abs(units[0]) <= 1) and not np.allclose(units[0], unit_vector(8, 3, "plant"))


def test_a_ppr_draw_perturbs_the_physical_parameters_and_keeps_the_mass_matrix(hydra):
    e = normalize_experiment(exp("case=bs_ppr_1", "fidelity=physical", "uncertainty=random",
                                 "uncertainty.delta=0.5", "uncertainty.seed=3"))
    real = realize(e)
    u = unit_vector(3, 6, "plant")
    m1, m2, m3, d3, i3, l3 = np.array([1.0, 0.8, 0.5, 0.2, 0.01, 0.5]) * (1 + 0.5 * u)
    assert real.plant["a1"] == pytest.approx(m1 + m2 + m3, rel=1e-12)
    assert real.plant["a3"] == pytest.approx(i3 + m3 * d3**2, rel=1e-12)
    assert real.plant["l3"] == pytest.approx(l3, rel=1e-12)
    assert real.belief == e["plant"] and real.reason is None
    p = prepare(e)
    assert p.model.belief == nhstab.PPR() and p.model.plant.a4 == pytest.approx(m3 * d3)


def test_identity_draws_never_dedupe_and_delta_zero_is_the_nominal_run(hydra):
    nominal = experiment_id(exp(*PHYS))
    ids = {experiment_id(random(d, s)) for d in (0.1, 0.2) for s in (0, 1, 2)}
    assert len(ids) == 6 and nominal not in ids
    assert experiment_id(random(0.0, 5)) == nominal  # every draw at delta 0 is the belief
    # a belief equal to the plant is the nominal run; a different one is not
    assert experiment_id(exp(*PHYS, "+belief.m=1.0")) == nominal
    assert experiment_id(exp(*PHYS, "+belief.m=1.2")) not in ids | {nominal}
    # the nominal experiment has neither key, so it hashes as before the groups existed
    assert not {"belief", "uncertainty"} & set(normalize_experiment(exp(*PHYS)))


def test_belief_equal_to_the_plant_reproduces_the_nominal_run_and_an_error_changes_it(hydra):
    recs = run_experiments([exp(*PHYS), exp(*PHYS, "belief=free_link"),
                            exp(*PHYS, "+belief.m=1.2")]).records
    assert recs[0]["run_id"] == recs[1]["run_id"]
    assert recs[0]["final_norm"] == recs[1]["final_norm"]
    assert recs[2]["final_norm"] != recs[0]["final_norm"]


def test_columns_hold_the_true_and_believed_values_and_a_query_selects_by_them(hydra, tmp_path):
    exps = [exp(*PHYS), exp(*PHYS, "+belief.m=1.2"), random(0.3, 4)]
    out = run_and_store(tmp_path, exps)
    assert set(out.ran.values()) == {"ok"}
    store = nhstab.store.Store(tmp_path)
    runs = store.load_runs().set_index("run_id")
    rid = out.run_ids
    assert runs.loc[rid[0], "plant_m"] == runs.loc[rid[0], "belief_m"] == 1.0
    assert runs.loc[rid[0], "uncertainty_kind"] == "none"
    assert runs.loc[rid[0], "uncertainty_delta"] == 0
    assert (runs.loc[rid[1], "plant_m"], runs.loc[rid[1], "belief_m"]) == (1.0, 1.2)
    drawn = 1.0 * (1 + 0.3 * unit_vector(4, 3, "plant")[0])
    assert runs.loc[rid[2], "plant_m"] == pytest.approx(drawn, rel=1e-12)
    assert runs.loc[rid[2], "belief_m"] == 1.0
    assert (runs.loc[rid[2], "uncertainty_seed"], runs.loc[rid[2], "uncertainty_delta"]) == (4, 0.3)
    sel = store.query("SELECT run_id FROM runs WHERE plant_m <> belief_m ORDER BY run_id")
    assert sorted(sel["run_id"]) == sorted(rid[1:])


def test_an_invalid_draw_is_a_rejected_run_stored_final_and_counted(hydra, tmp_path,
                                                                      monkeypatch):
    import runner.experiment as ex

    good = realize

    def invalid(e, *nominal):  # a draw that nhstab.uncertainty.perturb found invalid
        r = good(e, *nominal)
        return Realized(r.plant, r.belief, None, "plant parameter m must be > 0") \
            if "uncertainty" in e else r

    monkeypatch.setattr(ex, "realize", invalid)
    exps = [exp(*PHYS), random(0.3, 1)]
    out = run_and_store(tmp_path, exps)
    assert out.ran == {out.run_ids[0]: "ok", out.run_ids[1]: "rejected"}
    runs = nhstab.store.Store(tmp_path).load_runs(run_ids=[out.run_ids[1]])
    assert "not a valid plant: plant parameter m must be > 0" in runs["message"][0]
    assert "uncertainty.seed = 1" in runs["message"][0]
    again = run_and_store(tmp_path, exps)  # final: a re-run skips it, like a diverged run
    assert again.ran == {} and again.stored[out.run_ids[1]] == "rejected"


@pytest.mark.parametrize(("overrides", "words"), [
    (("uncertainty.delta=-0.1",), "uncertainty.delta = -0.1"),
    (("uncertainty.delta=1",), "uncertainty.delta = 1.0"),
    (("uncertainty.seed=-2",), "uncertainty.seed = -2"),
    (("uncertainty.perturb=[mass]",), "uncertainty.perturb = ['mass']"),
    (("uncertainty.perturb=[]",), "uncertainty.perturb = []"),
])
def test_bad_uncertainty_values_are_one_line_naming_key_and_value(hydra, overrides, words):
    with pytest.raises(ConfigError) as info:
        normalize_experiment(exp(*PHYS, "uncertainty=random", *overrides))
    assert words in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize(("overrides", "words"), [
    (("plant=ppr", "belief=free_link"), "belief._target_ = 'nhstab.FreeLink'"),
    (("+belief.zz=1",), "belief: unknown key(s) zz"),
    (("fidelity=thesis", "+belief.m=1.2"), "belief.m = 1.2: a belief has no meaning at thesis"),
    (("fidelity=chained", "uncertainty=random"), "have no meaning at chained fidelity"),
    (("+belief.m=abc",), "belief.m = 'abc'"),
])
def test_bad_beliefs_are_one_line_naming_key_and_value(hydra, overrides, words):
    with pytest.raises(ConfigError) as info:
        normalize_experiment(exp(*PHYS, *overrides))
    assert words in str(info.value) and "\n" not in str(info.value)


def test_a_bad_belief_value_fails_when_built_naming_the_key(hydra):
    with pytest.raises(ConfigError, match=r"belief \(nhstab.FreeLink\): plant parameter m"):
        prepare(exp(*PHYS, "+belief.m=-1"))


@pytest.mark.parametrize(("args", "words"), [
    (["uncertainty=random", "uncertainty.delta=1.5"], "uncertainty.delta = 1.5"),
    (["uncertainty=random", "uncertainty.seed=0.5"], "uncertainty.seed"),
    (["fidelity=thesis", "+belief.m=1.2"], "belief.m = 1.2"),
])
def test_nhstab_run_exits_2_with_one_line(tmp_path, args, words):
    res = run([*NHSTAB_RUN, *PHYS[:2], *args, f"store.root={tmp_path / 'r'}"], tmp_path)
    err = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(err) == 1 and words in err[0], res.stderr
    assert "Traceback" not in res.stderr and not (tmp_path / "r").exists()


def test_disturbance_scale_multiplies_every_term_and_the_bias(hydra):
    base = ("case=asmcbf_fl_1", "sim.horizon=0.2")
    p1, p2 = prepare(exp(*base)), prepare(exp(*base, "disturbance.scale=2"))
    assert [t.coef * 2 for t in p1.disturbance.terms] == [t.coef for t in p2.disturbance.terms]
    assert nhstab.Disturbance.from_config({"bias": 0.5, "scale": 4}).bias == 2.0
    # scale 1 is the disturbance as given: the same run; any other scale is another run
    assert experiment_id(exp(*base, "disturbance.scale=1")) == p1.run_id != p2.run_id
    zero = run_experiments([exp(*base, "disturbance.scale=0"),
                            exp(*base, "disturbance=none")]).records
    assert zero[0]["final_norm"] == zero[1]["final_norm"] == 0  # the origin, nothing moves it
    with pytest.raises(ConfigError, match=r"disturbance.scale = -1.0: must be a finite"):
        normalize_experiment(exp(*base, "disturbance.scale=-1"))


@pytest.mark.parametrize(("fidelity", "channels"), [("thesis", ("v1", "v2", "w")),
                                                    ("physical", ("f_x", "f_y"))])
def test_input_gain_draws_are_the_gains_simulate_applies(hydra, fidelity, channels):
    """An input-gain draw is nhstab.simulate with gains 1 + delta * u (u from the seed alone,
    the same at every delta); its columns hold the gains."""
    base = ("case=asmc_fl_1", f"fidelity={fidelity}", "sim.horizon=0.3")
    unit = unit_vector(3, len(channels), "input_gain")
    recs = run_experiments([exp(*base, "uncertainty=random", "uncertainty.perturb=[input_gain]",
                                f"uncertainty.delta={d}", "uncertainty.seed=3")
                            for d in (0.1, 0.4)]).records
    p = prepare(exp(*base))
    for rec, d in zip(recs, (0.1, 0.4), strict=True):
        gains = 1 + d * unit
        assert [rec[f"uncertainty_gain_{c}"] for c in channels] == pytest.approx(gains, rel=1e-15)
        ref = nhstab.simulate(p.model, p.controller, p.x0, disturbance=p.disturbance,
                              noise_seed=p.noise_seed, input_gain=gains, **p.sim_kwargs)
        assert rec["final_norm"] == ref.metrics["final_norm"][0]
        assert rec["plant_m"] == rec["belief_m"] == 1.0  # the plant is not drawn
    assert recs[0]["final_norm"] != recs[1]["final_norm"]


def test_plant_and_input_gain_draws_come_from_their_own_streams(hydra):
    both = realize(normalize_experiment(random(0.2, 9, "uncertainty.perturb=[plant,input_gain]")))
    alone = realize(normalize_experiment(random(0.2, 9)))
    assert both.plant == alone.plant and alone.input_gain is None
    assert both.input_gain == pytest.approx(tuple(1 + 0.2 * unit_vector(9, 2, "input_gain")))


def test_the_loop_applies_the_configured_gains_times_the_drawn_ones(hydra):
    e = exp("case=asmc_fl_1", "sim.input_gain=[0.5,2,1]", "uncertainty=random",
            "uncertainty.perturb=[input_gain]", "uncertainty.delta=0.3", "uncertainty.seed=2")
    drawn = 1 + 0.3 * unit_vector(2, 3, "input_gain")
    assert prepare(e).input_gain == pytest.approx(tuple(np.array([0.5, 2, 1]) * drawn))
