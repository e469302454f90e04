"""runner.sweep: the one sweep planner of both -m paths (issue 12), and Store.load_runs(run_ids=)
as the one way to select runs by id."""

from __future__ import annotations

import json
import re
import time

import pandas as pd
import pytest
from runner_util import PLAIN_BS

from nhstab.store import Store
from runner.app import run_cli
from runner.schema import ConfigError
from runner.stores import open_store
from runner.sweep import SUMMARY_KEYS, Job, new_sweep_id, plan_sweep


def _job(root, **changes) -> Job:
    return Job(dict(PLAIN_BS, **changes), {"store": {"root": str(root), "rerun": False}}, [])


def test_one_sweep_id_format():
    a, b = new_sweep_id(), new_sweep_id()
    assert re.fullmatch(r"\d{8}T\d{6}Z-[0-9a-f]{6}", a) and a != b


def test_plan_dedupes_names_the_bad_job_and_refuses_two_stores(tmp_path):
    plan = plan_sweep([_job(tmp_path), _job(tmp_path), _job(tmp_path, fidelity="chained")],
                      "s1")
    assert len(plan.run_ids) == 3 and len(plan.distinct) == 2 and plan.todo == plan.distinct
    assert "3 job(s), 2 distinct run(s) (1 job(s) repeat another's experiment)" in \
        plan.count_line()
    with pytest.raises(ConfigError, match=r"fidelity = 'nope'.*\[job 1: no overrides\]"):
        plan_sweep([_job(tmp_path), _job(tmp_path, fidelity="nope")])
    with pytest.raises(ConfigError, match="store.root differs between the jobs of one sweep"):
        plan_sweep([_job(tmp_path / "a"), _job(tmp_path / "b")])
    (tmp_path / "file").write_text("")
    with pytest.raises(ConfigError, match="store.root=.*file: is an existing file"):
        open_store({"root": str(tmp_path / "file")})


def test_experiment_ids_equal_experiment_id_over_shared_sections():
    """The planner identifies a sweep with experiment_ids, which checks a section shared by
    several jobs once: every id equals experiment_id of that job alone, also where the
    shared IC resolves differently per fidelity (ic.mapping null)."""
    from runner.expand import set_path
    from runner.experiment import experiment_id, experiment_ids

    jobs = []
    for fid in ("thesis", "physical", "chained"):
        base = dict(PLAIN_BS, fidelity=fid, ic=dict(PLAIN_BS["ic"], mapping=None))
        for k1 in (1, 1.0, 2.5):
            job = dict(base)
            set_path(job, "controller.k1", k1)
            jobs.append(job)
        jobs.append(base)
    assert experiment_ids(jobs) == [experiment_id(j) for j in jobs]
    assert len(set(experiment_ids(jobs))) == 6  # per fidelity: k1 = 1 (= 1.0, the base), 2.5
    with pytest.raises(ConfigError, match="fidelity = 'nope'"):
        experiment_ids([PLAIN_BS, dict(PLAIN_BS, fidelity="nope")])


def test_load_runs_by_id_selects_escapes_and_refuses_non_ids(tmp_path):
    store = Store(tmp_path)
    store.write_segment([{"run_id": f"r{i}", "status": "ok"} for i in range(4)])
    assert list(store.load_runs(run_ids=["r2", "r0", "r2", "zz"]).run_id) == ["r0", "r2"]
    assert len(store.load_runs(run_ids=[])) == 0
    assert list(store.load_runs("run_id <> 'r1'", run_ids=["r1", "r3"]).run_id) == ["r3"]
    with pytest.raises(ValueError, match="is not a valid run id"):
        store.load_runs(run_ids=["x' OR '1'='1"])


def test_query_binds_parameters_and_the_summary_counts_a_sweep_id_with_a_quote(tmp_path):
    """Store.query binds values (DuckDB's ``?`` and ``$name``), so no caller quotes one into
    SQL text: a sweep id holding a quote selects its own runs and nothing else."""
    from runner.sweep import sweep_summary

    store = Store(tmp_path)
    odd = "s' OR '1'='1"
    store.write_segment([{"run_id": "r0", "status": "ok", "sweep_id": odd},
                         {"run_id": "r1", "status": "ok", "sweep_id": "other"}])
    assert store.query("SELECT run_id FROM runs WHERE sweep_id = ?", [odd], rows=True) == [
        ("r0",)]
    assert list(store.query("SELECT run_id FROM runs WHERE sweep_id = $s", {"s": "other"})
                .run_id) == ["r1"]
    summary = sweep_summary(store, odd, ["r0", "r1"])
    assert summary["counts"]["ok"] == 1 and summary["counts"]["skipped"] == 1


def test_summary_counts_every_status():
    assert SUMMARY_KEYS == ("ok", "diverged", "left_domain", "failed", "rejected", "skipped",
                            "missing")


def test_batched_sweep_waits_for_runs_another_process_holds(tmp_path, capsys):
    """The batched path ends like the per-job one: it waits (store.wait_timeout) for the
    runs another live process holds, then says what to do (issue 11)."""
    def args(root):
        return ["-m", "hydra/sweeper=batched", "case=bs_ppr_1", "fidelity=thesis,chained",
                "sim.horizon=0.1", f"store.root={root}", f"hydra.sweep.dir={tmp_path / 'm'}",
                "store.wait_timeout=0.5"]
    assert run_cli(["--dry-run", *args(tmp_path / "first")]) == 0
    assert run_cli(args(tmp_path / "first")) == 0
    ids = sorted(Store(tmp_path / "first").query("SELECT run_id FROM runs")["run_id"])
    store = Store(tmp_path / "res")
    (store.root / "claims").mkdir(parents=True)
    (store.root / "claims" / f"{ids[0]}.claim").write_text(json.dumps(
        {"host": "other-node", "pid": 4242, "time": time.time(), "token": "theirs"}))
    capsys.readouterr()
    assert run_cli(args(store.root)) == 1
    out, err = capsys.readouterr()
    assert "waiting for 1 run(s) of this sweep that another process is running" in out
    assert "gave up waiting after 0.5 s (store.wait_timeout) for 1 run(s)" in err
    assert "1 ok, 0 diverged, 0 left_domain, 0 failed, 0 skipped (already stored), 1 missing" \
        in out
    assert store.stored_status(ids) == {ids[1]: "ok"}


def _count_compositions(monkeypatch) -> list:
    """The overrides of every Hydra composition from now on (ConfigLoaderImpl's)."""
    from hydra._internal.config_loader_impl import ConfigLoaderImpl

    calls: list = []
    real = ConfigLoaderImpl.load_configuration

    def counted(self, *args, **kwargs):
        calls.append(kwargs.get("overrides"))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(ConfigLoaderImpl, "load_configuration", counted)
    return calls


@pytest.mark.slow
def test_a_per_job_sweep_composes_each_job_once(tmp_path, monkeypatch, capsys):
    """nhstab-run plans the sweep without composing every job and the per_job sweeper does not
    re-validate, so only the launcher composes a job (issue 12: it was three times)."""
    calls = _count_compositions(monkeypatch)
    sweep = ["-m", "hydra/sweeper=per_job", "case=bs_ppr_2", "controller.k1=1,2,3,4,5,6",
             "sim.horizon=0.05",
             f"store.root={tmp_path / 'res'}", f"hydra.sweep.dir={tmp_path / 'm'}"]
    assert run_cli(sweep) == 0
    assert "6 ok, 0 diverged" in capsys.readouterr().out
    # the first job, composed once for choosing the sweeper and for planning (one Expander),
    # Hydra's own two of the primary config (its run mode, the sweep's config), and one for
    # the 6 jobs, which share their config groups (runner.expand.JobConfigs applies each job's
    # k1 to a copy)
    assert len(calls) == 3 + 1, calls
    calls.clear()  # Hydra's basic sweeper composes each job once more, to validate it
    assert run_cli([*sweep, "hydra/sweeper=basic", "store.rerun=true"]) == 0
    assert len(calls) >= 2 * 6 + 2, calls


def test_a_batched_sweep_composes_its_first_job_once(tmp_path, monkeypatch, capsys):
    """hydra/sweeper=batched: nhstab-run composes the first job once, for choosing the sweeper,
    store and report and for the sweeper's planning (issue 12: it was four times, with
    Hydra's get_mode and primary config and the sweeper's own); a swept config group composes
    each of its choices once. The jobs and stored rows are those of Hydra's own path
    (hydra.mode=MULTIRUN set: Hydra composes and calls the sweeper)."""
    calls = _count_compositions(monkeypatch)
    common = ["-m", "hydra/sweeper=batched", "case=bs_ppr_2", "controller.k1=1,2,3",
              "sim.horizon=0.05"]
    direct = [*common, f"store.root={tmp_path / 'a'}", f"hydra.sweep.dir={tmp_path / 'am'}"]
    assert run_cli(direct) == 0
    out = capsys.readouterr().out
    assert "3 ok, 0 diverged" in out and len(calls) == 1, calls
    # the manifest names the sweep directory given (Hydra's path named the default one)
    sweep_id = re.search(r"sweep (\S+): 3 job", out).group(1)
    assert Store(tmp_path / "a").sweep_meta(sweep_id)["hydra_sweep_dir"] == str(tmp_path / "am")
    calls.clear()
    assert run_cli([*direct[:2], "fidelity=thesis,chained", *direct[2:]]) == 0
    assert len(calls) == 2, calls  # one per fidelity; the thesis runs were stored already
    assert "3 ok, 0 diverged, 0 left_domain, 0 failed, 3 skipped" in capsys.readouterr().out
    via_hydra = [*common, "hydra.mode=MULTIRUN", f"store.root={tmp_path / 'b'}",
                 f"hydra.sweep.dir={tmp_path / 'bm'}"]
    assert run_cli(via_hydra) == 0
    capsys.readouterr()
    a = Store(tmp_path / "a").load_runs().sort_values("run_id").reset_index(drop=True)
    b = Store(tmp_path / "b").load_runs().sort_values("run_id").reset_index(drop=True)
    a = a[a["fidelity"] == "thesis"].reset_index(drop=True)
    assert list(a["run_id"]) == list(b["run_id"])
    # every column but the clock's, the sweep's and the segment's (and the store root each
    # sweep names in its overrides)
    skip = {"utc_start", "utc_end", "wall_s", "recorded_at", "segment", "sequence", "sweep_id"}
    cols = [c for c in b.columns if c not in skip]
    b["overrides"] = b["overrides"].str.replace(str(tmp_path / "b"), str(tmp_path / "a"))
    pd.testing.assert_frame_equal(a[cols], b[cols], check_dtype=True)


#: a sweep mixing config-group and value overrides, an interpolation of a swept key, a
#: ``+key=`` and a ``++key=`` (what JobConfigs must compose exactly as Hydra does)
MIXED = [["case=bs_ppr_1", "fidelity=thesis", "sim.horizon=0.05"],
         ["case=bs_ppr_1", "fidelity=chained", "sim.horizon=0.05"],
         ["case=bs_ppr_2", "fidelity=thesis", "sim.horizon=0.1"],
         ["case=bs_ppr_1", "fidelity=thesis", "sim.horizon=0.1"]]
EXTRA = ["+note=h${sim.horizon}", "case.claimed_settling_s=${sim.horizon}",
         "++sim.noise_seed=3"]


def _loader_and_master(overrides):
    from hydra.core.global_hydra import GlobalHydra
    from hydra.types import RunMode

    from runner.compose import hydra_context

    ctx = hydra_context()
    ctx.__enter__()
    loader = GlobalHydra.instance().config_loader()
    master = loader.load_configuration("config", overrides, run_mode=RunMode.MULTIRUN)
    return ctx, loader, master


def test_job_configs_equal_hydras_composition_of_each_job():
    """runner.expand.JobConfigs composes once per group combination and applies the values to
    a copy; every job's config (hydra node included) equals Hydra's own composition of it."""
    from omegaconf import OmegaConf

    from runner.expand import JobConfigs

    ctx, loader, master = _loader_and_master(["hydra.sweep.dir=/tmp/x"])
    try:
        configs = JobConfigs(loader, master)
        for job in MIXED:
            ours = configs([*job, *EXTRA])
            hydras = loader.load_sweep_config(master, [*job, *EXTRA])
            assert OmegaConf.to_container(ours) == OmegaConf.to_container(hydras), job
            def task(cfg):
                return OmegaConf.to_container(
                    OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"]), resolve=True)

            assert task(ours) == task(hydras), job
            assert ours.note == f"h{job[2].split('=')[1]}"
            assert ours.hydra.job.override_dirname == hydras.hydra.job.override_dirname
        assert len(configs.bases) == 3  # one composition per distinct (case, fidelity)
    finally:
        ctx.__exit__(None, None, None)


@pytest.mark.parametrize("bad", ["sim.horizon=soon", "sim.nokey=1", "+sim.horizon=1",
                                 "~sim.nokey"])
def test_job_configs_refuse_what_hydra_refuses_with_its_message(bad):
    from runner.compose import COMPOSE_ERRORS, describe_error
    from runner.expand import JobConfigs

    ctx, loader, master = _loader_and_master([])
    try:
        configs = JobConfigs(loader, master)
        configs(["case=bs_ppr_1", "sim.horizon=0.1"])  # the base is composed and cached
        with pytest.raises(COMPOSE_ERRORS) as ours:
            configs(["case=bs_ppr_1", bad])
        with pytest.raises(COMPOSE_ERRORS) as hydras:
            loader.load_sweep_config(master, ["case=bs_ppr_1", bad])
        assert describe_error(ours.value) == describe_error(hydras.value)
        assert bad.lstrip("+~").split("=")[0] in describe_error(ours.value)
    finally:
        ctx.__exit__(None, None, None)


@pytest.mark.slow
def test_a_basic_launcher_sweep_writes_what_hydras_launcher_writes(tmp_path, monkeypatch):
    """The per_job sweeper with Hydra's basic launcher composes once per group combination;
    the job configs, the .hydra/ files, the output directories and the HydraConfig the task
    reads equal those of Hydra's own launcher (forced here by is_basic_launcher -> False)."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    import runner.app as app
    from runner import _hydra

    seen: dict[str, list] = {}
    real_run_job = app.run_job

    from hydra._internal.config_loader_impl import ConfigLoaderImpl

    composed: dict[str, int] = {}
    real_sweep_config = ConfigLoaderImpl.load_sweep_config

    def counted(self, master, overrides):
        composed[tag] = composed.get(tag, 0) + 1
        return real_sweep_config(self, master, overrides)

    monkeypatch.setattr(ConfigLoaderImpl, "load_sweep_config", counted)

    def recording(cfg):
        hc = HydraConfig.get()
        seen[tag].append((OmegaConf.to_container(cfg, resolve=True), hc.job.num, hc.job.id,
                          hc.job.override_dirname, hc.mode.name, hc.runtime.output_dir,
                          list(hc.overrides.task), dict(hc.runtime.choices)))
        return real_run_job(cfg)

    monkeypatch.setattr(app, "run_job", recording)
    args = ["-m", "hydra/sweeper=per_job", "case=bs_ppr_1,bs_ppr_2", "fidelity=thesis,chained",
            "sim.horizon=0.05,0.1",
            *EXTRA, f"store.root={tmp_path / 'res'}", "store.rerun=true", "sweep.id=s-fixed",
            "hydra.sweep.subdir=${hydra.job.num}_${hydra.job.override_dirname}"]
    for tag, local in (("ours", True), ("hydras", False)):
        seen[tag] = []
        if not local:
            monkeypatch.setattr(_hydra, "is_basic_launcher", lambda launcher: False)
        assert run_cli([*args, f"hydra.sweep.dir={tmp_path / tag}"]) == 0
    assert len(seen["ours"]) == 8 and composed == {"ours": 4, "hydras": 8}

    def files(tag):
        root = tmp_path / tag
        return {str(p.relative_to(root)): p.read_text().replace(str(root), "SWEEP")
                for p in sorted(root.rglob("*")) if p.is_file() and p.suffix != ".log"}

    assert files("ours") == files("hydras")
    assert [s[:5] + s[6:] for s in seen["ours"]] == [s[:5] + s[6:] for s in seen["hydras"]]
    assert [s[5].replace(str(tmp_path / "ours"), "") for s in seen["ours"]] == \
        [s[5].replace(str(tmp_path / "hydras"), "") for s in seen["hydras"]]


@pytest.mark.parametrize("sweep", [
    # a swept dict merges into the composed node, as in Hydra (the width stays 0.3)
    ["controller=asmc_wide", "controller.switch={kind:sat},{kind:tanh}"],
    # value overrides on overlapping keys apply in command-line order
    ["controller=asmc", "controller.switch.width=0.2", "controller.switch={kind:sat},{kind:tanh}"],
    ["controller=asmc", "controller.switch={kind:sat,width:0.1},{kind:tanh,width:0.1}",
     "controller.switch.width=0.2"],
    ["case=bs_ppr_1,bs_ppr_2", "sim.horizon=0.05,0.1", *EXTRA],
])
def test_the_planner_plans_the_experiments_hydra_composes(tmp_path, sweep):
    """Each planned job's experiment (runner.expand.Expander, composing per group combination
    and setting values on plain copies) is the one Hydra composes for that job."""
    from hydra.core.global_hydra import GlobalHydra

    from runner.compose import (
        compose_job,
        config_dir_override,
        experiment_from_config,
        hydra_context,
    )
    from runner.expand import Expander
    from runner.experiment import experiment_id

    (tmp_path / "controller").mkdir()
    (tmp_path / "controller" / "asmc_wide.yaml").write_text(
        "defaults:\n  - asmc\n  - _self_\nswitch:\n  width: 0.3\n")
    extra = config_dir_override(str(tmp_path))
    with hydra_context():
        expander = Expander(GlobalHydra.instance().config_loader(),
                            lambda ov: compose_job([*extra, *ov]))
        jobs, _ = expander.expand(sweep)
        assert len(jobs) == 2 if len(sweep) < 4 else 4
        for job in jobs:
            want, _ = experiment_from_config(compose_job([*extra, *job.overrides]))
            assert experiment_id(job.experiment) == experiment_id(want), job.overrides
            assert job.experiment["controller"].get("switch") == want["controller"].get(
                "switch")


def test_expander_knows_groups_and_checks_one_number_per_type():
    """Group keys (nested ones too) are composed, scalar keys set on copies; a swept number is
    checked once per type on the typed config, so 2.5 among int seeds is still refused, naming
    the value."""
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException

    from runner.compose import compose_job, hydra_context
    from runner.expand import Expander

    with hydra_context():
        ex = Expander(GlobalHydra.instance().config_loader(), compose_job)
        axes = ex.axes(["hydra/sweeper=batched", "fidelity=thesis,chained", "ic=random_box",
                        "ic.seed=1,2", "sim.horizon=0.1"])
        assert [(a.key, a.compose) for a in axes] == [
            ("hydra/sweeper", True), ("fidelity", True), ("ic", True), ("ic.seed", False),
            ("sim.horizon", True)]
        jobs, _ = ex.expand(["ic=random_box", "ic.seed=range(0,5)", "sim.horizon=0.1"])
        assert [j.experiment["ic"]["seed"] for j in jobs] == [0, 1, 2, 3, 4]
        with pytest.raises(HydraException, match=r"ic\.seed=2\.5"):
            ex.expand(["ic=random_box", "ic.seed=0,1,2.5"])


def test_prepare_many_equals_prepare_one_by_one():
    """run_and_store prepares a batch with prepare_many, which builds a section object the
    jobs share once: every item equals prepare() of that job alone (the objects, the arrays,
    the batch key), a bad job gives the exception prepare raises, and the arrays are the job's
    own."""
    import numpy as np

    from runner.expand import set_path
    from runner.experiment import prepare, prepare_many

    base = dict(PLAIN_BS, ic=dict(PLAIN_BS["ic"], mapping=None))
    jobs = []
    for fid in ("thesis", "physical"):
        for k1 in (1.0, 2.5):
            job = dict(base, fidelity=fid)
            set_path(job, "controller.k1", k1)
            jobs.append(job)
    jobs.insert(2, dict(base, sim={"horizon": -1}))
    jobs.append(dict(base, ic={"values": [0.1, 0.2, 0.3, 0, 0, 0]}))
    got = prepare_many(jobs)
    for job, item in zip(jobs, got, strict=True):
        try:
            want = prepare(job)
        except ConfigError as exc:
            assert isinstance(item, ConfigError) and str(item) == str(exc)
            continue
        for f in ("experiment", "run_id", "model", "controller", "disturbance", "sim_kwargs",
                  "noise_seed", "batch_key"):
            assert getattr(item, f) == getattr(want, f), f
        np.testing.assert_array_equal(item.ic, want.ic)
        np.testing.assert_array_equal(item.x0, want.x0)
    assert got[0].x0 is not got[1].x0 and got[0].model is got[1].model


def test_a_per_job_resume_launches_only_the_jobs_left_under_their_own_numbers(tmp_path,
                                                                              capsys):
    """Resuming 2 of 5 stored jobs launches 3 and says 3 (it said 5, issue 25): each keeps its
    job number (its job directory), and the two stored have none made again."""
    base = ["-m", "hydra/sweeper=per_job", "controller=asmc", "plant=free_link",
            "ic=random_box", "sim.horizon=0.2", f"store.root={tmp_path / 'res'}",
            "hydra.verbose=nhstab.job"]
    assert run_cli([*base, "ic.seed=1,3", f"hydra.sweep.dir={tmp_path / 'first'}"]) == 0
    capsys.readouterr()
    assert run_cli([*base, "ic.seed=range(5)", f"hydra.sweep.dir={tmp_path / 'again'}"]) == 0
    got = capsys.readouterr()
    text = got.out + got.err
    assert "2 already stored (skipped), 3 to run" in text
    assert re.findall(r"Launching (\d+) jobs locally", text) == ["3"]
    assert re.findall(r"\t#(\d+) : ", text) == ["0", "2", "4"]
    assert sorted(p.name for p in (tmp_path / "again").iterdir() if p.is_dir()) == \
        ["0", "2", "4"]
    assert "3 ok, 0 diverged, 0 left_domain, 0 failed, 2 skipped (already stored)" in text
