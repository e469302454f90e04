"""nhstab-run end to end: single runs, sweeps, dedupe, failure isolation, resume after SIGKILL,
concurrent writers, bad input, launchers; and the execute layer on plain dicts."""

from __future__ import annotations

import time
from collections import Counter

import pytest
from runner_util import (
    NHSTAB_RUN,
    PLAIN_BS,
    finish,
    kill_then_resume,
    need_extra,
    raw_record_ids,
    run,
    run_on_terminal,
    start,
    warm_kernel,
)

import nhstab
from nhstab.store import Store
from runner.app import run_cli
from runner.execute import run_and_store, run_experiments
from runner.experiment import experiment_id


def _store_args(tmp_path):
    return [f"store.root={tmp_path / 'res'}", f"hydra.run.dir={tmp_path / 'out'}",
            f"hydra.sweep.dir={tmp_path / 'multirun'}"]


# --------------------------------------------------------------------------------------------
# execute layer (plain dicts, no Hydra)
# --------------------------------------------------------------------------------------------
def test_run_experiments_isolates_a_bad_experiment():
    bad = dict(PLAIN_BS, plant={"_target_": "nhstab.PPR", "a1": -1.0})
    worse = dict(PLAIN_BS, controller={"_target_": "nhstab.Backstepping"})  # gains missing
    other = dict(PLAIN_BS, fidelity="physical")
    out = run_experiments([PLAIN_BS, bad, worse, other])
    st = [r["status"] for r in out.records]
    assert st[0] == "ok" and st[3] == "ok"
    assert st[1] == "failed" and "a1" in out.records[1]["message"] and "-1.0" in \
        out.records[1]["message"]
    assert st[2] == "failed" and "controller.k1 is missing" in out.records[2]["message"]
    assert out.records[0]["run_id"] == experiment_id(PLAIN_BS)
    assert out.records[1]["run_id"] == experiment_id(bad)  # a value error keeps its real id
    for name in nhstab.METRIC_NAMES:
        assert name in out.records[0]
    rec = out.records[3]
    assert rec["plant"] == "ppr" and rec["controller"] == "backstepping"
    assert rec["fidelity"] == "physical" and rec["ic_mapping"] == "chart"
    assert rec["k1"] == 1.0 and rec["plant_a1"] == 2.3 and rec["sim_dt"] == 0.001
    assert rec["ic_x"] == 0.5 and rec["ic_theta"] == 0.2
    for key in ("git_sha", "git_dirty", "versions", "host", "utc_start", "utc_end", "wall_s",
                "source_hash", "nhstab_version"):
        assert key in rec
    ids = set(out.trajectories["run_id"])
    assert ids == {out.records[0]["run_id"], rec["run_id"]}


def test_run_and_store_skips_stored_and_retries_failed(tmp_path):
    bad = dict(PLAIN_BS, plant={"_target_": "nhstab.PPR", "a1": -1.0})
    first = run_and_store(tmp_path, [PLAIN_BS, bad, PLAIN_BS], sweep_id="one")
    rid, bid = experiment_id(PLAIN_BS), experiment_id(bad)
    assert first.ran == {rid: "ok", bid: "failed"} and first.run_ids == [rid, bid, rid]
    second = run_and_store(tmp_path, [PLAIN_BS, bad], sweep_id="two")
    assert second.stored == {rid: "ok"} and second.ran == {bid: "failed"}
    forced = run_and_store(tmp_path, [PLAIN_BS], rerun=True)
    assert forced.ran == {rid: "ok"}
    store = Store(tmp_path)
    assert store.stored_status([rid, bid]) == {rid: "ok", bid: "failed"}
    assert Counter(raw_record_ids(tmp_path)) == {rid: 2, bid: 2}
    assert store.verify() == []


# --------------------------------------------------------------------------------------------
# the Hydra app, in process
# --------------------------------------------------------------------------------------------
def test_single_run_then_dedupe_in_process(tmp_path, capsys):
    args = ["case=bs_ppr_2", "sim.horizon=0.1", *_store_args(tmp_path)]
    assert run_cli(args) == 0
    out = capsys.readouterr().out
    assert "ok" in out and "stored in" in out
    assert run_cli(args) == 0
    assert "already stored (ok)" in capsys.readouterr().out
    assert run_cli([*args, "--dry-run"]) == 0
    assert "0 would run" in capsys.readouterr().out
    runs = Store(tmp_path / "res").load_runs()
    assert list(runs["case"]) == ["bs_ppr_2"] and list(runs["claimed_settling_s"]) == [7.0]
    assert runs["overrides"].iloc[0].startswith('["case=bs_ppr_2"')


@pytest.mark.slow
def test_sweep_dry_run_dedupe_and_summary(tmp_path, capsys):
    args = ["-m", "case=bs_ppr_1", "fidelity=thesis,chained,physical", "sim.horizon=0.1",
            *_store_args(tmp_path)]
    assert run_cli([*args, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "3 distinct run(s); 0 already stored (skipped), 3 to run" in out
    assert not (tmp_path / "res").exists()
    assert run_cli(args) == 0
    out = capsys.readouterr().out
    assert "3 ok, 0 diverged, 0 left_domain, 0 failed, 0 skipped" in out
    store = Store(tmp_path / "res")
    sweeps = store.sweeps()
    assert len(sweeps) == 1 and len(store.sweep_run_ids(sweeps.sweep_id[0])) == 3
    # a second identical sweep runs nothing and says so; its manifest still covers all 3
    assert run_cli(args) == 0
    out = capsys.readouterr().out
    assert "3 already stored (skipped), 0 to run" in out and "nothing to run" in out
    assert "0 ok, 0 diverged, 0 left_domain, 0 failed, 3 skipped" in out
    sweeps = store.sweeps()
    assert len(sweeps) == 2 and all(n == 3 for n in sweeps.n_runs)
    assert len(raw_record_ids(tmp_path / "res")) == 3
    runs = store.load_runs()
    assert sorted(runs.fidelity) == ["chained", "physical", "thesis"]
    assert set(runs.sweep_id) == {sweeps.sweep_id[0]}


def test_single_run_with_a_users_config_dir(tmp_path, capsys):
    mine = tmp_path / "myconf" / "ic"
    mine.mkdir(parents=True)
    (mine / "near.yaml").write_text("defaults:\n  - fixed_schema\n  - _self_\nkind: fixed\n"
                                    "values: [0.01, 0.0, 0.0, 0.0, 0.0, 0.0]\nmapping: null\n")
    args = ["--config-dir", str(tmp_path / "myconf"), "ic=near", "sim.horizon=0.1",
            *_store_args(tmp_path)]
    assert run_cli(args) == 0, capsys.readouterr()
    assert "ok" in capsys.readouterr().out
    runs = Store(tmp_path / "res").load_runs()
    assert len(runs) == 1 and runs["ic_x"].iloc[0] == 0.01
    assert run_cli(["--config-dir", str(tmp_path / "nope"), *args[2:]]) == 2
    err = capsys.readouterr().err
    assert "--config-dir" in err and "nope" in err


def test_single_run_whose_output_dir_cannot_be_made(tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    code = run_cli(["case=bs_ppr_2", "sim.horizon=0.1", f"store.root={tmp_path / 'res'}",
                    f"hydra.run.dir={tmp_path / 'afile' / 'out'}"])
    err = capsys.readouterr().err
    assert code == 1 and err.startswith("nhstab-run: error:") and "afile" in err, err
    assert "Traceback" not in err and not (tmp_path / "res").exists()


COMPOSE_ERRORS = [
    (["plant=nope"], ["plant/nope", "free_link", "ppr"]),
    (["controller.k0=1"], ["controller.k0"]),
    (["+controller.k0=1"], ["controller", "k0"]),
    (["sim.dt=fast"], ["sim.dt", "fast"]),
]
VALUE_ERRORS = [
    (["plant=free_link", "plant.m=-2"], ["plant", " m ", "-2"]),
    (["sim.dt=0"], ["sim.dt", "0.0"]),
    (["sim.horizon=-1"], ["sim.horizon", "-1"]),
    (["plant.a4=1.15"], ["a4", "1.15", "singular"]),
    (["fidelity=physical", "ic.values=[0,0,1.6,0,0,0]"], ["theta", "1.6", "chart domain"]),
]


def _assert_bad_input(tmp_path, capsys, args, words):
    code = run_cli(args)
    err = capsys.readouterr().err
    assert code == 2
    msg = err.strip()
    assert msg.startswith("nhstab-run: error:") and "\n" not in msg, err
    assert "Traceback" not in err
    for w in words:
        assert w in msg, msg
    assert not (tmp_path / "res").exists()
    assert not (tmp_path / "out").exists()  # no output directory of a refused single run


@pytest.mark.parametrize(("override", "words"), COMPOSE_ERRORS + VALUE_ERRORS)
def test_bad_input_single_run(tmp_path, capsys, override, words):
    """Exit 2, one line naming the key and the value, no traceback, no store written."""
    _assert_bad_input(tmp_path, capsys, ["sim.horizon=0.1", *override, *_store_args(tmp_path)],
                      words)


@pytest.mark.parametrize(("override", "words"), COMPOSE_ERRORS)
def test_bad_config_in_a_sweep_stops_before_any_job(tmp_path, capsys, override, words):
    """A bad key or type in any job of a sweep is found before anything runs (a bad *value*
    in one job is that job's failed record instead: test_failure_isolation_in_a_sweep)."""
    _assert_bad_input(tmp_path, capsys, ["-m", "controller.k1=1,2", "sim.horizon=0.1",
                                         *override, *_store_args(tmp_path)], words)


def test_bad_values_leave_no_outputs_folder(tmp_path, capsys, monkeypatch):
    """Hydra makes outputs/<date>/<time>/ before the task runs; a refused run removes it (and
    the date folder, and outputs/, when they are left empty), but never anything else."""
    monkeypatch.chdir(tmp_path)
    assert run_cli(["sim.dt=0", "store.root=res"]) == 2
    assert "sim.dt" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    (tmp_path / "outputs" / "mine").mkdir(parents=True)
    assert run_cli(["plant.a4=1.15", "store.root=res"]) == 2
    assert [str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")] == [
        "outputs", "outputs/mine"]


def _store_root_is_a_file(tmp_path, capsys, args):
    (tmp_path / "afile").write_text("keep")
    code = run_cli(args)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert err.startswith("nhstab-run: error: store.root=") and "\n" not in err, err
    assert "afile" in err and "not a directory" in err and "Traceback" not in err
    assert (tmp_path / "afile").read_text() == "keep"
    assert not (tmp_path / "out").exists() and not (tmp_path / "multirun").exists()


@pytest.mark.parametrize("mode", [[], ["--dry-run"], ["-m", "sim.horizon=0.1,0.2"],
                                  ["-m", "hydra/sweeper=batched", "sim.horizon=0.1,0.2"]],
                         ids=["single", "dry-run", "sweep", "batched-sweep"])
@pytest.mark.parametrize("root", ["afile", "afile/res"])
def test_store_root_that_is_a_file(tmp_path, capsys, mode, root):
    _store_root_is_a_file(tmp_path, capsys, [*mode, "case=bs_ppr_2", "sim.horizon=0.1",
                                             *_store_args(tmp_path),
                                             f"store.root={tmp_path / root}"])


def test_help_shows_user_groups_and_nhstab_options(capsys):
    """The groups and options are those of the YAML files in runner/conf, no schema node."""
    from importlib import resources
    from pathlib import Path

    import runner
    from runner.compose import plugin_config_packages

    assert run_cli(["--help"]) == 0
    out = capsys.readouterr().out
    assert "_schema" not in out and "Powered by Hydra" not in out
    for flag in ("--dry-run", "-m, --multirun", "--config-dir", "--cfg job", "--hydra-help"):
        assert flag in out, flag
    conf = Path(runner.__file__).parent / "conf"
    shown = {line.split(":")[0].strip(): line.split(":", 1)[1] for line in out.splitlines()
             if line.startswith("  ") and ":" in line and not line.strip().startswith("-")
             and "nhstab-run" not in line
             and "=" not in line.split(":")[0]}  # the "keys set most" lines are no groups
    groups = sorted(d.name for d in conf.iterdir() if d.is_dir() and d.name != "__pycache__"
                    and d.name != "tune")  # nhstab tune's studies: not a group of a run
    assert sorted(g for g in shown if "/" not in g and not g.startswith("hydra")) == groups
    plugin: dict[str, set[str]] = {}  # the options of installed plug-ins' config packages
    for package in plugin_config_packages().values():
        for d in (d for d in resources.files(package).iterdir() if d.is_dir()):
            plugin.setdefault(d.name, set()).update(
                f.name.removesuffix(".yaml") for f in d.iterdir() if f.name.endswith(".yaml"))
    for g in groups:
        if g == "gains":
            continue
        names = sorted(n.strip().strip("[]") for n in shown[g].split(","))
        own = {f.stem for f in (conf / g).glob("*.yaml")}
        assert names == sorted(own | plugin.get(g, set())), g
    assert "  plant: free_link, [ppr]" in out and "batched" in shown["hydra/sweeper (with -m)"]


@pytest.mark.slow
def test_sweep_writes_its_report_when_enabled(tmp_path, capsys):
    args = ["-m", "ic=random_box", "ic.seed=0,1", "sim.horizon=0.1", "report.enabled=true",
            *_store_args(tmp_path)]
    assert run_cli(args) == 0
    out = capsys.readouterr().out
    report = tmp_path / "multirun" / "report.html"
    assert f"report: {report}" in out
    html = report.read_text()
    store = Store(tmp_path / "res")
    (sid,) = store.sweeps().sweep_id
    assert sid in html and all(r in html for r in store.sweep_run_ids(sid))


@pytest.mark.slow
def test_failure_isolation_in_a_sweep(tmp_path, capsys):
    args = ["-m", "plant=free_link", "controller=asmc", "plant.m=1,-1,2", "sim.horizon=0.1",
            *_store_args(tmp_path)]
    assert run_cli(args) == 1
    out = capsys.readouterr().out
    assert "2 ok, 0 diverged, 0 left_domain, 1 failed, 0 skipped" in out
    assert "plant parameter m must be a finite number > 0, got -1.0" in out
    runs = Store(tmp_path / "res").load_runs()
    assert sorted(runs.status) == ["failed", "ok", "ok"]
    failed = runs[runs.status == "failed"].iloc[0]
    assert failed.plant_m == -1.0 and "-1.0" in failed.message
    assert failed.run_id in out
    # the failed run is retried by the next identical sweep, the others are skipped
    assert run_cli(args) == 1
    out = capsys.readouterr().out
    assert "2 already stored (skipped), 1 to run (1 failed before, retried)" in out


# --------------------------------------------------------------------------------------------
# subprocesses: the console script, SIGKILL, concurrency, launchers
# --------------------------------------------------------------------------------------------
@pytest.fixture
def warm():
    warm_kernel()


@pytest.mark.slow
def test_resume_after_sigkill(tmp_path, warm):
    root = tmp_path / "res"
    cmd = [*NHSTAB_RUN, "-m", "hydra/sweeper=per_job", "ic=random_box", "ic.seed=range(6)",
           "sim.horizon=0.5", *_store_args(tmp_path)]  # the per-job path's (batched: its tests)
    kill_then_resume(cmd, tmp_path, root, n_runs=6, kill_at=2, timeout=240)


@pytest.mark.slow
def test_ctrl_c_then_resume(tmp_path, warm):
    """Ctrl-C (SIGINT to the process group) mid-sweep: exit 130, one line, nothing held."""
    import signal

    root = tmp_path / "res"
    cmd = [*NHSTAB_RUN, "-m", "hydra/sweeper=per_job", "ic=random_box", "ic.seed=range(8)",
           "sim.horizon=0.5", *_store_args(tmp_path)]  # the per-job path's (batched: its tests)
    kill_then_resume(cmd, tmp_path, root, n_runs=8, kill_at=2, timeout=240, sig=signal.SIGINT)
    store = Store(root)
    assert sorted(store.sweep_meta(s)["state"] for s in store.sweeps().sweep_id) == [
        "finished", "interrupted"]


@pytest.mark.slow
def test_sweep_console_on_a_terminal(tmp_path, warm):
    """On a terminal a per-job sweep shows its progress bar and the summary, not two log lines
    per job (they are console DEBUG; each job's log file keeps its line); with
    hydra.verbose=nhstab.job the lines are shown, each on its own line above the bar."""
    import re

    cmd = [*NHSTAB_RUN, "-m", "hydra/sweeper=per_job", "ic=random_box", "ic.seed=range(3)",
           "sim.horizon=0.2", *_store_args(tmp_path)]
    code, screen = run_on_terminal(cmd, tmp_path)
    assert code == 0, screen
    pieces = re.split(r"[\r\n]+", screen)
    assert any(re.match(r"sweep: 100%\|.*\| 3/3 ", p) for p in pieces), screen
    assert "ran (ok)" not in screen and "#0 :" not in screen
    assert "3 ok, 0 diverged, 0 left_domain, 0 failed, 0 skipped" in screen
    logs = sorted((tmp_path / "multirun").glob("*/app.log"))
    assert len(logs) == 3 and all(re.search(r"\[nhstab\.job\]\[INFO\] - run [0-9a-f]{16}: "
                                            r"ran \(ok\)", p.read_text()) for p in logs)

    code, screen = run_on_terminal([*cmd, "store.rerun=true", "hydra.verbose=nhstab.job"],
                                   tmp_path)
    assert code == 0, screen
    pieces = [p for p in re.split(r"[\r\n]+", screen) if p.strip()]
    lines = [p for p in pieces if "[nhstab.job]" in p or "[HYDRA]" in p]
    assert sum("ran (ok)" in p for p in lines) == 3, screen
    assert sum(re.search(r"\[HYDRA\] \t#\d : ", p) is not None for p in lines) == 3, screen
    for p in lines:  # each starts a line of its own: nothing of the bar before or after it
        assert p.startswith("[") and "%|" not in p and "run/s" not in p, repr(p)


@pytest.mark.slow
def test_concurrent_sweeps_run_each_run_once(tmp_path, warm):
    root = tmp_path / "res"
    common = ["sim.horizon=0.5", f"store.root={root}"]
    a = [*NHSTAB_RUN, "-m", "ic=random_box", "ic.seed=range(0,4)", *common,
         f"hydra.sweep.dir={tmp_path / 'ma'}"]
    b = [*NHSTAB_RUN, "-m", "ic=random_box", "ic.seed=range(2,6)", *common,
         f"hydra.sweep.dir={tmp_path / 'mb'}"]
    pa, pb = start(a, tmp_path), start(b, tmp_path)
    ra, rb = finish(pa), finish(pb)
    assert ra.returncode == 0 and rb.returncode == 0, (ra.stdout, ra.stderr, rb.stdout, rb.stderr)
    ids = Counter(raw_record_ids(root))
    assert len(ids) == 6 and set(ids.values()) == {1}, ids
    store = Store(root)
    assert store.verify() == []
    for sid in store.sweeps().sweep_id:
        assert len(store.sweep_run_ids(sid)) == 4
        assert set(store.stored_status(store.sweep_run_ids(sid)).values()) == {"ok"}


@pytest.mark.slow
@pytest.mark.parametrize(("launcher", "n"), [("joblib", 3), ("submitit_local", 2)])
def test_launchers_write_into_one_store(tmp_path, warm, launcher, n):
    need_extra(f"hydra_plugins.hydra_{launcher.split('_')[0]}_launcher", "cluster")
    root = tmp_path / "res"
    extra = ["hydra.launcher.n_jobs=2"] if launcher == "joblib" else [
        "hydra.launcher.timeout_min=10"]
    cmd = [*NHSTAB_RUN, "-m", f"hydra/launcher={launcher}", *extra, "ic=random_box",
           f"ic.seed=range({n})", "sim.horizon=0.1", *_store_args(tmp_path)]
    t0 = time.time()
    proc = start(cmd, tmp_path)
    res = finish(proc)
    out = res.stdout
    assert res.returncode == 0, out + res.stderr
    assert f"{n} ok, 0 diverged, 0 left_domain, 0 failed, 0 skipped" in out
    runs = Store(root).load_runs()
    assert len(runs) == n
    # every run was written by a worker process, not by nhstab-run itself
    assert proc.pid not in set(runs["pid"])
    print(f"{launcher}: {n} jobs end to end in {time.time() - t0:.1f} s")


@pytest.mark.slow
def test_console_script_exit_code_on_bad_input(tmp_path):
    bad = run([*NHSTAB_RUN, "case=asmc_fl_1", "controller.k1=-1", *_store_args(tmp_path)],
              tmp_path)
    assert bad.returncode == 2 and "asmc.k1 must be > 0, got -1.0" in bad.stderr
    assert "Traceback" not in bad.stderr
    assert not (tmp_path / "res").exists()
