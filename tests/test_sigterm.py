"""SIGTERM — what SLURM sends on ``scancel``, a time limit or preemption, and ``kill`` by
default — is handled as Ctrl-C is (issue 24): the claims of the runs cut short are released,
one line says what is stored, the command exits 143, and the same command resumes. Also in
the middle of a batch's kernel: it runs in a thread, so the signal is taken at once, not when
the batch is over (past SLURM's SIGKILL). On CI's SLURM: tests/test_slurm.py."""

from __future__ import annotations

import os
import signal
import time

import pytest
from runner_util import NHSTAB, NHSTAB_RUN, assert_stored_once, kill_then_resume, run, start

pytestmark = pytest.mark.slow


def _args(tmp_path):
    return [f"store.root={tmp_path / 'res'}", f"hydra.run.dir={tmp_path / 'out'}",
            f"hydra.sweep.dir={tmp_path / 'multirun'}"]


def test_sigterm_per_job_sweep_then_resume(tmp_path):
    cmd = [*NHSTAB_RUN, "-m", "hydra/sweeper=per_job", "ic=random_box", "ic.seed=range(8)",
           "sim.horizon=0.5", *_args(tmp_path)]
    kill_then_resume(cmd, tmp_path, tmp_path / "res", n_runs=8, kill_at=2, timeout=240,
                     sig=signal.SIGTERM)


def test_sigterm_batched_sweep_then_resume(tmp_path):
    cmd = [*NHSTAB_RUN, "-m", "hydra/sweeper=batched", "hydra.sweeper.max_batch_size=4",
           "plant=free_link", "controller=asmc", "ic=random_box", "ic.seed=range(120)",
           "sim.horizon=2", *_args(tmp_path)]
    kill_then_resume(cmd, tmp_path, tmp_path / "res", n_runs=120, kill_at=8, timeout=300,
                     sig=signal.SIGTERM)


def test_sigterm_in_the_middle_of_a_batch_releases_its_claims_at_once(tmp_path):
    """SIGTERM to the process alone while its one batch's kernel computes (long horizons):
    exit 143 within seconds, one line, no claim or lease left; the re-run runs everything."""
    root = tmp_path / "res"
    cmd = [*NHSTAB_RUN, "-m", "hydra/sweeper=batched", "plant=free_link", "controller=asmc",
           "ic=random_box", "ic.seed=range(2)", "sim.horizon=100000",
           "sim.store_trajectory=false", *_args(tmp_path)]
    proc = start(cmd, tmp_path)
    try:
        t0 = time.monotonic()
        while not list((root / "claims").glob("*.claim")):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() - t0 < 300, "no claim after 300 s"
            time.sleep(0.05)
        time.sleep(1.0)  # inside the kernel
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
        took = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 143, (proc.returncode, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted: 0 of 2 run(s)" in lines[0], err
    assert took < 20, f"{took:.1f} s from SIGTERM to exit"
    assert not list((root / "claims").iterdir()), "a claim or lease was left behind"
    assert not (root / "segments").exists() or not [
        s for s in (root / "segments").iterdir() if not s.name.startswith(".")]
    res = run([c.replace("sim.horizon=100000", "sim.horizon=1") for c in cmd], tmp_path)
    assert res.returncode == 0, res.stderr


def test_sigterm_during_reproduce_then_resume(tmp_path):
    root = tmp_path / "res"
    cmd = [*NHSTAB, "reproduce", "--store", str(root), "--out", str(tmp_path / "rep"),
           "--fidelity", "thesis,chained", "--horizon", "400", "--robustness-draws", "0"]
    kill_then_resume(cmd, tmp_path, root, n_runs=30, kill_at=1, timeout=300,
                     sig=signal.SIGTERM, resumed="({todo} run, {done} already stored)")
    assert_stored_once(root, 30)
