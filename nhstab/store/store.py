"""``Store``: the results database of nhstab runs (docs/store.md)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import secrets
import threading
import time
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import duckdb
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from . import _fs, claims, compaction, integrity, maintenance, query
from ._sql import first_line, sql_str
from .arrow import column
from .errors import QueryError, SettingError, StoreFault
from .segments import (
    FINAL_STATUSES,
    MANIFEST,
    RECORDS,
    TRAJECTORIES,
    SegmentWriter,
    as_table,
    check_run_id,
    iter_chunks,
    read_manifest,
    salvage_records,
)

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["Store"]

STORE_FILE = "STORE.json"
STORE_FORMAT = "nhstab-store"
STORE_VERSION = 1
_SWEEP_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._=+-]{0,199}$")
_RETRIES = 5
#: the manifest cache is cleared when it holds more run ids than this (bounds its memory)
_MANIFEST_CACHE_RUNS = 2_000_000
#: the plans (columns read) of this many queries are remembered (``Store._read_columns``)
_PLANS_KEPT = 256
#: default lease of claims and locks, seconds (a heartbeat refreshes them every quarter)
DEFAULT_LEASE = 600.0
#: up to this many ids are looked up in a compacted file by row-group statistics, more by a scan
_FEW = 8


class Store:
    """A directory of run segments, queried through DuckDB (docs/store.md).

    Parameters
    ----------
    root
        Any directory, local or on a cluster's shared file system (NFS, Lustre, GPFS, BeeGFS);
        created with its layout on the first write. Nothing but atomic ``rename``, ``link`` and
        ``O_CREAT | O_EXCL`` is relied on; no ``fcntl`` locks, no SQLite.
    stale_after
        Seconds after which a temporary entry of a writer on another host (or whose liveness
        cannot be checked) counts as abandoned. Must exceed the longest time one segment takes
        to write.
    lease
        Seconds a claim or lock of a process on another host stays valid without a heartbeat.
        Claims taken by :meth:`claim` and the maintenance lock are refreshed every
        ``lease / 4`` seconds while held (:class:`~nhstab.store.claims.Heartbeat`), so a
        batch may run longer than the lease; the claims of a host that dies expire ``lease``
        seconds after its last heartbeat (``nhstab runs gc --release-host`` frees them after
        half of it).
    row_group_rows
        Target rows per trajectory row group (whole runs per group); ``load_trajectory``
        decodes one row group.
    durable
        fsync every file and directory before it is renamed into place (a power cut then loses
        nothing that was reported written). False is faster on local scratch disks.
    auto_compact
        After a write, compact when at least this many segments are not covered by the current
        compaction generation (None or 0: only explicit :meth:`compact`). Keeps ``runs``
        queries fast for callers that never compact (thousands of single-run segments cost
        seconds per query; docs/store.md).

    Raises
    ------
    ValueError
        If ``root`` holds a store of another format version, or a parameter is out of range.
    """

    def __init__(self, root: str | os.PathLike, *, stale_after: float = 6 * 3600.0,
                 lease: float = DEFAULT_LEASE, row_group_rows: int = 8192,
                 durable: bool = True, auto_compact: int | None = 64):
        self.root = Path(root).expanduser().absolute()
        if not (0 < float(stale_after) < math.inf):
            raise ValueError(f"stale_after must be a finite number of seconds > 0, got "
                             f"{stale_after!r}")
        if not (0 < float(lease) < math.inf):
            raise ValueError(f"lease must be a finite number of seconds > 0, got {lease!r}")
        self.lease = float(lease)
        if int(row_group_rows) < 1:
            raise ValueError(f"row_group_rows must be >= 1, got {row_group_rows!r}")
        self.stale_after = float(stale_after)
        self.row_group_rows = int(row_group_rows)
        self.durable = bool(durable)
        if auto_compact is not None and int(auto_compact) < 0:
            raise ValueError(f"auto_compact must be >= 0 or None, got {auto_compact!r}")
        self.auto_compact = int(auto_compact or 0)
        self._indexes = query.IndexCache()
        self._manifests: dict[str, dict] = {}  # segment id -> manifest (immutable once visible)
        self._manifest_runs = 0
        self._traj_meta: dict[tuple, Any] = {}
        self._plans: dict[tuple, str | None] = {}  # query and its files -> columns it reads
        self._check_format()

    @classmethod
    def from_settings(cls, settings) -> Store:
        """A store from the runner's plain ``store`` settings (a mapping with ``root`` and
        optionally ``lease``, seconds; other keys are the runner's).

        Raises
        ------
        SettingError
            A value out of range, naming its key (``store.lease = 0: ...``).
        """
        lease = settings.get("lease")
        if lease is None:
            lease = DEFAULT_LEASE
        try:
            ok = not isinstance(lease, bool) and 0 < float(lease) < math.inf
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise SettingError(f"store.lease = {lease!r}: expected a finite number of seconds "
                               "> 0 (how long a claim stays valid without a heartbeat)")
        return cls(settings["root"], lease=float(lease))

    def __repr__(self) -> str:
        return f"Store({str(self.root)!r})"

    # -- layout ---------------------------------------------------------------------------
    def _check_format(self) -> None:
        info = _fs.read_json(self.root / STORE_FILE)
        if info is None:
            return
        if info.get("format") != STORE_FORMAT or info.get("version") != STORE_VERSION:
            raise ValueError(
                f"{self.root / STORE_FILE}: format {info.get('format')!r} version "
                f"{info.get('version')!r}; this nhstab reads {STORE_FORMAT!r} version "
                f"{STORE_VERSION}"
            )

    def _ensure_layout(self) -> None:
        for sub in ("segments", "index", "sweeps", "claims", "locks"):
            _fs.make_dir(self.root / sub, durable=self.durable)
        marker = self.root / STORE_FILE
        if not marker.exists():
            body = json.dumps({"format": STORE_FORMAT, "version": STORE_VERSION}).encode()
            _fs.link_bytes_exclusive(marker, body, durable=self.durable)

    # -- writing --------------------------------------------------------------------------
    def open_segment(self, *, sweep_id: str | None = None) -> SegmentWriter:
        """A :class:`SegmentWriter` for a segment written chunk by chunk (bounded memory).

        ``with store.open_segment(sweep_id=s) as w: w.add(records, traj_chunk); ...`` publishes
        the segment when the block ends without an exception (then call
        :meth:`maybe_compact`, as :meth:`write_segment` does).
        """
        if sweep_id is not None:
            self._check_sweep_id(sweep_id)
        self._ensure_layout()
        return SegmentWriter(self.root / "segments", sweep_id=sweep_id,
                             row_group_rows=self.row_group_rows, durable=self.durable,
                             revisions=self._revisions, sequence=self._max_sequence)

    def write_segment(self, records: list[dict], trajectories: Any = None, *,
                      sweep_id: str | None = None) -> Path:
        """Write runs as one segment, atomically, manifest last.

        Parameters
        ----------
        records
            One flat dict per run: ``run_id``, ``status`` (ok, diverged, left_domain, failed),
            optionally ``message``, ``traceback``, ``config`` (JSON text, or a dict that is
            serialized), and any other scalar columns (flattened config, metrics, provenance).
            Columns may differ between segments.
        trajectories
            The long trajectory table of these runs with a ``run_id`` column (DataFrame or
            Arrow table), an iterable of such chunks (written as they come; each run's rows in
            one chunk), or None (metrics only). When given, every run whose status is not
            ``failed`` must have rows.
        sweep_id
            Stored in the ``sweep_id`` column and the manifest.

        Returns
        -------
        Path
            The published segment directory.

        Raises
        ------
        ValueError
            Naming the offending run id, column or value (see :meth:`SegmentWriter.add`).
        """
        w = self.open_segment(sweep_id=sweep_id)
        try:
            w.add(records)
            for chunk in iter_chunks(trajectories):
                w.add(None, chunk)
            path = w.commit()
        except BaseException:
            w.abort()
            raise
        self.maybe_compact()
        return path

    def write_salvaging(self, records: list[dict], trajectories: Any = None, *,
                        sweep_id: str | None = None) -> dict[str, str]:
        """:meth:`write_segment`, but a record that cannot be stored does not lose the others.

        When the records convert as one segment this is :meth:`write_segment`. Otherwise
        every record that cannot be stored even alone (a value out of range, a non-scalar) is
        stored as a ``failed`` record naming the column and value (its trajectory rows are
        dropped), and records that conflict only with each other are written in separate
        segments. Returns ``run_id -> reason`` of the records stored as failed.

        Raises
        ------
        ValueError
            As :meth:`write_segment` for problems that are not a record's (bad trajectories,
            a bad ``sweep_id``).
        """
        w = self.open_segment(sweep_id=sweep_id)
        try:
            w.add(records)
        except ValueError:
            w.abort()  # some record cannot be stored: salvage the others below
        else:
            try:
                for chunk in iter_chunks(trajectories):
                    w.add(None, chunk)
                w.commit()
            except BaseException:
                w.abort()
                raise
            self.maybe_compact()
            return {}
        groups, failed = salvage_records(records, sweep_id)
        chunks = list(iter_chunks(trajectories))
        traj = None
        if chunks:
            traj = pa.concat_tables([as_table(c) for c in chunks], promote_options="permissive")
        for group in groups:
            keep = [r["run_id"] for r in group if r["run_id"] not in failed]
            part = None
            if traj is not None:
                part = traj.filter(pc.is_in(traj.column("run_id"),
                                            value_set=column(keep, pa.string())))
            self.write_segment(group, part, sweep_id=sweep_id)
        return failed

    def maybe_compact(self) -> dict | None:
        """Compact if ``auto_compact`` or more segments are uncovered; the summary, or None.

        A failed compaction is reported as a warning, not raised: the segment just written is
        stored either way, and readers do not need the compaction to see it.
        """
        if not (self.auto_compact and len(self.snapshot().uncovered) >= self.auto_compact):
            return None
        try:
            return self.compact()
        except Exception as exc:  # noqa: BLE001 - see docstring; verify() reports the cause
            warnings.warn(f"automatic compaction of {self.root} failed: {exc}; run "
                          "Store.verify() to find the cause", RuntimeWarning, stacklevel=3)
            return None

    # -- reading --------------------------------------------------------------------------
    def snapshot(self) -> query.Snapshot:
        """The files a reader sees now (visible segments and the current compaction index)."""
        return query.take_snapshot(self.root, self._indexes)

    def _read(self, fn):
        """Run ``fn(snapshot)``, retrying with a fresh snapshot if a file vanished under it
        (a concurrent gc or compaction removed it after the snapshot was taken)."""
        for attempt in range(_RETRIES):
            snap = self.snapshot()
            try:
                return fn(snap)
            except Exception as exc:  # noqa: BLE001 - re-raised unless a file vanished
                if attempt == _RETRIES - 1 or not query.missing_file_error(exc):
                    raise
                time.sleep(0.01 * (attempt + 1))
        raise AssertionError("unreachable")

    def query(self, sql: str, params: Sequence | Mapping | None = None, *, rows: bool = False,
              memory_limit: int | None | str = "default", timeout: float | None | str = "default"
              ) -> pd.DataFrame | list[tuple]:
        """Run SQL in DuckDB over the views ``runs`` and ``trajectories``.

        ``runs`` has one row per run id (the latest record); ``trajectories`` holds the rows of
        those records only. Example: ``store.query("SELECT controller, avg(settling_s) FROM
        runs WHERE settled GROUP BY 1")``. With ``rows=True`` the result is a list of tuples
        instead of a data frame (without importing pandas, ~0.2 s).

        ``memory_limit`` (bytes; default a quarter of the physical memory,
        ``query.QUERY_MEMORY_FRACTION``) and ``timeout`` (seconds; default
        ``query.QUERY_TIMEOUT`` = 300) bound the query; None lifts a limit. A query that
        exceeds one is a :class:`QueryError` saying which.

        ``params``: the values of the statement's ``?`` (a sequence) or ``$name`` (a mapping)
        placeholders, bound by DuckDB, never quoted into the text: ``store.query("SELECT *
        FROM runs WHERE sweep_id = ?", [sweep_id])``.
        """
        if memory_limit == "default":
            memory_limit = query.default_memory_limit()
        if timeout == "default":
            timeout = query.QUERY_TIMEOUT
        if memory_limit is not None and not int(memory_limit) > 0:
            raise ValueError(f"memory_limit must be > 0 bytes or None, got {memory_limit!r}")
        if timeout is not None and not (float(timeout) > 0):
            raise ValueError(f"timeout must be > 0 seconds or None, got {timeout!r}")
        try:
            query.read_only_statement(sql)
        except QueryError as exc:
            if getattr(exc, "parse_error", False):
                raise QueryError(f"{exc}{self._keyword_hint(sql)}") from None
            raise
        # the trajectories view binds runs a second time: create it only when it is used
        need_traj = "trajectories" in sql.lower()

        def run(snap):
            checks = []
            try:
                result = execute(snap, checks)
            except KeyboardInterrupt:
                for c in checks:
                    c.cancel()
                raise
            except BaseException:
                for c in checks:
                    if (exc := c.failure()) is not None:
                        raise exc from None
                raise
            for c in checks:
                c.wait()
            return result

        def execute(snap, checks: list):
            try:
                con = query.connect(snap, trajectories=need_traj, memory_limit=memory_limit)
            except duckdb.Error as exc:
                checks.append(integrity.Checks(self._query_files(snap, need_traj)))
                if query.missing_file_error(exc):
                    raise
                raise self._fault(exc) from None
            # the bytes of the columns the plan reads are hashed while DuckDB runs the query;
            # nothing it read is returned before every check passed, and a failed check
            # outranks DuckDB's error (docs/store.md, "Integrity on read")
            try:
                items = self._query_files(snap, need_traj)
                big = integrity.unchecked_bytes(items) > integrity.COLUMN_CHECK_BYTES
                checks.append(integrity.Checks(
                    items, self._read_columns(con, snap, sql, params) if big else None))
            except BaseException:
                con.close()
                raise
            timer = None
            if timeout is not None:
                timer = threading.Timer(float(timeout), con.interrupt)
                timer.daemon = True
                timer.start()
            try:
                res = con.execute(sql, params)
                return res.fetchall() if rows else _bounded_frame(res, memory_limit)
            except duckdb.InterruptException:
                if timer is None:  # not ours: Ctrl-C
                    raise KeyboardInterrupt from None
                raise QueryError(f"the query ran longer than its time-out of {timeout:g} s "
                                 "(nhstab query --timeout SECONDS sets it)") from None
            except duckdb.OutOfMemoryException:
                limit = ("DuckDB's default" if memory_limit is None else
                         f"{int(memory_limit) / 2**20:,.0f} MiB")
                raise QueryError(f"the query needs more memory than its limit of {limit} "
                                 "(nhstab query --memory-limit sets it)") from None
            except duckdb.Error as exc:
                if query.missing_file_error(exc):
                    raise
                raise self._classify(exc, con, sql) from None
            finally:
                if timer is not None:
                    timer.cancel()
                con.close()
        return self._read(run)

    def _read_columns(self, con, snap: query.Snapshot, sql: str, params) -> str | None:
        """:func:`query.read_columns`, remembered for the same query, parameters and files
        (the same plan: planning a trajectories query again costs ~10 % of running it)."""
        key = (sql, repr(params), snap.index.path if snap.index is not None else None,
               tuple(snap.uncovered), tuple(snap.uncovered_traj), tuple(snap.gone))
        if key not in self._plans:
            if len(self._plans) >= _PLANS_KEPT:
                self._plans.clear()
            self._plans[key] = query.read_columns(con, sql, params)
        return self._plans[key]

    def _query_files(self, snap: query.Snapshot, trajectories: bool) -> list[tuple]:
        """(path, size, sha256, listed in, crc32, parts) of every file a DuckDB query of
        ``snap`` may read, for :func:`integrity.check_columns` (DuckDB verifies no page
        checksum; docs/store.md, "Integrity on read"); :class:`StoreFault` naming a manifest
        that cannot list them."""
        items = []
        if snap.index is not None:
            for name, entry in snap.index.files.items():
                items.append((snap.index.path.parent / name, entry.get("size"),
                              entry.get("sha256"), snap.index.path, entry.get("crc32"),
                              _parts(entry)))
        for seg, name in [(s, RECORDS) for s in snap.uncovered] + (
                [(s, TRAJECTORIES) for s in snap.traj_segments()] if trajectories else []):
            man = self.manifest(seg)
            mpath = snap.segment_dir(seg) / MANIFEST
            if man is None:
                raise integrity.fault(mpath, "not a valid segment manifest, so the files of "
                                      "its segment cannot be checked", what="is corrupt")
            entry = man["files"].get(name)
            if not isinstance(entry, dict):
                raise integrity.fault(mpath, f"it lists no {name}", what="is corrupt")
            items.append((snap.segment_dir(seg) / name, entry.get("size"),
                          entry.get("sha256"), mpath, entry.get("crc32"), _parts(entry)))
        return items

    def _keyword_hint(self, sql: str) -> str:
        def run(snap):
            con = query.connect(snap, trajectories=True)
            try:
                return query.keyword_hint(con, sql)
            finally:
                con.close()
        try:
            return self._read(run)
        except (duckdb.Error, OSError, ValueError):
            return ""

    def _fault(self, exc: BaseException) -> StoreFault:
        line = first_line(exc)
        return StoreFault(f"a file of the store {self.root} cannot be read ({line}); "
                          "`nhstab runs verify` names it, `nhstab runs verify --repair` moves "
                          "it aside")

    def _classify(self, exc: duckdb.Error, con, sql: str) -> Exception:
        """A failed user query as :class:`QueryError` (the SQL's fault) or :class:`StoreFault`
        (a store file's)."""
        line = first_line(exc)
        if isinstance(exc, duckdb.ParserException):
            return QueryError(line + query.keyword_hint(con, sql))
        if isinstance(exc, duckdb.PermissionException):
            return QueryError(f"{line} (a query reads only the store's own files, through the "
                              "views runs and trajectories)")
        text = str(exc)
        if isinstance(exc, (duckdb.IOException, duckdb.InvalidInputException)) and (
                str(self.root) in text or "arquet" in text) or "TProtocolException" in text:
            return self._fault(exc)
        return QueryError(line)

    def load_runs(self, where: str | None = None, *,
                  run_ids: Iterable[str] | None = None,
                  columns: Iterable[str] | None = None,
                  column_pattern: str | None = None) -> pd.DataFrame:
        """The ``runs`` view as a DataFrame sorted by ``run_id``.

        Parameters
        ----------
        where
            SQL condition text, e.g. ``"status = 'ok' AND controller = 'asmc'"``.
        run_ids
            Only these runs (the one way to select runs by id; each is checked to be a run
            id, so no text reaches the SQL unescaped). Ids not stored are absent; an empty
            list selects nothing. Combined with ``where`` by AND.
        columns, column_pattern
            Only these columns (names) and those whose name matches the regular expression
            (DuckDB's ``COLUMNS(regex)``); default every column. Reading the ~15 outcome
            columns of a study's runs is about a third of reading all of them (the config
            JSON and every config column).
        """
        conds = [f"({where})"] if where else []
        if run_ids is not None:
            ids = [check_run_id(r, "run_ids entry") for r in dict.fromkeys(run_ids)]
            conds.append(f"run_id IN ({', '.join(map(sql_str, ids))})" if ids
                         else "FALSE")
        cond = f" WHERE {' AND '.join(conds)}" if conds else ""
        picked = ['"' + c.replace('"', '""') + '"' for c in (columns or ())]
        if column_pattern is not None:
            picked.append(f"COLUMNS({sql_str(column_pattern)})")
        return self.query(f"SELECT {', '.join(picked) or '*'} FROM runs{cond} ORDER BY run_id")

    def stored_status(self, run_ids: Iterable[str]) -> dict[str, str]:
        """The status of the latest stored record of each of ``run_ids`` that is stored.

        Runs never stored are absent from the result. Reads four columns of the compacted
        file and the manifests of the segments it does not cover (cached per Store object);
        no record file of a segment is opened, so this stays fast before compaction too
        (docs/store.md, "Performance").
        """
        ids = [check_run_id(r, "run_ids entry") for r in dict.fromkeys(run_ids)]
        if not ids:
            return {}
        return self._read(lambda snap: {r: v[2] for r, v in self._latest(snap, ids).items()})

    def _latest(self, snap: query.Snapshot, ids: list[str]
                ) -> dict[str, tuple[tuple[int, int, str], str, str]]:
        """``run_id -> (order key, segment, status)`` of the latest record of each stored run
        among ``ids``: the order of the ``runs`` view (:func:`query.latest_key`)."""
        best: dict[str, tuple[tuple[int, int, str], str, str]] = {}

        def offer(r, cand):
            if r not in best or cand[0] > best[r][0]:
                best[r] = cand

        if snap.index is not None and len(ids) <= _FEW:
            # a few ids: decode only the row groups whose run-id statistics admit them
            gone = set(snap.gone)
            for path in snap.index.file_paths():
                footer = snap.index.files[path.name].get("footer_sha256")
                for r in ids:
                    try:
                        hit = _lookup_sorted(path, r, self._traj_meta, footer)
                    except integrity.READ_ERRORS as exc:
                        if isinstance(exc, FileNotFoundError):
                            raise
                        raise integrity.fault(path, exc) from None
                    if hit is not None and hit[1] not in gone:
                        offer(r, hit)
        elif snap.index is not None:
            wanted = column(ids, pa.string())
            gone = set(snap.gone)
            for path in snap.index.file_paths():
                footer = snap.index.files[path.name].get("footer_sha256")
                # one file: ParquetFile, since read_table loads pyarrow.dataset, hence pandas
                try:
                    t = _order_columns(_parquet_file(path, self._traj_meta, footer).read(
                        columns=_order_names(path, self._traj_meta)))
                except integrity.READ_ERRORS as exc:
                    if isinstance(exc, FileNotFoundError):
                        raise
                    raise integrity.fault(path, exc) from None
                t = t.filter(pc.is_in(t.column("run_id"), value_set=wanted))
                for r, cand in _order_rows(t):
                    if cand[1] not in gone:
                        offer(r, cand)
        want = set(ids)
        for seg in snap.uncovered:
            man = self.manifest(seg)
            if man is None:
                continue  # unreadable manifest: readers skip the segment (verify reports it)
            pos = man["_pos"]
            us = int(man["recorded_at_us"])
            per_run = man.get("recorded_at_us_runs")  # a segment merged by compaction
            revs = man.get("revisions") or [0] * len(man["run_ids"])
            hits = want.intersection(pos) if len(pos) > len(want) else (
                r for r in pos if r in want)
            for r in hits:
                k = pos[r]
                t = per_run[k] if per_run else us
                offer(r, (query.latest_key(revs[k], t, seg), seg, man["statuses"][k]))
        return best

    def _revisions(self, ids: list[str]) -> dict[str, int]:
        """The highest stored revision of each of ``ids`` that is stored (for a new record)."""
        ids = list(dict.fromkeys(ids))
        return self._read(lambda snap: {r: v[0][0] for r, v in self._latest(snap, ids).items()})

    def _max_sequence(self) -> int:
        """The highest ``sequence`` stored (0 if none): the current index's and that of every
        segment it does not cover. A new segment gets one more; a segment visible before
        another was committed therefore orders before it, whatever the writers' clocks."""
        def run(snap):
            best = snap.index.max_sequence if snap.index is not None else 0
            for seg in snap.uncovered:
                man = self.manifest(seg)
                if man is not None:
                    best = max(best, int(man.get("sequence") or 0))
            return best
        return self._read(run)

    def manifest(self, seg: str) -> dict | None:
        """The parsed manifest of a visible segment, or None if it is not a valid one (the
        segment is then skipped by readers, reported by verify and moved aside by
        ``verify(repair=True)``)."""
        man = self._manifests.get(seg)
        if man is None:
            try:
                man = read_manifest(self.root / "segments" / seg)
                tix = man["trajectory_index"]
                man["_traj"] = {r: (g, o, n) for r, g, o, n in zip(
                    tix["run_ids"], tix["row_group"], tix["offset"], tix["rows"], strict=True)}
                man["_pos"] = {r: i for i, r in enumerate(man["run_ids"])}
                if len(man["statuses"]) != len(man["run_ids"]):
                    raise ValueError("statuses and run_ids differ in length")
            except FileNotFoundError:
                raise
            except (OSError, ValueError, KeyError, TypeError, AttributeError):
                return None
            self._manifest_runs += len(man["run_ids"])
            if self._manifest_runs > _MANIFEST_CACHE_RUNS:
                self._manifests.clear()
                self._manifest_runs = len(man["run_ids"])
            self._manifests[seg] = man
        return man

    def load_trajectory(self, run_id: str) -> pd.DataFrame:
        """The trajectory table of one run (its latest record), all stored columns.

        Reads one row group of one file: a few milliseconds (docs/store.md).

        Raises
        ------
        KeyError
            If the run is not stored, or its latest record has no trajectory (failed, or the
            sweep stored metrics only); the message says which.
        """
        check_run_id(run_id)

        def run(snap):
            loc = self._latest(snap, [run_id]).get(run_id)
            if loc is None:
                raise KeyError(f"run_id {run_id!r} is not stored in {self.root}")
            _, seg, status = loc
            man = self.manifest(seg)
            if man is None:
                raise integrity.fault(self.root / "segments" / seg / MANIFEST, "not a valid "
                                      "segment manifest", what="is corrupt")
            where = man["_traj"].get(run_id)
            if where is None:
                why = ("the segment stored metrics only" if not man.get("trajectories")
                       else f"its status is {status!r}")
                raise KeyError(f"run_id {run_id!r} has no stored trajectory ({why}; segment "
                               f"{seg})")
            rg, off, n = where
            path = self.root / "segments" / seg / TRAJECTORIES
            footer = (man["files"].get(TRAJECTORIES) or {}).get("footer_sha256")
            try:
                pf = _parquet_file(path, self._traj_meta, footer)
                part = pf.read_row_group(rg)
            except integrity.READ_ERRORS as exc:
                if isinstance(exc, FileNotFoundError):
                    raise
                raise integrity.fault(path, exc) from None
            if part.num_rows < off + n:
                raise integrity.fault(path, f"row group {rg} has {part.num_rows} rows, the "
                                      f"manifest places run {run_id} at rows {off}..{off + n}",
                                      what="is corrupt")
            return part.slice(off, n).to_pandas()
        return self._read(run)

    # -- sweeps ---------------------------------------------------------------------------
    @staticmethod
    def _check_sweep_id(sweep_id: Any) -> str:
        if not isinstance(sweep_id, str) or not _SWEEP_RE.match(sweep_id):
            raise ValueError(
                f"sweep_id = {sweep_id!r} is not valid (1-200 characters from "
                "[A-Za-z0-9._=+-], starting with a letter or digit)"
            )
        return sweep_id

    def write_sweep_manifest(self, sweep_id: str, run_ids: list[str], meta: dict) -> Path:
        """Write (or replace) ``sweeps/<sweep_id>.json`` listing every run the sweep covers.

        Parameters
        ----------
        sweep_id
            1-200 characters from ``[A-Za-z0-9._=+-]``.
        run_ids
            Every run of the sweep, including those found already stored.
        meta
            JSON-serializable metadata (command, overrides, counts, ...).
        """
        self._check_sweep_id(sweep_id)
        ids = [check_run_id(r, f"run_ids[{i}]") for i, r in enumerate(run_ids)]
        if not isinstance(meta, dict):
            raise ValueError(f"meta must be a dict, got {type(meta).__name__}")
        try:
            meta_json = json.loads(json.dumps(meta, allow_nan=False))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"sweep {sweep_id!r}: meta is not JSON-serializable ({exc})") from None
        self._ensure_layout()
        body = {"format": "nhstab-sweep", "version": 1, "sweep_id": sweep_id,
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "host": _fs.hostname(), "n_runs": len(ids), "run_ids": ids, "meta": meta_json}
        path = self.root / "sweeps" / f"{sweep_id}.json"
        _fs.write_bytes_atomic(path, json.dumps(body, separators=(",", ":")).encode(),
                               durable=self.durable)
        return path

    def _sweep(self, sweep_id: str) -> dict:
        self._check_sweep_id(sweep_id)
        path = self.root / "sweeps" / f"{sweep_id}.json"
        body = _fs.read_json(path)
        if body is None:
            if path.exists():
                raise ValueError(f"{path}: sweep manifest is not valid JSON")
            raise KeyError(f"sweep_id {sweep_id!r} has no manifest in {self.root / 'sweeps'}")
        return body

    def sweep_run_ids(self, sweep_id: str) -> list[str]:
        """Every run id the sweep's manifest lists (stored or not)."""
        return list(self._sweep(sweep_id)["run_ids"])

    def sweep_meta(self, sweep_id: str) -> dict:
        """The ``meta`` dict a sweep manifest was written with."""
        return dict(self._sweep(sweep_id)["meta"])

    def sweeps(self) -> pd.DataFrame:
        """One row per sweep manifest: ``sweep_id``, ``created``, ``host``, ``n_runs``,
        ``meta`` (JSON text), sorted by creation time."""
        rows = []
        d = self.root / "sweeps"
        for p in sorted(d.glob("*.json")) if d.exists() else ():
            body = _fs.read_json(p)
            if body is None or body.get("format") != "nhstab-sweep":
                continue
            rows.append({"sweep_id": body["sweep_id"], "created": body["created"],
                         "host": body.get("host"), "n_runs": int(body["n_runs"]),
                         "meta": json.dumps(body.get("meta", {}), sort_keys=True)})
        import pandas as pd  # deferred (issue 12: a single run does not import pandas)

        df = pd.DataFrame(rows, columns=["sweep_id", "created", "host", "n_runs", "meta"])
        return df.sort_values(["created", "sweep_id"], ignore_index=True)

    # -- claims ---------------------------------------------------------------------------
    @contextlib.contextmanager
    def claim(self, run_ids: Iterable[str], *, skip_stored: bool = True
              ) -> Iterator[claims.Claimed]:
        """Claim runs for this process; yields the subset it may run.

        A run is left out if it is stored with a final status (ok, diverged, left_domain;
        unless ``skip_stored`` is False, e.g. for ``store.rerun``) or claimed by another live
        process. Stale claims (holder known dead, or no heartbeat for the lease on either
        clock; ``nhstab.store.claims``) are taken over. Claims are released when the block
        ends; write each batch's segment *inside* the block, so a run is visible before its
        claim goes.

        Yields
        ------
        Claimed
            A list of run ids, with ``.stored`` (id -> status of the skipped stored runs),
            ``.busy`` (ids held elsewhere) and ``.release(ids)``.
        """
        ids = [check_run_id(r, "run_ids entry") for r in dict.fromkeys(run_ids)]
        self._ensure_layout()
        cdir = self.root / "claims"
        token = secrets.token_hex(8)
        stored = self.stored_status(ids) if skip_stored else {}
        stored = {r: s for r, s in stored.items() if s in FINAL_STATUSES}
        beat = claims.Heartbeat(self.lease / 4)
        got = claims.Claimed(cdir, token, [], stored, [])
        try:
            mine, busy = [], []
            source = claims.body_file(cdir, token, self.lease) if len(ids) > 1 else None
            try:
                if source is not None:
                    got.linked_to(source)
                for rid in ids:  # an exception (or Ctrl-C) here releases what was claimed so far
                    if rid in stored:
                        continue
                    path = cdir / f"{rid}.claim"
                    if claims.acquire(path, token, self.lease, body_file=source):
                        got.hold(rid)
                        mine.append(rid)
                    else:
                        busy.append(rid)
            finally:
                if source is not None:
                    source.unlink(missing_ok=True)
            if mine:  # one lease file for all: the holder's heartbeat
                beat.add(claims.lease_path(cdir, token), _fs.owner_record(token, self.lease))
            got[:] = mine
            got.busy = busy
            if skip_stored and mine:
                # stored (and released) by another process between the first look and our claim
                again = {r: s for r, s in self.stored_status(mine).items()
                         if s in FINAL_STATUSES}
                if again:
                    got.release(list(again))
                    stored.update(again)
                    got[:] = [r for r in got if r not in again]
            yield got
        finally:
            got.release()
            beat.close()

    # -- maintenance ----------------------------------------------------------------------
    @contextlib.contextmanager
    def maintenance_lock(self) -> Iterator[bool]:
        """Hold the store's maintenance lock (``locks/maintenance.lock``, heartbeated) for the
        ``with`` block; yields False, holding nothing, when another process holds it. What
        compacts, merges, repairs or collects the store runs inside it."""
        self._ensure_layout()
        path = self.root / "locks" / "maintenance.lock"
        token = secrets.token_hex(8)
        ok = claims.acquire(path, token, self.lease)
        beat = claims.Heartbeat(self.lease / 4)
        try:
            if ok:
                beat.add(claims.lease_path(path.parent, token),
                         _fs.owner_record(token, self.lease))
            yield ok
        finally:
            if ok:
                claims.release(path, token)
            beat.close()  # after the release: the lock never outlives its heartbeat

    def compact_locked(self, full: bool = False) -> dict:
        """:meth:`compact`'s new generation, for a caller already inside
        :meth:`maintenance_lock` (retried when a concurrent gc removed a file it read)."""
        for attempt in range(_RETRIES):
            try:
                return compaction.build_generation(self.snapshot(), durable=self.durable,
                                                   full=full)
            except Exception as exc:  # noqa: BLE001 - retried only if a file vanished
                if attempt == _RETRIES - 1 or not query.missing_file_error(exc):
                    raise
        raise AssertionError("unreachable")

    def compact(self, *, full: bool = False) -> dict:
        """Merge the run records of the uncovered segments into the compacted tiers (a new
        generation; docs/store.md, "Compaction").

        Readers switch from the old generation to the new one in one atomic step; segments are
        not modified, so nothing is lost if this is interrupted. A no-op (``changed`` False)
        when the current generation already covers every visible segment (unless ``full``),
        or when another process holds the maintenance lock (``skipped`` says so).

        Parameters
        ----------
        full
            Rewrite every tier into one file, dropping the rows of removed segments: what a
            store written in batches has, and what queries read fastest (docs/store.md,
            "Soak"). Costs one rewrite of every record; ordinary compaction stays O(log N)
            rewrites per record.

        Returns
        -------
        dict
            ``changed``, ``generation``, ``segments``, ``runs``, ``seconds``,
            ``rows_written``, ``tiers`` and, when skipped, ``skipped``.
        """
        with self.maintenance_lock() as locked:
            if not locked:
                return {"changed": False, "skipped": "another process holds "
                        f"{self.root / 'locks' / 'maintenance.lock'}"}
            info = self.compact_locked()
            merged = maintenance.merge_small_segments(self)
            if merged or full:
                info = dict(self.compact_locked(full=full),
                            **({"merged_segments": merged} if merged else {}))
            return info

    def verify(self, *, deep: bool = False) -> list[maintenance.Problem]:
        """Check every file of the store; an empty list means no problem was found.

        Finds temporary leftovers of dead writers, segment directories without a manifest,
        invalid manifests, missing files, size and sha256 mismatches against the manifest,
        unreadable Parquet, records and trajectory index that disagree with the manifest,
        non-failed runs without trajectory rows in a segment that stored trajectories, bad
        compaction indexes and stale claims. ``deep`` also decodes every row group and checks
        each run's rows against the trajectory index.

        Returns
        -------
        list of Problem
            ``kind`` (see ``nhstab.store.PROBLEM_KINDS``), ``path`` (relative to the root),
            ``detail``, ``run_ids``.
        """
        return maintenance.verify(self, deep=deep)

    def repair(self, *, deep: bool = False) -> dict:
        """Move what :meth:`verify` finds unreadable out of the way, so the store queries and
        verifies clean again; returns what was done.

        Every segment with a problem that makes it unreadable or untrustworthy (kinds
        ``nhstab.store.maintenance.QUARANTINE_KINDS``) is renamed, whole, into
        ``quarantine/`` (nothing is deleted: inspect or delete it by hand); a bad compaction
        generation is moved there too and the index rebuilt from the segments. Then temporary
        leftovers and stale claims are removed, as :meth:`gc` does.

        Returns
        -------
        dict
            ``quarantined`` (``{path, from, run_ids}`` per moved entry), ``runs`` (every run
            id the moved segments held: re-run them), ``temp_removed``, ``claims_removed``,
            ``left_alone``, and ``compaction`` when the index was rebuilt.
        """
        return maintenance.repair(self, deep=deep)

    def remove_leftovers(self, own: bool = False) -> int:
        """Remove what killed writers left behind: temporary entries (a writer on this host
        whose process is gone, or any writer silent for ``stale_after`` seconds) and stale
        claims and locks (dead holder, or no heartbeat for ``lease`` seconds); returns how
        many were removed. Published segments and records are not touched; a sweep calls this
        when it finishes (a writer killed after its segment and before releasing leaves claims
        on stored runs, which no resumed sweep takes over), :meth:`gc` does it and more.
        ``own=True`` also removes this process's own temporary entries: call it only once this
        process has stopped writing to the store (a command cut short by Ctrl-C leaves the
        ones it was writing).
        """
        return maintenance.remove_leftovers(self, own=own)

    def gc(self, *, release_host: str | None = None,
           release_older_than: float | None = None) -> dict:
        """Remove what is safe to remove; returns counts of what was removed.

        Removes temporary entries of dead or timed-out writers, stale claims and locks, and
        superseded records (a segment whose runs all have a later record elsewhere is deleted;
        one with some live runs is first copied without the superseded ones), then compacts.
        Segment directories without a manifest that this store did not make are left alone
        and listed under ``left_alone``.

        Parameters
        ----------
        release_host
            Also remove the claims and locks held under this host name (see
            :func:`nhstab.store._fs.hostname`) that are not beating, and those whose every
            stamp is in the future (clock skew: nothing dates them), unless held by a live
            process of this machine: for a job killed on another host that you know is gone.
        release_older_than
            Also remove claims and locks whose last heartbeat is older than this many
            seconds (shorter than the lease, e.g. after a cluster-wide outage).

        Neither ever removes a claim whose holder is alive and beating
        (:meth:`nhstab.store.claims.Holder.beating`: a live process of this host, or a
        heartbeat younger than half the lease).
        """
        if release_older_than is not None and not (float(release_older_than) >= 0):
            raise ValueError(f"release_older_than must be >= 0 seconds, got "
                             f"{release_older_than!r}")
        return maintenance.gc(self, release_host=release_host,
                              release_older_than=release_older_than)

    def claim_holders(self, run_ids: Iterable[str]) -> dict[str, dict]:
        """The live claims among ``run_ids``: ``run_id -> {host, pid, age_s}`` (age of the
        last heartbeat); runs nobody holds, or whose claim is stale, are absent."""
        out: dict[str, dict] = {}
        cache: dict = {}  # the runs of one holder share its lease file
        for rid in dict.fromkeys(run_ids):
            h = claims.holder(self.root / "claims" / f"{check_run_id(rid)}.claim", cache)
            if h is not None and not h.stale(self.lease):
                info = h.info or {}
                out[rid] = {"host": info.get("host"), "pid": info.get("pid"),
                            "age_s": h.age or 0.0}
        return out

    def wait_for(self, run_ids: Iterable[str], *, timeout: float | None,
                 poll: float = 0.5, on_wait=None) -> tuple[list[str], dict[str, dict]]:
        """Wait while other processes hold claims on the runs of ``run_ids`` not yet stored.

        Returns ``(missing, held)``: the runs still not stored, and those of them still held
        by a live claim (``run_id -> {host, pid, age_s}``; non-empty only when ``timeout``
        seconds passed). ``on_wait(held)`` is called once, when waiting starts. A claim whose
        holder dies expires after the lease and stops the wait; see :meth:`gc` to free the
        claims of a host known to be gone.
        """
        missing = [r for r in dict.fromkeys(run_ids)]
        status = self.stored_status(missing)
        missing = [r for r in missing if r not in status]
        start = time.monotonic()
        said = False
        while missing:
            held = self.claim_holders(missing)
            if not held:
                return missing, {}
            if timeout is not None and time.monotonic() - start >= timeout:
                return missing, held
            if not said and on_wait is not None:
                on_wait(held)
            said = True
            time.sleep(poll)
            status = self.stored_status(missing)
            missing = [r for r in missing if r not in status]
        return [], {}


_META_CACHE_MAX = 256
#: DuckDB vectors (2,048 rows each) per chunk of a query's result fetched into pandas
_FETCH_VECTORS = 64


def _parts(entry: dict) -> tuple:
    """The per-column digests of a file's manifest or index entry, for
    :func:`integrity.check_columns`."""
    return entry.get("column_crc32"), entry.get("rest_crc32"), entry.get("footer_sha256")


def _bounded_frame(res, memory_limit: int | None):
    """The result as one data frame, fetched chunk by chunk (DuckDB streams it) and refused
    once the frame would hold more than ``memory_limit`` bytes: DuckDB's ``memory_limit``
    bounds its own buffers, not the frame a result becomes (a self cross join reached 6 GB)."""
    chunks, total = [], 0
    while True:
        df = res.fetch_df_chunk(_FETCH_VECTORS)
        if not chunks or len(df):
            chunks.append(df)
        if not len(df):
            break
        total += int(df.memory_usage(index=False, deep=True).sum())
        if memory_limit is not None and total > memory_limit:
            raise QueryError(f"the query's result needs more than its memory limit of "
                             f"{int(memory_limit) / 2**20:,.0f} MiB (nhstab query "
                             "--memory-limit sets it; LIMIT or an aggregate makes it smaller)")
    if len(chunks) == 1:
        return chunks[0]
    import pandas as pd

    return pd.concat(chunks, ignore_index=True)


def _parquet_file(path: Path, cache: dict, footer: str | None = None) -> pq.ParquetFile:
    """The file, its metadata read once per (path, size, mtime) and checked against ``footer``
    (its manifest's ``footer_sha256``) then; pages are checked as they are decoded."""
    st = os.stat(path)
    key = (str(path), st.st_size, st.st_mtime_ns)
    md = cache.get(key)
    if md is None:
        if len(cache) > _META_CACHE_MAX:
            cache.clear()
        md = cache[key] = integrity.read_metadata(path, footer)
    return integrity.parquet_file(path, metadata=md)


def _order_names(path: Path, cache: dict) -> list[str]:
    """The columns of a compacted file that decide the latest record (revision may be absent:
    files compacted before revisions existed)."""
    names = _parquet_file(path, cache).schema_arrow.names
    return ["run_id", "recorded_at", "segment", "status"] + (
        ["revision"] if "revision" in names else [])


def _order_columns(t: pa.Table) -> pa.Table:
    if "revision" not in t.column_names:
        t = t.append_column("revision", pa.nulls(t.num_rows, pa.int64()))
    return t


def _order_rows(t: pa.Table):
    """``(run_id, (order key, segment, status))`` for each row of ``t``."""
    us = t.column("recorded_at").cast(pa.timestamp("us", tz="UTC")).cast(pa.int64())
    for r, u, seg, st, rev in zip(t.column("run_id").to_pylist(), us.to_pylist(),
                                  t.column("segment").to_pylist(),
                                  t.column("status").to_pylist(),
                                  t.column("revision").to_pylist(), strict=True):
        yield r, (query.latest_key(rev, u, seg), seg, st)


def _lookup_sorted(path: Path, rid: str, cache: dict, footer: str | None = None):
    """Find ``rid`` in a compacted file sorted by run id, decoding only the row groups whose
    run-id statistics admit it: ``(order key, segment, status)`` or None."""
    pf = _parquet_file(path, cache, footer)
    md = pf.metadata
    col = md.schema.to_arrow_schema().get_field_index("run_id")
    names = _order_names(path, cache)
    for i in range(md.num_row_groups):
        stats = md.row_group(i).column(col).statistics
        if stats is not None and stats.has_min_max and not (stats.min <= rid <= stats.max):
            continue
        t = _order_columns(pf.read_row_group(i, columns=names))
        hit = t.filter(pc.equal(t.column("run_id"), column([rid], pa.string())[0]))
        if hit.num_rows:
            return next(_order_rows(hit))[1]
    return None
