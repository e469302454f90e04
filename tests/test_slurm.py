"""The batched sweeper on a real SLURM cluster (issue 14; docs/cluster.md, "The CI cluster").

`.ci/slurm-up` starts a one-node cluster on the machine (slurmctld, slurmd, and slurmdbd with
MariaDB, so that ``sacct`` and hence submitit see a cancelled job's state) and `.ci/run` sets
``NHSTAB_TEST_SLURM=1`` after it came up. Without the variable (a developer's machine with no
SLURM) the test is skipped; with it, a cluster that does not answer fails the test.

The sweep runs with ``hydra.sweeper.executor=submitit hydra.sweeper.submitit.cluster=slurm``,
every job exporting its own store host name ``NHSTAB_HOST=slurm-<array>-<task>`` (submitit's
``setup``, ``hydra.sweeper.submitit.slurm_setup``) and the submitter another one, so that every
claim is judged by its lease (the cross-host path), never by the dead-pid shortcut of
processes that share a host name.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from runner_util import NHSTAB_RUN, assert_stored_once, env, need_extra, raw_record_ids, wait_for

#: set by .ci/run once .ci/slurm-up has started the cluster
SLURM_ENV = "NHSTAB_TEST_SLURM"
#: the store's lease in this test, seconds: a cancelled job's claims expire this long after
#: its heartbeat stopped (every lease / 4 s while it ran)
LEASE = 8
SUBMITTER = "nhstab-submitter"

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not os.environ.get(SLURM_ENV),
                       reason=f"{SLURM_ENV} is not set: no SLURM cluster here (.ci/slurm-up "
                              "starts one as root; .ci/run sets it)"),
]


def _slurm(*args: str, timeout: float = 60) -> str:
    """A SLURM command's output; fails the test (never skips) if it does not work."""
    need_extra("submitit", "cluster")
    if shutil.which(args[0]) is None:
        pytest.fail(f"{SLURM_ENV} is set but {args[0]} is not installed: run .ci/slurm-up")
    p = subprocess.run(args, capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        pytest.fail(f"{SLURM_ENV} is set but `{' '.join(args)}` failed "
                    f"(exit {p.returncode}): {p.stderr.strip()}; run .ci/slurm-up")
    return p.stdout


def _holder_hosts(root: Path) -> set[str]:
    """The host names in every claim and lease file present now."""
    out = set()
    for p in [*(root / "claims").glob("*.claim"), *(root / "claims").glob("*.lease")]:
        if p.name.startswith("."):
            continue  # a temporary name (pathlib's glob matches hidden files)
        try:
            out.add(str(json.loads(p.read_text())["host"]))
        except (OSError, ValueError, KeyError):
            pass
    return out


def _claim_hosts(root: Path) -> dict[str, str]:
    """run id -> the host name in its claim file, for every claim held now."""
    out = {}
    for p in (root / "claims").glob("*.claim"):
        if p.name.startswith("."):  # a claim being released, renamed aside (hidden), not held
            continue
        try:
            out[p.stem] = str(json.loads(p.read_text())["host"])
        except (OSError, ValueError, KeyError):
            pass  # released (or being written) while we looked
    return out


def _short_and_long(tmp_path: Path, root: Path) -> list[str]:
    """The overrides of the sweeps of short (0.2 s) and long (100,000 s: seconds of kernel)
    runs into ``root``, with this test's lease (``sim.horizon=0.2,100000`` goes before the
    seeds: the batched sweeper's chunks follow the sweep's order, a pair of each)."""
    return ["plant=free_link", "controller=asmc", "ic=random_box",
            "sim.store_trajectory=false", f"store.lease={LEASE}", "store.wait_timeout=300",
            f"store.root={root}", f"hydra.run.dir={tmp_path / 'out'}",
            f"hydra.sweep.dir={tmp_path / 'multirun'}"]


def _batched_on_slurm(batch: int, *overrides: str) -> list[str]:
    """The command of a batched sweep on SLURM, ``batch`` runs per array task, each task under
    its own store host name ``slurm-<array>-<task>``."""
    return [*NHSTAB_RUN, "-m", "hydra/sweeper=batched", "hydra.sweeper.executor=submitit",
            "hydra.sweeper.submitit.cluster=slurm", f"hydra.sweeper.max_batch_size={batch}",
            "hydra.sweeper.submitit.timeout_min=10",
            'hydra.sweeper.submitit.slurm_setup=["export NHSTAB_HOST=slurm-'
            '$SLURM_ARRAY_JOB_ID-$SLURM_ARRAY_TASK_ID"]', *overrides]


def _cancel_the_holder(cmd, cwd: Path, root: Path, log: Path, sub_env: dict, stored: int,
                       held: int) -> tuple[int, str]:
    """Run the sweep ``cmd``; once ``stored`` runs are stored and one SLURM job (host name
    ``slurm-<job id>``) holds ``held`` claims, ``scancel`` it in the middle of its batch and
    check that it releases its claims and its heartbeat's lease itself (SIGTERM, mid-kernel)
    before SLURM's SIGKILL (KillWait=2 s), well within their lease. Returns (the sweep's exit
    code, the cancelled job's host name)."""
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=fh, stderr=subprocess.STDOUT,
                                text=True, env=sub_env, start_new_session=True)
    try:
        def waiting() -> dict[str, str]:  # claims on runs not stored (a job that has stored
            done = set(raw_record_ids(root))  # its runs may not have released them yet)
            return {r: h for r, h in _claim_hosts(root).items() if r not in done}

        wait_for(lambda: len(raw_record_ids(root)) >= stored and len(waiting()) == held
                 if (root / "segments").exists() else False,
                 timeout=240, what=f"{stored} run(s) stored and {held} claim(s) of one job")
        hosts = set(waiting().values())
        assert len(hosts) == 1 and next(iter(hosts)).startswith("slurm-"), hosts
        host = hosts.pop()
        assert host != SUBMITTER
        _slurm("scancel", host.removeprefix("slurm-").replace("-", "_"))  # an array task: a_t
        cancelled = time.monotonic()
        wait_for(lambda: host not in _holder_hosts(root), timeout=LEASE - 2,
                 what="the cancelled job's claims released", interval=0.1)
        assert time.monotonic() - cancelled < LEASE
        return proc.wait(timeout=300), host
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()


def test_batched_sweep_on_slurm_survives_scancel(tmp_path):
    states = _slurm("sinfo", "-h", "-o", "%t").split()
    assert any(s in ("idle", "mix", "alloc") for s in states), f"no usable node: {states}"
    root = tmp_path / "res"
    # four runs in two jobs of two: the short pair (horizon 0.2 s) and the long pair, whose
    # 100,000 s horizon (10^8 RK4 steps, ~10 s at the kernel's ~100 ns per step) keeps its job
    # simulating long enough to scancel it there (3,000 s was enough only while the kernel
    # was 5x slower: CI then saw the long job finish before the cancel)
    cmd = _batched_on_slurm(2, "sim.horizon=0.2,100000", "ic.seed=range(2)",
                            *_short_and_long(tmp_path, root))
    sub_env = dict(env(), NHSTAB_HOST=SUBMITTER)

    log1 = tmp_path / "sweep1.log"
    # the short job has stored its pair and the long job holds claims on the other two
    code, host = _cancel_the_holder(cmd, tmp_path, root, log1, sub_env, stored=2, held=2)
    job_id = host.removeprefix("slurm-").replace("-", "_")  # the array task's id
    out1 = log1.read_text()
    assert len(raw_record_ids(root)) == 2, "the cancelled job's runs were stored: it finished " \
                                           "before it could be cancelled\n" + out1
    # submitit read the job's fate from the accounting (sacct); the submitter, another host
    # name, found the cancelled job's claims released and counted the two runs missing
    acct = _slurm("sacct", "-n", "-X", "-P", "-j", job_id, "-o", "State").split()
    assert acct and acct[0].startswith("CANCELLED"), acct
    assert code == 1, out1
    assert f"submitit job {job_id} failed" in out1 and "CANCELLED" in out1, out1
    assert "gave up waiting" not in out1, out1
    assert "2 ok, 0 diverged, 0 left_domain, 0 failed, 0 skipped (already stored), 2 missing" \
        in out1, out1

    # the same command again: the stored pair is skipped, a new job (another host name) runs
    # the rest
    rerun = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, env=sub_env,
                           timeout=600)
    out2 = rerun.stdout + rerun.stderr
    assert rerun.returncode == 0, out2
    assert "2 already stored (skipped), 2 to run" in out2, out2
    assert "2 ok, 0 diverged, 0 left_domain, 0 failed, 2 skipped (already stored)" in out2, out2

    runs = assert_stored_once(root, 4)
    assert sorted(runs.sim_horizon) == [0.2, 0.2, 100000.0, 100000.0]
    # every segment was written by a SLURM job under its own host name, the cancelled one's by
    # none (segment names carry the writer's host name)
    writers = {s.split("_")[1] for s in runs.segment}
    assert all(w.startswith("slurm-") for w in writers) and host not in writers, writers
    assert len(writers) == 2, writers


def test_batched_sweep_on_slurm_submits_one_array_job(tmp_path):
    """The batched sweeper's chunks go to SLURM as one array job (submitit's
    ``executor.batch()``, one sbatch), a task per chunk, collected as they finish: ``sacct``
    shows one array whose tasks all completed, and every run is stored once."""
    _slurm("sinfo", "-h")
    root = tmp_path / "res"
    cmd = [*NHSTAB_RUN, "-m", "hydra/sweeper=batched", "hydra.sweeper.executor=submitit",
           "hydra.sweeper.submitit.cluster=slurm", "hydra.sweeper.max_batch_size=1",
           "hydra.sweeper.submitit.timeout_min=10", "plant=free_link", "controller=asmc",
           "ic=random_box", "ic.seed=range(3)", "sim.horizon=0.2", f"store.root={root}",
           f"hydra.run.dir={tmp_path / 'out'}", f"hydra.sweep.dir={tmp_path / 'multirun'}"]
    p = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, env=env(),
                       timeout=600)
    out = p.stdout + p.stderr
    assert p.returncode == 0, out
    assert "3 ok, 0 diverged, 0 left_domain, 0 failed, 0 skipped" in p.stdout, out
    (array,) = re.findall(r"3 chunk\(s\) submitted as one array job (\d+) \(submitit, slurm\)",
                          p.stdout)
    tasks = dict(line.split("|") for line in
                 _slurm("sacct", "-n", "-X", "-P", "-j", array, "-o", "JobID,State").split())
    assert tasks == {f"{array}_{i}": "COMPLETED" for i in range(3)}, tasks
    assert_stored_once(root, 3)


def test_submitit_slurm_launcher_task_cancelled_releases_its_claim(tmp_path):
    """The per-job path (``hydra/launcher=submitit_slurm``) under ``scancel``: the cancelled
    task (SIGTERM mid-kernel) releases its claim itself, the sweep counts its run missing
    (exit 1), and the same command runs it (issue 24)."""
    _slurm("sinfo", "-h")
    root = tmp_path / "res"
    cmd = [*NHSTAB_RUN, "-m", "hydra/launcher=submitit_slurm", "hydra.launcher.timeout_min=10",
           'hydra.launcher.setup=["export NHSTAB_HOST=slurm-$SLURM_JOB_ID"]',
           "sim.horizon=0.2,100000", "ic.seed=range(1)", *_short_and_long(tmp_path, root)]
    sub_env = dict(env(), NHSTAB_HOST=SUBMITTER)
    log = tmp_path / "sweep.log"
    code, _ = _cancel_the_holder(cmd, tmp_path, root, log, sub_env, stored=1, held=1)
    out = log.read_text()
    assert code == 1 and len(raw_record_ids(root)) == 1, out
    again = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, env=sub_env,
                           timeout=600)
    assert again.returncode == 0, again.stdout + again.stderr
    assert_stored_once(root, 2)


def test_submitit_slurm_launcher_runs_a_sweep_as_one_array(tmp_path):
    """The per-job path on the cluster (``hydra/launcher=submitit_slurm``, docs/cluster.md
    "SLURM"): one SLURM array, a task per run, every run stored once; a re-run skips them."""
    _slurm("sinfo", "-h")
    root = tmp_path / "res"
    cmd = [*NHSTAB_RUN, "-m", "hydra/launcher=submitit_slurm", "hydra.launcher.timeout_min=10",
           "plant=free_link", "controller=asmc", "ic=random_box", "ic.seed=range(3)",
           "sim.horizon=0.2", f"store.root={root}", f"hydra.run.dir={tmp_path / 'out'}",
           f"hydra.sweep.dir={tmp_path / 'multirun'}"]
    first = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, env=env(),
                           timeout=600)
    assert first.returncode == 0, first.stdout + first.stderr
    assert "3 ok, 0 diverged, 0 left_domain, 0 failed, 0 skipped" in first.stdout, first.stdout
    (array,) = [p.name for p in (tmp_path / "multirun" / ".submitit").iterdir()
                if p.name.isdigit()]
    want = {f"{array}_{i}": "COMPLETED" for i in range(3)}

    def tasks() -> dict:
        return dict(line.split("|") for line in
                    _slurm("sacct", "-n", "-X", "-P", "-j", array, "-o", "JobID,State").split())
    # a task's result is read before its process has exited: the accounting may say RUNNING
    # for a moment (seen at load 18)
    wait_for(lambda: tasks() == want or "RUNNING" not in tasks().values(), timeout=60,
             what="the array's tasks to end in the accounting", interval=0.5)
    assert tasks() == want, tasks()
    again = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, env=env(),
                           timeout=600)
    assert again.returncode == 0 and "3 already stored (skipped), 0 to run" in again.stdout, \
        again.stdout + again.stderr
    assert_stored_once(root, 3)


def test_the_documented_gc_commands_never_free_a_live_slurm_jobs_claims(tmp_path, capsys,
                                                                        monkeypatch):
    """docs/cluster.md's gc examples, run again and again from the submitting host while a
    batched sweep's array tasks simulate on SLURM (each task its own host name, so every claim
    is judged by its heartbeat, never by a pid): ``--release-older-than 120``,
    ``--release-host`` of another host, ``--release-host`` of the very task that holds the
    claims, and ``--release-older-than 1``, each after the claim and lease files were stamped
    two hours old (``touch -d '2 hours ago'``: the age the mtime alone would give). None frees
    a live task's claim: a claim of this host on the held runs gets only runs that are
    already stored, and at the end every run is stored once and the sweep exits 0 (issue 24:
    ``--release-older-than 120`` 122 s into a sweep freed its claims, and a second sweep ran
    the same runs again)."""
    from nhstab.store import Store
    from nhstab.store._fs import HOST_ENV
    from runner import cli

    _slurm("sinfo", "-h")
    root = tmp_path / "res"
    # three tasks of one long run each (100,000 s horizon, seconds of kernel), two at once on
    # the CI node's two CPUs: claims are held for a while, and held by more than one task
    cmd = _batched_on_slurm(1, "sim.horizon=100000", "ic.seed=range(3)",
                            *_short_and_long(tmp_path, root))
    monkeypatch.setenv(HOST_ENV, SUBMITTER)  # gc and the probing claim: the submitter's name
    log = tmp_path / "sweep.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=fh, stderr=subprocess.STDOUT,
                                text=True, env=dict(env(), NHSTAB_HOST=SUBMITTER),
                                start_new_session=True)
    rounds = 0  # gc rounds that met claims of live tasks
    try:
        while proc.poll() is None:
            stored = set(raw_record_ids(root)) if (root / "segments").exists() else set()
            held = {r: h for r, h in _claim_hosts(root).items() if r not in stored}
            if not held:
                time.sleep(0.2)
                continue
            now = time.time()
            for p in (root / "claims").iterdir():  # two hours old by their mtime
                try:
                    os.utime(p, (now - 7200, now - 7200))
                except FileNotFoundError:
                    pass  # released meanwhile
            for extra in (["--release-older-than", "120"], ["--release-host", "node042"],
                          *(["--release-host", h] for h in sorted(set(held.values()))),
                          ["--release-older-than", "1"]):
                assert cli.run(["runs", "gc", "--store", str(root), *extra]) == 0
                out = capsys.readouterr().out
                assert "claims removed 0" in out, (extra, held, out)
            # a claim gc had freed would be the submitter's to take (and to run twice)
            with Store(root).claim(sorted(held)) as mine:
                taken = list(mine)
            twice = set(taken) - set(raw_record_ids(root))
            assert not twice, f"claims of live tasks were free after gc: {twice} ({held})"
            rounds += 1
            time.sleep(0.5)  # two cores shared with the tasks
        code = proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()
    out = log.read_text()
    assert code == 0, out
    assert "3 ok, 0 diverged, 0 left_domain, 0 failed, 0 skipped" in out, out
    assert rounds >= 2, f"only {rounds} gc round(s) met a live task's claims\n{out}"
    assert_stored_once(root, 3)
