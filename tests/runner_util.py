"""Helpers shared by the runner tests (test_configs, test_runner, test_cli)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pyarrow.parquet as pq

#: ``nhstab-run`` exactly as the console script runs it, without relying on PATH
NHSTAB_RUN = [sys.executable, "-c", "from runner.app import main; main()"]
NHSTAB = [sys.executable, "-c", "from runner.cli import main; main()"]

#: a backstepping experiment on the PPR as a plain dict, with every default left out
PLAIN_BS = {
    "plant": {"_target_": "nhstab.PPR"},
    "controller": {"_target_": "nhstab.Backstepping", "k1": 1, "k2": 2.1, "k3": 2, "k4": 2.7,
                   "k5": 1.2, "k6": 1, "k7": 1.2},
    "fidelity": "thesis",
    "disturbance": {},
    "ic": {"values": [0.5, 0.3, 0.2, 0, 0, 0]},
    "sim": {"horizon": 0.1},
    "metrics": {},
}


def need_extra(module: str, extra: str) -> None:
    """Skip the test where ``module`` (of nhstab's optional extra ``extra``) is not installed,
    naming the install (CI, which installs every extra, refuses the skip: tests/conftest.py)."""
    import importlib.util

    import pytest

    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not installed (pip install -e '.[{extra}]')")


def env() -> dict:
    """Environment of a subprocess: no Hydra full errors, the tests' numba cache."""
    e = dict(os.environ)
    e.pop("HYDRA_FULL_ERROR", None)
    return e


def start(cmd: list[str], cwd: Path) -> subprocess.Popen:
    """Start a command in its own session (so a test can kill it and all its children)."""
    return subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env(), start_new_session=True)


def finish(proc: subprocess.Popen, timeout: float = 600) -> subprocess.CompletedProcess:
    """Wait for a started command; on timeout kill its whole process group, then raise."""
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def run_on_terminal(cmd: list[str], cwd: Path, timeout: float = 600, columns: int = 120
                    ) -> tuple[int, str]:
    """Run a command with stdout and stderr on a pseudo-terminal ``columns`` wide, as a user
    at a terminal sees it; returns (exit code, everything it wrote, carriage returns kept)."""
    import fcntl
    import pty
    import select
    import struct
    import termios

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, columns, 0, 0))
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=slave, stderr=slave, stdin=subprocess.DEVNULL,
                            env=env(), start_new_session=True)
    os.close(slave)
    chunks, t0 = [], time.time()
    try:
        while time.time() - t0 < timeout:
            ready, _, _ = select.select([master], [], [], 1.0)
            if not ready:
                if proc.poll() is not None:
                    break
                continue
            try:
                data = os.read(master, 65536)
            except OSError:  # the terminal closed: every writer is gone
                break
            if not data:
                break
            chunks.append(data)
        else:
            os.killpg(proc.pid, signal.SIGKILL)
            raise AssertionError(f"timed out after {timeout:.0f} s: {' '.join(cmd)}")
    finally:
        os.close(master)
    return proc.wait(timeout=60), b"".join(chunks).decode(errors="replace")


def run(cmd: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    return finish(start(cmd, cwd), timeout)


def warm_kernel() -> None:
    """Load (or compile, on a cold cache) backstepping's simulation kernel in this process, so
    that the subprocesses a test starts load numba's cache instead of each compiling it (a
    cold compile costs 12-15 s of CPU; there is one kernel per law, docs/simulator.md)."""
    from runner.execute import run_experiments

    (rec,) = run_experiments([PLAIN_BS]).records
    assert rec["status"] == "ok", rec["message"]


def raw_record_ids(root: Path) -> list[str]:
    """Every run id in every published segment (duplicates included), read file by file."""
    ids: list[str] = []
    for seg in sorted((root / "segments").glob("*")):
        if seg.name.startswith(".") or not (seg / "manifest.json").exists():
            continue
        ids += pq.read_table(seg / "records.parquet", columns=["run_id"]).column(
            "run_id").to_pylist()
    return ids


def wait_for(predicate, timeout: float, what: str, interval: float = 0.2) -> None:
    t0 = time.time()
    while not predicate():
        if time.time() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)


def kill_then_resume(cmd: list[str], cwd: Path, root: Path, n_runs: int, kill_at: int,
                     timeout: float, resume_timeout: float = 600, sig: int = signal.SIGKILL,
                     resumed: str = "{done} already stored (skipped), {todo} to run",
                     ) -> subprocess.CompletedProcess:
    """Send ``sig`` (SIGKILL; SIGINT as Ctrl-C on a terminal does; SIGTERM as SLURM's
    ``scancel`` and time limits do) to the sweep ``cmd`` (its whole process group) once
    ``kill_at`` runs are in the store ``root``, run the same command again, and check the
    guarantees of a resume: it says it skips exactly what was stored (``resumed``, formatted
    with ``done`` and ``todo``), stores every one of the ``n_runs`` runs exactly once, and
    leaves a store that verifies clean with every run ``ok``. After SIGINT or SIGTERM the
    command must also exit 130 or 143 with one line on stderr saying how many runs are stored
    and that a re-run resumes, and hold no claim. Returns the resumed run."""
    from nhstab.store import Store

    asked = sig in (signal.SIGINT, signal.SIGTERM)  # handled: one line, exit 128 + sig
    out = subprocess.PIPE if asked else subprocess.DEVNULL
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=out, stderr=out, text=True, env=env(),
                            start_new_session=True)
    try:
        wait_for(lambda: len(raw_record_ids(root)) >= kill_at if (root / "segments").exists()
                 else False, timeout=timeout, what=f"{kill_at} runs stored")
        os.killpg(proc.pid, sig)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    done = len(raw_record_ids(root))
    assert done < n_runs, "the sweep finished before it could be stopped"
    if asked:
        lines = err.strip().splitlines()
        assert proc.returncode == 128 + sig and len(lines) == 1, (proc.returncode, err)
        assert f"interrupted: {done} of {n_runs} run(s)" in lines[0], lines[0]
        assert "run the same command again to resume" in lines[0]
        assert not list((root / "claims").iterdir()), "a claim was left behind"
        left = [str(p) for p in Store(root).verify()]
        assert left == [], left
    res = run(cmd, cwd, timeout=resume_timeout)
    assert res.returncode == 0, res.stdout + res.stderr
    assert resumed.format(done=done, todo=n_runs - done) in res.stdout
    assert_stored_once(root, n_runs)
    return res


def assert_stored_once(root: Path, n_runs: int):
    """The store ``root`` holds ``n_runs`` runs, each ``ok`` and in exactly one record of all
    its segments, and verifies clean; returns its ``runs`` table."""
    from nhstab.store import Store

    ids = Counter(raw_record_ids(root))
    assert len(ids) == n_runs and set(ids.values()) == {1}, ids
    store = Store(root)
    left = [str(p) for p in store.verify()]
    assert left == [], left
    runs = store.load_runs()
    assert set(runs.status) == {"ok"} and len(runs) == n_runs, runs[["run_id", "status"]]
    return runs
