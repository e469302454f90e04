"""Claims as leases on a cluster (issue 11): heartbeat, gc release of a dead host's claims,
a bounded wait, host identities, no leaked claims, the no-hardlink fallback."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from nhstab.store import Store, _fs, claims

REPO = Path(__file__).resolve().parents[1]


def rid(i: int) -> str:
    return f"{i:016x}"


def fake_claim(store: Store, run: str, host: str, pid: int = 4242, age: float = 0.0) -> Path:
    """A claim as a process on ``host`` would have left it, last touched ``age`` s ago."""
    (store.root / "claims").mkdir(parents=True, exist_ok=True)
    path = store.root / "claims" / f"{run}.claim"
    path.write_text(json.dumps({"host": host, "pid": pid, "time": time.time() - age,
                                "token": "theirs"}))
    os.utime(path, (time.time() - age,) * 2)
    return path


def child(code: str, *args: str, host: str | None = None) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    if host is not None:
        env[_fs.HOST_ENV] = host
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_host_name_comes_from_the_environment(monkeypatch):
    monkeypatch.setenv(_fs.HOST_ENV, "node 7/a")
    assert _fs.hostname() == "node-7-a"
    monkeypatch.delenv(_fs.HOST_ENV)
    assert _fs.hostname() != "node-7-a"


HOLD_LONG = """
    import os, sys, time
    from nhstab.store import Store
    store = Store(sys.argv[1], lease=float(sys.argv[2]))
    with store.claim([sys.argv[3]]) as mine:
        assert list(mine) == [sys.argv[3]]
        print("claimed", flush=True)
        t0 = time.monotonic()
        while time.monotonic() - t0 < float(sys.argv[4]) and not os.path.exists(sys.argv[5]):
            sum(range(20000))  # busy, like a batch (the kernel holds the GIL)
        store.write_segment([{"run_id": sys.argv[3], "status": "ok"}])
    print("done", flush=True)
"""


def test_a_batch_longer_than_the_lease_keeps_its_claim(tmp_path):
    """Without a heartbeat the claim would be taken over once 0.4 s old."""
    store = Store(tmp_path / "s", lease=0.4)
    stop = tmp_path / "stop"
    p = child(HOLD_LONG, str(store.root), "0.4", rid(1), "60", str(stop), host="worker-a")
    try:
        assert p.stdout.readline().strip() == "claimed"
        t_claimed = time.monotonic()
        time.sleep(0.8)  # two leases since the claim was made
        other = child("""
            import sys
            from nhstab.store import Store
            with Store(sys.argv[1], lease=0.4).claim([sys.argv[2]]) as mine:
                print(list(mine), mine.busy)
        """, str(store.root), rid(1), host="worker-b")
        out, err = other.communicate(timeout=60)
        assert time.monotonic() - t_claimed > 2 * 0.4
        assert out.strip() == f"[] ['{rid(1)}']", err
        stop.touch()
        assert p.wait(timeout=60) == 0, p.stderr.read()
    finally:
        p.kill()
        p.wait()
    assert store.stored_status([rid(1)]) == {rid(1): "ok"}
    assert list((store.root / "claims").iterdir()) == []


def test_a_killed_holder_stops_its_heartbeat_and_its_lease_expires(tmp_path):
    store = Store(tmp_path / "s", lease=0.5)
    p = child(HOLD_LONG, str(store.root), "0.5", rid(2), "60", str(tmp_path / "stop"),
              host="worker-a")
    try:
        assert p.stdout.readline().strip() == "claimed"
    finally:
        p.kill()
        p.wait()
    time.sleep(1.0)  # the heartbeat child saw its stdin close and stopped
    assert Store(tmp_path / "s", lease=0.5).claim_holders([rid(2)]) == {}
    with store.claim([rid(2)]) as mine:
        assert list(mine) == [rid(2)]


def test_gc_releases_a_named_hosts_claims_once_they_stop_beating(tmp_path):
    """``--release-host`` and ``--release-older-than`` free only claims whose heartbeat has
    missed two beats (half the lease): a live job on the named host, or a live holder whose
    last beat is older than the given age but due, keeps its runs (issue 24)."""
    store = Store(tmp_path / "s")  # lease 10 min: a beat every 150 s
    fake_claim(store, rid(1), "dead-node", age=310)
    fake_claim(store, rid(2), "dead-node", age=400)
    fake_claim(store, rid(5), "dead-node", age=10)  # another job on that node, beating
    fake_claim(store, rid(3), "live-node")
    fake_claim(store, rid(4), "live-node", age=350)
    assert store.gc()["claims_removed"] == 0  # within the lease: the plain rule keeps them
    assert store.gc(release_host="dead-node")["claims_removed"] == 2
    assert sorted(p.name for p in (store.root / "claims").iterdir()) == [
        f"{rid(3)}.claim", f"{rid(4)}.claim", f"{rid(5)}.claim"]
    assert store.gc(release_older_than=200)["claims_removed"] == 1
    assert store.gc(release_older_than=0)["claims_removed"] == 0
    assert sorted(p.name for p in (store.root / "claims").iterdir()) == [
        f"{rid(3)}.claim", f"{rid(5)}.claim"]
    with store.claim([rid(1), rid(2), rid(3)]) as mine:
        assert list(mine) == [rid(1), rid(2)] and mine.busy == [rid(3)]


def test_gc_release_host_never_frees_a_live_process_of_this_host(tmp_path):
    store = Store(tmp_path / "s")
    with store.claim([rid(1)]) as mine:
        assert store.gc(release_host=_fs.hostname())["claims_removed"] == 0
        assert mine.held == {rid(1)}
        assert (store.root / "claims" / f"{rid(1)}.claim").exists()


def test_waiting_for_a_dead_hosts_claims_times_out_naming_them(tmp_path):
    store = Store(tmp_path / "s")
    fake_claim(store, rid(1), "dead-node", pid=77, age=400)  # silent: missed two beats
    fake_claim(store, rid(2), "dead-node", pid=77, age=400)
    store.write_segment([{"run_id": rid(3), "status": "ok"}])
    seen = []
    t0 = time.monotonic()
    missing, held = store.wait_for([rid(1), rid(2), rid(3), rid(4)], timeout=0.3, poll=0.05,
                                   on_wait=seen.append)
    assert time.monotonic() - t0 < 5
    assert missing == [rid(1), rid(2), rid(4)] and sorted(held) == [rid(1), rid(2)]
    assert len(seen) == 1
    text = claims.describe_holders(held)
    assert "host dead-node pid 77: 2 run(s)" in text and rid(1) in text
    # nobody holds them any more: no wait at all
    store.gc(release_host="dead-node")
    assert store.wait_for([rid(1), rid(3)], timeout=None) == ([rid(1)], {})


def test_an_exception_in_the_claim_loop_releases_what_was_claimed(tmp_path, monkeypatch):
    store = Store(tmp_path / "s")
    real = claims.acquire
    calls = []

    def flaky(path, token, lease, **kw):
        calls.append(path)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(path, token, lease, **kw)

    monkeypatch.setattr(claims, "acquire", flaky)
    with pytest.raises(KeyboardInterrupt):
        with store.claim([rid(i) for i in range(5)]):
            pass
    assert list((store.root / "claims").iterdir()) == []


def test_release_does_not_delete_a_claim_taken_over_meanwhile(tmp_path, monkeypatch):
    store = Store(tmp_path / "s")
    path = store.root / "claims" / f"{rid(1)}.claim"
    with store.claim([rid(1)]) as mine:
        token = json.loads(path.read_text())["token"]
        real_read = _fs.read_json

        def read_then_taken_over(p):
            out = real_read(p)
            if Path(p) == path:  # a takeover lands between our look and our delete
                path.unlink()
                path.write_text(json.dumps({"host": "x", "pid": 1, "time": 0, "token": "new"}))
            return out

        monkeypatch.setattr(_fs, "read_json", read_then_taken_over)
        assert claims.release(path, token) is False
        monkeypatch.setattr(_fs, "read_json", real_read)
        assert json.loads(path.read_text())["token"] == "new"
        mine._held.clear()


def test_a_batchs_claims_are_released_by_inode_and_a_replaced_one_is_kept(tmp_path,
                                                                         monkeypatch):
    """A batch's claims are hard links of one body file: released by its inode
    (claims.release_linked, no token read), except a claim that another holder replaced —
    before our look, or between our look and our rename — which stays theirs."""
    store = Store(tmp_path / "s")
    cdir = store.root / "claims"
    theirs = json.dumps({"host": "x", "pid": 1, "time": 0, "token": "new"})
    with store.claim([rid(i) for i in range(4)]) as mine:
        inodes = {os.stat(cdir / f"{rid(i)}.claim").st_ino for i in range(4)}
        assert len(inodes) == 1 and mine._ident is not None
        (cdir / f"{rid(1)}.claim").unlink()  # taken over before we look
        (cdir / f"{rid(1)}.claim").write_text(theirs)
        real_rename = os.rename

        def taken_over_first(src, dst):
            if Path(src).name == f"{rid(2)}.claim":  # a takeover between our look and rename
                Path(src).unlink()
                Path(src).write_text(theirs)
            return real_rename(src, dst)

        monkeypatch.setattr(os, "rename", taken_over_first)
        mine.release([rid(1), rid(2), rid(3)])
        monkeypatch.setattr(os, "rename", real_rename)
        left = sorted(p.name for p in cdir.iterdir() if not p.name.startswith(_fs.TMP_PREFIX))
        assert left == [f"{rid(0)}.claim", f"{rid(1)}.claim", f"{rid(2)}.claim"]
        assert json.loads((cdir / f"{rid(2)}.claim").read_text())["token"] == "new"
        assert mine._source is not None  # rid(0) still held: the body stays open
    assert mine._source is None and mine._ident is None
    assert sorted(p.name for p in cdir.iterdir()) == [f"{rid(1)}.claim", f"{rid(2)}.claim"]


def test_no_hardlink_fallback_leaves_no_marker_and_the_run_can_be_claimed_again(
        tmp_path, monkeypatch):
    def no_link(src, dst, *a, **k):
        raise OSError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "link", no_link)
    store = Store(tmp_path / "s")
    with store.claim([rid(1)]) as mine:
        assert list(mine) == [rid(1)]
        assert (store.root / "claims" / f"{rid(1)}.claim.excl").exists()
    assert list((store.root / "claims").iterdir()) == []
    with store.claim([rid(1)]) as mine:
        assert list(mine) == [rid(1)]


def test_no_hardlink_marker_of_a_killed_claimer_is_judged_like_a_claim(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "link", lambda *a, **k: (_ for _ in ()).throw(
        OSError(errno.ENOTSUP, "no links")))
    store = Store(tmp_path / "s")
    (store.root / "claims").mkdir(parents=True)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    marker = store.root / "claims" / f"{rid(1)}.claim.excl"
    marker.write_text(json.dumps({"host": _fs.hostname(), "pid": int(dead.stdout),
                                  "time": 0, "token": "dead"}))
    with store.claim([rid(1)]) as mine:  # the marker's process is dead: not busy
        assert list(mine) == [rid(1)]


def test_cli_gc_release_host(tmp_path, capsys):
    from runner import cli

    store = Store(tmp_path / "s")
    store.write_segment([{"run_id": rid(9), "status": "ok"}])
    fake_claim(store, rid(1), "dead-node", age=400)
    assert cli.run(["runs", "gc", "--store", str(store.root), "--release-host",
                    "dead-node"]) == 0
    assert "claims removed 1" in capsys.readouterr().out
    assert cli.run(["runs", "gc", "--store", str(store.root), "--release-older-than",
                    "-1"]) == 2
    assert "--release-older-than -1: must be >= 0" in capsys.readouterr().err


@pytest.mark.slow
def test_a_sweep_waiting_on_a_dead_hosts_claim_times_out_and_says_what_to_do(tmp_path, capsys):
    from runner import cli
    from runner.app import run_cli

    def args(store):
        return ["-m", "case=bs_ppr_1", "fidelity=thesis,chained", "sim.horizon=0.1",
                f"store.root={store}", f"hydra.run.dir={tmp_path / 'out'}",
                f"hydra.sweep.dir={tmp_path / 'multirun'}"]
    assert run_cli(args(tmp_path / "first")) == 0  # only to learn the sweep's run ids
    ids = sorted(Store(tmp_path / "first").query("SELECT run_id FROM runs")["run_id"])
    store = Store(tmp_path / "res")
    # a job killed on another node (SIGKILL: no release), its heartbeat silent for 400 s
    fake_claim(store, ids[0], "dead-node", pid=31337, age=400)
    capsys.readouterr()
    t0 = time.monotonic()
    assert run_cli([*args(store.root), "store.wait_timeout=0.5"]) == 1
    assert time.monotonic() - t0 < 120
    captured = capsys.readouterr()
    err = captured.err
    assert "gave up waiting after 0.5 s (store.wait_timeout) for 1 run(s)" in err
    assert f"host dead-node pid 31337: 1 run(s) ({ids[0]})" in err
    assert "--release-host dead-node" in err
    assert "1 missing" in captured.out
    assert cli.run(["runs", "gc", "--store", str(store.root), "--release-host", "dead-node"]) == 0
    assert run_cli([*args(store.root), "store.wait_timeout=0.5"]) == 0
    assert store.stored_status(ids) == {r: "ok" for r in ids}


@pytest.mark.parametrize("skew_h", [-3.0, 3.0])
def test_lease_ages_are_judged_by_the_file_systems_clock_not_the_observers(
        tmp_path, monkeypatch, skew_h):
    store = Store(tmp_path / "s", lease=60, stale_after=3600)
    fake_claim(store, rid(1), "other-node", age=5)    # heartbeat 5 s ago: alive
    fake_claim(store, rid(2), "other-node", age=600)  # silent for 10 min: expired
    store._ensure_layout()
    writing = store.root / "segments" / f"{_fs.TMP_PREFIX}other-node_99_abcd_seg"
    writing.mkdir()  # another host's segment being written right now
    # this observer's clock is off by hours; the file system stamped the files with its own
    real = time.time
    monkeypatch.setattr(time, "time", lambda: real() + skew_h * 3600)
    _fs._clock_probes.clear()
    assert set(store.claim_holders([rid(1), rid(2)])) == {rid(1)}
    # an observer behind by hours sees the holder's stamps in its future: skew, reported
    assert sorted(p.kind for p in store.verify()) == (
        ["clock_skew", "stale_claim"] if skew_h < 0 else ["stale_claim"])
    with store.claim([rid(1), rid(2)]) as mine:
        assert list(mine) == [rid(2)] and mine.busy == [rid(1)]
    assert writing.exists() and store.remove_leftovers() == 0
    assert not list((store.root / "claims").glob(".tmp_*clock"))  # the probe is removed


def test_the_file_system_clock_is_extrapolated_between_probes(tmp_path, monkeypatch):
    _fs._clock_probes.clear()
    first = _fs.fs_now(tmp_path)
    assert abs(first - time.time()) < 5  # a local file system stamps with this clock
    calls = []
    real_utime = os.utime
    monkeypatch.setattr(os, "utime", lambda *a, **k: (calls.append(a), real_utime(*a, **k)))
    time.sleep(0.05)
    later = _fs.fs_now(tmp_path)
    assert later > first and not calls  # no new probe within CLOCK_PROBE_EVERY
    monkeypatch.setattr(_fs, "CLOCK_PROBE_EVERY", 0.0)
    _fs.fs_now(tmp_path)
    assert calls and list(tmp_path.iterdir()) == []
    assert _fs.fs_now(tmp_path / "missing") == pytest.approx(time.time(), abs=1)


def test_claims_of_a_writer_killed_after_its_segment_are_removed_at_the_end_of_a_sweep(
        tmp_path):
    """Killed between publishing its segment and releasing its claims (the window the resume
    tests kill in: right after the first batch is stored), a writer leaves claims on stored
    runs. A resumed sweep skips those runs without taking the claims over, so only the
    sweep's final cleanup can remove them (flaky CI: verify() found them after the resume)."""
    root = tmp_path / "s"
    ids = [rid(i) for i in range(3)]
    p = child("""
        import os, signal, sys
        from nhstab.store import Store
        store = Store(sys.argv[1])
        ids = sys.argv[2:]
        with store.claim(ids) as mine:
            store.write_segment([{"run_id": r, "status": "ok"} for r in mine])
            os.kill(os.getpid(), signal.SIGKILL)  # before the claims are released
    """, str(root), *ids)
    p.communicate(timeout=60)
    assert p.returncode == -9
    store = Store(root)
    assert sorted(q.name for q in (root / "claims").iterdir()) == sorted(
        f"{r}.claim" for r in ids)
    with store.claim(ids) as mine:  # the resumed sweep: everything is stored
        assert list(mine) == [] and set(mine.stored) == set(ids)
    assert store.remove_leftovers() == 3  # what the sweep calls when it finishes
    assert store.verify() == [] and not list((root / "claims").iterdir())
    live = fake_claim(store, rid(9), "other-node", age=1)
    assert store.remove_leftovers() == 0 and live.exists()  # a live lease stays
