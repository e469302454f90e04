"""verify under faults it used to miss (issue 24, item 5): a segment the index covers that is
gone, ``--repair`` after a damaged index file (it finishes what it starts: no leftover), and
the exit code when verify's output goes to a pipe that closes early."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from nhstab.store import Store


def rid(i: int) -> str:
    return f"{i:016x}"


def _store(root: Path) -> Store:
    store = Store(root, auto_compact=None)
    for i in range(3):
        store.write_segment([{"run_id": rid(i), "status": "ok"},
                             {"run_id": rid(10 + i), "status": "ok"}])
    store.write_segment([{"run_id": rid(0), "status": "ok"}])  # run 0 is stored twice
    store.compact()
    return store


def test_verify_reports_a_covered_segment_that_is_gone_and_repair_says_which_runs(tmp_path):
    """``rm -rf`` of a segment the index covers: queries lose its runs; verify names the
    segment and the runs stored nowhere else (run 0 has another record), ``--repair``
    rebuilds the index and lists them, and the store then verifies clean. Before: "no
    problem found"."""
    store = _store(tmp_path / "s")
    first = min(p for p in (store.root / "segments").iterdir())
    held = sorted(json.loads((first / "manifest.json").read_text())["run_ids"])
    assert held == [rid(0), rid(10)]
    shutil.rmtree(first)
    assert len(store.query("SELECT run_id FROM runs")) == 5
    (problem,) = store.verify()
    assert problem.kind == "missing_segment" and problem.path == f"segments/{first.name}"
    assert problem.run_ids == (rid(10),) and "index/index-0000000001.json" in problem.detail
    summary = store.repair()
    assert summary["lost"] == [{"path": f"segments/{first.name}", "run_ids": [rid(10)]}]
    assert summary["runs"] == [rid(10)]
    assert store.verify() == [] and len(store.query("SELECT run_id FROM runs")) == 5


def test_segments_removed_by_gc_are_not_reported(tmp_path):
    store = _store(tmp_path / "s")
    store.write_segment([{"run_id": rid(i), "status": "ok"} for i in (1, 2, 11, 12)])
    store.compact()
    assert store.gc()["segments_removed"] >= 2
    assert store.verify() == []


def test_repair_after_a_damaged_index_file_leaves_no_leftover(tmp_path, capsys):
    """A flipped byte in the older generation's index JSON: ``verify --repair`` moves it
    aside and removes a compacted file no index lists any more: the store verifies clean.
    Before: exit 1, ``temp_leftover: index/records-0000000001.parquet`` until a gc."""
    from runner import cli

    store = Store(tmp_path / "s", auto_compact=None)
    for batch in ((0, 1, 2), (3, 4)):  # two generations: the second one rewrites the first's
        for i in batch:
            store.write_segment([{"run_id": rid(i), "status": "ok"}])
        store.compact()
    assert store.verify() == []
    path = store.root / "index" / "index-0000000001.json"
    data = bytearray(path.read_bytes())
    data[100] ^= 0xFF
    path.write_bytes(bytes(data))
    assert [p.kind for p in store.verify()] == ["bad_index"]
    assert cli.run(["runs", "verify", "--repair", "--store", str(store.root)]) == 0
    out = capsys.readouterr().out
    assert "quarantined index/index-0000000001.json" in out and "no problem found" in out
    assert store.verify() == []
    assert len(store.query("SELECT run_id FROM runs")) == 5


def test_verify_exits_1_when_its_reader_stops_early(tmp_path):
    """``set -o pipefail; nhstab runs verify | head -1``: the pipe closes after the first
    line; the exit code is still 1. Before: 0 (the broken pipe was taken as success)."""
    root = tmp_path / "s"
    Store(root).write_segment([{"run_id": rid(1), "status": "ok"}])
    (root / "claims").mkdir(exist_ok=True)
    for i in range(3000):  # more output than a pipe holds
        p = root / "claims" / f"{rid(i)}.claim"
        p.write_text(json.dumps({"host": "gone", "pid": 1, "time": 0, "token": "ab"}))
        os.utime(p, (0, 0))
    cmd = f"set -o pipefail; {sys.executable} -c 'from runner.cli import main; main()' " \
          f"runs verify --store {root} | head -1"
    t0 = time.monotonic()
    p = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=300)
    assert p.returncode == 1, (p.returncode, p.stderr)
    assert p.stdout.startswith("stale_claim: claims/") and p.stdout.count("\n") == 1
    assert "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr
    assert time.monotonic() - t0 < 300
