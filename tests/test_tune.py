"""``nhstab tune`` (issue 14): Optuna studies whose trials are stored runs (runner/studies/tune/,
reports/tune.py, docs/tuning.md)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

optuna = pytest.importorskip("optuna", reason="needs the tune extra: pip install -e '.[tune]'")

from runner_util import NHSTAB, NHSTAB_RUN, env, finish, start  # noqa: E402

from nhstab.store import Store  # noqa: E402
from runner.cli import run as cli_run  # noqa: E402
from runner.studies import tune  # noqa: E402
from runner.studies.tune import _loop, _spec  # noqa: E402

#: a short asmc_fl_1 (the case's IC, 10 s): every trial is one quick run
QUICK = ["case=asmc_fl_1", "sim.horizon=10"]


def _preset(tmp_path: Path, name: str = "study", experiment=QUICK, **settings) -> Path:
    """A preset file of the form of conf/tune/*.yaml."""
    base = {"params": {"controller.k1": "interval(0.5, 5)"}, "objectives": ["settling_s"],
            "trials": 4, "batch": 2, "seed": 1}
    base.update(settings)
    path = tmp_path / f"{name}.yaml"
    path.write_text(json.dumps({"experiment": list(experiment), "tune": base}))
    return path


def _tune(tmp_path: Path, preset, *overrides, store="results", out="out"):
    return subprocess.run([*NHSTAB, "tune", str(preset), *overrides, "--store", store,
                           "--out", out], cwd=tmp_path, capture_output=True, text=True,
                          env=env(), timeout=600)


def _study(tmp_path: Path, name: str = "study", store="results"):
    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(
        str(tmp_path / store / "tune" / name / "journal.log")))
    return optuna.load_study(study_name=name, storage=storage)


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------
def test_presets_load_and_name_their_search_space():
    for name in tune.preset_names():
        spec = tune.load_spec(name)
        assert spec.name == name
        assert spec.params and spec.objectives
        assert all(p.key.startswith("controller.") for p in spec.params)
    fixed = tune.load_spec("asmc_fl_1_surface_fixed")
    assert {p.key for p in fixed.params} == {f"controller.k{i}" for i in range(1, 6)}
    free = tune.load_spec("asmc_fl_1_surface_free")
    assert {"controller.c1", "controller.c2"} <= {p.key for p in free.params}
    box = tune.load_spec("sigma_process_box_ppr")
    assert box.over == (("ic.seed", tuple(range(100))),) and tune.len_over(box) == 100
    assert box.sampler_name() == "nsgaii" and fixed.sampler_name() == "tpe"


def test_command_line_settings_use_hydras_sweep_syntax(tmp_path):
    spec = tune.load_spec(str(_preset(tmp_path)), [
        "tune.params.controller.k2=tag(log, interval(0.1, 10))",
        "tune.params.controller.switch.kind=choice(sign,tanh)",
        "tune.objectives=[settling_s,peak_v2]", "tune.constraints=[settled,'peak_v2 <= 40']",
        "tune.aggregate=q90", "tune.trials=9", "sim.dt=0.002"])
    by = {p.key: p for p in spec.params}
    assert by["controller.k2"].log and by["controller.k2"].low == 0.1
    assert by["controller.switch.kind"].values == ("sign", "tanh")
    assert spec.objectives == ("settling_s", "peak_v2") and spec.trials == 9
    assert [c.text for c in spec.constraints] == ["settled", "peak_v2 <= 40"]
    assert spec.experiment[-1] == "sim.dt=0.002"
    assert isinstance(by["controller.k2"].distribution(),
                      optuna.distributions.FloatDistribution)


def test_an_empty_setting_is_an_empty_list(tmp_path):
    preset = str(_preset(tmp_path, constraints=["settled"]))
    assert tune.load_spec(preset, ["tune.constraints="]).constraints == ()
    with pytest.raises(tune.TuneError, match=r"tune\.objectives = \[\]: expected a list"):
        tune.load_spec(preset, ["tune.objectives="])


@pytest.mark.parametrize("override, words", [
    ("tune.params.controller.k9=interval(0.1,2)", ["tune.params.controller.k9", "no such key"]),
    ("tune.params.controller.k1=interval(5,1)", ["tune.params.controller.k1", "LOW < HIGH"]),
    ("tune.params.controller.k1=interval(-1,2)", ["tune.params.controller.k1", "-1.0"]),
    ("tune.params.controller.k1=3", ["tune.params.controller.k1", "search range"]),
    ("tune.params.sim.dt=interval(0.001,0.002)", ["tune.params.sim.dt", "controller"]),
    ("tune.objectives=[settling_time]", ["tune.objectives", "'settling_time'"]),
    ("tune.objectives=[settled]", ["tune.objectives", "constraint"]),
    ("tune.constraints=['peak_v9 <= 3']", ["tune.constraints", "peak_v9"]),
    ("tune.constraints=['peak_v2 < 3']", ["tune.constraints", "'peak_v2 < 3'"]),
    ("tune.aggregate=worst", ["tune.aggregate", "'worst'"]),
    ("tune.batch=0", ["tune.batch", "0"]),
    ("tune.sampler=cmaes", ["tune.sampler", "'cmaes'"]),
    ("tune.budget=3", ["tune.budget", "unknown setting"]),
    ("tune.over.ic.seed=interval(0,3)", ["tune.over.ic.seed", "range"]),
    ("tune.over.ic.seed=range(0)", ["tune.over.ic.seed", "the range is empty"]),
    ("tune.params.controller.k1=range(3,3)", ["tune.params.controller.k1 = range(...): the "
                                              "range is empty"]),
    ("controller.k2=-2", ["experiment: controller", "k2", "-2"]),
])
def test_bad_input_is_one_line_exit_2_and_stores_nothing(tmp_path, capsys, override, words):
    code = cli_run(["tune", str(_preset(tmp_path)), override, "--store",
                    str(tmp_path / "results"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("nhstab: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    for w in words:
        assert w in err, err
    results = tmp_path / "results"
    assert not results.exists() or Store(results).load_runs().empty
    assert not (tmp_path / "out").exists()


def test_a_preset_whose_settings_are_not_a_mapping_is_one_line(tmp_path, capsys):
    path = tmp_path / "study.yaml"
    path.write_text(json.dumps({"experiment": list(QUICK), "tune": [1, 2]}))
    assert cli_run(["tune", str(path), "--store", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("nhstab: error: tune = [1, 2]: expected a mapping") and \
        err.count("\n") == 1, err


def test_unknown_preset_names_the_presets(tmp_path, capsys):
    assert cli_run(["tune", "no_such", "--store", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "'no_such'" in err and "asmc_fl_1_surface_fixed" in err


def test_nhstab_run_help_does_not_offer_the_studies_as_a_group(capsys):
    from runner.app import run_cli

    assert run_cli(["--help"]) == 0
    out = capsys.readouterr().out
    assert "  plant: " in out
    assert "  tune:" not in out and "asmc_fl_1_surface_fixed" not in out


def test_the_runner_uses_the_stores_public_host_helpers_only():
    import re

    import runner

    root = Path(runner.__file__).resolve().parent.parent
    private = re.compile(r"nhstab\.store\._|from \._fs|store import _fs")
    for pkg in ("runner", "reports", "hydra_plugins"):
        for path in (root / pkg).rglob("*.py"):
            assert not private.search(path.read_text()), path
    from nhstab.store import hostname, pid_alive

    assert pid_alive(os.getpid()) and callable(hostname)


def test_records_name_the_host_as_the_store_does(tmp_path, monkeypatch):
    """docs/cluster.md: NHSTAB_HOST names the worker; the run records' ``host`` column says
    the same name as its claims and the study table, not the machine's."""
    from nhstab.store import HOST_ENV, hostname
    from runner.execute import run_and_store

    monkeypatch.setenv(HOST_ENV, "node-7-a")
    assert hostname() == "node-7-a"
    spec = tune.load_spec(str(_preset(tmp_path)), ["sim.horizon=1"])
    exps, metas = tune.trial_experiments(tune.compose_bases(spec), {"controller.k1": 1.5})
    store = Store(tmp_path / "results")
    run_and_store(store, exps, metas)
    assert store.load_runs()["host"].tolist() == ["node-7-a"]


# --------------------------------------------------------------------------------------------
# Aggregates and constraints
# --------------------------------------------------------------------------------------------
def test_importances_leave_the_process_warning_filters_as_they_were(tmp_path):
    import warnings

    from runner.studies.tune import _outputs

    spec = tune.load_spec(str(_preset(tmp_path, params={
        "controller.k1": "interval(0.5, 5)", "controller.k2": "interval(0.5, 5)"})))
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=1))
    for _ in range(8):
        t = study.ask()
        study.tell(t, t.suggest_float("controller.k1", 0.5, 5)
                   + 0.1 * t.suggest_float("controller.k2", 0.5, 5))
    before = list(warnings.filters)
    imp = _outputs.importances(study, spec)
    assert warnings.filters == before
    assert set(imp["settling_s"]) == {"controller.k1", "controller.k2"}


def test_aggregates_over_the_ics():
    v = [3.0, 1.0, 7.0, 5.0]
    assert tune.aggregate(v, "max") == 7.0
    assert tune.aggregate(v, "mean") == 4.0
    assert tune.aggregate(v, "median") == 4.0
    assert tune.aggregate(v, "q90") == pytest.approx(np.quantile(v, 0.9))
    assert tune.aggregate([1.0, math.inf], "max") == math.inf
    assert math.isnan(tune.aggregate([1.0, math.nan], "q50"))


def test_settled_is_a_constraint_not_a_penalty():
    import pandas as pd

    spec = tune.load_spec("asmc_fl_1_surface_fixed", ["tune.constraints=[settled,"
                                                      "'max_abs_theta_deg <= 70']"])
    runs = pd.DataFrame({"status": ["ok", "ok", "diverged"], "settled": [True, False, False],
                         "settling_s": [2.0, math.inf, math.inf],
                         "max_abs_theta_deg": [10.0, 80.0, 20.0]})
    values, cons = tune.evaluate(spec, runs)
    assert values == [math.inf]  # the objective is what was measured
    assert cons["settled"] == 2.0  # two runs did not settle: infeasible
    assert cons[spec.constraints[1].key] == pytest.approx(10.0)  # worst case 80 - 70
    values, cons = tune.evaluate(spec, runs.iloc[:1])
    assert values == [2.0] and all(c <= 0 for c in cons.values())


# --------------------------------------------------------------------------------------------
# A study end to end
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def quick_study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tune")
    preset = _preset(tmp, trials=6, batch=3)
    r = _tune(tmp, preset)
    assert r.returncode == 0, r.stderr
    return tmp, preset, r


def test_every_trial_is_a_stored_run_in_the_study_table(quick_study):
    tmp, _, r = quick_study
    table = tune.trial_table(tmp / "results", "study")
    assert sorted(table["trial"]) == list(range(6))
    store = Store(tmp / "results")
    status = store.stored_status(table["run_id"].tolist())
    assert set(status) == set(table["run_id"]) and set(status.values()) <= {"ok", "diverged"}
    study = _study(tmp)
    for _, row in table.iterrows():  # the table agrees with Optuna's journal
        t = study.trials[int(row["trial"])]
        assert t.params["controller.k1"] == row["param_k1"]
        assert t.values[0] == pytest.approx(row["value_settling_s"])
    runs = store.load_runs().set_index("run_id")
    for _, row in table.iterrows():  # and with the stored runs
        assert runs.loc[row["run_id"], "k1"] == row["param_k1"]
        assert runs.loc[row["run_id"], "settling_s"] == row["value_settling_s"]
    assert "trials 0-2 (3 runs" in r.stderr and "trials 3-5 (3 runs" in r.stderr


def test_the_study_table_is_queryable_beside_runs(quick_study):
    tmp, _, _ = quick_study
    sql = ("SELECT t.trial, r.k1, r.settling_s FROM read_parquet('results/tune/study/trials/"
           "*.parquet') t JOIN runs r USING (run_id) ORDER BY t.trial")
    r = subprocess.run([*NHSTAB, "query", sql, "--store", "results", "--format", "json"],
                       cwd=tmp, capture_output=True, text=True, env=env(), timeout=120)
    assert r.returncode == 0, r.stderr
    assert [row["trial"] for row in json.loads(r.stdout)] == list(range(6))


def test_the_gains_file_runs_through_nhstab_run_as_it_is(quick_study):
    tmp, _, r = quick_study
    gains = tmp / "out" / "gains" / "study.yaml"
    assert "gains:  out/gains/study.yaml" in r.stdout, r.stdout
    text = gains.read_text()
    assert text.startswith("# @package controller\n")
    study = _study(tmp)
    best = study.best_trial
    table = tune.trial_table(tmp / "results", "study")
    best_id = table.loc[table["trial"] == best.number, "run_id"].item()
    store_dir = tmp / "rerun"
    p = subprocess.run([*NHSTAB_RUN, "--config-dir", "out", *QUICK, "gains=study",
                        f"store.root={store_dir}"], cwd=tmp, capture_output=True, text=True,
                       env=env(), timeout=600)
    assert p.returncode == 0, p.stderr
    (rid,) = Store(store_dir).load_runs()["run_id"]
    assert rid == best_id  # the same experiment, hence the same run id
    assert f"k1: {best.params['controller.k1']!r}" in text


def test_the_report_is_self_contained_with_history_and_trajectories(quick_study):
    tmp, _, r = quick_study
    html = (tmp / "out" / "report.html").read_text()
    assert "report: out/report.html" in r.stdout
    for part in ('id="history"', 'id="importance"', 'id="trajectories"', 'id="best"',
                 "experiment&#39;s own gains", "<title>trial 0 "):
        assert part in html, part
    assert "http://" not in html and "https://" not in html and "<script src" not in html


@pytest.mark.slow
def test_rerunning_a_finished_study_runs_nothing_and_a_bigger_budget_continues(quick_study):
    tmp, preset, _ = quick_study
    r = _tune(tmp, preset, "tune.trials=8", "--no-report")
    assert r.returncode == 0, r.stderr
    assert "trials 6-7 (2 runs" in r.stderr
    assert len(_study(tmp).trials) == 8
    r = _tune(tmp, preset, "tune.trials=8", "--no-report")
    assert r.returncode == 0 and "0 run(s) this call" in r.stdout, r.stdout + r.stderr


def test_a_study_with_another_search_space_is_refused(quick_study):
    tmp, preset, _ = quick_study
    r = _tune(tmp, preset, "tune.params.controller.k1=interval(0.5,6)")
    assert r.returncode == 2
    assert "tune.study = 'study'" in r.stderr and "params" in r.stderr
    assert "Traceback" not in r.stderr


def test_a_batch_is_evaluated_from_its_own_records_and_the_store_only_for_the_others(
        tmp_path, monkeypatch):
    from runner.execute import run_and_store

    spec = tune.load_spec(str(_preset(tmp_path)), ["sim.horizon=2"])
    bases = tune.compose_bases(spec)
    exps = [tune.trial_experiments(bases, {"controller.k1": k})[0][0] for k in (1.0, 2.0, 3.0)]
    store = Store(tmp_path / "results")
    run_and_store(store, exps[:2])
    asked = []
    real = store.load_runs
    monkeypatch.setattr(store, "load_runs", lambda **kw: (asked.append(kw["run_ids"]),
                                                          real(**kw))[1])
    out = run_and_store(store, exps[::-1] + exps[:1])  # one new run, two stored, one repeated
    got = _loop._batch_records(store, out)
    assert asked == [[out.run_ids[1], out.run_ids[2]]]  # only the runs stored before
    assert list(got.index) == out.run_ids
    stored = real(run_ids=out.run_ids).set_index("run_id").loc[out.run_ids]
    for col in ("status", "settled", "settling_s", "peak_v2", "k1"):
        assert got[col].tolist() == stored[col].tolist(), col
    values, cons = tune.evaluate(spec, stored.reset_index())
    assert _spec._evaluate(spec, _spec._columns(spec, got)) == (values, cons)


def test_identical_trials_are_one_run(tmp_path):
    preset = _preset(tmp_path, params={"controller.k1": "choice(1.0, 2.0)"}, trials=6,
                     batch=3, sampler="random")
    r = _tune(tmp_path, preset, "--no-report")
    assert r.returncode == 0, r.stderr
    # --no-report writes the gains file and says so, but no report (docs/tuning.md, Outputs)
    assert (tmp_path / "out" / "gains" / "study.yaml").is_file()
    assert "gains:  out/gains/study.yaml" in r.stdout, r.stdout
    assert "report:" not in r.stdout and not (tmp_path / "out" / "report.html").exists()
    table = tune.trial_table(tmp_path / "results", "study")
    assert len(table) == 6 and table["run_id"].nunique() <= 2
    by_value = table.groupby("param_k1")["run_id"].nunique()
    assert (by_value == 1).all()  # equal gains -> one run id
    assert len(Store(tmp_path / "results").load_runs()) == table["run_id"].nunique()


@pytest.mark.slow
def test_several_objectives_over_a_set_of_ics_give_a_pareto_set(tmp_path):
    preset = _preset(
        tmp_path, experiment=["plant=free_link", "controller=asmc", "ic=random_box",
                              "sim.horizon=3", "sim.store_trajectory=false"],
        params={"controller.k1": "interval(0.5, 5)", "controller.k2": "interval(0.5, 5)"},
        objectives=["final_norm", "peak_v2"], over={"ic.seed": "range(3)"}, trials=6, batch=3)
    r = _tune(tmp_path, preset)
    assert r.returncode == 0, r.stderr
    table = tune.trial_table(tmp_path / "results", "study")
    assert len(table) == 18 and sorted(set(table["ic"])) == [0, 1, 2]
    runs = Store(tmp_path / "results").load_runs().set_index("run_id")
    t0 = table[table["trial"] == 0]
    worst = max(runs.loc[rid, "final_norm"] for rid in t0["run_id"])
    assert t0["value_final_norm"].iloc[0] == worst  # max = the worst case over the ICs
    study = _study(tmp_path)
    spec = tune.load_spec(str(preset))
    assert isinstance(_loop._sampler(spec), optuna.samplers.NSGAIISampler)
    pareto = sorted(t.number for t in study.best_trials)
    files = sorted(p.name for p in (tmp_path / "out" / "gains").iterdir())
    assert files == sorted(f"study_t{n}.yaml" for n in pareto)
    html = (tmp_path / "out" / "report.html").read_text()
    assert 'id="pareto"' in html and html.count("<title>trial ") >= 2 * 6
    # the shown runs were run again with their trajectories (the study's runs have none)
    shown = runs[runs["sweep_id"].astype(str).str.endswith("-shown")]
    assert len(shown) >= 2 and (shown["sim_store_trajectory"] == True).all()  # noqa: E712


@pytest.mark.slow
def test_the_same_seed_gives_the_same_trials(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        d.mkdir()
        assert _tune(d, _preset(d, trials=6, batch=3), "--no-report").returncode == 0
    pa = [t.params for t in _study(a).trials]
    pb = [t.params for t in _study(b).trials]
    assert pa == pb


def test_the_journal_is_fsynced_once_per_batch_and_stays_optunas_format(tmp_path,
                                                                         monkeypatch):
    real, calls = os.fsync, []
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(fd), real(fd))[1])
    path = tmp_path / "journal.log"
    backend = tune.journal_backend(path)
    study = optuna.create_study(study_name="s", storage=optuna.storages.JournalStorage(backend))
    x = {"x": optuna.distributions.FloatDistribution(0, 1)}
    for _ in range(3):  # a batch: ~4 journal operations per trial, none fsynced alone
        t = study.ask(x)
        t.set_user_attr("a", 1)
        study.tell(t, 0.5)
    assert calls == []
    backend.sync()
    assert len(calls) == 1
    # Optuna's own backend reads it, shares its lock and writes to it; ours reads that back
    other = optuna.load_study(study_name="s", storage=optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(path))))
    assert [t.state.name for t in other.trials] == ["COMPLETE"] * 3
    other.tell(other.ask(x), 0.1)
    assert len(study.trials) == 4 and study.best_value == 0.1
    assert not (tmp_path / "journal.log.lock").exists()


# --------------------------------------------------------------------------------------------
# Resuming
# --------------------------------------------------------------------------------------------
def test_trials_of_a_killed_process_are_asked_again(tmp_path):
    preset = _preset(tmp_path, trials=3, batch=3)
    spec = tune.load_spec(str(preset))
    (tmp_path / "results").mkdir()
    Store(tmp_path / "results")
    study, _ = _loop._open_study(spec, str(tmp_path / "results"))
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    t = study.ask({p.key: p.distribution() for p in spec.params})
    t.set_user_attr("owner", f"{os.uname().nodename}:{dead.pid}")
    k1 = t.params["controller.k1"]
    r = _tune(tmp_path, preset, "--no-report")
    assert r.returncode == 0, r.stderr
    assert "1 trial(s) of a killed process are asked again" in r.stderr
    study = _study(tmp_path)
    states = [s.state.name for s in study.trials]
    assert states == ["FAIL", "COMPLETE", "COMPLETE", "COMPLETE"]  # the budget is kept
    assert study.trials[1].params["controller.k1"] == k1  # asked again with its gains


def _wait_for_table(tmp_path: Path, proc, timeout: float = 300) -> None:
    trials = tmp_path / "results" / "tune" / "study" / "trials"
    t0 = time.monotonic()
    while not (trials.exists() and list(trials.glob("*.parquet"))):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.05)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
def test_a_killed_study_resumes(tmp_path, sig):
    preset = _preset(tmp_path, trials=12, batch=2)
    cmd = [*NHSTAB, "tune", str(preset), "--store", "results", "--no-report"]
    proc = start(cmd, tmp_path)
    _wait_for_table(tmp_path, proc)
    os.kill(proc.pid, sig)
    done = finish(proc)
    if sig == signal.SIGINT and done.returncode != 0:
        assert done.returncode == 130, done.stderr
        assert "run the same command again to resume" in done.stderr
        assert "Traceback" not in done.stderr
    # what a kill inside a segment write leaves (CI once hit it): the resumed study removes it
    from nhstab.store import _fs

    seg_dir = tmp_path / "results" / "segments"
    seg_dir.mkdir(parents=True, exist_ok=True)
    (seg_dir / f"{_fs.TMP_PREFIX}{_fs.hostname()}_{proc.pid}_0badc0de_cut").mkdir()
    r = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, env=env(),
                       timeout=600)
    assert r.returncode == 0, r.stderr
    orphans = [t for t in _study(tmp_path).trials if t.state.name == "RUNNING"]
    if orphans:  # killed between Optuna's ask and the next call: no pid to check
        assert all("owner" not in t.user_attrs for t in orphans)
        time.sleep(tune.ORPHAN_AFTER_S + 1)
        r = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, env=env(),
                           timeout=600)
        assert r.returncode == 0 and "of a killed process are asked again" in r.stderr
    study = _study(tmp_path)
    complete = [t for t in study.trials if t.state.name == "COMPLETE"]
    failed = [t for t in study.trials if t.state.name == "FAIL"]
    assert len(complete) == 12 and not [t for t in study.trials if t.state.name == "RUNNING"]
    assert len(failed) == sum(1 for k in study.user_attrs if k.startswith("nhstab_requeued_"))
    table = tune.trial_table(tmp_path / "results", "study")
    assert {t.number for t in complete} <= set(table["trial"])
    store = Store(tmp_path / "results")
    assert store.verify() == []
    status = store.stored_status(table["run_id"].tolist())
    assert set(status) == set(table["run_id"])


@pytest.mark.slow
def test_trials_told_but_not_tabled_by_a_killed_process_get_their_rows(tmp_path):
    """SIGKILL after a batch's tells and before its table file (CI hit it: a trial COMPLETE
    in Optuna had no row, and a resumed study never wrote one): the next ``nhstab tune``
    writes the rows from the stored runs, with Optuna's states, and runs nothing again."""
    preset = _preset(tmp_path, trials=4, batch=2)
    child = (
        "import os, signal, sys\n"
        "from runner.studies import tune\n"
        "from runner.studies.tune import _loop\n"
        "from nhstab.store import Store\n"
        "real, calls = _loop._write_rows, []\n"
        "def cut(*a, **k):\n"
        "    calls.append(1)\n"
        "    if len(calls) == 2:\n"
        "        os.kill(os.getpid(), signal.SIGKILL)\n"
        "    return real(*a, **k)\n"
        "_loop._write_rows = cut\n"
        "Store('results')\n"
        "tune.run_study('results', tune.load_spec(sys.argv[1]), progress=lambda line: None)\n")
    p = subprocess.run([sys.executable, "-c", child, str(preset)], cwd=tmp_path, env=env(),
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == -signal.SIGKILL, p.stderr
    study = _study(tmp_path)
    assert [t.state.name for t in study.trials] == ["COMPLETE"] * 4
    assert set(tune.trial_table(tmp_path / "results", "study")["trial"]) == {0, 1}
    r = _tune(tmp_path, preset, "--no-report")
    assert r.returncode == 0, r.stderr
    assert "the table rows of 2 trial(s) a killed process had told Optuna" in r.stderr
    table = tune.trial_table(tmp_path / "results", "study")
    assert list(table["trial"]) == [0, 1, 2, 3] and set(table["state"]) == {"COMPLETE"}
    assert len(_study(tmp_path).trials) == 4
    values = {t.number: t.values[0] for t in _study(tmp_path).trials}
    assert all(table["value_settling_s"][i] == values[n] for i, n in enumerate(table["trial"]))
    again = _tune(tmp_path, preset, "--no-report")
    assert again.returncode == 0 and "table rows" not in again.stderr


@pytest.mark.slow
def test_a_journal_lock_left_by_a_killed_process_is_taken_over(tmp_path):
    """SIGKILL while Optuna's lock on the journal is held (here: as the first operation is
    appended) leaves the lock; the next ``nhstab tune`` takes it over after Optuna's grace
    period (30 s) instead of waiting forever (it did, with a relative store path: the lock's
    symlink target was relative and Optuna's staleness check could not stat it)."""
    preset = _preset(tmp_path, trials=2, batch=2)
    child = (
        "import builtins, os, signal, sys\n"
        "import optuna\n"
        "from runner.studies import tune\n"
        "spec = tune.load_spec(sys.argv[1])\n"
        "from runner.studies.tune import _loop\n"
        "storage, _ = _loop._storage(spec, 'results')\n"
        "real = builtins.open\n"
        "def append(path, mode='r', *a, **k):\n"
        "    if str(path).endswith('journal.log') and os.path.islink(str(path) + '.lock'):\n"
        "        os.kill(os.getpid(), signal.SIGKILL)\n"
        "    return real(path, mode, *a, **k)\n"
        "builtins.open = append\n"
        "optuna.create_study(study_name=spec.name, storage=storage)\n")
    (tmp_path / "results").mkdir()
    Store(tmp_path / "results")
    p = subprocess.run([sys.executable, "-c", child, str(preset)], cwd=tmp_path, env=env(),
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == -signal.SIGKILL, p.stderr
    assert (tmp_path / "results" / "tune" / "study" / "journal.log.lock").is_symlink()
    r = _tune(tmp_path, preset, "--no-report")
    assert r.returncode == 0, r.stderr
    assert len(_study(tmp_path).trials) == 2
