"""Segments: the unit a store is written in (docs/store.md, "Segments").

A segment is a directory ``segments/<segment id>/`` holding ``records.parquet`` (one row per
run), optionally ``trajectories.parquet`` (the long trajectory table of its runs) and
``manifest.json``, written last. The directory is built under a hidden temporary name in the
same parent and renamed into place in one step, so a reader either sees the whole segment or
nothing; a process killed at any point leaves at most a hidden ``.tmp_*`` directory.
"""

from __future__ import annotations

import datetime as _dt
import itertools
import json
import os
import re
import shutil
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..vocabulary import FINAL_STATUSES, ROWLESS_STATUSES, STATUSES
from . import _fs, integrity
from .arrow import column
from .errors import naming

__all__ = [
    "STATUSES", "FINAL_STATUSES", "ROWLESS_STATUSES", "STORE_COLUMNS", "RESERVED_COLUMNS",
    "SegmentWriter",
    "MANIFEST", "RECORDS", "TRAJECTORIES", "RunChunk", "check_run_id", "read_manifest", "INT_MIN",
    "INT_MAX", "storable", "as_table",
]

MANIFEST = "manifest.json"
RECORDS = "records.parquet"
TRAJECTORIES = "trajectories.parquet"
SEGMENT_FORMAT = "nhstab-segment"
SEGMENT_VERSION = 1

#: columns the store adds to every record (a record given to the store must not carry them)
RESERVED_COLUMNS = ("segment", "recorded_at", "revision", "sequence", "has_trajectory",
                    "trajectory_rows")
#: the columns of the ``runs`` view that the store defines, with their Arrow types
STORE_COLUMNS: dict[str, pa.DataType] = {
    "run_id": pa.string(),
    "status": pa.string(),
    "message": pa.string(),
    "traceback": pa.string(),
    "config": pa.string(),
    "sweep_id": pa.string(),
    "segment": pa.string(),
    "recorded_at": pa.timestamp("us", tz="UTC"),
    #: per run, 1 + the highest revision stored before this record (docs/store.md, "Dedupe")
    "revision": pa.int64(),
    #: store-wide: 1 + the highest sequence visible when the segment was committed; the order
    #: runs were stored in, by no clock (docs/store.md, "Dedupe")
    "sequence": pa.int64(),
    "has_trajectory": pa.bool_(),
    "trajectory_rows": pa.int64(),
}

#: the integers a record column can hold (Parquet INT64); larger ones cannot be stored
INT_MIN, INT_MAX = -(2**63), 2**63 - 1

_RUN_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
_SCALARS = (str, bool, int, float, _dt.datetime, _dt.date)


def check_run_id(value: Any, where: str = "run_id") -> str:
    """Return ``value`` if it is a valid run id (it names files: ``[A-Za-z0-9._-]``, <= 128
    characters, not starting with ``.``, ``_`` or ``-``); raise ValueError naming it otherwise."""
    if not isinstance(value, str) or not _RUN_ID_RE.match(value):
        raise ValueError(
            f"{where} = {value!r} is not a valid run id (1-128 characters from [A-Za-z0-9._-], "
            "starting with a letter or digit)"
        )
    return value


def storable(value: Any) -> bool:
    """Whether ``value`` can be a record column's value on its own (a scalar; an integer in
    ``INT_MIN..INT_MAX``)."""
    if isinstance(value, np.generic) and value.ndim == 0:
        value = value.item()
    if isinstance(value, int) and not isinstance(value, bool):
        return INT_MIN <= value <= INT_MAX
    return value is None or isinstance(value, _SCALARS)


def _scalar(value: Any, key: str, rid: str) -> Any:
    if isinstance(value, np.generic) and value.ndim == 0:
        value = value.item()
    if isinstance(value, int) and not isinstance(value, bool) and not (
            INT_MIN <= value <= INT_MAX):
        raise ValueError(f"record {rid!r}: column {key!r} = {value!r} is outside the 64-bit "
                         f"integer range a store column holds ({INT_MIN}..{INT_MAX})")
    if value is None or isinstance(value, _SCALARS):
        return value
    raise ValueError(
        f"record {rid!r}: column {key!r} = {value!r} is not a scalar (records are flat dicts of "
        "str, int, float, bool, datetime or None; serialize nested values, e.g. as JSON)"
    )


#: the exact value types a record column takes as they are (anything else: the checks of
#: :func:`_records_table` one value at a time, which convert numpy scalars or name the bad one)
_PLAIN_TYPES = frozenset(_SCALARS) | {type(None)}
_TEXT_TYPES = frozenset({str, type(None)})
_FIRST = ("run_id", "status", "message", "traceback")


def _records_table(records: list[Mapping], sweep_id: str | None) -> pa.Table:
    """Validate flat record dicts and turn them into one Arrow table (columns first-seen)."""
    table = _plain_records_table(records, sweep_id)
    return table if table is not None else _checked_records_table(records, sweep_id)


def _plain_records_table(records: list[Mapping], sweep_id: str | None) -> pa.Table | None:
    """:func:`_checked_records_table` of records whose every value is a plain scalar, checked
    column by column (a batch of a sweep: thousands of records, ~100 columns); None when
    some record needs the checks value by value (they convert, or raise naming the value)."""
    if not all(type(rec) is dict for rec in records):
        return None
    keys = dict.fromkeys(itertools.chain(_FIRST, *records))
    if not all(type(k) is str for k in keys) or not keys.keys().isdisjoint(RESERVED_COLUMNS):
        return None
    if sweep_id is not None and "sweep_id" in keys and any(
            rec.get("sweep_id", sweep_id) != sweep_id for rec in records):
        return None
    columns = {k: [rec.get(k) for rec in records] for k in keys}
    if not all(type(r) is str and _RUN_ID_RE.match(r) for r in columns["run_id"]):
        return None
    if not set(columns["status"]) <= set(STATUSES):
        return None
    for key, values in columns.items():
        types = set(map(type, values))
        if not types <= (_TEXT_TYPES if key in ("message", "traceback", "config", "sweep_id")
                         else _PLAIN_TYPES):
            return None
        if int in types:
            ints = [v for v in values if type(v) is int]
            if min(ints) < INT_MIN or max(ints) > INT_MAX:
                return None
    arrays = {}
    for key, values in _with_sweep_id(columns, sweep_id, len(records)).items():
        try:
            arrays[key] = _arrow(key, values)
        except _ARROW_ERRORS:
            return None
    return pa.table(arrays)


_ARROW_ERRORS = (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, OverflowError)


def _with_sweep_id(columns: dict[str, list], sweep_id: str | None, n: int) -> dict[str, list]:
    """``columns`` with the ``sweep_id`` column: the segment's, else the records' (or null)."""
    if sweep_id is not None:
        columns["sweep_id"] = [sweep_id] * n
    columns.setdefault("sweep_id", [None] * n)
    return columns


def _arrow(key: str, values: list) -> pa.Array:
    """One record column as an Arrow array (the store's type for its own columns)."""
    return column(values, STORE_COLUMNS.get(key))  # pa.array's, without importing pandas


def _checked_records_table(records: list[Mapping], sweep_id: str | None) -> pa.Table:
    """:func:`_records_table`, each value checked (and a numpy scalar converted) in turn."""
    columns: dict[str, list] = {"run_id": [], "status": [], "message": [], "traceback": []}
    n = 0
    for i, rec in enumerate(records):
        if not isinstance(rec, Mapping):
            raise ValueError(f"records[{i}] must be a dict, got {type(rec).__name__}")
        rid = check_run_id(rec.get("run_id"), f"records[{i}]['run_id']")
        status = rec.get("status")
        if status not in STATUSES:
            raise ValueError(
                f"record {rid!r}: status = {status!r} is not one of {', '.join(STATUSES)}"
            )
        for key in RESERVED_COLUMNS:
            if key in rec:
                raise ValueError(
                    f"record {rid!r}: column {key!r} is set by the store and must not be given"
                )
        if sweep_id is not None and rec.get("sweep_id", sweep_id) != sweep_id:
            raise ValueError(
                f"record {rid!r}: sweep_id = {rec['sweep_id']!r} differs from the segment's "
                f"sweep_id = {sweep_id!r}"
            )
        for key, value in rec.items():
            if not isinstance(key, str):
                raise ValueError(f"record {rid!r}: column names must be str, got {key!r}")
            if key == "config" and isinstance(value, dict):
                value = json.dumps(value, sort_keys=True, allow_nan=True)
            elif key in ("message", "traceback", "config", "sweep_id") and not (
                value is None or isinstance(value, str)
            ):
                raise ValueError(
                    f"record {rid!r}: column {key!r} must be a str or None, got {value!r}"
                )
            col = columns.get(key)
            if col is None:
                col = columns[key] = [None] * n
            col.append(_scalar(value, key, rid))
        n += 1
        for col in columns.values():
            if len(col) < n:
                col.append(None)
    arrays = {}
    for key, values in _with_sweep_id(columns, sweep_id, n).items():
        try:
            arrays[key] = _arrow(key, values)
        except _ARROW_ERRORS as exc:
            for rid, v in zip(columns["run_id"], values, strict=True):
                try:
                    _arrow(key, [v])
                except _ARROW_ERRORS as one:
                    raise ValueError(f"record {rid!r}: column {key!r} = {v!r} cannot be "
                                     f"stored ({one})") from None
            kinds = sorted({type(v).__name__ for v in values if v is not None})
            raise ValueError(
                f"column {key!r} mixes value types {kinds} across records ({exc}); give it one "
                "type in every record of a segment"
            ) from None
    return pa.table(arrays)


def salvage_records(records: list[Mapping], sweep_id: str | None
                    ) -> tuple[list[list[dict]], dict[str, str]]:
    """Split records that cannot be stored together into storable groups.

    Returns ``(groups, failed)``: each group converts into one segment; ``failed`` maps the run
    id of every record that cannot be stored even alone to the reason, and such a record is
    replaced (in a group) by a ``failed`` record that keeps its storable columns and says why.
    Records that only conflict with each other (a column of another type in another record) go
    into groups of their own. Records without a valid run id are dropped (they cannot be
    named).
    """
    good, failed = [], {}
    for rec in records:
        try:
            _records_table([rec], sweep_id)
            good.append(dict(rec))
        except ValueError as exc:
            rid = rec.get("run_id") if isinstance(rec, Mapping) else None
            try:
                check_run_id(rid)
            except ValueError:
                continue
            failed[rid] = str(exc)
            keep = {k: v for k, v in rec.items() if isinstance(k, str) and storable(v)
                    and k not in RESERVED_COLUMNS and not isinstance(v, (_dt.datetime,
                                                                         _dt.date))}
            why = f"the record could not be stored as given: {exc}"
            if rec.get("status") == "failed" and isinstance(rec.get("message"), str):
                why = f"{rec['message']} ({why})"  # the run's own failure comes first
            keep.update(run_id=rid, status="failed", message=why)
            if not isinstance(keep.get("traceback"), str):
                keep["traceback"] = None
            for k in ("config", "sweep_id"):
                if k in keep and not isinstance(keep[k], str):
                    keep.pop(k)
            good.append(keep)
    try:
        _records_table(good, sweep_id)
        return ([good] if good else []), failed
    except ValueError:
        groups: list[list[dict]] = []
        for rec in good:  # rare: records of one batch disagree on a column's type
            for g in groups:
                try:
                    _records_table([*g, rec], sweep_id)
                except ValueError:
                    continue
                g.append(rec)
                break
            else:
                groups.append([rec])
        return groups, failed


@dataclass(frozen=True)
class RunChunk:
    """A trajectory chunk whose run boundaries are known: the rows of ``run_ids[i]`` are the
    next ``counts[i]`` rows of ``table`` (the simulator's row counts, passed along so that the
    writer does not find them again by comparing ``run_id`` strings)."""

    table: pa.Table
    run_ids: tuple[str, ...]
    counts: tuple[int, ...]

    def plain(self) -> pa.Table:
        """``table`` with ``run_id`` as plain strings, as the store gives it back (a chunk of
        :func:`nhstab.trajectories.run_chunk` holds it as a dictionary array of its runs)."""
        return _string_run_id(self.table)

    def blocks(self) -> list[tuple[str, int, int]]:
        """``(run_id, start, n)`` of each run with rows."""
        out, start = [], 0
        for rid, n in zip(self.run_ids, self.counts, strict=True):
            if n:
                out.append((rid, start, int(n)))
            start += int(n)
        if start != self.table.num_rows:
            raise ValueError(f"trajectories: row counts add up to {start}, the chunk has "
                             f"{self.table.num_rows} rows")
        return out


def _string_run_id(table: pa.Table) -> pa.Table:
    """``table`` with its ``run_id`` column as plain strings (as it is, if it is already)."""
    at = table.schema.get_field_index("run_id")
    if pa.types.is_string(table.schema.field(at).type):
        return table
    return table.set_column(at, "run_id", table.column(at).cast(pa.string()))


def as_table(obj: Any) -> pa.Table:
    """``obj`` as a trajectory table: plain types, a ``run_id`` column without nulls. A
    :class:`RunChunk`'s ``run_id`` keeps its type (the run_chunk's is a dictionary array): the
    writer builds each row group's ``run_id`` from the chunk's run boundaries anyway."""
    chunk = isinstance(obj, RunChunk)
    if chunk:
        obj = obj.table
    if isinstance(obj, pa.Table):
        table = obj
    elif isinstance(obj, pa.RecordBatch):
        table = pa.Table.from_batches([obj])
    else:
        import pandas as pd

        if not isinstance(obj, pd.DataFrame):
            raise ValueError(
                "trajectories must be a pandas.DataFrame, a pyarrow.Table or an iterable of "
                f"them, got {type(obj).__name__}"
            )
        table = pa.Table.from_pandas(obj, preserve_index=False)
    table = table.replace_schema_metadata(None)
    if "run_id" not in table.column_names:
        raise ValueError(
            f"trajectories need a 'run_id' column; got columns {table.column_names}"
        )
    fields = []
    for f in table.schema:
        typ = f.type
        if pa.types.is_dictionary(typ):
            typ = typ.value_type
        if f.name == "run_id" and chunk:
            typ = f.type
        elif pa.types.is_large_string(typ) or f.name == "run_id":
            typ = pa.string()  # plain strings: dictionary arrays break group_by across files
        fields.append(pa.field(f.name, typ))
    schema = pa.schema(fields)
    if schema != table.schema:
        table = table.cast(schema)
    if table.column("run_id").null_count:
        raise ValueError("trajectories: column 'run_id' has null values")
    return table


def _run_blocks(table: pa.Table) -> tuple[pa.Table, list[tuple[str, int, int]]]:
    """Rows grouped by run (stable, so each run keeps its row order): ``(run_id, start, n)``."""
    if table.num_rows == 0:
        return table, []
    col = table.column("run_id").combine_chunks()
    change = pc.not_equal(col[1:], col[:-1]) if len(col) > 1 else column([], pa.bool_())
    starts = [0] + [int(i) + 1 for i in np.flatnonzero(change.to_numpy(zero_copy_only=False))]
    if len(starts) != len(pc.unique(col)):  # runs interleaved: group them (one copy)
        table = table.take(pc.sort_indices(table, [("run_id", "ascending")]))
        col = table.column("run_id").combine_chunks()
        change = pc.not_equal(col[1:], col[:-1])
        starts = [0] + [int(i) + 1 for i in np.flatnonzero(change.to_numpy(zero_copy_only=False))]
    ends = starts[1:] + [table.num_rows]
    ids = col.take(column(np.asarray(starts, dtype=np.int64))).to_pylist()
    return table, [(rid, s, e - s) for rid, s, e in zip(ids, starts, ends, strict=True)]


#: the Arrow types a Parquet file gives back as they were written without the Arrow schema
#: stored beside it (ParquetWriter's ``store_schema``)
_PARQUET_EXACT = frozenset({pa.string(), pa.float64(), pa.float32(), pa.int64(), pa.int32(),
                            pa.bool_()})
_RUN_ID_DICTIONARY = pa.dictionary(pa.int32(), pa.string())


def _plain_run_id(schema: pa.Schema) -> pa.Schema:
    """``schema`` with ``run_id`` a plain string (how the file gives it back)."""
    at = schema.get_field_index("run_id")
    return schema.set(at, pa.field("run_id", pa.string()))


def _run_id_dictionary(blocks: list[tuple[str, int, int]]) -> pa.DictionaryArray:
    """The ``run_id`` column of consecutive runs ``(run_id, start, n)`` as a dictionary array:
    each id once, then one index per row."""
    counts = np.fromiter((n for _, _, n in blocks), dtype=np.int64, count=len(blocks))
    index = np.repeat(np.arange(len(blocks), dtype=np.int32), counts)
    return pa.DictionaryArray.from_arrays(column(index), column([b[0] for b in blocks],
                                                                pa.string()))


def _utc_now() -> _dt.datetime:
    return _dt.datetime.now(_dt.UTC)


def new_segment_id(now: _dt.datetime | None = None) -> str:
    """``<UTC time, microseconds>_<host>_<pid>_<random>``: sorts by creation time."""
    now = now or _utc_now()
    return f"{now.strftime('%Y%m%dT%H%M%S%fZ')}_{_fs.owner_tag()}"


class SegmentWriter:
    """Write one segment incrementally; nothing is visible until :meth:`commit`.

    Records are collected in memory (small); trajectory chunks are written to the segment's
    Parquet file as they arrive, so memory stays bounded by one chunk. Use as a context manager
    (commits on success, removes the temporary directory on an exception), or call
    :meth:`commit` / :meth:`abort`.

    Parameters
    ----------
    segments_dir
        The store's ``segments/`` directory.
    sweep_id
        Written into the ``sweep_id`` column of every record and into the manifest.
    row_group_rows
        Target rows per trajectory row group; row groups hold whole runs, so
        ``load_trajectory`` decodes one row group of about this size.
    durable
        fsync files and directories before renaming them into place.
    """

    def __init__(self, segments_dir: Path, *, sweep_id: str | None = None,
                 row_group_rows: int = 8192, durable: bool = True,
                 revisions=None, sequence=None, _keep_recorded_at: bool = False):
        if sweep_id is not None and not isinstance(sweep_id, str):
            raise ValueError(f"sweep_id must be a str or None, got {sweep_id!r}")
        if int(row_group_rows) < 1:
            raise ValueError(f"row_group_rows must be >= 1, got {row_group_rows!r}")
        self.segment_id = new_segment_id()
        self.sweep_id = sweep_id
        self._segments_dir = Path(segments_dir)
        _fs.make_dir(self._segments_dir, durable=durable)
        self._tmp = self._segments_dir / _fs.tmp_name(self.segment_id)
        self._tmp.mkdir()  # fsynced into segments/ when it is renamed into place
        self._row_group_rows = int(row_group_rows)
        self._durable = durable
        self._keep_recorded_at = _keep_recorded_at
        #: ``revisions(run_ids) -> {run_id: highest stored revision}``, asked at commit time
        self._revisions = revisions
        #: ``sequence() -> highest sequence stored``, asked at commit time
        self._sequence = sequence
        self._recorded_at_runs: list[int] | None = None
        self._record_tables: list[pa.Table] = []
        self._record_ids: dict[str, None] = {}
        self._traj_given = False
        self._traj_writer: pq.ParquetWriter | None = None
        self._traj_tmp = self._tmp / _fs.tmp_name(TRAJECTORIES)
        self._traj_schema: pa.Schema | None = None
        self._dictionary_ids = False
        self._traj_index: dict[str, tuple[int, int, int]] = {}
        self._n_row_groups = 0
        self._traj_rows = 0
        self._done = False

    # -- adding ---------------------------------------------------------------------------
    def add(self, records: list[Mapping] | None = None, trajectories: Any = None) -> None:
        """Add run records (flat dicts) and/or one chunk of trajectories.

        A run's trajectory rows must come in one chunk, in the same call as its record or
        after it.

        Raises
        ------
        ValueError
            Naming the offending run id or column: invalid or duplicate run id, unknown
            status, a non-scalar value, trajectory rows of a run without a record, a run
            split over two chunks, a chunk whose columns differ from the first chunk's.
        """
        self._check_open()
        if records:
            self.add_record_table(_records_table(list(records), self.sweep_id))
        if trajectories is not None:
            blocks = trajectories.blocks() if isinstance(trajectories, RunChunk) else None
            self.add_trajectories(as_table(trajectories), blocks)

    def add_record_table(self, table: pa.Table) -> None:
        """Add run records already in the store's record schema (a ``records.parquet`` read
        back, as repair and merge rewrite segments); a run id given twice is refused."""
        ids = table.column("run_id").to_pylist()
        seen = self._record_ids
        for rid in ids:
            if rid in seen:
                raise ValueError(f"run_id {rid!r} appears twice in one segment")
            seen[rid] = None
        self._record_tables.append(table)

    def add_trajectories(self, table: pa.Table,
                         blocks: list[tuple[str, int, int]] | None = None) -> None:
        """Add a trajectory table (see :func:`as_table`) whose runs already have records in
        this segment, each run's rows in one piece; ``blocks`` (run id, start, rows) spares
        finding the run boundaries again."""
        self._traj_given = True
        if blocks is None:
            table, blocks = _run_blocks(table)
        for rid, _, _ in blocks:
            if rid not in self._record_ids:
                raise ValueError(
                    f"trajectory rows for run_id {rid!r}, which has no record in this segment"
                )
            if rid in self._traj_index:
                raise ValueError(
                    f"trajectory rows for run_id {rid!r} arrived in two chunks; give each run's "
                    "rows in one chunk"
                )
        if self._traj_schema is None:
            self._open_traj_writer(_plain_run_id(table.schema))
        elif _plain_run_id(table.schema) != self._traj_schema:
            table = self._conform(table)
        at = table.schema.get_field_index("run_id")
        target = self._row_group_rows
        i = 0
        while i < len(blocks):
            j, rows = i, 0
            while j < len(blocks) and (rows == 0 or rows + blocks[j][2] <= target):
                rows += blocks[j][2]
                j += 1
            start = blocks[i][1]
            part = table.slice(start, rows)
            if self._dictionary_ids:
                part = part.set_column(at, "run_id", _run_id_dictionary(blocks[i:j]))
            else:
                part = _string_run_id(part)
            with naming(self._traj_tmp):  # a full disk names the file
                self._traj_writer.write_table(part, row_group_size=max(rows, 1))
            for rid, s, n in blocks[i:j]:
                self._traj_index[rid] = (self._n_row_groups, s - start, n)
            self._n_row_groups += 1
            self._traj_rows += rows
            i = j

    def _open_traj_writer(self, schema: pa.Schema) -> None:
        floats = [f.name for f in schema if pa.types.is_floating(f.type)]
        strings = [f.name for f in schema if pa.types.is_string(f.type)]
        stats = [n for n in ("run_id", "t") if n in schema.names]
        self._traj_schema = schema
        # run_id goes to Parquet as the dictionary it is encoded as anyway, built per row group
        # from the run boundaries (no string per row); the file's schema then comes from its
        # Parquet types alone, so only where those round-trip every column (docs/store.md)
        self._dictionary_ids = all(f.type in _PARQUET_EXACT for f in schema)
        write_schema = schema
        if self._dictionary_ids:
            at = schema.get_field_index("run_id")
            write_schema = schema.set(at, pa.field("run_id", _RUN_ID_DICTIONARY))
        # byte-stream-split floats compress ~30% better and write ~3x faster than zstd on
        # dictionary-attempted doubles; lz4 writes them in 0.6x zstd's time for 2% more bytes
        # (measured, docs/store.md and docs/benchmarks.md, "The trajectory path of a sweep")
        self._traj_writer = pq.ParquetWriter(
            self._traj_tmp, write_schema, compression="lz4", use_dictionary=strings,
            use_byte_stream_split=floats or False, write_statistics=stats,
            store_schema=not self._dictionary_ids, **integrity.WRITE_OPTIONS,
        )

    def _conform(self, table: pa.Table) -> pa.Table:
        want = self._traj_schema
        missing = [n for n in want.names if n not in table.column_names]
        extra = [n for n in table.column_names if n not in want.names]
        if missing or extra:
            raise ValueError(
                f"trajectory chunk columns differ from the segment's first chunk: missing "
                f"{missing}, extra {extra}; write runs with other channels in another segment"
            )
        try:
            return table.select(want.names).cast(want)
        except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
            raise ValueError(
                f"trajectory chunk column types differ from the segment's first chunk: {exc}"
            ) from None

    # -- finishing ------------------------------------------------------------------------
    def commit(self) -> Path:
        """Write the records and the manifest (last), then publish the segment directory.

        Returns
        -------
        Path
            ``segments/<segment id>``.

        Raises
        ------
        ValueError
            No records, or trajectories were given but a run whose status is not ``failed``
            has no rows (the message names the runs).
        """
        self._check_open()
        try:
            return self._commit()
        except BaseException:
            self.abort()
            raise

    def _commit(self) -> Path:
        if not self._record_tables:
            raise ValueError("a segment needs at least one record")
        records = pa.concat_tables(self._record_tables, promote_options="permissive")
        self._record_tables = []
        files: dict[str, dict] = {}
        if self._traj_writer is not None:
            with naming(self._traj_tmp):
                self._traj_writer.close()
            self._traj_writer = None
            files[TRAJECTORIES] = self._publish_file(self._traj_tmp, TRAJECTORIES,
                                                     self._traj_rows)
        ids = records.column("run_id").to_pylist()
        rows = [self._traj_index.get(rid, (0, 0, 0))[2] for rid in ids]
        if self._traj_given:
            status = records.column("status").to_pylist()
            lacking = [rid for rid, st, n in zip(ids, status, rows, strict=True)
                       if n == 0 and st not in ROWLESS_STATUSES]
            if lacking:
                raise ValueError(
                    f"trajectories were given but {len(lacking)} run(s) with a status other "
                    f"than {' or '.join(sorted(ROWLESS_STATUSES))} have no rows: {lacking[:5]}"
                )
        now = _utc_now()
        n = records.num_rows
        records = records.append_column("segment", column([self.segment_id] * n, pa.string()))
        ts_type = STORE_COLUMNS["recorded_at"]
        if self._keep_recorded_at and "recorded_at" in records.column_names:
            # a gc rewrite keeps the original write time, so the copy orders like the original
            rec_at = records.column("recorded_at").cast(ts_type)
            records = records.drop_columns(["recorded_at"]).append_column("recorded_at", rec_at)
            per_run = rec_at.cast(pa.int64()).to_pylist()
            recorded_at_us = max(per_run)
            if len(set(per_run)) > 1:  # merged from several segments (compaction)
                self._recorded_at_runs = per_run
        else:
            records = records.append_column("recorded_at", column([now] * n, ts_type))
            recorded_at_us = records.column("recorded_at").cast(pa.int64())[0].as_py()
        if self._keep_recorded_at:  # a gc rewrite keeps the order of the original too
            rev = (records.column("revision").cast(pa.int64())
                   if "revision" in records.column_names else pa.nulls(n, pa.int64()))
            if "revision" in records.column_names:
                records = records.drop_columns(["revision"])
        else:
            # asked as late as possible: after every earlier writer of these runs published
            seen = self._revisions(ids) if self._revisions is not None else {}
            rev = column([int(seen.get(r, 0)) + 1 for r in ids], pa.int64())
        records = records.append_column("revision", rev)
        if self._keep_recorded_at:  # a merge or gc rewrite keeps each record's place
            seq = (records.column("sequence").cast(pa.int64())
                   if "sequence" in records.column_names else pa.nulls(n, pa.int64()))
            if "sequence" in records.column_names:
                records = records.drop_columns(["sequence"])
        else:
            top = int(self._sequence()) if self._sequence is not None else 0
            seq = column([top + 1] * n, pa.int64())
        records = records.append_column("sequence", seq)
        seq_max = pc.max(seq).as_py()
        records = records.append_column("has_trajectory", column([r > 0 for r in rows], pa.bool_()))
        records = records.append_column("trajectory_rows", column(rows, pa.int64()))
        rec_tmp = self._tmp / _fs.tmp_name(RECORDS)
        with naming(rec_tmp):
            pq.write_table(records, rec_tmp, compression="zstd", **integrity.WRITE_OPTIONS)
        files[RECORDS] = self._publish_file(rec_tmp, RECORDS, n)
        index = {rid: self._traj_index[rid] for rid in ids if rid in self._traj_index}
        manifest = {
            "format": SEGMENT_FORMAT,
            "version": SEGMENT_VERSION,
            "segment": self.segment_id,
            "created": now.isoformat(timespec="microseconds"),
            "recorded_at_us": recorded_at_us,
            "host": _fs.hostname(),
            "pid": os.getpid(),
            "sweep_id": self.sweep_id,
            "n_runs": n,
            "run_ids": ids,
            "statuses": records.column("status").to_pylist(),
            "revisions": records.column("revision").to_pylist(),
            "sequence": seq_max,
            **({"recorded_at_us_runs": self._recorded_at_runs}
               if self._recorded_at_runs is not None else {}),
            "files": files,
            "trajectories": self._traj_given,
            "trajectory_index": {
                "run_ids": list(index),
                "row_group": [v[0] for v in index.values()],
                "offset": [v[1] for v in index.values()],
                "rows": [v[2] for v in index.values()],
            },
        }
        _fs.write_bytes_atomic(self._tmp / MANIFEST, integrity.seal(manifest),
                               durable=self._durable)
        final = self._segments_dir / self.segment_id
        self._publish_dir(final)
        self._done = True
        return final

    def _publish_file(self, tmp: Path, name: str, rows: int) -> dict:
        if self._durable:
            with naming(tmp), open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        entry = integrity.parquet_digests(tmp)
        os.replace(tmp, self._tmp / name)
        return {**entry, "rows": int(rows)}

    def _publish_dir(self, final: Path) -> None:
        if self._durable:
            _fs.fsync_dir(self._tmp)
        os.rename(self._tmp, final)  # the one step that makes the segment visible
        if self._durable:
            _fs.fsync_dir(self._segments_dir)

    def abort(self) -> None:
        """Drop everything written so far (the temporary directory)."""
        if self._done:
            return
        self._done = True
        if self._traj_writer is not None:
            try:
                self._traj_writer.close()
            except Exception:  # noqa: BLE001 - the file is being thrown away
                pass
            self._traj_writer = None
        shutil.rmtree(self._tmp, ignore_errors=True)

    def _check_open(self) -> None:
        if self._done:
            raise RuntimeError(f"segment {self.segment_id} is already committed or aborted")

    def __enter__(self) -> SegmentWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def iter_chunks(trajectories: Any) -> Iterable:
    """``trajectories`` as an iterable of chunks (a single table or frame is one chunk)."""
    if trajectories is None:
        return ()
    if isinstance(trajectories, (pa.Table, pa.RecordBatch, RunChunk)):
        return (trajectories,)
    import pandas as pd

    if isinstance(trajectories, pd.DataFrame):
        return (trajectories,)
    if isinstance(trajectories, Iterable) and not isinstance(trajectories, (str, bytes, dict)):
        return trajectories
    raise ValueError(
        "trajectories must be a pandas.DataFrame, a pyarrow.Table, an iterable of them or None, "
        f"got {type(trajectories).__name__}"
    )


def read_manifest(segment_dir: Path) -> dict:
    """The manifest of a segment; raises ValueError naming the file if it is not one."""
    path = Path(segment_dir) / MANIFEST
    with open(path, "rb") as fh:
        raw = fh.read()
    try:
        man = json.loads(raw)
    except ValueError as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None
    if not isinstance(man, dict) or man.get("format") != SEGMENT_FORMAT:
        raise ValueError(f"{path}: not a {SEGMENT_FORMAT} manifest")
    integrity.check_seal(man, path)
    if man.get("version") != SEGMENT_VERSION:
        raise ValueError(f"{path}: manifest version {man.get('version')!r} is not "
                         f"{SEGMENT_VERSION}")
    for key in ("segment", "run_ids", "statuses", "recorded_at_us", "files",
                "trajectory_index"):
        if key not in man:
            raise ValueError(f"{path}: manifest lacks key {key!r}")
    return man

