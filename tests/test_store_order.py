"""Which record of a run is current does not depend on a writer's clock (issue 11): per-run
revisions, stores written before revisions existed, and gc never deleting the only verified
copy."""

from __future__ import annotations

import datetime as dt
import shutil
from pathlib import Path

import pandas as pd
import pytest

from nhstab.store import Store, segments

DATA = Path(__file__).resolve().parent / "data" / "store_before_revisions"
A, B = "00000000000000a1", "00000000000000b2"


def skew(monkeypatch, hours: float) -> None:
    """Make this writer's clock run ``hours`` behind (negative: ahead)."""
    real = segments._utc_now
    monkeypatch.setattr(segments, "_utc_now", lambda: real() - dt.timedelta(hours=hours))


def messages(store: Store) -> dict[str, str]:
    df = store.query("SELECT run_id, message FROM runs ORDER BY run_id")
    return dict(zip(df["run_id"], df["message"], strict=True))


@pytest.mark.parametrize("compact_between", [False, True])
def test_a_rerun_on_a_host_whose_clock_is_behind_wins(tmp_path, monkeypatch, compact_between):
    store = Store(tmp_path / "s", auto_compact=None)
    store.write_segment([{"run_id": A, "status": "failed", "message": "first"}])
    if compact_between:
        store.compact()
    skew(monkeypatch, 5)  # the re-run's host is 5 h behind
    with store.claim([A]) as mine:
        assert list(mine) == [A]  # failed runs are retried
        store.write_segment([{"run_id": A, "status": "ok", "message": "second"}],
                            pd.DataFrame({"run_id": [A], "t": [0.0]}))
    assert store.stored_status([A]) == {A: "ok"}
    assert messages(store) == {A: "second"}
    assert store.query("SELECT revision FROM runs")["revision"].tolist() == [2]
    assert len(store.load_trajectory(A)) == 1
    summary = store.gc()
    assert summary["records_removed"] == 1  # the old record goes, not the new one
    assert messages(store) == {A: "second"} and store.stored_status([A]) == {A: "ok"}
    assert store.verify() == []


def test_many_ids_and_few_ids_agree_with_the_view(tmp_path, monkeypatch):
    store = Store(tmp_path / "s", auto_compact=None)
    ids = [f"{i:016x}" for i in range(20)]
    store.write_segment([{"run_id": r, "status": "failed"} for r in ids])
    store.compact()
    skew(monkeypatch, 2)
    store.write_segment([{"run_id": r, "status": "ok"} for r in ids[::2]])
    want = {r: ("ok" if i % 2 == 0 else "failed") for i, r in enumerate(ids)}
    assert store.stored_status(ids) == want  # a scan (more than a few ids)
    assert store.stored_status(ids[:4]) == {r: want[r] for r in ids[:4]}  # row-group lookup
    view = store.query("SELECT run_id, status FROM runs")
    assert dict(zip(view["run_id"], view["status"], strict=True)) == want
    store.compact()
    view = store.query("SELECT run_id, status FROM runs")
    assert dict(zip(view["run_id"], view["status"], strict=True)) == want


def test_a_store_written_before_revisions_reads_and_takes_new_records(tmp_path):
    root = tmp_path / "old"
    shutil.copytree(DATA, root)
    store = Store(root, auto_compact=None)
    assert store.verify() == []
    assert messages(store) == {A: "second try", B: "b rerun"}  # recorded_at decides there
    assert store.stored_status([A, B]) == {A: "ok", B: "ok"}
    assert store.stored_status([A, B, *[f"{i:016x}" for i in range(10)]]) == {A: "ok", B: "ok"}
    assert len(store.load_trajectory(A)) == 2
    assert store.query("SELECT count(*) AS n FROM runs WHERE revision IS NULL")["n"][0] == 2
    store.write_segment([{"run_id": B, "status": "ok", "message": "b third"}])
    assert messages(store)[B] == "b third"
    assert store.query(f"SELECT revision FROM runs WHERE run_id = '{B}'")["revision"][0] == 1
    store.compact()
    assert messages(store) == {A: "second try", B: "b third"}
    store.gc()
    assert messages(store) == {A: "second try", B: "b third"}
    assert store.verify() == []


def test_gc_keeps_the_only_verified_copy(tmp_path):
    store = Store(tmp_path / "s", auto_compact=None)
    store.write_segment([{"run_id": A, "status": "ok", "message": "old"}],
                        pd.DataFrame({"run_id": [A], "t": [0.0]}))
    new = store.write_segment([{"run_id": A, "status": "ok", "message": "new"}],
                              pd.DataFrame({"run_id": [A], "t": [1.0]}))
    with open(new / "trajectories.parquet", "r+b") as fh:  # bit rot in the newer copy
        fh.seek(10)
        fh.write(b"\xff\xff\xff\xff")
    summary = store.gc()
    assert summary["records_removed"] == 0 and summary["segments_removed"] == 0
    assert any("fail verification" in s for s in summary["left_alone"])
    assert len([d for d in (store.root / "segments").iterdir()
                if not d.name.startswith(".")]) == 2


def test_compaction_merges_small_segments_keeping_every_view(tmp_path, monkeypatch):
    from nhstab.store import maintenance

    monkeypatch.setattr(maintenance, "MERGE_AT", 40)
    store = Store(tmp_path / "s", auto_compact=None)
    ids = [f"{i:016x}" for i in range(40)]
    for r in ids:  # one run per segment, as the basic sweeper writes
        store.write_segment([{"run_id": r, "status": "failed", "message": "first", "k": 1}],
                            pd.DataFrame({"run_id": [r] * 2, "t": [0.0, 0.1]}))
    for r in ids[:10]:  # re-runs: the same runs again, later
        store.write_segment([{"run_id": r, "status": "ok", "message": "second", "k": 2}],
                            pd.DataFrame({"run_id": [r] * 3, "t": [0.0, 0.1, 0.2]}))
    cols = "run_id, status, message, k, revision, recorded_at, has_trajectory, trajectory_rows"
    before = store.query(f"SELECT {cols} FROM runs ORDER BY run_id")
    traj = store.query("SELECT * FROM trajectories ORDER BY run_id, t")
    info = store.compact()
    assert info["merged_segments"] >= 40
    assert len(store.snapshot().segments) <= 3
    pd.testing.assert_frame_equal(store.query(f"SELECT {cols} FROM runs ORDER BY run_id"), before)
    pd.testing.assert_frame_equal(store.query("SELECT * FROM trajectories ORDER BY run_id, t"),
                                  traj)
    assert store.stored_status(ids) == {r: ("ok" if i < 10 else "failed")
                                        for i, r in enumerate(ids)}
    assert store.stored_status(ids[:3]) == {r: "ok" for r in ids[:3]}
    assert len(store.load_trajectory(ids[0])) == 3 and len(store.load_trajectory(ids[20])) == 2
    assert store.verify() == []
    reader = Store(store.root)  # without the index, the merged manifests alone order records
    for f in (store.root / "index").iterdir():
        f.rename(tmp_path / f.name)
    assert reader.stored_status(ids) == store.stored_status(ids[:0]) | {
        r: ("ok" if i < 10 else "failed") for i, r in enumerate(ids)}
    pd.testing.assert_frame_equal(reader.query(f"SELECT {cols} FROM runs ORDER BY run_id"),
                                  before)
    for f in tmp_path.iterdir():
        if f.name.startswith(("index-", "records-")):
            f.rename(store.root / "index" / f.name)
    store.gc()  # the superseded first records go; the views stay
    pd.testing.assert_frame_equal(store.query(f"SELECT {cols} FROM runs ORDER BY run_id"), before)
    assert store.verify() == []


def test_sequence_orders_runs_as_stored_whatever_the_writers_clocks(tmp_path, monkeypatch,
                                                                     capsys):
    """``sequence`` is 1 + the highest stored when a segment is committed: a run stored after
    another orders after it even if its writer's clock is hours behind; ``nhstab runs list``
    lists in that order (it sorted by ``recorded_at``, the writer's clock)."""
    from runner.cli import run as nhstab_cli

    store = Store(tmp_path / "s", auto_compact=None)
    ids = [f"{i:016x}" for i in (9, 3, 7, 1)]
    store.write_segment([{"run_id": ids[0], "status": "ok"}])
    skew(monkeypatch, 5)  # the next writer's clock is 5 h behind
    store.write_segment([{"run_id": ids[1], "status": "ok"}])
    store.compact()  # the order survives compaction (the index keeps the highest sequence)
    skew(monkeypatch, -3)  # and this one's 3 h ahead
    store.write_segment([{"run_id": ids[2], "status": "ok"}, {"run_id": ids[3], "status": "ok"}])
    seq = store.query("SELECT run_id, sequence FROM runs ORDER BY sequence, run_id")
    assert seq["run_id"].tolist() == [ids[0], ids[1], ids[3], ids[2]]
    assert seq["sequence"].tolist() == [1, 2, 3, 3]  # one segment, one place
    monkeypatch.undo()
    for _ in range(300):  # merged small segments keep each record's place
        store.write_segment([{"run_id": "ffff" + f"{_:012x}", "status": "ok"}])
    store.compact()
    assert store.query("SELECT sequence FROM runs WHERE run_id = "
                       f"'{ids[1]}'")["sequence"][0] == 2
    capsys.readouterr()
    assert nhstab_cli(["runs", "list", "--store", str(store.root), "--columns", "run_id",
                       "--format", "csv", "--limit", "4"]) == 0
    out = capsys.readouterr().out.split()
    assert out[1:] == [ids[0], ids[1], ids[3], ids[2]], out


def test_a_store_without_sequences_lists_by_recorded_at(tmp_path, capsys):
    from runner.cli import run as nhstab_cli

    root = tmp_path / "old"
    shutil.copytree(DATA, root)
    store = Store(root, auto_compact=None)
    assert store.query("SELECT count(*) AS n FROM runs WHERE sequence IS NULL")["n"][0] == 2
    store.write_segment([{"run_id": "00000000000000c3", "status": "ok"}])
    assert nhstab_cli(["runs", "list", "--store", str(root), "--columns", "run_id",
                       "--format", "csv"]) == 0
    assert capsys.readouterr().out.split()[1:] == [A, B, "00000000000000c3"]
