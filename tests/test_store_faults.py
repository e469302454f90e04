"""The store under faults and abuse (issue 11): a read-only query gate, one line (not a
traceback) for every store failure, and a quarantine that leaves a store that verifies clean."""

from __future__ import annotations

import errno
import json

import pandas as pd
import pytest

from nhstab.store import QueryError, Store, StoreFault, _fs
from runner import cli


def rid(i: int) -> str:
    return f"{i:016x}"


@pytest.fixture
def store(tmp_path) -> Store:
    s = Store(tmp_path / "s", auto_compact=None)
    s.write_segment([{"run_id": rid(0), "status": "ok", "case": "bs_ppr_1", "k": 1.0}],
                    pd.DataFrame({"run_id": [rid(0)] * 2, "t": [0.0, 0.1]}))
    s.write_segment([{"run_id": rid(1), "status": "ok", "case": "bs_ppr_2", "k": 2.0}])
    return s


def segment_dirs(store: Store):
    return sorted(d for d in (store.root / "segments").iterdir() if not d.name.startswith("."))


def run_cli(capsys, *argv):
    code = cli.run(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


# -- the read-only gate ---------------------------------------------------------------------
@pytest.mark.parametrize("sql, why", [
    ("COPY (SELECT 1) TO '{seg}/records.parquet'", "COPY statements are not allowed"),
    ("SELECT 1; SELECT 2", "exactly one statement, got 2"),
    ("EXPLAIN ANALYZE SELECT * FROM runs", "EXPLAIN ANALYZE runs its statement"),
    ("SELECT * FROM read_csv('/etc/passwd')", "Permission Error"),
    ("SET enable_external_access = true", "SET statements are not allowed"),
    ("INSTALL httpfs", "not allowed"),
    ("ATTACH '{root}/x.db' AS x", "ATTACH statements are not allowed"),
    ("CREATE TABLE t AS SELECT 1", "CREATE statements are not allowed"),
    ("PRAGMA version", "PRAGMA statements are not allowed"),
])
def test_the_query_gate_refuses_anything_but_one_read_only_statement(store, sql, why):
    seg = segment_dirs(store)[0]
    before = (seg / "records.parquet").read_bytes()
    with pytest.raises(QueryError, match=why):
        store.query(sql.format(seg=seg, root=store.root))
    assert (seg / "records.parquet").read_bytes() == before
    assert not (store.root / "x.db").exists()
    assert store.verify() == []


@pytest.mark.parametrize("sql", [
    "SELECT count(*) FROM runs", "WITH a AS (SELECT * FROM runs) SELECT * FROM a",
    "FROM runs", "DESCRIBE runs", "SHOW TABLES", "EXPLAIN SELECT * FROM runs",
    "SUMMARIZE runs", "SELECT * FROM trajectories",
    "SELECT count(*) FROM read_parquet('{root}/segments/*/records.parquet')",
])
def test_the_query_gate_accepts_read_only_statements(store, sql):
    assert len(store.query(sql.format(root=store.root))) >= 1


def test_where_text_goes_through_the_gate(store):
    seg = segment_dirs(store)[0]
    with pytest.raises(QueryError, match="exactly one statement"):
        store.load_runs(f"true); COPY (SELECT 1) TO '{seg}/records.parquet'; SELECT (1")
    assert store.verify() == []


def test_an_sql_keyword_column_gets_a_quoting_hint(store, capsys):
    code, _, err = run_cli(capsys, "query", "--store", str(store.root), "SELECT case FROM runs")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert 'case is an SQL keyword: quote it as a column name, "case"' in err
    code, out, _ = run_cli(capsys, "query", "--store", str(store.root),
                           'SELECT "case" FROM runs ORDER BY 1')
    assert code == 0 and "bs_ppr_1" in out


def test_cli_query_refusals_are_one_line_exit_2(store, capsys):
    code, _, err = run_cli(capsys, "query", "--store", str(store.root),
                           "SELECT * FROM read_csv('/etc/passwd')")
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    code, _, err = run_cli(capsys, "runs", "list", "--store", str(store.root), "--where",
                           "nope = 1")
    assert code == 2 and err.count("\n") == 1 and 'column "nope" not found' in err


def test_report_where_binder_error_is_one_line(store, capsys, tmp_path):
    code, _, err = run_cli(capsys, "report", "--store", str(store.root), "--where", "nope=1",
                           "-o", str(tmp_path / "r.html"))
    assert code == 2 and err.count("\n") == 1 and "Binder Error" in err


# -- corrupt files, quarantine --------------------------------------------------------------
def test_corrupt_records_are_a_store_fault_and_repair_quarantines_them(store, capsys):
    bad = segment_dirs(store)[1]
    (bad / "records.parquet").write_bytes(b"garbage")
    with pytest.raises(StoreFault, match="runs verify --repair"):
        store.query("SELECT * FROM runs")
    code, _, err = run_cli(capsys, "query", "--store", str(store.root), "SELECT * FROM runs")
    assert code == 1 and err.count("\n") == 1 and "Traceback" not in err
    code, out, _ = run_cli(capsys, "runs", "verify", "--store", str(store.root))
    assert code == 1 and ("unreadable_parquet" in out or "size_mismatch" in out)
    code, out, _ = run_cli(capsys, "runs", "verify", "--store", str(store.root), "--repair")
    assert code == 0, out
    assert f"quarantined segments/{bad.name} -> quarantine/{bad.name} (1 run(s): {rid(1)})" in out
    assert "no problem found (1 runs)" in out
    assert (store.root / "quarantine" / bad.name / "records.parquet").read_bytes() == b"garbage"
    assert store.query("SELECT run_id FROM runs")["run_id"].tolist() == [rid(0)]
    assert store.stored_status([rid(0), rid(1)]) == {rid(0): "ok"}  # rid(1) runs again


def test_a_garbage_manifest_does_not_break_readers_and_is_quarantined(store):
    bad = segment_dirs(store)[1]
    (bad / "manifest.json").write_text("{not json")
    assert store.stored_status([rid(0), rid(1)]) == {rid(0): "ok"}
    with store.claim([rid(0), rid(1)]) as mine:
        assert list(mine) == [rid(1)]
    (problem,) = store.verify()
    assert problem.kind == "bad_manifest" and problem.run_ids == (rid(1),)
    summary = store.repair()
    assert summary["runs"] == [rid(1)] and store.verify() == []


def test_a_manifest_missing_a_key_is_reported_not_raised(store):
    bad = segment_dirs(store)[0]
    man = json.loads((bad / "manifest.json").read_text())
    del man["trajectory_index"]["row_group"]
    man.pop("checksum")  # as a writer without the seal would have written it
    (bad / "manifest.json").write_text(json.dumps(man))
    (problem,) = store.verify()
    assert problem.kind == "bad_manifest" and "'row_group' missing" in problem.detail
    assert problem.run_ids == (rid(0),)
    store.repair()
    assert store.verify() == []


def test_a_corrupt_compacted_file_is_moved_aside_and_rebuilt(store):
    store.compact()
    (rec,) = (store.root / "index").glob("records-*.parquet")
    rec.write_bytes(b"garbage")
    with pytest.raises(StoreFault):
        store.query("SELECT * FROM runs")
    summary = store.repair()
    assert summary["runs"] == [] and summary["compaction"]["changed"]
    assert sorted(store.query("SELECT run_id FROM runs")["run_id"]) == [rid(0), rid(1)]
    assert store.verify() == []


# -- a store that cannot be written ---------------------------------------------------------
def _read_only(monkeypatch):
    def refuse(path, data, durable):
        raise OSError(errno.EROFS, "Read-only file system", str(path))
    monkeypatch.setattr(_fs, "_write_file", refuse)


@pytest.mark.parametrize("argv", [["runs", "gc"], ["compact"], ["runs", "verify", "--repair"]])
def test_maintenance_on_a_read_only_store_is_one_line_exit_1(store, capsys, monkeypatch, argv):
    _read_only(monkeypatch)
    code, _, err = run_cli(capsys, *argv, "--store", str(store.root))
    assert code == 1 and err.count("\n") == 1, err
    assert "Read-only file system" in err and str(store.root) in err


def test_nhstab_run_m_on_a_read_only_store_is_one_line_exit_1(tmp_path, capsys, monkeypatch):
    from runner.app import run_cli as nhstab_run

    _read_only(monkeypatch)
    code = nhstab_run(["-m", "case=bs_ppr_1", "fidelity=thesis,chained", "sim.horizon=0.1",
                       f"store.root={tmp_path / 'res'}", f"hydra.run.dir={tmp_path / 'out'}",
                       f"hydra.sweep.dir={tmp_path / 'multirun'}"])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1, err
    assert "store: Read-only file system" in err and str(tmp_path / "res") in err


# -- bounded memory -------------------------------------------------------------------------
def test_a_long_lived_reader_keeps_only_the_published_index_generations(tmp_path):
    from nhstab.store import query

    writer = Store(tmp_path / "s", auto_compact=None)
    reader = Store(tmp_path / "s")
    for i in range(12):  # a poller watching a sweep that compacts as it goes
        writer.write_segment([{"run_id": rid(i), "status": "ok"}])
        writer.compact()
        assert len(reader.query("SELECT * FROM runs")) == i + 1
        assert len(reader._indexes) <= query.CACHE_GENERATIONS


# -- the smaller ones -----------------------------------------------------------------------
def test_a_failing_directory_fsync_is_raised_not_swallowed(tmp_path, monkeypatch):
    import os

    store = Store(tmp_path / "s")
    store.write_segment([{"run_id": rid(0), "status": "ok"}])
    real = os.fsync

    def fsync(fd):
        import stat

        if stat.S_ISDIR(os.fstat(fd).st_mode):
            raise OSError(errno.EIO, "Input/output error")
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    with pytest.raises(OSError, match="Input/output error"):
        store.write_segment([{"run_id": rid(1), "status": "ok"}])
    monkeypatch.setattr(os, "fsync", lambda fd: (_ for _ in ()).throw(
        OSError(errno.EINVAL, "Invalid argument")) if __import__("stat").S_ISDIR(
        os.fstat(fd).st_mode) else real(fd))
    store.write_segment([{"run_id": rid(2), "status": "ok"}])  # "not supported here": fine


def test_new_directories_are_fsynced_into_their_parents(tmp_path, monkeypatch):
    synced = []
    real = _fs.fsync_dir
    monkeypatch.setattr(_fs, "fsync_dir", lambda p: (synced.append(str(p)), real(p)))
    Store(tmp_path / "a" / "s").write_segment([{"run_id": rid(0), "status": "ok"}])
    for d in (tmp_path, tmp_path / "a", tmp_path / "a" / "s"):
        assert str(d) in synced


def test_a_live_appender_on_another_host_keeps_its_temporary_segment(tmp_path):
    import os
    import time

    store = Store(tmp_path / "s", stale_after=60)
    store.write_segment([{"run_id": rid(0), "status": "ok"}])
    tmp = store.root / "segments" / ".tmp_other-node_4242_abcd_20260101T000000Z_x"
    tmp.mkdir()
    (tmp / "chunk").write_bytes(b"being appended")  # fresh: the writer is alive
    old = time.time() - 3600
    os.utime(tmp, (old, old))  # the directory itself was made an hour ago
    assert store.remove_leftovers() == 0 and tmp.exists()
    os.utime(tmp / "chunk", (old, old))  # silent for an hour: abandoned
    assert store.remove_leftovers() == 1 and not tmp.exists()
