"""``verify`` and ``gc``: find what is wrong in a store, and clean up what is safe to clean."""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import duckdb
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from . import _fs, claims, compaction, integrity
from .arrow import column
from .query import LATEST_ORDER, index_files, list_segments, parse_index, records_sql
from .segments import (
    MANIFEST,
    RECORDS,
    ROWLESS_STATUSES,
    TRAJECTORIES,
    SegmentWriter,
    read_manifest,
)

if TYPE_CHECKING:  # pragma: no cover
    from .store import Store

#: every kind of :class:`Problem` verify() reports
PROBLEM_KINDS = (
    "temp_leftover",        # a hidden .tmp_/.trash_ entry of a dead or timed-out writer
    "no_manifest",          # a segment directory without manifest.json (readers ignore it)
    "bad_manifest",         # manifest.json is not a valid segment manifest
    "missing_file",         # a file named by a manifest or index is missing
    "size_mismatch",        # a file's size differs from its manifest/index entry
    "checksum_mismatch",    # a file's sha256 differs from its manifest/index entry
    "unreadable_parquet",   # a Parquet file whose footer or data cannot be decoded
    "row_count_mismatch",   # a file has another number of rows than its manifest says
    "run_ids_mismatch",     # records.parquet holds other run ids than the manifest lists
    "missing_trajectory",   # a non-failed run without trajectory rows in a segment with them
    "trajectory_index_mismatch",  # the manifest's row-group index disagrees with the file
    "bad_index",            # a compaction index file that cannot be used
    "missing_segment",      # a segment the index covers is gone, with runs stored nowhere else
    "stale_claim",          # a claim or lock of a dead or timed-out process
    "clock_skew",           # a claim or lock stamped in the future (clocks disagree, or touched)
)


@dataclass(frozen=True)
class Problem:
    """One finding of :meth:`nhstab.store.Store.verify`.

    Attributes
    ----------
    kind
        One of :data:`PROBLEM_KINDS`.
    path
        The file or directory concerned, relative to the store root.
    detail
        A sentence saying what is wrong, with the expected and found values.
    run_ids
        The runs concerned, where known.
    """

    kind: str
    path: str
    detail: str
    run_ids: tuple[str, ...] = ()

    def __str__(self) -> str:
        runs = f" (runs {', '.join(self.run_ids[:5])}{', ...' if len(self.run_ids) > 5 else ''})"
        return f"{self.kind}: {self.path}: {self.detail}{runs if self.run_ids else ''}"


def _rel(store: Store, path: Path) -> str:
    try:
        return str(Path(path).relative_to(store.root))
    except ValueError:
        return str(path)


def _leftovers(store: Store, own: bool = False) -> list[Path]:
    """Hidden temporary or trash entries whose owner is dead or timed out (or, with ``own``,
    is this process)."""
    out = []
    for d in (store.root, store.root / "segments", store.root / "index",
              store.root / "sweeps", store.root / "claims", store.root / "locks"):
        try:
            entries = list(os.scandir(d))
        except FileNotFoundError:
            continue
        if not entries:
            continue
        now = _fs.fs_now(d)  # ages by the clock that stamped the entries (see claims.holder)
        for e in entries:
            name = e.name
            if name.startswith(_fs.TMP_PREFIX):
                owner = _fs.parse_tmp_owner(name)
            elif name.startswith(_fs.TRASH_PREFIX):
                owner = _fs.parse_tmp_owner(_fs.TMP_PREFIX + name[len(_fs.TRASH_PREFIX):])
            else:
                continue
            try:
                age = now - _newest_mtime(e)
            except FileNotFoundError:
                continue
            host, pid = owner if owner is not None else ("", -1)
            mine = own and host == _fs.hostname() and pid == os.getpid()
            if mine or _fs.is_stale(host, pid, age, store.stale_after):
                out.append(Path(e.path))
    if not _maintenance_live(store):  # else a compaction in progress owns its unpublished file
        out.extend(compaction.orphan_files(store.root))
    return out


def _newest_mtime(entry: os.DirEntry) -> float:
    """The latest modification time of a temporary entry and, for a directory, of what is in
    it: a writer appending to a file inside its temporary segment directory leaves the
    directory's own mtime old, yet is alive."""
    newest = entry.stat(follow_symlinks=False).st_mtime
    if entry.is_dir(follow_symlinks=False):
        try:
            with os.scandir(entry.path) as it:
                for sub in it:
                    try:
                        newest = max(newest, sub.stat(follow_symlinks=False).st_mtime)
                    except FileNotFoundError:
                        continue
        except (FileNotFoundError, NotADirectoryError):
            pass
    return newest


def _maintenance_live(store: Store) -> bool:
    """Whether another process holds the maintenance lock (compacting, gc, repair)."""
    h = claims.holder(store.root / "locks" / "maintenance.lock")
    return h is not None and not h.ours and not h.stale(store.lease)


def _check_file(store: Store, path: Path, entry: dict, problems: list, run_ids=()) -> bool:
    rel = _rel(store, path)
    try:
        size, digest = _fs.file_digest(path)
    except FileNotFoundError:
        problems.append(Problem("missing_file", rel, "listed in the manifest but missing",
                                tuple(run_ids)))
        return False
    if size != entry.get("size"):
        problems.append(Problem("size_mismatch", rel,
                                f"{size} bytes on disk, {entry.get('size')} in the manifest",
                                tuple(run_ids)))
        return False
    if digest != entry.get("sha256"):
        problems.append(Problem("checksum_mismatch", rel,
                                f"sha256 {digest[:12]}... on disk, "
                                f"{str(entry.get('sha256'))[:12]}... in the manifest",
                                tuple(run_ids)))
        return False
    return True


def _open_parquet(store: Store, path: Path, problems: list, run_ids, deep: bool):
    try:
        pf = integrity.parquet_file(path)  # deep: page checksums verified as it decodes
        if deep:
            for i in range(pf.metadata.num_row_groups):
                pf.read_row_group(i)
        return pf
    except (OSError, pa.ArrowException) as exc:
        problems.append(Problem("unreadable_parquet", _rel(store, path), str(exc),
                                tuple(run_ids)))
        return None


def verify_segment(store: Store, seg_dir: Path, deep: bool = False) -> list[Problem]:
    """Check one visible segment against its manifest."""
    rel = _rel(store, seg_dir)
    if not (seg_dir / MANIFEST).exists():
        return [Problem("no_manifest", rel,
                        "segment directory without manifest.json; readers ignore it")]
    try:
        man = read_manifest(seg_dir)
    except (OSError, ValueError) as exc:
        return [Problem("bad_manifest", rel, str(exc), _record_ids(seg_dir))]
    try:
        return _verify_segment(store, seg_dir, man, deep)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        # a manifest of the right format whose entries have the wrong shape
        what = f"key {exc.args[0]!r} missing" if isinstance(exc, KeyError) else str(exc)
        return [Problem("bad_manifest", rel, f"{seg_dir / MANIFEST}: {what}",
                        _record_ids(seg_dir))]


def _record_ids(seg_dir: Path) -> tuple[str, ...]:
    """The run ids a segment holds, from its manifest or else its records file; () if neither
    can be read."""
    try:
        ids = read_manifest(seg_dir)["run_ids"]
        if isinstance(ids, list) and all(isinstance(r, str) for r in ids):
            return tuple(ids)
    except (OSError, ValueError, KeyError, TypeError):
        pass
    try:
        return tuple(pq.read_table(seg_dir / RECORDS, columns=["run_id"]).column(0).to_pylist())
    except (OSError, pa.ArrowException, KeyError):
        return ()


def _verify_segment(store: Store, seg_dir: Path, man: dict, deep: bool) -> list[Problem]:
    problems: list[Problem] = []
    rel = _rel(store, seg_dir)
    ids = list(man["run_ids"])
    files = man["files"]
    if RECORDS not in files:
        problems.append(Problem("bad_manifest", rel, "manifest lists no records.parquet"))
        return problems
    if _check_file(store, seg_dir / RECORDS, files[RECORDS], problems, ids):
        pf = _open_parquet(store, seg_dir / RECORDS, problems, ids, deep)
        if pf is not None:
            try:
                got = pf.read(columns=["run_id"]).column("run_id").to_pylist()
            except (OSError, pa.ArrowException) as exc:
                problems.append(Problem("unreadable_parquet", _rel(store, seg_dir / RECORDS),
                                        str(exc), tuple(ids)))
            else:
                if got != ids:
                    problems.append(Problem(
                        "run_ids_mismatch", _rel(store, seg_dir / RECORDS),
                        f"{len(got)} run ids in the file, {len(ids)} in the manifest",
                        tuple(sorted(set(got) ^ set(ids)))))
    tix = man["trajectory_index"]
    if man.get("trajectories"):
        statuses = man.get("statuses") or [None] * len(ids)
        have = set(tix["run_ids"])
        lacking = tuple(r for r, s in zip(ids, statuses, strict=False)
                        if r not in have and s not in ROWLESS_STATUSES)
        if lacking:
            problems.append(Problem("missing_trajectory", rel,
                                    f"{len(lacking)} simulated run(s) without trajectory rows",
                                    lacking))
        if TRAJECTORIES not in files:
            problems.append(Problem("missing_file", _rel(store, seg_dir / TRAJECTORIES),
                                    "the manifest says trajectories were stored but lists no "
                                    "file", tuple(ids)))
        elif _check_file(store, seg_dir / TRAJECTORIES, files[TRAJECTORIES], problems,
                         tix["run_ids"]):
            pf = _open_parquet(store, seg_dir / TRAJECTORIES, problems, tix["run_ids"], deep)
            if pf is not None:
                _check_traj_index(store, seg_dir / TRAJECTORIES, pf, tix, files[TRAJECTORIES],
                                  problems, deep)
    return problems


def _check_traj_index(store, path, pf, tix, entry, problems, deep) -> None:
    md = pf.metadata
    rel = _rel(store, path)
    if md.num_rows != entry.get("rows"):
        problems.append(Problem("row_count_mismatch", rel,
                                f"{md.num_rows} rows in the file, {entry.get('rows')} in the "
                                "manifest", tuple(tix["run_ids"])))
        return
    bad = []
    for rid, rg, off, n in zip(tix["run_ids"], tix["row_group"], tix["offset"], tix["rows"],
                               strict=True):
        if not (0 <= rg < md.num_row_groups and off + n <= md.row_group(rg).num_rows):
            bad.append(rid)
    if not bad and deep:
        col = {}
        for rid, rg, off, n in zip(tix["run_ids"], tix["row_group"], tix["offset"],
                                   tix["rows"], strict=True):
            if rg not in col:
                col[rg] = pf.read_row_group(rg, columns=["run_id"]).column("run_id")
            part = col[rg].slice(off, n)
            if n == 0 or pc.all(pc.equal(part, column([rid], pa.string())[0])).as_py() is not True:
                bad.append(rid)
    if bad:
        problems.append(Problem("trajectory_index_mismatch", rel,
                                f"{len(bad)} run(s) are not where the manifest's index puts them",
                                tuple(bad)))


def verify_index(store: Store) -> list[Problem]:
    """Check the published compaction generations."""
    problems: list[Problem] = []
    checked: set[str] = set()  # a tier is listed by every generation that kept it: check once
    for _, path in index_files(store.root):
        try:
            idx = parse_index(path)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            problems.append(Problem("bad_index", _rel(store, path), str(exc)))
            continue
        for name, entry in idx.files.items():
            if name in checked:
                continue
            checked.add(name)
            p = path.parent / name
            if _check_file(store, p, entry, problems):
                pf = _open_parquet(store, p, problems, (), False)
                if pf is not None and pf.metadata.num_rows != entry.get("rows"):
                    problems.append(Problem("row_count_mismatch", _rel(store, p),
                                            f"{pf.metadata.num_rows} rows in the file, "
                                            f"{entry.get('rows')} in the index"))
    return problems


def stale_claims(store: Store) -> list[Path]:
    """Claim, takeover, lock and lease files whose holders are stale."""
    return [p for p, h in _holders(store) if h.stale(store.lease)]


def _holders(store: Store) -> list[tuple[Path, claims.Holder]]:
    """Every claim, takeover, lock and lease file with its :class:`~claims.Holder`."""
    cache: dict = {}
    out = []
    for p in claim_files(store):
        h = claims.holder(p, cache)
        if h is not None:
            out.append((p, h))
    return out


def verify(store: Store, deep: bool = False) -> list[Problem]:
    """See :meth:`nhstab.store.Store.verify`."""
    problems: list[Problem] = []
    for p in _leftovers(store):
        problems.append(Problem("temp_leftover", _rel(store, p),
                                "temporary entry of a dead or timed-out writer; gc() removes it"))
    for seg in list_segments(store.root):
        problems.extend(verify_segment(store, store.root / "segments" / seg, deep))
    problems.extend(verify_index(store))
    problems.extend(verify_coverage(store))
    problems.extend(verify_claims(store))
    return problems


def verify_coverage(store: Store) -> list[Problem]:
    """Segments the current index covers that are gone while some of their runs are stored
    nowhere else: queries silently drop those runs (the index's rows of a segment no longer
    visible are filtered out, as gc's removals must be). gc and merging remove a segment only
    once its every run has a record in another visible segment; so does this check, and it is
    skipped while a maintenance process (which removes before it recompacts) is at work."""
    snap = store.snapshot()
    if snap.index is None:
        return []
    gone = sorted(snap.index.segments - set(list_segments(store.root)))
    if not gone or _maintenance_live(store):
        return []
    files = snap.index.file_paths()
    files += [snap.segment_dir(s) / RECORDS for s in snap.uncovered]
    con = duckdb.connect(":memory:")
    try:
        rows = con.execute(
            f"WITH r AS (SELECT run_id, segment FROM ({records_sql(files)})) "
            "SELECT segment, list(DISTINCT run_id ORDER BY run_id) FROM r "
            "WHERE list_contains($1, segment) AND run_id NOT IN "
            "(SELECT run_id FROM r WHERE NOT list_contains($1, segment)) "
            "GROUP BY segment ORDER BY segment", [gone]).fetchall()
    except (duckdb.Error, OSError):
        return []  # an unreadable compacted file: verify_index reports it
    finally:
        con.close()
    name = _rel(store, snap.index.path)
    return [Problem("missing_segment", f"segments/{seg}",
                    f"covered by {name} but gone: {len(ids)} run(s) stored nowhere else are "
                    "missing from queries (restore the directory, or `--repair` and re-run "
                    "their sweeps)", tuple(ids))
            for seg, ids in rows]


def verify_claims(store: Store) -> list[Problem]:
    """Stale claims, locks and leases, and those stamped in the future (clock skew)."""
    problems = []
    for p, h in _holders(store):
        if h.stale(store.lease):
            skew = f" ({'; '.join(h.skew)})" if h.skew else ""
            problems.append(Problem("stale_claim", _rel(store, p),
                                    f"claim or lock of a dead or timed-out process{skew}; "
                                    "gc() removes it"))
        elif h.skew:
            info = h.info or {}
            fix = (f"gc() frees it once its holder (host {info.get('host')} pid "
                   f"{info.get('pid')}) is known dead or silent on the other clock for the "
                   "lease" if h.age is not None else
                   "no clock can date its heartbeat: check the hosts' clocks, or free it with "
                   f"`nhstab runs gc --release-host {info.get('host')}` if that host is gone")
            problems.append(Problem("clock_skew", _rel(store, p),
                                    f"{'; '.join(h.skew)}; {fix}"))
    return problems


#: problems that make a segment unreadable or untrustworthy: repair moves it to quarantine/
QUARANTINE_KINDS = frozenset({
    "bad_manifest", "missing_file", "size_mismatch", "checksum_mismatch", "unreadable_parquet",
    "row_count_mismatch", "run_ids_mismatch", "missing_trajectory",
    "trajectory_index_mismatch",
})
QUARANTINE = "quarantine"


def _quarantine_dest(store: Store, name: str) -> Path:
    qdir = store.root / QUARANTINE
    qdir.mkdir(exist_ok=True)
    dest = qdir / name
    k = 1
    while dest.exists():
        dest = qdir / f"{name}.{k}"
        k += 1
    return dest


def repair(store: Store, deep: bool = False) -> dict:
    """See :meth:`nhstab.store.Store.repair`."""
    summary: dict = {"quarantined": [], "lost": [], "runs": [], "left_alone": []}
    with store.maintenance_lock() as locked:
        if not locked:
            summary["left_alone"].append("another process holds the maintenance lock; try "
                                         "again when its compaction or gc has finished")
            return summary
        problems = verify(store, deep)
        bad_segs: dict[str, set[str]] = {}
        bad_index: set[str] = set()  # names in index/: bad files and every index listing one
        for prob in problems:
            parts = Path(prob.path).parts
            if prob.kind in QUARANTINE_KINDS and len(parts) >= 2 and parts[0] == "segments":
                bad_segs.setdefault(parts[1], set()).update(prob.run_ids)
            elif len(parts) == 2 and parts[0] == "index" and prob.kind != "temp_leftover":
                bad_index.add(parts[1])
                bad_index.update(p.name for p in compaction.indexes_listing(store.root,
                                                                            parts[1]))
        for seg, ids in sorted(bad_segs.items()):
            src = store.root / "segments" / seg
            held = sorted(set(_record_ids(src)) | ids)
            dest = _quarantine_dest(store, seg)
            os.rename(src, dest)  # one atomic step out of every reader's view
            summary["quarantined"].append({"path": _rel(store, dest), "from": f"segments/{seg}",
                                           "run_ids": held})
            summary["runs"].extend(held)
        # compacted files are derived: a bad one, and the generations listing it, go; the index
        # is rebuilt from the segments (and the tiers of the generation still standing)
        for name in sorted(bad_index):
            src = store.root / "index" / name
            if src.exists():
                dest = _quarantine_dest(store, name)
                os.rename(src, dest)
                summary["quarantined"].append({"path": _rel(store, dest),
                                               "from": f"index/{name}", "run_ids": []})
        lost = [p for p in problems if p.kind == "missing_segment"]
        for prob in lost:  # nothing to move: the runs are reported, the index rebuilt
            summary["lost"].append({"path": prob.path, "run_ids": list(prob.run_ids)})
            summary["runs"].extend(prob.run_ids)
        if bad_segs or bad_index or lost:
            summary["compaction"] = store.compact_locked(full=bool(lost))
        # the compacted files of the generations moved aside: no index lists them any more
        for p in compaction.orphan_files(store.root):
            p.unlink(missing_ok=True)
    summary["temp_removed"] = _remove_temp(store)
    summary["claims_removed"] = _remove_stale_claims(store)
    summary["runs"] = sorted(set(summary["runs"]))
    return summary


def _superseded(store: Store, segs: list[str]
                ) -> dict[str, tuple[list[str], list[str], set[str]]]:
    """Per segment with superseded records: (run ids whose record there is the latest, run ids
    superseded elsewhere, the segments holding their latest records)."""
    files = [store.root / "segments" / s / RECORDS for s in segs]
    if not files:
        return {}
    compaction.check_segment_files(store.root, segs)  # DuckDB verifies no page checksum
    con = duckdb.connect(":memory:")
    try:
        win = f"OVER (PARTITION BY run_id ORDER BY {LATEST_ORDER})"
        rows = con.execute(
            f"SELECT segment, run_id, row_number() {win} AS rn, first_value(segment) {win} "
            f"FROM ({records_sql(files)})"
        ).fetchall()
    finally:
        con.close()
    out: dict[str, tuple[list[str], list[str], set[str]]] = {}
    for seg, rid, rn, winner in rows:
        live, dead, winners = out.setdefault(seg, ([], [], set()))
        if rn == 1:
            live.append(rid)
        else:
            dead.append(rid)
            winners.add(winner)
    return {s: v for s, v in out.items() if v[1]}


def _rewrite_segment(store: Store, seg: str, live: list[str]) -> Path:
    """Copy the live runs of a segment into a new segment (records keep their recorded_at)."""
    src = store.root / "segments" / seg
    man = read_manifest(src)
    keep = column(live, pa.string())
    compaction.check_segment_files(store.root, [seg])
    rec = integrity.read_table(src / RECORDS)
    rec = rec.filter(pc.is_in(rec.column("run_id"), value_set=keep))
    rec = rec.drop_columns(["segment", "has_trajectory", "trajectory_rows"])
    w = SegmentWriter(store.root / "segments", sweep_id=man.get("sweep_id"),
                      row_group_rows=store.row_group_rows, durable=store.durable,
                      _keep_recorded_at=True)
    try:
        w.add_record_table(rec)
        if man.get("trajectories") and (src / TRAJECTORIES).exists():
            compaction.check_segment_files(store.root, [seg], TRAJECTORIES)
            pf = integrity.parquet_file(src / TRAJECTORIES)
            w._traj_given = True
            for i in range(pf.metadata.num_row_groups):
                part = pf.read_row_group(i)
                part = part.filter(pc.is_in(part.column("run_id"), value_set=keep))
                if part.num_rows:
                    w.add_trajectories(part)
        return w.commit()
    except BaseException:
        w.abort()
        raise


#: compaction merges small segments once this many segment directories are visible
MERGE_AT = 256
#: a segment of at most this many runs is small; a merged segment holds up to MERGE_RUNS
SMALL_RUNS, MERGE_RUNS = 256, 16384


def merge_small_segments(store: Store) -> int:
    """Merge small covered segments into larger ones (records and trajectories, every record
    kept with its revision and recorded_at, so the views are unchanged but for ``segment``);
    returns how many segments were merged away. Call with the maintenance lock held, after a
    compaction (only segments the current generation covers are merged)."""
    snap = store.snapshot()
    if snap.index is None or len(snap.segments) < MERGE_AT:
        return 0
    groups: dict[tuple, list[tuple[str, dict]]] = {}
    for seg in snap.segments:
        if seg not in snap.index.segments:
            continue
        man = store.manifest(seg)
        if man is None or len(man["run_ids"]) > SMALL_RUNS:
            continue
        d = store.root / "segments" / seg
        schema = None
        if man.get("trajectories") and (d / TRAJECTORIES).exists():
            try:
                schema = pq.read_schema(d / TRAJECTORIES).remove_metadata().to_string()
            except (OSError, pa.ArrowException):
                continue
        groups.setdefault((man.get("sweep_id"), bool(man.get("trajectories")), schema),
                          []).append((seg, man))
    merged = 0
    for (sweep_id, with_traj, _), members in groups.items():
        batch: list[tuple[str, dict]] = []
        seen: set[str] = set()
        for seg, man in members + [(None, None)]:
            ids = set(man["run_ids"]) if man is not None else set()
            full = man is None or (sum(len(m["run_ids"]) for _, m in batch) + len(ids)
                                   > MERGE_RUNS) or ids & seen
            if full and len(batch) >= 2:
                _merge(store, [s for s, _ in batch], sweep_id, with_traj)
                merged += len(batch)
            if full:
                batch, seen = [], set()
            if man is not None:
                batch.append((seg, man))
                seen |= ids
    return merged


def _merge(store: Store, segs: list[str], sweep_id, with_traj: bool) -> None:
    w = SegmentWriter(store.root / "segments", sweep_id=sweep_id,
                      row_group_rows=store.row_group_rows, durable=store.durable,
                      _keep_recorded_at=True)
    try:
        for seg in segs:
            src = store.root / "segments" / seg
            compaction.check_segment_files(store.root, [seg])  # never merge a damaged file
            rec = integrity.read_table(src / RECORDS)
            rec = rec.drop_columns([c for c in ("segment", "has_trajectory", "trajectory_rows")
                                    if c in rec.column_names])
            w.add_record_table(rec)
            if with_traj:
                w._traj_given = True
                compaction.check_segment_files(store.root, [seg], TRAJECTORIES)
                part = integrity.read_table(src / TRAJECTORIES)
                if part.num_rows:
                    w.add_trajectories(part)
        w.commit()
    except BaseException:
        w.abort()
        raise
    for seg in segs:  # the merged copy is visible: the originals go (readers retry)
        _fs.remove_tree(store.root / "segments" / seg)


def remove_leftovers(store: Store, own: bool = False) -> int:
    """Remove the hidden temporary and trash entries of dead or timed-out writers, and stale
    claims and locks (the part of :func:`gc` that never touches a published file); returns
    how many were removed. With ``own``, also this process's own temporary entries: only for a
    process that has stopped writing (Ctrl-C).

    Stale claims matter here because a writer killed after publishing its segment and before
    releasing its claims leaves claims on *stored* runs: a resumed sweep skips those runs and
    never takes their claims over, so nothing else would remove them. Compaction's
    unpublished files are left to :func:`gc`, which removes them under the maintenance lock.
    """
    return _remove_temp(store, own) + _remove_stale_claims(store)


def _remove_temp(store: Store, own: bool = False) -> int:
    orphans = set(compaction.orphan_files(store.root))
    n = 0
    for p in _leftovers(store, own):
        if p in orphans:
            continue
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        n += 1
    return n


def _remove_stale_claims(store: Store) -> int:
    return _release_claims(store, lambda h: h.stale(store.lease))


def _release_claims(store: Store, judge) -> int:
    cache: dict = {}
    return sum(claims.release_matching(p, judge, cache) for p in claim_files(store))


def claim_files(store: Store) -> list[Path]:
    """Every claim, takeover, lock and lease file (not hidden temporary names)."""
    out = []
    for d in (store.root / "claims", store.root / "locks"):
        try:
            entries = list(os.scandir(d))
        except FileNotFoundError:
            continue
        out.extend(Path(e.path) for e in entries if not e.name.startswith("."))
    return out


def gc(store: Store, *, release_host: str | None = None,
       release_older_than: float | None = None) -> dict:
    """See :meth:`nhstab.store.Store.gc`."""
    t0 = time.perf_counter()
    summary = {"temp_removed": 0, "claims_removed": 0, "segments_removed": 0,
               "segments_rewritten": 0, "records_removed": 0, "left_alone": []}
    summary["claims_removed"] += _release_claims(
        store, lambda h: h.releasable(store.lease, release_host, release_older_than))
    summary["temp_removed"] += _remove_temp(store)
    segs = [s for s in list_segments(store.root)
            if (store.root / "segments" / s / MANIFEST).exists()]
    incomplete = [s for s in list_segments(store.root) if s not in set(segs)]
    for s in incomplete:
        summary["left_alone"].append(
            f"segments/{s}: no manifest (not made by this store's writer, or being copied in); "
            "readers ignore it; remove it by hand if it is garbage")
    with store.maintenance_lock() as locked:
        if not locked:
            summary["left_alone"].append(
                "superseded records: another process holds the maintenance lock")
        else:
            for p in compaction.orphan_files(store.root):
                p.unlink(missing_ok=True)
                summary["temp_removed"] += 1
            changed = False
            sound: dict[str, bool] = {}
            for seg, (live, dead, winners) in sorted(_superseded(store, segs).items()):
                for w in winners - set(sound):
                    sound[w] = not verify_segment(store, store.root / "segments" / w)
                bad = sorted(w for w in winners if not sound[w])
                if bad:  # never drop a verified copy for one that fails verification
                    summary["left_alone"].append(
                        f"segments/{seg}: {len(dead)} superseded record(s) kept, their newer "
                        f"records in {', '.join('segments/' + b for b in bad)} fail "
                        "verification (`nhstab runs verify`)")
                    continue
                if live:
                    _rewrite_segment(store, seg, live)
                    summary["segments_rewritten"] += 1
                else:
                    summary["segments_removed"] += 1
                _fs.remove_tree(store.root / "segments" / seg)
                summary["records_removed"] += len(dead)
                changed = True
            if changed or index_files(store.root):
                summary["compaction"] = store.compact_locked()
    summary["seconds"] = time.perf_counter() - t0
    return summary
