"""Integrity on read (issue 24, item 2): bytes flipped at random offsets of any file of a store
are a one-line StoreFault naming the file, or (where the flip is outside what the read uses)
the values as written, never other values (docs/store.md, "Integrity on read")."""

from __future__ import annotations

import random

import numpy as np
import pandas as pd
import pytest

from nhstab.store import Store, StoreFault, integrity
from runner import cli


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


def read_all(store: Store) -> dict:
    ids = sorted(store.query("SELECT run_id FROM runs")["run_id"])
    return {
        "runs": store.query("SELECT * EXCLUDE (recorded_at) FROM runs ORDER BY run_id"),
        "traj": store.query("SELECT * FROM trajectories ORDER BY run_id, t"),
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
        for _ in range(12):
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


def test_a_flipped_data_page_read_by_duckdb_is_a_fault(built, capsys):
    """The reproduction of the issue: 16 flipped bytes in an index records file made
    `nhstab query` print peak_v2 = 1.04e+301 (DuckDB verifies no page checksum)."""
    root, intact = built
    path = kinds(root)["index records"]
    original = path.read_bytes()
    import pyarrow.parquet as pq

    md = pq.read_metadata(path)
    col = md.schema.to_arrow_schema().get_field_index("peak_v2")
    at = md.row_group(0).column(col).data_page_offset + 40
    data = bytearray(original)
    data[at:at + 16] = bytes(b ^ 0x5A for b in data[at:at + 16])
    try:
        path.write_bytes(bytes(data))
        code = cli.run(["query", "--store", str(root), "SELECT run_id, peak_v2 FROM runs"])
        out, err = capsys.readouterr()
        assert code == 1 and len(err.strip().splitlines()) == 1 and str(path) in err, err
        assert "e+301" not in out and "peak_v2" not in out
    finally:
        path.write_bytes(original)


def test_a_file_is_checked_whole_once_per_process(built, monkeypatch):
    root, intact = built
    integrity.verified_files().clear()
    calls = []
    real = integrity._digest
    monkeypatch.setattr(integrity, "_digest", lambda p: calls.append(p) or real(p))
    Store(root).query("SELECT count(*) FROM runs")
    first = len(calls)
    Store(root).query("SELECT count(*) FROM runs")
    assert first > 0 and len(calls) == first
