"""hydra/sweeper=batched: same sweep syntax and guarantees as the per-job path (issue 6)."""

from __future__ import annotations

import os
from collections import Counter

import numpy as np
import pandas as pd
import pytest
from runner_util import NHSTAB_RUN, kill_then_resume, need_extra, raw_record_ids

from nhstab.store import Store
from runner.app import run_cli
from runner.expand import depends as _depends
from runner.expand import set_path as _set_path


def _args(tmp_path, name="res"):
    return [f"store.root={tmp_path / name}", f"hydra.run.dir={tmp_path / 'out'}",
            f"hydra.sweep.dir={tmp_path / ('multirun-' + name)}"]


SWEEP = ["plant=free_link", "controller=asmc", "fidelity=thesis,chained", "ic=random_box",
         "controller.k1=0.5,1.3", "ic.seed=range(3)", "sim.horizon=0.5"]


def _runs(root) -> pd.DataFrame:
    return Store(root).load_runs().sort_values("run_id").reset_index(drop=True)


def test_results_identical_to_the_per_job_path(tmp_path, capsys):
    assert run_cli(["-m", *SWEEP, *_args(tmp_path, "basic")]) == 0
    assert run_cli(["-m", "hydra/sweeper=batched", *SWEEP, *_args(tmp_path, "batched")]) == 0
    out = capsys.readouterr().out
    assert "12 ok, 0 diverged, 0 left_domain, 0 failed, 0 skipped" in out
    a, b = _runs(tmp_path / "basic"), _runs(tmp_path / "batched")
    assert len(a) == 12 and list(a.run_id) == list(b.run_id)
    for col in ("settling_s", "final_norm", "iae", "energy", "chattering_tv_v2", "peak_v2"):
        np.testing.assert_array_equal(a[col].to_numpy(), b[col].to_numpy(), err_msg=col)
    assert list(a.fidelity) == list(b.fidelity) and list(a.k1) == list(b.k1)
    ta = Store(tmp_path / "basic").load_trajectory(a.run_id[5])
    tb = Store(tmp_path / "batched").load_trajectory(a.run_id[5])
    pd.testing.assert_frame_equal(ta.reset_index(drop=True), tb.reset_index(drop=True))
    # a batched re-run of the same sweep finds everything stored
    assert run_cli(["-m", "hydra/sweeper=batched", *SWEEP, *_args(tmp_path, "batched")]) == 0
    out = capsys.readouterr().out
    assert "12 already stored (skipped), 0 to run" in out
    assert "0 ok, 0 diverged, 0 left_domain, 0 failed, 12 skipped" in out
    assert Counter(raw_record_ids(tmp_path / "batched")) == Counter(set(a.run_id))


def test_dry_run_counts_without_running(tmp_path, capsys):
    args = ["-m", "hydra/sweeper=batched", "controller=asmc", "plant=free_link",
            "ic=random_box", "ic.seed=range(4)", "sim.horizon=0.2", *_args(tmp_path)]
    assert run_cli(args[:-3] + ["ic.seed=range(2)"] + args[-3:]) == 0
    capsys.readouterr()
    assert run_cli([*args, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "dry run: nothing was run (4 runs in the sweep, 2 stored, 2 would run)" in out
    assert len(Store(tmp_path / "res").load_runs()) == 2


def test_failure_and_divergence_isolated_within_a_batch(tmp_path, capsys):
    args = ["-m", "hydra/sweeper=batched", "plant=free_link", "controller=asmc",
            "plant.m=1,-1,2", "sim.divergence_bound=1e6,0.01", "sim.horizon=0.2",
            *_args(tmp_path)]
    assert run_cli(args) == 1
    out = capsys.readouterr().out
    assert "2 ok, 2 diverged, 0 left_domain, 2 failed, 0 skipped" in out
    assert "plant parameter m must be a finite number > 0, got -1.0" in out
    runs = Store(tmp_path / "res").load_runs()
    assert Counter(runs.status) == {"ok": 2, "diverged": 2, "failed": 2}
    assert set(runs[runs.status == "failed"].plant_m) == {-1.0}
    assert set(runs[runs.status == "diverged"].sim_divergence_bound) == {0.01}


@pytest.mark.parametrize(("override", "words"), [
    ("+controller.kk=1,2", "unknown key(s) kk"),
    ("controller.kx=1,2", "controller.kx"),
    ("controller.k1=1,abc", "controller.k1 = 'abc'"),
    # a sweep over nothing is refused (it was one job with every override dropped, or, for
    # an empty glob, an IndexError traceback)
    ("controller.k1=range(0)", "controller.k1=range(0): the sweep selects no value"),
    ("controller=glob(zzz*)", "controller=glob(zzz*): the sweep selects no value"),
])
def test_bad_swept_value_refuses_the_sweep_before_any_run(tmp_path, capsys, override, words):
    args = ["-m", "hydra/sweeper=batched", "plant=free_link", "controller=asmc", override,
            "sim.horizon=0.2", *_args(tmp_path)]
    assert run_cli(args) == 2
    captured = capsys.readouterr()
    assert words in captured.out + captured.err
    assert not (tmp_path / "res" / "segments").exists() or not raw_record_ids(tmp_path / "res")


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_ctrl_c_then_resume(tmp_path, workers):
    """Ctrl-C to the process group (this process and its local workers): exit 130, one line
    on stderr (no worker traceback), no claim held, and the same command resumes."""
    import signal

    root = tmp_path / "res"
    cmd = [*NHSTAB_RUN, "-m", "hydra/sweeper=batched", "hydra.sweeper.max_batch_size=4",
           f"hydra.sweeper.workers={workers}", "plant=free_link", "controller=asmc",
           "ic=random_box", "ic.seed=range(120)", "sim.horizon=2", *_args(tmp_path)]
    kill_then_resume(cmd, tmp_path, root, n_runs=120, kill_at=8, timeout=300,
                     sig=signal.SIGINT)


@pytest.mark.slow
def test_resume_after_sigkill_with_hundreds_of_jobs(tmp_path):
    root = tmp_path / "res"
    cmd = [*NHSTAB_RUN, "-m", "hydra/sweeper=batched", "hydra.sweeper.max_batch_size=50",
           "plant=free_link", "controller=asmc_bf", "disturbance=thesis", "ic=random_box",
           "ic.seed=range(300)", "sim.horizon=4", "sim.store_trajectory=false",
           *_args(tmp_path)]
    kill_then_resume(cmd, tmp_path, root, n_runs=300, kill_at=50, timeout=300)


@pytest.mark.slow
def test_local_worker_processes(tmp_path, capsys):
    args = ["-m", "hydra/sweeper=batched", "hydra.sweeper.workers=2",
            "hydra.sweeper.max_batch_size=3", "plant=free_link", "controller=asmc",
            "ic=random_box", "ic.seed=range(6)", "sim.horizon=0.2", *_args(tmp_path)]
    assert run_cli(args) == 0
    assert "6 ok" in capsys.readouterr().out
    assert len(Counter(raw_record_ids(tmp_path / "res"))) == 6


@pytest.mark.slow
def test_submitit_local_executor(tmp_path, capsys):
    """Needs the cluster extra (submitit). The chunks are one submitit batch (an array job on
    SLURM, tests/test_slurm.py), collected as they finish."""
    need_extra("submitit", "cluster")
    args = ["-m", "hydra/sweeper=batched", "hydra.sweeper.executor=submitit",
            "hydra.sweeper.max_batch_size=2", "plant=free_link", "controller=asmc",
            "ic=random_box", "ic.seed=range(4)", "sim.horizon=0.2", *_args(tmp_path)]
    assert run_cli(args) == 0
    out = capsys.readouterr().out
    assert "4 ok" in out and "2 chunk(s) submitted as one array job" in out
    segs = [p for p in (tmp_path / "res" / "segments").iterdir() if not p.name.startswith(".")]
    assert len(segs) >= 2  # one segment per submitit job


def test_plain_dict_helpers():
    d = {"a": {"b": 1}}
    _set_path(d, "a.b", 2)
    _set_path(d, "x.y", 3)
    assert d == {"a": {"b": 2}, "x": {"y": 3}}
    assert _depends("sim.dt", {"sim.dt"}) and _depends("sim", {"sim.dt"})
    assert _depends("sim.dt.x", {"sim.dt"}) and not _depends("sim.d", {"sim.dt"})


@pytest.mark.slow
def test_end_of_sweep_wait_ends_after_the_sweeps_own_lease(tmp_path, capsys):
    """The runs of a sweep that another host holds are waited for, at the end, only until
    that host's claims expire by the sweep's ``store.lease`` (here 8 s), not the default 600 s
    (found on the SLURM cluster, issue 14: a scancelled job's runs kept the submitter waiting
    for store.wait_timeout); they are then counted missing and a re-run runs them."""
    import json
    import threading
    import time

    sweep = ["-m", "hydra/sweeper=batched", "plant=free_link", "controller=asmc",
             "ic=random_box", "ic.seed=range(2)", "sim.horizon=0.2", "store.lease=8",
             "store.wait_timeout=60"]
    assert run_cli([*sweep, *_args(tmp_path, "probe")]) == 0
    ids = sorted(_runs(tmp_path / "probe").run_id)
    root = tmp_path / "res"
    claims = root / "claims"
    claims.mkdir(parents=True)
    for rid in ids:  # a worker on another host holds both runs ...
        (claims / f"{rid}.claim").write_text(json.dumps(
            {"host": "dead-node", "pid": 4242, "time": time.time(), "token": "0123abcd"}))
    started = []

    def heartbeat():  # ... alive until the sweep starts running (its manifest is written),
        while not list((root / "sweeps").glob("*.json")):  # then it dies
            for rid in ids:
                os.utime(claims / f"{rid}.claim")
            time.sleep(0.25)
        started.append(time.monotonic())

    beat = threading.Thread(target=heartbeat, daemon=True)
    beat.start()
    capsys.readouterr()
    try:
        assert run_cli([*sweep, *_args(tmp_path)]) == 1
    finally:
        beat.join(timeout=5)
    waited = time.monotonic() - started[0]
    out = "".join(capsys.readouterr())
    assert "waiting for 2 run(s) of this sweep that another process is running (host " \
           "dead-node pid 4242" in out, out
    assert "gave up waiting" not in out and "2 missing" in out, out
    assert waited < 50, f"waited {waited:.0f} s for claims with an 8 s lease"
    assert run_cli([*sweep, *_args(tmp_path)]) == 0
    assert "2 ok, 0 diverged, 0 left_domain, 0 failed, 0 skipped" in capsys.readouterr().out
    assert sorted(_runs(root).run_id) == ids


@pytest.mark.parametrize("sweeper", ["batched", "per_job"])
def test_a_sweep_states_its_trajectory_bytes_and_warns_past_the_setting(tmp_path, capsys,
                                                                        sweeper):
    """Before it runs, a sweep says how many bytes of trajectory values it will hand the
    store (rows x columns x bytes per value: the stored runs' own shapes, float32 channels at
    4 bytes) and warns past store.warn_trajectory_bytes (issue 25); a bad setting is one line."""
    from runner.sweep import _size

    args = ["-m", f"hydra/sweeper={sweeper}", "controller=asmc", "plant=free_link",
            "ic=random_box", "ic.seed=range(2)", "sim.horizon=0.2",
            "sim.trajectory_dtype=float64,float32", *_args(tmp_path)]
    assert run_cli([*args, "store.warn_trajectory_bytes=1000"]) == 0
    got = capsys.readouterr()
    store = Store(tmp_path / "res")
    total = 0
    for rid in store.load_runs().run_id:
        df = store.load_trajectory(rid).drop(columns="run_id")
        total += sum(len(df) * df[c].dtype.itemsize for c in df.columns)
    assert (f"trajectories: 4 run(s) to write, at most {_size(total)} of values before "
            "compression") in got.out
    assert (f"nhstab-run: warning: this sweep's trajectories ({_size(total)} before "
            "compression) exceed store.warn_trajectory_bytes = 1000") in got.err
    assert run_cli([*args[:-3], "ic.seed=range(3)", *args[-3:]]) == 0  # default: 1e9
    got = capsys.readouterr()
    assert "trajectories: 2 run(s) to write" in got.out and "warning" not in got.err
    assert run_cli([*args, "store.warn_trajectory_bytes=-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "store.warn_trajectory_bytes = -1.0: expected a number" in err[0]


@pytest.mark.parametrize("sweeper", ["batched", "per_job"])
def test_a_sweeps_summary_names_its_fidelity(tmp_path, capsys, sweeper):
    """"asmc 4/4 ok" reads as real stabilization unless the line says the fidelity; at thesis
    that the virtual input w is applied (issue 25), as a single run's line does."""
    base = ["-m", f"hydra/sweeper={sweeper}", "controller=asmc", "plant=free_link",
            "ic=random_box", "ic.seed=range(2)", "sim.horizon=0.2", *_args(tmp_path)]
    assert run_cli([*base, "fidelity=thesis"]) == 0
    assert "0 skipped (already stored); at fidelity thesis (the virtual input w applied)\n" \
        in capsys.readouterr().out
    assert run_cli([*base, "fidelity=chained,thesis"]) == 0
    assert ("2 ok, 0 diverged, 0 left_domain, 0 failed, 2 skipped (already stored); at "
            "fidelities chained, thesis (at thesis the virtual input w applied)\n"
            ) in capsys.readouterr().out
    assert run_cli([*base, "fidelity=physical"]) == 0
    assert "(already stored); at fidelity physical\n" in capsys.readouterr().out


def test_the_batched_sweeper_is_the_default_and_per_job_one_override_away(tmp_path, capsys):
    """nhstab-run -m runs batched (no job directories; issue 25);
    hydra/sweeper=per_job makes one Hydra job (directory) per run."""
    sweep = ["-m", "controller=asmc", "plant=free_link", "ic=random_box", "sim.horizon=0.2",
             f"store.root={tmp_path / 'res'}"]
    assert run_cli([*sweep, "ic.seed=range(2)", f"hydra.sweep.dir={tmp_path / 'a'}"]) == 0
    out = capsys.readouterr().out
    assert "2 ok, 0 diverged" in out and not (tmp_path / "a").exists()
    assert run_cli([*sweep, "ic.seed=range(3)", "hydra/sweeper=per_job",
                    f"hydra.sweep.dir={tmp_path / 'b'}"]) == 0
    assert "1 ok, 0 diverged, 0 left_domain, 0 failed, 2 skipped" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "b").iterdir() if p.is_dir()) == ["2"]


def test_a_hydra_launcher_under_an_explicit_batched_sweeper_is_one_line(tmp_path, capsys):
    """A Hydra launcher under an explicit batched sweeper is one line saying to add
    hydra/sweeper=per_job (the launcher must be installed to get this far)."""
    need_extra("hydra_plugins.hydra_joblib_launcher", "cluster")
    sweep = ["-m", "controller=asmc", "plant=free_link", "ic=random_box", "sim.horizon=0.2",
             f"store.root={tmp_path / 'res'}"]
    assert run_cli([*sweep, "ic.seed=range(2)", "hydra/sweeper=batched",
                    "hydra/launcher=joblib"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nhstab-run: error: hydra/launcher=joblib: the "
                                               "batched sweeper dispatches its own batches")
    assert err[0].endswith("add hydra/sweeper=per_job to launch one Hydra job per run through it")


def test_a_hydra_launcher_on_the_command_line_picks_the_per_job_sweeper(tmp_path, capsys):
    need_extra("hydra_plugins.hydra_joblib_launcher", "cluster")
    assert run_cli(["-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "controller=asmc",
                    "plant=free_link", "ic=random_box", "ic.seed=range(2)", "sim.horizon=0.2",
                    f"store.root={tmp_path / 'res'}", f"hydra.sweep.dir={tmp_path / 'j'}"]) == 0
    assert "2 ok, 0 diverged" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "j").iterdir() if p.is_dir()) == ["0", "1"]
