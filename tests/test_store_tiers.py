"""Incremental compaction (issue 11): compacted records live in geometric tiers, so a store
written one run at a time rewrites each record O(log N) times, not once per compaction; the
views, re-runs, removed segments and readers' snapshots behave as with one compacted file."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import pyarrow.parquet as pq

from nhstab.store import Store, compaction


def rid(i: int) -> str:
    return f"{i:016x}"


def rec(i: int, **extra) -> dict:
    return {"run_id": rid(i), "status": "ok", "x": float(i), **extra}


def written_rows(store: Store, seen: set[str]) -> int:
    """Rows of the compacted files that appeared since ``seen`` (updated): what compaction
    wrote, whatever its bookkeeping says."""
    n = 0
    for p in sorted((store.root / "index").glob("records-*.parquet")):
        if p.name not in seen:
            seen.add(p.name)
            n += pq.read_metadata(p).num_rows
    return n


def test_rows_rewritten_grow_as_n_log_n_not_n_squared(tmp_path):
    store = Store(tmp_path / "s", durable=False, auto_compact=None)
    n, every = 240, 4  # fewer than MERGE_AT segments: no segment merging in the way
    seen: set[str] = set()
    total = 0
    for i in range(n):
        store.write_segment([rec(i)])
        if (i + 1) % every == 0:
            store.compact()
            total += written_rows(store, seen)
    compactions = n // every
    quadratic = sum(every * k for k in range(1, compactions + 1))  # one file per generation
    assert total <= n * (math.log2(compactions) + 2), (total, quadratic)
    assert total < quadratic / 3
    idx = store.snapshot().index
    assert len(idx.files) <= math.log2(compactions) + 2 and idx.disjoint
    df = store.query("SELECT run_id, x FROM runs ORDER BY run_id")
    assert df["run_id"].tolist() == [rid(i) for i in range(n)]
    assert df["x"].tolist() == [float(i) for i in range(n)]
    assert store.verify() == []


def test_tier_sizes_shrink_geometrically():
    tiers = []
    visible: set[str] = set()
    for k in range(200):  # 200 compactions of 10 new runs each
        seg = f"s{k}"
        visible.add(seg)
        merge = compaction.plan_merge(tiers, visible, 10)
        rows = 10 + sum(int(tiers[i][1]["rows"]) for i in merge)
        tiers = [t for i, t in enumerate(tiers) if i not in merge]
        tiers.append((f"f{k}", {"rows": rows, "segments": {seg: rows}}))
        sizes = [int(e["rows"]) for _, e in tiers]
        pairs = zip(sizes[:-1], sizes[1:], strict=True)
        assert all(a > compaction.TIER_RATIO * b for a, b in pairs), sizes
    assert sum(sizes) == 2000 and len(tiers) <= math.log2(200) + 1


def test_a_rerun_in_a_newer_tier_wins_and_the_view_has_one_row_per_run(tmp_path):
    store = Store(tmp_path / "s", durable=False, auto_compact=None)
    for i in range(40):
        store.write_segment([rec(i, msg="first")])
    store.compact()  # one big tier
    with store.claim([rid(3), rid(7)], skip_stored=False):
        store.write_segment([rec(3, msg="second"), rec(7, msg="second")])
    info = store.compact()  # a small new tier: the old tier is not rewritten
    assert info["rows_written"] == 2 and info["tiers"] == 2 and info["disjoint"] is False
    df = store.query("SELECT run_id, msg, revision FROM runs ORDER BY run_id")
    assert len(df) == 40 and df["run_id"].is_unique
    got = dict(zip(df["run_id"], df["msg"], strict=True))
    assert got[rid(3)] == got[rid(7)] == "second" and got[rid(4)] == "first"
    assert store.stored_status([rid(3), rid(4)]) == {rid(3): "ok", rid(4): "ok"}
    assert store.query("SELECT count(*) AS n FROM runs")["n"][0] == 40
    # gc drops the superseded records; the tier holding them is then mostly alive, and a
    # later full merge makes the tiers disjoint again
    store.gc()
    for i in range(40, 200):
        store.write_segment([rec(i, msg="later")])
    info = store.compact()
    assert store.snapshot().index.disjoint
    df = store.query("SELECT run_id, msg FROM runs ORDER BY run_id")
    assert len(df) == 200 and dict(zip(df["run_id"], df["msg"], strict=True))[rid(3)] == "second"
    assert store.verify() == []


def test_removed_segments_are_filtered_and_dead_tiers_rewritten(tmp_path):
    store = Store(tmp_path / "s", durable=False, auto_compact=None)
    for i in range(100):
        store.write_segment([rec(i)])
    store.compact()
    for i in range(100, 110):
        store.write_segment([rec(i)])
    store.compact()
    # supersede 30 of the big tier's runs by re-runs (one new segment: a small tier); gc
    # then deletes their old segments, and 30% of the big tier is dead
    store.write_segment([rec(i, msg="again") for i in range(30)])
    info = store.compact()
    assert info["tiers"] == 2 and info["rows_written"] == 40 and not info["disjoint"]
    before = store.query("SELECT run_id, msg FROM runs ORDER BY run_id")
    assert store.gc()["segments_removed"] == 30
    idx = store.snapshot().index
    assert [e["rows"] for e in idx.files.values()] == [110], "a tier 30% dead is rewritten"
    assert idx.disjoint
    after = store.query("SELECT run_id, msg FROM runs ORDER BY run_id")
    assert before.equals(after) and len(after) == 110
    assert store.verify() == []


def test_a_reader_of_the_previous_generation_keeps_its_tiers(tmp_path):
    store = Store(tmp_path / "s", durable=False, auto_compact=None)
    for i in range(30):
        store.write_segment([rec(i)])
    store.compact()
    old = store.snapshot()
    for i in range(30, 33):
        store.write_segment([rec(i)])
    store.compact()  # old is now the previous generation, kept
    assert all(p.exists() for p in old.index.file_paths())
    assert Store(store.root).query("SELECT count(*) AS n FROM runs")["n"][0] == 33


def test_a_version_1_index_is_read_and_rewritten_once(tmp_path):
    data = Path(__file__).resolve().parent / "data" / "store_before_revisions"
    root = tmp_path / "old"
    shutil.copytree(data, root)
    store = Store(root, auto_compact=None)
    before = store.query("SELECT run_id, status, message FROM runs ORDER BY run_id")
    store.write_segment([{"run_id": "00000000000000c3", "status": "ok"}])
    info = store.compact()
    assert info["changed"] and info["tiers"] == 1  # the version-1 file is merged in
    after = store.query("SELECT run_id, status, message FROM runs ORDER BY run_id")
    assert after.iloc[:len(before)].reset_index(drop=True).equals(before)
    assert store.verify() == []


def test_a_full_compaction_leaves_one_file_without_dead_rows(tmp_path):
    store = Store(tmp_path / "s", durable=False, auto_compact=None)
    for i in range(60):
        store.write_segment([rec(i)])
        if i % 7 == 6:
            store.compact()
    store.write_segment([rec(i, msg="again") for i in range(5)])
    store.compact()
    store.gc()  # superseded segments removed: dead rows in the tiers
    before = store.query("SELECT run_id, msg FROM runs ORDER BY run_id")
    assert len(store.snapshot().index.files) > 1
    info = store.compact(full=True)
    snap = store.snapshot()
    assert info["changed"] and len(snap.index.files) == 1 and not snap.gone
    assert snap.index.disjoint and info["rows_written"] == 60
    assert store.query("SELECT run_id, msg FROM runs ORDER BY run_id").equals(before)
    assert store.compact(full=True)["changed"] is False  # nothing left to do
    assert store.verify() == []
