"""Compaction: merge every segment's run records into one file per generation (docs/store.md).

A generation ``k`` is ``index/records-<k>.parquet`` (the latest record of every run in the
segments it covers, sorted by run id) plus ``index/index-<k>.json``, which names that file and
every covered segment. The JSON is published last with ``link`` (create-if-absent, atomic on
NFS too), so readers see generation ``k`` completely or not at all; segments are never touched,
so a crash at any point loses nothing and leaves at most hidden ``.tmp_*`` files.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import duckdb

from . import _fs
from .query import (
    INDEX_FORMAT,
    INDEX_VERSION,
    LATEST_ORDER,
    Snapshot,
    _sql_str,
    all_records_sql,
    index_files,
)

#: rows per row group of a compacted file: small enough that looking one run up by its
#: run-id statistics decodes little, large enough that the footer stays small
COMPACT_ROW_GROUP = 16384
#: published generations kept: the current one and its predecessor, which readers that took
#: their snapshot just before the switch may still be reading
KEEP_GENERATIONS = 2


def _index_name(gen: int) -> str:
    return f"index-{gen:010d}.json"


def _records_name(gen: int) -> str:
    return f"records-{gen:010d}.parquet"


def build_generation(snap: Snapshot, *, durable: bool = True) -> dict:
    """Write the next generation from ``snap``; see :meth:`nhstab.store.Store.compact`."""
    t0 = time.perf_counter()
    index_dir = snap.root / "index"
    index_dir.mkdir(parents=True, exist_ok=True)
    prev = snap.index
    covered = set(snap.segments)
    if prev is not None and not snap.uncovered and not snap.gone:
        return {"changed": False, "generation": prev.generation, "segments": len(covered),
                "runs": sum(int(f.get("rows", 0)) for f in prev.files.values()),
                "seconds": time.perf_counter() - t0}
    published = index_files(snap.root)
    gen = (published[0][0] if published else 0) + 1
    base = all_records_sql(snap)
    if base is None:
        return {"changed": False, "generation": 0, "segments": 0, "runs": 0,
                "seconds": time.perf_counter() - t0}
    name = _records_name(gen)
    tmp = index_dir / _fs.tmp_name(name)
    final = index_dir / name
    try:
        con = duckdb.connect(":memory:")
        try:
            con.execute(
                f"COPY (SELECT * FROM ({base}) QUALIFY row_number() OVER (PARTITION BY run_id "
                f"ORDER BY {LATEST_ORDER}) = 1 ORDER BY run_id) TO {_sql_str(tmp)} "
                f"(FORMAT parquet, COMPRESSION zstd, ROW_GROUP_SIZE {COMPACT_ROW_GROUP})"
            )
            n_runs = con.execute(
                f"SELECT count(*) FROM read_parquet({_sql_str(tmp)})").fetchone()[0]
        finally:
            con.close()
        if durable:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        size, digest = _fs.file_digest(tmp)
        tmp.replace(final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    traj = set(snap.traj_segments())
    body = {
        "format": INDEX_FORMAT,
        "version": INDEX_VERSION,
        "generation": gen,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "host": _fs.hostname(),
        "files": {name: {"size": size, "sha256": digest, "rows": int(n_runs)}},
        "segments": sorted(covered),
        "traj_segments": sorted(covered & traj),
    }
    data = json.dumps(body, separators=(",", ":")).encode()
    if not publish_index(index_dir / _index_name(gen), data, durable=durable):
        final.unlink(missing_ok=True)  # another compactor published this generation first
        return {"changed": False, "generation": gen, "segments": len(covered),
                "runs": int(n_runs), "seconds": time.perf_counter() - t0,
                "skipped": f"generation {gen} was published concurrently"}
    removed = drop_old_generations(snap.root)
    return {"changed": True, "generation": gen, "segments": len(covered), "runs": int(n_runs),
            "generations_removed": removed, "seconds": time.perf_counter() - t0}


def publish_index(path: Path, data: bytes, *, durable: bool = True) -> bool:
    """Publish an index file if its generation is still free (the commit point of compaction)."""
    return _fs.link_bytes_exclusive(path, data, durable=durable)


def orphan_files(root: Path) -> list[Path]:
    """Compacted files whose generation has no index JSON: left by a compaction killed before
    it published, or by one that lost the race to publish. Safe to delete only while holding
    the maintenance lock (a compaction in progress has such a file until it publishes)."""
    published = {g for g, _ in index_files(root)}
    out = []
    for p in (root / "index").glob("records-*.parquet"):
        try:
            g = int(p.name[len("records-"):-len(".parquet")])
        except ValueError:
            continue
        if g not in published:
            out.append(p)
    return sorted(out)


def drop_old_generations(root: Path, keep: int = KEEP_GENERATIONS) -> int:
    """Remove generations older than the ``keep`` newest (index JSON first, then its file) and
    orphaned compacted files. Call with the maintenance lock held."""
    index_dir = root / "index"
    removed = 0
    for gen, path in index_files(root)[keep:]:
        path.unlink(missing_ok=True)
        _fs.excl_marker(path).unlink(missing_ok=True)  # see link_bytes_exclusive
        (index_dir / _records_name(gen)).unlink(missing_ok=True)
        removed += 1
    for p in orphan_files(root):
        p.unlink(missing_ok=True)
    return removed
