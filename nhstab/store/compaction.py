"""Compaction: merge segments' run records into compacted files, tier by tier (docs/store.md).

A generation ``k`` is ``index/index-<k>.json``, which names its compacted files (*tiers*,
``index/records-<g>.parquet``, each written by some generation ``g <= k``, oldest first), the
segments each holds records of, and every segment it covers. Each tier holds at most one
record per run (the latest of its inputs), sorted by run id. Generation ``k + 1`` writes one
new file from the records of the uncovered segments and of the newest tiers whose live rows
are at most :data:`TIER_RATIO` times the rows merged so far (and of any tier with
:data:`DEAD_FRACTION` of its rows in removed segments); the other tiers are listed again,
untouched. So tiers grow geometrically: a record is rewritten O(log N) times over N runs
written (not once per compaction, as with a single compacted file: O(N^2) in total).

The JSON is published last with ``link`` (create-if-absent, atomic on NFS too), so readers see
generation ``k`` completely or not at all; segments and published tiers are never modified, so
a crash at any point loses nothing and leaves at most hidden ``.tmp_*`` files or an unpublished
compacted file (removed under the maintenance lock).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import duckdb
import pyarrow.parquet as pq

from . import _fs, integrity
from ._sql import sql_str
from .errors import naming
from .query import (
    INDEX_FORMAT,
    INDEX_VERSION,
    LATEST_ORDER,
    Snapshot,
    all_records_sql,
    index_files,
    parse_index,
    register_gone,
    tier_sql,
)
from .segments import MANIFEST, RECORDS, read_manifest

#: rows per row group of a compacted file: small enough that looking one run up by its
#: run-id statistics decodes little, large enough that the footer stays small
COMPACT_ROW_GROUP = 16384
#: published generations kept: the current one and its predecessor, which readers that took
#: their snapshot just before the switch may still be reading
KEEP_GENERATIONS = 2
#: a tier is merged into the new file when its live rows are at most this many times the rows
#: merged so far (newest tiers first): tiers then shrink geometrically from the oldest, so
#: there are O(log N) of them and each merge at least multiplies the size of the file a record
#: is in by 1 + 1/TIER_RATIO
TIER_RATIO = 2
#: a tier is rewritten (its dead rows dropped) once this fraction of its rows are records of
#: segments no longer visible (merged or deleted): each dead row is dropped once, so this
#: costs O(N) in total, and a reader never scans more than 1 / (1 - DEAD_FRACTION) times the
#: live rows
DEAD_FRACTION = 0.25



def _arrow_reader(rel, rows: int):
    """A relation's result as a pyarrow RecordBatchReader of ``rows``-row batches: DuckDB 2.0
    calls it ``to_arrow_reader`` (and deprecates ``fetch_arrow_reader``), 1.2 has only the
    latter (pyproject.toml allows duckdb >= 1.2; CI's lower-bounds step runs 1.2)."""
    try:
        return rel.to_arrow_reader(rows)
    except AttributeError:  # DuckDB 1.2 (a relation's unknown attribute is a column lookup)
        return rel.fetch_arrow_reader(rows)

def _index_name(gen: int) -> str:
    return f"index-{gen:010d}.json"


def _records_name(gen: int) -> str:
    return f"records-{gen:010d}.parquet"


def _segment_info(snap: Snapshot, seg: str) -> tuple[int, int]:
    """``(records, highest sequence)`` of an uncovered segment, from its manifest (0 if
    unreadable or absent)."""
    try:
        man = read_manifest(snap.segment_dir(seg))
        return int(man.get("n_runs") or 0), int(man.get("sequence") or 0)
    except (OSError, TypeError, ValueError):
        return 0, 0


def check_segment_files(root: Path, segs, name: str = RECORDS) -> None:
    """Check the file ``name`` of each segment of ``segs`` whole against its manifest before it
    is read by DuckDB or copied (so a damaged file is never merged into a new one); a
    :class:`~nhstab.store.errors.StoreFault` naming the file or manifest otherwise."""
    for seg in segs:
        d = root / "segments" / seg
        try:
            entry = read_manifest(d)["files"][name]
        except FileNotFoundError:
            raise
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise integrity.fault(d / MANIFEST, exc, what="is not a valid manifest") from None
        integrity.check_file(d / name, entry.get("size"), entry.get("sha256"), d / MANIFEST,
                             crc32=entry.get("crc32"))


def check_tiers(snap: Snapshot, names) -> None:
    """:func:`check_segment_files` for compacted files of ``snap``'s index."""
    for name in names:
        entry = snap.index.files[name]
        integrity.check_file(snap.root / "index" / name, entry.get("size"), entry.get("sha256"),
                             snap.index.path, crc32=entry.get("crc32"))


def plan_merge(tiers: list[tuple[str, dict]], visible: set[str], new_rows: int) -> set[int]:
    """Which tiers (indices into ``tiers``, oldest first) the next generation rewrites
    together with ``new_rows`` records of uncovered segments (module docstring)."""
    live, merge = [], set()
    for i, (_, entry) in enumerate(tiers):
        segs = entry.get("segments")
        rows = int(entry.get("rows", 0))
        if segs is None:  # a version-1 file: rewrite it once into a tier that lists them
            merge.add(i)
            live.append(rows)
            continue
        dead = sum(int(n) for s, n in segs.items() if s not in visible)
        live.append(rows - dead)
        if rows and dead >= DEAD_FRACTION * rows:
            merge.add(i)
    total = new_rows + sum(live[i] for i in merge)
    for i in range(len(tiers) - 1, -1, -1):
        if i in merge:
            continue
        if total and live[i] <= TIER_RATIO * total:
            merge.add(i)
            total += live[i]
        else:
            break
    return merge


def build_generation(snap: Snapshot, *, durable: bool = True, full: bool = False) -> dict:
    """Write the next generation from ``snap``; see :meth:`nhstab.store.Store.compact`.

    Returns a summary with, besides ``changed``, ``generation``, ``segments`` and ``runs``
    (rows in the compacted files), ``rows_written`` and ``bytes_written`` (of the new
    compacted file; 0 when only the list of covered segments changed), ``tiers`` and
    ``disjoint``. With ``full``, every tier is rewritten into one file (unless it is one
    already, holding no removed segment's rows).
    """
    t0 = time.perf_counter()
    index_dir = snap.root / "index"
    index_dir.mkdir(parents=True, exist_ok=True)
    prev = snap.index
    visible = set(snap.segments)
    tiers = list(prev.files.items()) if prev is not None else []
    settled = len(tiers) <= 1 and not snap.gone  # one file, no dead rows
    if prev is not None and not snap.uncovered and prev.segments <= visible and (
            not full or settled):
        return {"changed": False, "generation": prev.generation, "segments": len(visible),
                "runs": sum(int(f.get("rows", 0)) for f in prev.files.values()),
                "seconds": time.perf_counter() - t0}
    if prev is None and not snap.uncovered:
        return {"changed": False, "generation": 0, "segments": 0, "runs": 0,
                "seconds": time.perf_counter() - t0}
    published = index_files(snap.root)
    gen = (published[0][0] if published else 0) + 1
    info = [_segment_info(snap, s) for s in snap.uncovered]
    merge = (set(range(len(tiers))) if full else
             plan_merge(tiers, visible, sum(n for n, _ in info)))
    max_sequence = max([prev.max_sequence if prev is not None else 0] + [q for _, q in info])
    kept = [(n, e) for i, (n, e) in enumerate(tiers) if i not in merge]
    files = {n: e for n, e in kept}
    disjoint = prev is None or prev.disjoint or len(kept) <= 1
    name = _records_name(gen)
    final = index_dir / name
    rows_written = bytes_written = 0
    check_segment_files(snap.root, snap.uncovered)  # what DuckDB reads, checked first
    check_tiers(snap, [n for i, (n, _) in enumerate(tiers) if i in merge] + (
        [n for n, _ in kept] if not disjoint else []))
    con = duckdb.connect(":memory:")
    try:
        if snap.gone:
            register_gone(con, snap.gone)
        kept_sql = tier_sql([index_dir / n for n, _ in kept], bool(snap.gone)) if kept else None
        if not disjoint:  # a run in two of the kept tiers (not known which): count again
            disjoint = con.execute(f"SELECT count(*) = count(DISTINCT run_id) FROM "
                                   f"({kept_sql})").fetchone()[0]
        if snap.uncovered or merge:
            entry, overlap = _write_tier(con, snap, [index_dir / tiers[i][0] for i in
                                                     sorted(merge)], final, kept_sql, durable)
            rows_written, bytes_written = entry["rows"], entry["size"]
            if entry["rows"]:
                files[name] = entry
                disjoint = disjoint and not overlap
            else:  # only dead rows were merged: nothing to list
                final.unlink(missing_ok=True)
    except BaseException:
        final.unlink(missing_ok=True)
        raise
    finally:
        con.close()
    traj = set(snap.traj_segments())
    body = {
        "format": INDEX_FORMAT,
        "version": INDEX_VERSION,
        "generation": gen,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "host": _fs.hostname(),
        "files": files,
        "segments": sorted(visible),
        "traj_segments": sorted(visible & traj),
        "disjoint": bool(disjoint),
        "max_sequence": int(max_sequence),
    }
    data = integrity.seal(body)
    runs = sum(int(e["rows"]) for e in files.values())
    if not publish_index(index_dir / _index_name(gen), data, durable=durable):
        final.unlink(missing_ok=True)  # another compactor published this generation first
        return {"changed": False, "generation": gen, "segments": len(visible),
                "runs": runs, "seconds": time.perf_counter() - t0,
                "skipped": f"generation {gen} was published concurrently"}
    removed = drop_old_generations(snap.root)
    return {"changed": True, "generation": gen, "segments": len(visible), "runs": runs,
            "rows_written": int(rows_written), "bytes_written": int(bytes_written),
            "tiers": len(files), "disjoint": bool(disjoint), "generations_removed": removed,
            "seconds": time.perf_counter() - t0}


def _write_tier(con, snap: Snapshot, merged: list[Path], final: Path, kept_sql: str | None,
                durable: bool) -> tuple[dict, bool]:
    """Write the new compacted file ``final`` from the tiers ``merged`` and the uncovered
    segments (the latest record per run, sorted by run id); its index entry, and whether a
    run in it still has a live row in a kept tier."""
    base = all_records_sql(snap, tiers=merged)
    tmp = final.with_name(_fs.tmp_name(final.name))
    try:
        # written by pyarrow, not DuckDB's COPY, for its page checksums (module integrity)
        con.execute("SET TimeZone = 'UTC'")
        reader = _arrow_reader(con.sql(
            f"SELECT * FROM ({base}) QUALIFY row_number() OVER (PARTITION BY run_id "
            f"ORDER BY {LATEST_ORDER}) = 1 ORDER BY run_id"), COMPACT_ROW_GROUP)
        with naming(tmp), pq.ParquetWriter(tmp, reader.schema, compression="zstd",
                                           **integrity.WRITE_OPTIONS) as writer:
            for batch in reader:
                writer.write_batch(batch, row_group_size=COMPACT_ROW_GROUP)
        per_seg = dict(con.execute(
            f"SELECT segment, count(*) FROM read_parquet({sql_str(tmp)}) GROUP BY 1"
        ).fetchall())
        overlap = bool(kept_sql) and con.execute(
            f"SELECT count(*) FROM read_parquet({sql_str(tmp)}) WHERE run_id IN "
            f"(SELECT run_id FROM ({kept_sql}))").fetchone()[0] > 0
        if durable:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        digests = integrity.parquet_digests(tmp)
        tmp.replace(final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    entry = {**digests, "rows": int(sum(per_seg.values())),
             "segments": {s: int(n) for s, n in sorted(per_seg.items())}}
    return entry, overlap


def publish_index(path: Path, data: bytes, *, durable: bool = True) -> bool:
    """Publish an index file if its generation is still free (the commit point of compaction)."""
    return _fs.link_bytes_exclusive(path, data, durable=durable)


def referenced_files(root: Path) -> set[str]:
    """Names of the compacted files that a published generation lists (for one whose index
    cannot be parsed, the file of its own generation: never judged orphaned on a guess)."""
    names = set()
    for gen, path in index_files(root):
        try:
            names.update(parse_index(path).files)
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            names.add(_records_name(gen))
    return names


def orphan_files(root: Path) -> list[Path]:
    """Compacted files no published generation lists: left by a compaction killed before it
    published, by one that lost the race to publish, or tiers of generations dropped since.
    Safe to delete only while holding the maintenance lock (a compaction in progress has such
    a file until it publishes)."""
    used = referenced_files(root)
    return sorted(p for p in (root / "index").glob("records-*.parquet") if p.name not in used)


def drop_old_generations(root: Path, keep: int = KEEP_GENERATIONS) -> int:
    """Remove generations older than the ``keep`` newest (index JSON first, then the compacted
    files no kept generation lists). Call with the maintenance lock held."""
    removed = 0
    for _, path in index_files(root)[keep:]:
        path.unlink(missing_ok=True)
        _fs.excl_marker(path).unlink(missing_ok=True)  # see link_bytes_exclusive
        removed += 1
    for p in orphan_files(root):
        p.unlink(missing_ok=True)
    return removed


def indexes_listing(root: Path, name: str) -> list[Path]:
    """The published index files that list the compacted file ``name``."""
    out = []
    for _, path in index_files(root):
        try:
            if name in parse_index(path).files:
                out.append(path)
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            continue
    return out

