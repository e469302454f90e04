"""Fault injection for the liveness of claims and the maintenance lock (issue 24): gc never frees
a claim whose holder is alive and beating, whatever ``--release-older-than`` says (the
examples of docs/cluster.md included); a claim is judged by its holder's heartbeat, never by
its file's mtime alone; stamps in the future (clock skew, touched files) are reported by
``verify`` and resolved by the same rule, for the maintenance lock too.

Other hosts are played on this machine with ``NHSTAB_HOST`` (docs/cluster.md): their claims are
judged by the lease only, as across the nodes of a cluster."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from nhstab.store import Store, _fs

REPO = Path(__file__).resolve().parents[1]
DAY = 86400.0


def rid(i: int) -> str:
    return f"{i:016x}"


def fake_claim(root: Path, name: str, host: str, age: float, pid: int = 4242,
               where: str = "claims") -> Path:
    """A claim (or lock) as a process on ``host`` left it, its last heartbeat ``age`` s ago
    on both clocks (its record's time and its file's mtime)."""
    (root / where).mkdir(parents=True, exist_ok=True)
    path = root / where / name
    then = time.time() - age
    path.write_text(json.dumps({"host": host, "pid": pid, "time": then, "token": "0badf00d"}))
    os.utime(path, (then, then))
    return path


def touch(path: Path, offset: float) -> None:
    """``touch -d`` by ``offset`` seconds from now."""
    t = time.time() + offset
    os.utime(path, (t, t))


HOLDER = """
    import os, sys, time
    from nhstab.store import Store
    root, lease, stop, ids = sys.argv[1], float(sys.argv[2]), sys.argv[3], sys.argv[4:]
    store = Store(root, lease=lease)
    with store.claim(ids) as mine:
        print(len(mine), flush=True)
        t0 = time.monotonic()
        while not os.path.exists(stop) and time.monotonic() - t0 < 120:
            sum(range(20000))  # a batch simulating (the kernel may hold the GIL)
        store.write_segment([{"run_id": r, "status": "ok"} for r in mine])
    print("done", flush=True)
"""


def holder(root: Path, lease: float, stop: Path, ids: list[str], host: str | None
           ) -> subprocess.Popen:
    """A process (posing as ``host``) that claims ``ids`` and runs them until ``stop``."""
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop(_fs.HOST_ENV, None)
    if host is not None:
        env[_fs.HOST_ENV] = host
    p = subprocess.Popen([sys.executable, "-c", textwrap.dedent(HOLDER), str(root), str(lease),
                          str(stop), *ids], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == str(len(ids)), p.stderr.read()
    return p


def finish(p: subprocess.Popen, stop: Path) -> None:
    stop.touch()
    try:
        out, err = p.communicate(timeout=120)
    finally:
        p.kill()
    assert p.returncode == 0 and "done" in out, err


def leases(root: Path) -> list[Path]:
    return [p for p in (root / "claims").glob("*.lease") if not p.name.startswith(".")]


def stored_once(root: Path, ids: list[str]) -> None:
    import pyarrow.parquet as pq

    got = []
    for seg in (root / "segments").iterdir():
        if (seg / "manifest.json").exists():
            got += pq.read_table(seg / "records.parquet", columns=["run_id"])["run_id"].to_pylist()
    assert sorted(got) == sorted(ids), f"{len(got)} records for {len(ids)} runs"


@pytest.mark.parametrize("host", ["worker-a", None], ids=["other-host", "same-host"])
def test_gc_with_a_short_release_age_never_frees_a_live_beating_holder(tmp_path, host):
    """``gc --release-older-than S`` with S shorter than the heartbeat's interval (the
    documented 120 s against the default 150 s): run again and again while a holder works, it
    frees nothing, and a second sweep (another host name) gets none of the runs; each run is
    stored once. Before: the claims' mtime was their age, 20 of 20 runs ran twice."""
    root, stop = tmp_path / "s", tmp_path / "stop"
    ids = [rid(i) for i in range(20)]
    lease = 4.0  # a beat every 1 s; 0.8 s is the documented example's proportion (120 / 150)
    p = holder(root, lease, stop, ids, host)
    try:
        removed = 0
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2 * lease:
            removed += Store(root, lease=lease).gc(release_older_than=0.8)["claims_removed"]
            if host is not None:
                removed += Store(root, lease=lease).gc(release_host=host)["claims_removed"]
            time.sleep(0.05)
        assert removed == 0
        second = subprocess.run(
            [sys.executable, "-c", textwrap.dedent("""
                import sys
                from nhstab.store import Store
                with Store(sys.argv[1], lease=float(sys.argv[2])).claim(sys.argv[3:]) as mine:
                    print(len(mine))
            """), str(root), str(lease), *ids], capture_output=True, text=True, timeout=120,
            env={**os.environ, _fs.HOST_ENV: "worker-b",
                 "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")})
        assert second.stdout.strip() == "0", second.stderr
    finally:
        finish(p, stop)
    stored_once(root, ids)
    assert Store(root, lease=lease).verify() == []


def test_backdated_claim_files_of_a_live_holder_stay_its_own(tmp_path):
    """``touch -d '2 hours ago'`` on the claims of a live holder (default lease, 10 min):
    their records' heartbeat is fresh, so nothing takes them over. Before: 200 runs, 400
    records."""
    root, stop = tmp_path / "s", tmp_path / "stop"
    ids = [rid(i) for i in range(200)]
    p = holder(root, 600.0, stop, ids, "worker-a")
    try:
        for c in (root / "claims").glob("*.claim"):
            touch(c, -7200)
        store = Store(root)
        assert store.verify() == [] and store.gc()["claims_removed"] == 0
        with store.claim(ids) as mine:
            assert list(mine) == [] and len(mine.busy) == 200
    finally:
        finish(p, stop)
    stored_once(root, ids)


def test_the_documented_gc_commands_keep_a_beating_claim(tmp_path, capsys):
    """docs/cluster.md's two commands, 122 s after a live holder's last beat (default lease
    600 s, a beat every 150 s): neither frees it; 400 s after, both do."""
    from runner import cli

    root = tmp_path / "s"
    Store(root).write_segment([{"run_id": rid(99), "status": "ok"}])
    fake_claim(root, f"{rid(1)}.claim", "node042", age=122)
    for extra in (["--release-older-than", "120"], ["--release-host", "node042"]):
        assert cli.run(["runs", "gc", "--store", str(root), *extra]) == 0
        assert "claims removed 0" in capsys.readouterr().out
    assert (root / "claims" / f"{rid(1)}.claim").exists()
    for i, extra in enumerate((["--release-older-than", "120"], ["--release-host", "node042"])):
        fake_claim(root, f"{rid(10 + i)}.claim", "node042", age=400)
        assert cli.run(["runs", "gc", "--store", str(root), *extra]) == 0
        assert "claims removed 1" in capsys.readouterr().out


def test_a_reused_pid_is_not_the_holder(tmp_path):
    """A claim of this host whose pid now belongs to another process (its start time
    differs) is stale at once, not after the lease."""
    root = tmp_path / "s"
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        path = fake_claim(root, f"{rid(1)}.claim", _fs.hostname(), age=0, pid=sleeper.pid)
        body = json.loads(path.read_text())
        path.write_text(json.dumps({**body, "start": _fs.process_start(sleeper.pid)}))
        store = Store(root)
        assert store.claim_holders([rid(1)]) != {}  # the very process: live
        path.write_text(json.dumps({**body, "start": "another-boot:1"}))
        assert store.claim_holders([rid(1)]) == {}
        assert [p.kind for p in store.verify()] == ["stale_claim"]
        with store.claim([rid(1)]) as mine:
            assert list(mine) == [rid(1)]
    finally:
        sleeper.kill()
        sleeper.wait()


def test_claims_of_a_dead_host_stamped_in_the_future_are_reported_and_freed(tmp_path):
    """200 claims of a dead host, silent for longer than the lease, then ``touch -d '+1
    day'``: verify names them (stale, stamped in the future), gc frees them and a re-run
    runs them. Before: "no problem found", gc removed 0, the re-run waited for a day."""
    root = tmp_path / "s"
    ids = [rid(i) for i in range(200)]
    for r in ids:
        touch(fake_claim(root, f"{r}.claim", "dead-node", age=700), DAY)
    store = Store(root)
    problems = store.verify()
    assert len(problems) == 200 and {p.kind for p in problems} == {"stale_claim"}
    assert "in the future" in problems[0].detail
    assert store.claim_holders(ids) == {}
    assert store.gc(release_older_than=60)["claims_removed"] == 200
    with store.claim(ids) as mine:
        assert len(mine) == 200


def test_a_live_holders_claim_stamped_in_the_future_is_kept_and_reported(tmp_path):
    """A claim whose heartbeat is fresh but whose file is stamped a day ahead: still held
    (its holder's clock dates it), and verify reports the skew."""
    root = tmp_path / "s"
    touch(fake_claim(root, f"{rid(1)}.claim", "live-node", age=5), DAY)
    ahead = fake_claim(root, f"{rid(2)}.claim", "skewed-node", age=-DAY)  # its clock a day ahead
    os.utime(ahead, (time.time() - 5,) * 2)
    store = Store(root, lease=60)
    assert sorted(store.claim_holders([rid(1), rid(2)])) == [rid(1), rid(2)]
    problems = store.verify()
    assert sorted(p.kind for p in problems) == ["clock_skew", "clock_skew"]
    assert all("in the future" in p.detail for p in problems)
    assert store.gc(release_older_than=0)["claims_removed"] == 0
    with store.claim([rid(1), rid(2)]) as mine:
        assert list(mine) == [] and mine.busy == [rid(1), rid(2)]


def test_release_host_frees_a_named_hosts_claims_whatever_their_stamps(tmp_path, capsys):
    """Claims and the maintenance lock of a gone host whose every stamp is a day ahead (its
    record's time and its files' mtimes: no clock can date its heartbeat): verify reports
    them as clock skew naming ``gc --release-host``, and that command frees them (another
    host's skewed claims and a live process of this machine are kept). Before: plain gc and
    ``--release-host`` both removed 0, so the command verify named could not free them."""
    from runner import cli

    root = tmp_path / "s"
    gone = [rid(i) for i in range(3)]
    for r in gone:
        touch(fake_claim(root, f"{r}.claim", "gone-node", age=-DAY), DAY)
    touch(fake_claim(root, "maintenance.lock", "gone-node", age=-DAY, where="locks"), DAY)
    touch(fake_claim(root, f"{rid(7)}.claim", "other-node", age=-DAY), DAY)
    store = Store(root, lease=60)
    problems = store.verify()
    assert sorted(p.kind for p in problems) == ["clock_skew"] * 5
    named = [p for p in problems if p.path != f"claims/{rid(7)}.claim"]
    assert all("--release-host gone-node" in p.detail for p in named), named
    assert store.gc(release_older_than=0)["claims_removed"] == 0
    with store.claim([rid(8)]) as mine:  # a live holder on this host, named too
        assert cli.run(["runs", "gc", "--store", str(root), "--release-host",
                        _fs.hostname()]) == 0
        assert mine.held == {rid(8)}
        assert cli.run(["runs", "gc", "--store", str(root), "--release-host",
                        "gone-node"]) == 0
        assert "claims removed 4" in capsys.readouterr().out
        assert mine.held == {rid(8)}
    assert sorted(p.name for p in (root / "claims").glob("*.claim")) == [f"{rid(7)}.claim"]
    assert not (root / "locks" / "maintenance.lock").exists()
    with store.claim(gone) as mine:
        assert list(mine) == gone


def test_a_dead_hosts_maintenance_lock_stamped_in_the_future_blocks_nothing(tmp_path,
                                                                           capsys):
    """``locks/maintenance.lock`` of a dead host, silent past the lease and stamped a day
    ahead: verify reports it; compact, gc and ``verify --repair`` take it over and do their
    work, and a sweep's automatic compaction runs. Before: all skipped with exit 0."""
    from runner import cli

    root = tmp_path / "s"
    store = Store(root, auto_compact=2)
    store.write_segment([{"run_id": rid(0), "status": "ok"}])
    lock = fake_claim(root, "maintenance.lock", "dead-node", age=700, where="locks")
    touch(lock, DAY)
    assert [(p.kind, p.path) for p in store.verify()] == [
        ("stale_claim", "locks/maintenance.lock")]
    store.write_segment([{"run_id": rid(1), "status": "ok"}])  # auto-compacts at 2 segments
    assert store.snapshot().index is not None
    for k in range(2, 5):
        store.write_segment([{"run_id": rid(k), "status": "ok"}])
        touch(fake_claim(root, "maintenance.lock", "dead-node", age=700, where="locks"), DAY)
        if k == 2:
            info = store.compact()
            assert "skipped" not in info and info["changed"]
        elif k == 3:
            assert store.gc()["left_alone"] == []
        else:
            assert cli.run(["runs", "verify", "--repair", "--store", str(root)]) == 0
            assert "left alone" not in capsys.readouterr().out
    assert store.verify() == [] and not (root / "locks" / "maintenance.lock").exists()


def test_a_killed_holders_lease_is_removed_by_its_heartbeat_and_its_claims_judged_by_age(
        tmp_path):
    """The heartbeat writes ``<token>.lease`` beside the claims; when its parent is killed
    it removes it, and the claims are then judged by their own record."""
    root, stop = tmp_path / "s", tmp_path / "stop"
    p = holder(root, 0.8, stop, [rid(1), rid(2)], "worker-a")
    try:
        time.sleep(0.6)  # past the first beat
        assert len(leases(root)) == 1
        assert sorted(Store(root, lease=0.8).claim_holders([rid(1), rid(2)])) == [rid(1), rid(2)]
    finally:
        p.kill()
        p.wait()
    t0 = time.monotonic()
    while leases(root) and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    assert not leases(root) and not list((root / "claims").glob(".tmp_*"))
    time.sleep(0.8)
    with Store(root, lease=0.8).claim([rid(1), rid(2)]) as mine:
        assert list(mine) == [rid(1), rid(2)]
