"""Integrity on read (issue 24, item 2): bytes flipped at random offsets of any file of a store
are a one-line StoreFault naming the file, or (where the flip is outside what the read uses)
the values as written, never other values (docs/store.md, "Integrity on read")."""

from __future__ import annotations

import hashlib
import os
import random

import numpy as np
import pandas as pd
import pytest
from runner_util import raw_record_ids

from nhstab.store import Store, StoreFault, integrity
from runner import cli
from runner.app import run_cli


@pytest.fixture(autouse=True)
def column_checks(monkeypatch):
    """Queries check the columns they read whatever the size of the files (in a store, only
    where more than ``integrity.COLUMN_CHECK_BYTES`` are unchecked): the test files are small."""
    monkeypatch.setattr(integrity, "COLUMN_CHECK_BYTES", 0)


def rid(i: int) -> str:
    return f"{i:016x}"


def traj(ids, n=300):
    return pd.DataFrame({"run_id": np.repeat(ids, n), "t": np.tile(np.arange(n) * 0.01, len(ids)),
                         "x4": np.arange(len(ids) * n, dtype=float) * 1.25,
                         "v2": np.sin(np.arange(len(ids) * n, dtype=float))})


def records(ids):
    return [{"run_id": r, "status": "ok", "controller": "asmc", "peak_v2": 6.02 + i,
             "settling_s": 1.5 * i} for i, r in enumerate(ids)]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A store with compacted tiers (index records, index JSON), covered segments and one
    uncovered segment, each with trajectories; and what every read gives back intact."""
    root = tmp_path_factory.mktemp("integrity") / "s"
    store = Store(root, auto_compact=None, row_group_rows=600)
    for k in range(3):
        ids = [rid(10 * k + i) for i in range(4)]
        store.write_segment(records(ids), traj(ids))
        if k == 1:
            store.compact()
    return root, read_all(Store(root))


#: a query that reads some columns only (a query checks the columns it reads)
X4 = "SELECT run_id, max(x4) AS m FROM trajectories WHERE t > 1 GROUP BY 1 ORDER BY 1"


def read_all(store: Store) -> dict:
    ids = sorted(store.query("SELECT run_id FROM runs")["run_id"])
    return {
        "runs": store.query("SELECT * EXCLUDE (recorded_at) FROM runs ORDER BY run_id"),
        "traj": store.query("SELECT * FROM trajectories ORDER BY run_id, t"),
        "x4": store.query(X4),
        "status": store.stored_status(ids),
        "one": {r: store.load_trajectory(r) for r in ids},
    }


def kinds(root):
    segs = sorted(d for d in (root / "segments").iterdir() if not d.name.startswith("."))
    index = sorted((root / "index").glob("index-*.json"))[-1]
    return {
        "index records": sorted((root / "index").glob("records-*.parquet"))[-1],
        "index JSON": index,
        "segment records": segs[-1] / "records.parquet",
        "covered segment records": segs[0] / "records.parquet",
        "trajectories": segs[0] / "trajectories.parquet",
        "uncovered trajectories": segs[-1] / "trajectories.parquet",
        "manifest": segs[-1] / "manifest.json",
        "covered manifest": segs[0] / "manifest.json",
    }


def same(a, b) -> bool:
    if isinstance(a, pd.DataFrame):
        return a.equals(b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    return a == b


def checked_reads(store: Store, intact: dict, path) -> list[str]:
    """Each read either gives the intact values or fails with a StoreFault naming ``path``
    (a flipped manifest or index may also make a run look unstored: then it is re-run, no
    value is read); returns what happened per read."""
    seen = []
    ids = list(intact["status"])
    reads = {
        "runs": lambda: store.query("SELECT * EXCLUDE (recorded_at) FROM runs ORDER BY run_id"),
        "traj": lambda: store.query("SELECT * FROM trajectories ORDER BY run_id, t"),
        "x4": lambda: store.query(X4),
        "status": lambda: store.stored_status(ids),
        "one": lambda: {r: store.load_trajectory(r) for r in ids},
    }
    for name, read in reads.items():
        try:
            got = read()
        except StoreFault as exc:
            text = str(exc)
            assert "\n" not in text and str(path) in text, text
            seen.append(f"{name}: fault")
            continue
        except KeyError as exc:  # a run the damaged manifest no longer lists as stored
            assert name == "one" and path.name == "manifest.json", exc
            seen.append(f"{name}: not stored")
            continue
        if name == "status" and path.suffix == ".json":
            # a damaged manifest is not a valid one: its runs are not stored (re-run), the
            # others keep their status
            assert all(intact["status"][r] == s for r, s in got.items())
        else:
            assert same(intact[name], got), f"{name} read other values after a flip in {path}"
        seen.append(f"{name}: intact")
    return seen


@pytest.mark.parametrize("kind", ["index records", "index JSON", "segment records",
                                  "covered segment records", "trajectories",
                                  "uncovered trajectories", "manifest", "covered manifest"])
def test_flipped_bytes_are_a_fault_naming_the_file_never_a_value(built, kind):
    root, intact = built
    path = kinds(root)[kind]
    original = path.read_bytes()
    rng = random.Random(f"integrity-{kind}")
    faults = 0
    try:
        for _ in range(8):
            data = bytearray(original)
            at = rng.randrange(len(data))
            width = rng.choice([1, 4, 16])
            for i in range(at, min(at + width, len(data))):
                data[i] ^= rng.randrange(1, 256)
            path.write_bytes(bytes(data))
            seen = checked_reads(Store(root), intact, path)
            faults += any("fault" in s for s in seen)
    finally:
        path.write_bytes(original)
    assert same(read_all(Store(root)), intact)
    # a damaged index is passed over (the segments are read instead); the records of covered
    # segments are read by no reader (the index holds them): only verify finds those
    if kind not in ("index JSON", "covered segment records"):
        assert faults > 0


def _flip_through(path, column, width, spots, read):
    """Flip ``width`` bytes at ``spots`` offsets spread over ``column``'s chunk of ``path``
    (row group 0); ``read()`` after each must give the intact values or a StoreFault naming
    the file. Returns how many flips were faults."""
    import pyarrow.parquet as pq

    md = pq.read_metadata(path).row_group(0)
    col = next(md.column(i) for i in range(md.num_columns)
               if md.column(i).path_in_schema == column)
    lo = col.dictionary_page_offset or col.data_page_offset
    hi = lo + col.total_compressed_size
    original = path.read_bytes()
    intact = read()
    faults = 0
    try:
        for k in range(spots):
            at = lo + 32 + (hi - lo - 64 - width) * k // max(spots - 1, 1)
            data = bytearray(original)
            data[at:at + width] = bytes(b ^ 0x5A for b in data[at:at + width])
            path.write_bytes(bytes(data))
            try:
                got = read()
            except StoreFault as exc:
                assert str(path) in str(exc) and "\n" not in str(exc)
                faults += 1
                continue
            assert same(intact, got), f"a flip at byte {at} of {path} was read as values"
    finally:
        path.write_bytes(original)
    return faults


def test_flipped_bytes_in_a_data_page_read_by_duckdb_are_a_fault(tmp_path, capsys):
    """The issue's reproduction: 16 flipped bytes in an index records file made `nhstab
    query` print peak_v2 = 1.04e+301 (DuckDB verifies no page checksum)."""
    store = Store(tmp_path / "s", auto_compact=None)
    rng = np.random.default_rng(7)
    ids = [rid(i) for i in range(2000)]
    store.write_segment([{"run_id": r, "status": "ok", "peak_v2": float(v)}
                         for r, v in zip(ids, rng.normal(6.0, 1.0, len(ids)), strict=True)])
    store.compact()
    path = sorted((tmp_path / "s" / "index").glob("records-*.parquet"))[-1]
    faults = _flip_through(path, "peak_v2", 16, 24, lambda: Store(tmp_path / "s").query(
        "SELECT run_id, peak_v2 FROM runs ORDER BY run_id"))
    assert faults == 24
    data = bytearray(path.read_bytes())
    at = len(data) // 3
    data[at:at + 16] = bytes(b ^ 0x5A for b in data[at:at + 16])
    path.write_bytes(bytes(data))
    code = cli.run(["query", "--store", str(tmp_path / "s"), "SELECT run_id, peak_v2 FROM runs"])
    out, err = capsys.readouterr()
    assert code == 1 and len(err.strip().splitlines()) == 1 and str(path) in err, err
    assert "peak_v2" not in out


def test_flipped_bytes_in_trajectory_values_are_a_fault(tmp_path):
    """The issue's second case: 64 flipped bytes in a trajectories.parquet silently changed 64
    x4 values (lz4 keeps such values as literals: a flip decodes)."""
    store = Store(tmp_path / "s", auto_compact=None)
    rng = np.random.default_rng(3)
    ids = [rid(i) for i in range(4)]
    frame = pd.DataFrame({"run_id": np.repeat(ids, 2000), "t": np.tile(np.arange(2000) * 0.01, 4),
                          "x4": rng.normal(size=8000)})
    seg = store.write_segment(records(ids), frame)
    path = seg / "trajectories.parquet"
    for read in (lambda: Store(tmp_path / "s").load_trajectory(ids[0]),
                 lambda: Store(tmp_path / "s").query(
                     "SELECT * FROM trajectories ORDER BY run_id, t")):
        assert _flip_through(path, "x4", 64, 8, read) == 8


def test_a_file_is_checked_once_per_process(built, monkeypatch):
    root, intact = built
    integrity.verified_files().clear()
    calls = []
    for name in ("_digest", "read_metadata"):
        real = getattr(integrity, name)
        monkeypatch.setattr(integrity, name, lambda *a, real=real: calls.append(a) or real(*a))
    for sql in ("SELECT max(peak_v2) FROM runs", "SELECT * FROM trajectories"):
        Store(root).query(sql)
        first = len(calls)
        Store(root).query(sql)
        assert first > 0 and len(calls) == first


def test_a_file_rewritten_in_place_with_its_mtime_restored_is_checked_again(tmp_path):
    """The process's cache of checked files is keyed by size, mtime, inode and ctime: a flip
    written in place, size kept and mtime put back (``touch -d``), still changes the ctime."""
    store = Store(tmp_path / "s", auto_compact=None)
    ids = [rid(i) for i in range(4)]
    seg = store.write_segment(records(ids), traj(ids, 500))
    path = seg / "trajectories.parquet"
    sql = "SELECT max(x4) AS m FROM trajectories"
    intact = store.query(sql, rows=True)
    st = os.stat(path)
    lo, hi = _chunk(path, "x4")
    original = path.read_bytes()
    data = bytearray(original)
    data[(lo + hi) // 2] ^= 0x5A
    with open(path, "r+b") as fh:
        fh.write(bytes(data))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert (os.stat(path).st_size, os.stat(path).st_mtime_ns) == (st.st_size, st.st_mtime_ns)
    with pytest.raises(StoreFault, match=str(path)):
        store.query(sql, rows=True)
    path.write_bytes(original)
    assert store.query(sql, rows=True) == intact


def _chunk(path, column):
    import pyarrow.parquet as pq

    md = pq.read_metadata(path).row_group(0)
    col = next(md.column(i) for i in range(md.num_columns)
               if md.column(i).path_in_schema == column)
    lo = col.dictionary_page_offset or col.data_page_offset
    return lo, lo + col.total_compressed_size


def test_a_query_checks_the_columns_it_reads_and_every_byte_outside_columns(tmp_path):
    """A query hashes only the chunks of the columns its plan reads (and the bytes outside any
    column chunk: magic, footer): a flip in a column it does not read leaves its values
    intact, a flip in one it reads, or outside the chunks, is the fault naming the file."""
    store = Store(tmp_path / "s", auto_compact=None)
    ids = [rid(i) for i in range(4)]
    seg = store.write_segment(records(ids), traj(ids, 500))
    path = seg / "trajectories.parquet"
    entry = store.manifest(seg.name)["files"]["trajectories.parquet"]
    assert sorted(entry["column_crc32"]) == ["run_id", "t", "v2", "x4"]
    x4 = "SELECT max(x4) AS m FROM trajectories WHERE t > 1"
    v2 = "SELECT sum(v2) AS m FROM trajectories"
    intact = {sql: Store(store.root).query(sql, rows=True) for sql in (x4, v2)}
    original = path.read_bytes()
    lo, hi = _chunk(path, "v2")
    outside = len(original) - 20  # in the footer
    try:
        for at, faults in ((lo + (hi - lo) // 2, {v2}), (outside, {x4, v2})):
            data = bytearray(original)
            data[at:at + 4] = bytes(b ^ 0x5A for b in data[at:at + 4])
            path.write_bytes(bytes(data))
            for sql in (x4, v2):
                integrity.verified_files().clear()
                if sql in faults:
                    with pytest.raises(StoreFault, match=str(path)):
                        Store(store.root).query(sql, rows=True)
                else:
                    assert Store(store.root).query(sql, rows=True) == intact[sql]
    finally:
        path.write_bytes(original)


def test_the_columns_a_query_reads_come_from_its_plan(built):
    """``query.read_columns``: the projections and filters of the plan's Parquet scans (a
    column used only in a filter included), None where the plan cannot tell."""
    from nhstab.store import query

    root, _ = built
    snap = Store(root).snapshot()
    con = query.connect(snap)
    try:
        text = query.read_columns(con, "SELECT max(x4) FROM trajectories WHERE t > ?", [1.0])
        assert "x4" in text and "t" in text and "v2" not in text
        assert "v2" in query.read_columns(con, "SELECT tr FROM trajectories tr LIMIT 1")
        assert query.read_columns(con, "EXPLAIN SELECT 1") is None
    finally:
        con.close()


# -- every store fault is one line naming the file (issue 24, item 6) -----------------------
def small_store(root) -> Store:
    store = Store(root, auto_compact=None)
    for k in range(3):
        ids = [rid(10 * k + i) for i in range(3)]
        store.write_segment(records(ids), traj(ids, 50))
    store.compact()
    return store


def segs(root):
    return sorted(d for d in (root / "segments").iterdir() if not d.name.startswith("."))


def truncate(path, n=None):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2 if n is None else n])


def one_line_naming(capsys, argv, path, code=1):
    got = cli.run(argv)
    _, err = capsys.readouterr()
    assert got == code and len(err.strip().splitlines()) == 1 and str(path) in err, err
    assert len(err.strip()) <= 300 + len(str(path))


def test_a_half_truncated_index_file_is_a_fault_for_readers(tmp_path):
    small_store(tmp_path / "s")
    path = sorted((tmp_path / "s" / "index").glob("records-*.parquet"))[-1]
    truncate(path)
    for ids in ([rid(0)], [rid(i) for i in range(30)]):  # by statistics, and by a scan
        with pytest.raises(StoreFault, match=str(path)):
            Store(tmp_path / "s").stored_status(ids)


def test_a_1000_byte_records_file_then_gc_is_one_line(tmp_path, capsys):
    root = tmp_path / "s"
    small_store(root)
    path = segs(root)[0] / "records.parquet"
    truncate(path, 1000)
    one_line_naming(capsys, ["runs", "gc", "--store", str(root)], path)


def test_a_deleted_index_and_a_truncated_segment_then_compact_is_one_line(tmp_path, capsys):
    import shutil

    root = tmp_path / "s"
    small_store(root)
    shutil.rmtree(root / "index")
    path = segs(root)[0] / "records.parquet"
    truncate(path)
    one_line_naming(capsys, ["compact", "--store", str(root)], path)


def test_a_truncated_trajectory_file_is_one_line_naming_it(tmp_path, capsys):
    root = tmp_path / "s"
    small_store(root)
    path = segs(root)[0] / "trajectories.parquet"
    truncate(path)
    with pytest.raises(StoreFault, match=str(path)):
        Store(root).load_trajectory(rid(0))
    one_line_naming(capsys, ["report", "--store", str(root), rid(0), "-o",
                             str(tmp_path / "r.html")], path)


def test_a_full_disk_names_the_file(tmp_path, monkeypatch):
    """pyarrow says "Error writing bytes to file ... No space left on device" naming no file."""
    import pyarrow.parquet as pq

    from nhstab.store import fault_message

    def full(*a, **k):
        raise OSError("Error writing bytes to file. Detail: [errno 28] No space left on device")

    monkeypatch.setattr(pq.ParquetWriter, "write_table", full)
    store = Store(tmp_path / "s", auto_compact=None)
    with pytest.raises(OSError) as info:
        store.write_segment(records([rid(0)]), traj([rid(0)], 5))
    line = fault_message(info.value)
    assert "No space left" in line and str(tmp_path / "s" / "segments") in line, line
    assert not [p for p in (tmp_path / "s" / "segments").iterdir()]  # nothing left behind


def test_a_full_disk_while_claiming_leaves_no_empty_temporary_file(tmp_path, monkeypatch):
    import errno
    import os

    from nhstab.store import _fs

    store = Store(tmp_path / "s", auto_compact=None)
    store.write_segment(records([rid(0)]))
    real = os.write

    def full(fd, data):
        if b"token" in data:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data)

    monkeypatch.setattr(_fs.os, "write", full)
    with pytest.raises(OSError, match="No space left"):
        with store.claim([rid(1), rid(2)]):
            pass
    monkeypatch.undo()
    assert list((tmp_path / "s" / "claims").iterdir()) == []
    assert store.verify() == []


@pytest.mark.parametrize("lease", [0, -5, float("nan"), float("inf"), "x", True])
def test_a_bad_store_lease_is_a_setting_error_naming_the_key(tmp_path, lease):
    from nhstab.store import SettingError

    with pytest.raises(SettingError, match=r"^store\.lease = "):
        Store.from_settings({"root": str(tmp_path / "s"), "lease": lease})


@pytest.mark.skipif(not hasattr(os, "fork"), reason="fork is POSIX only")
def test_checks_run_in_a_forked_child(tmp_path):
    """The background checks of a query work in a child forked after the parent used them
    (a fork has none of its parent's threads), and a mismatch is the fault naming the file."""
    f = tmp_path / "x.parquet"
    f.write_bytes(b"a" * 10_000)
    good = hashlib.sha256(f.read_bytes()).hexdigest()
    integrity.Checks([(f, 10_000, good, tmp_path / "m", None)]).wait()
    integrity.verified_files().clear()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child's exit code is the verdict
        try:
            integrity.Checks([(f, 10_000, "0" * 64, tmp_path / "m", None)]).wait()
        except StoreFault as exc:
            os._exit(0 if str(f) in str(exc) else 2)
        except BaseException:
            os._exit(3)
        os._exit(4)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


@pytest.mark.parametrize("sweeper", ["batched", "per_job"])
def test_a_half_truncated_index_file_then_a_sweep_is_one_line_and_loses_nothing(
        tmp_path, capsys, sweeper):
    """A sweep into a store whose newest index records file was cut in half: one line naming
    the file, exit 1, no traceback (before: 51 lines ending in ArrowInvalid, on both paths);
    every stored run is still in its segment, and after ``runs verify --repair`` the same
    sweep skips them and runs the rest."""
    root = tmp_path / "res"
    sweep = ["-m", f"hydra/sweeper={sweeper}", "controller=asmc", "plant=free_link",
             "ic=random_box", "sim.horizon=0.2", f"store.root={root}",
             f"hydra.run.dir={tmp_path / 'out'}", f"hydra.sweep.dir={tmp_path / 'multirun'}"]
    assert run_cli([*sweep, "ic.seed=range(3)"]) == 0
    assert cli.run(["compact", "--store", str(root)]) == 0
    stored = sorted(raw_record_ids(root))
    path = sorted((root / "index").glob("records-*.parquet"))[-1]
    truncate(path)
    capsys.readouterr()
    code = run_cli([*sweep, "ic.seed=range(4)"])
    err = capsys.readouterr().err
    assert code == 1 and len(err.strip().splitlines()) == 1 and str(path) in err, err
    assert "Traceback" not in err and len(err.strip()) <= 300 + len(str(path)), err
    assert sorted(raw_record_ids(root)) == stored
    assert cli.run(["runs", "verify", "--repair", "--store", str(root)]) == 0
    capsys.readouterr()
    assert run_cli([*sweep, "ic.seed=range(4)"]) == 0
    assert "1 ok, 0 diverged, 0 left_domain, 0 failed, 3 skipped" in capsys.readouterr().out
    assert sorted(Store(root).load_runs().run_id) == sorted({*stored, *raw_record_ids(root)})
