"""Fault injection (issue 11): ENOSPC at each write step, SIGKILL during gc, gc concurrent with
writers. Each leaves a store that loses nothing reported written and verifies clean after gc."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest

from nhstab.store import Store, _fs, segments

REPO = Path(__file__).resolve().parents[1]


def rid(i: int) -> str:
    return f"{i:016x}"


def traj(ids) -> pd.DataFrame:
    return pd.DataFrame({"run_id": [r for r in ids for _ in range(3)],
                         "t": [0.0, 0.1, 0.2] * len(ids)})


def views(store: Store):
    return (store.query("SELECT run_id, status, message FROM runs ORDER BY run_id"),
            store.query("SELECT * FROM trajectories ORDER BY run_id, t"))


def same(a, b) -> None:
    for x, y in zip(a, b, strict=True):
        pd.testing.assert_frame_equal(x, y)


def enospc(*a, **k):
    raise OSError(errno.ENOSPC, "No space left on device")


STEPS = ("trajectory chunk", "records file", "file fsync", "manifest", "directory fsync",
         "publish rename")


@pytest.mark.parametrize("step", STEPS)
def test_enospc_at_each_write_step_loses_nothing_stored(tmp_path, monkeypatch, step):
    store = Store(tmp_path / "s")
    store.write_segment([{"run_id": rid(0), "status": "ok", "message": "kept"}], traj([rid(0)]))
    before = views(store)
    if step == "trajectory chunk":
        monkeypatch.setattr(pq.ParquetWriter, "write_table", enospc)
    elif step == "records file":
        monkeypatch.setattr(segments.pq, "write_table", enospc)
    elif step == "file fsync":
        monkeypatch.setattr(os, "fsync", enospc)
    elif step == "manifest":
        monkeypatch.setattr(_fs, "_write_file", enospc)
    elif step == "directory fsync":
        monkeypatch.setattr(_fs, "fsync_dir", enospc)
    else:
        monkeypatch.setattr(os, "rename", enospc)
    with pytest.raises(OSError, match="No space left"):
        store.write_segment([{"run_id": rid(1), "status": "ok", "message": "new"},
                             {"run_id": rid(0), "status": "ok", "message": "rerun"}],
                            traj([rid(1), rid(0)]))
    monkeypatch.undo()
    same(views(store), before)  # the failed write is invisible, the stored run intact
    assert store.stored_status([rid(1)]) == {}
    assert store.verify() == []  # no half-written segment, no temporary leftover


CHILD_GC = """
    import os, shutil, signal, sys
    from nhstab.store import Store, _fs, maintenance
    root, where = sys.argv[1], sys.argv[2]
    def die(*a, **k):
        os.kill(os.getpid(), signal.SIGKILL)
    if where == "after_rewrite":
        maintenance._fs.remove_tree = die    # the copy is published, the original not yet gone
    else:
        _fs.shutil.rmtree = die              # the original renamed to .trash_, not yet removed
    Store(root).gc()
"""


@pytest.mark.parametrize("where", ["after_rewrite", "mid_remove"])
def test_sigkill_during_gc_loses_nothing(tmp_path, where):
    store = Store(tmp_path / "s", auto_compact=None)
    store.write_segment([{"run_id": rid(i), "status": "ok", "message": f"a{i}"}
                         for i in range(3)], traj([rid(i) for i in range(3)]))
    store.write_segment([{"run_id": rid(0), "status": "ok", "message": "b0"}], traj([rid(0)]))
    before = views(store)
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.run([sys.executable, "-c", textwrap.dedent(CHILD_GC), str(store.root), where],
                       env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == -signal.SIGKILL, p.stderr
    same(views(store), before)
    assert {pr.kind for pr in store.verify()} <= {"stale_claim", "temp_leftover"}
    store.gc()
    assert store.verify() == []
    same(views(store), before)


def test_gc_concurrent_with_writers(tmp_path):
    store = Store(tmp_path / "s", auto_compact=8)
    errors: list[BaseException] = []
    done = threading.Event()

    def writer(k: int) -> None:
        try:
            w = Store(store.root, auto_compact=8)
            for i in range(30):
                r = rid(1000 * k + i % 10)  # every run written three times: gc has work
                w.write_segment([{"run_id": r, "status": "ok", "message": f"{k}-{i}"}], traj([r]))
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    def collector() -> None:
        try:
            g = Store(store.root)
            while not done.is_set():
                g.gc()
                g.query("SELECT count(*) FROM runs")
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    writers = [threading.Thread(target=writer, args=(k,)) for k in range(2)]
    gcs = threading.Thread(target=collector)
    gcs.start()
    for t in writers:
        t.start()
    for t in writers:
        t.join()
    done.set()
    gcs.join()
    assert errors == []
    store.gc()
    assert store.verify() == []
    got = store.query("SELECT run_id, message FROM runs ORDER BY run_id")
    want = {rid(1000 * k + j): f"{k}-{20 + j}" for k in range(2) for j in range(10)}
    assert dict(zip(got["run_id"], got["message"], strict=True)) == want  # the last write wins
    for r in want:
        assert len(store.load_trajectory(r)) == 3
