"""What a reader sees: a snapshot of the store's files, and DuckDB views over it.

A snapshot is the list of visible segments plus the newest compaction index. Records come from
the index's compacted file(s) for the segments it covers and from each other segment's own
``records.parquet``; the ``runs`` view keeps the latest record per run id. Files are immutable
once visible, so a snapshot is consistent; a file removed by a concurrent gc or compaction after
the snapshot was taken makes the query fail with a missing-file error, and the store retries
with a fresh snapshot.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import duckdb

from . import _fs, integrity
from ._sql import first_line, sql_list, sql_str
from .errors import QueryError
from .segments import MANIFEST, RECORDS, STORE_COLUMNS, TRAJECTORIES

#: parsed index generations a reader keeps (the published ones: compaction keeps two)
CACHE_GENERATIONS = 3
INDEX_FORMAT = "nhstab-index"
#: 2: several compacted files (tiers), each listing the segments whose records it holds, and
#: whether they are disjoint in run ids; 1 (still read): one file covering ``segments``
INDEX_VERSION = 2
INDEX_VERSIONS = (1, 2)
#: the table a reader's connection holds the ids of segments no longer visible in, whose
#: records compacted files may still hold (filtered out by an anti-join: a literal
#: ``NOT IN (...)`` list of thousands of ids costs tens of ms to parse, measured)
GONE_TABLE = "_nhstab_gone"

_DUCK_TYPES = {
    "run_id": "VARCHAR", "status": "VARCHAR", "message": "VARCHAR", "traceback": "VARCHAR",
    "config": "VARCHAR", "sweep_id": "VARCHAR", "segment": "VARCHAR",
    "recorded_at": "TIMESTAMPTZ", "revision": "BIGINT", "sequence": "BIGINT",
    "has_trajectory": "BOOLEAN",
    "trajectory_rows": "BIGINT",
}
assert set(_DUCK_TYPES) == set(STORE_COLUMNS)

#: the order that decides which record of a run is the latest: its revision (stores written
#: before revisions existed have none: 0), then the writer's clock, then the segment id
LATEST_ORDER = "coalesce(revision, 0) DESC, recorded_at DESC, segment DESC"


def latest_key(revision, recorded_at_us: int, segment: str) -> tuple[int, int, str]:
    """:data:`LATEST_ORDER` as a Python sort key (larger is later)."""
    return (int(revision or 0), int(recorded_at_us), segment)


@dataclass(frozen=True)
class Index:
    """A published compaction generation: compacted record files (tiers, oldest first) and
    the segments they cover.

    ``segments`` are the segments that were visible when it was written (their records are in
    the files); ``held`` every segment whose records the files hold, including segments
    removed since a file was written (gc, merging: readers filter those rows out);
    ``disjoint`` says no run id has a live row in two files (then the files need no dedupe).
    """

    generation: int
    path: Path
    files: dict[str, dict]
    segments: frozenset[str]
    traj_segments: frozenset[str]
    held: frozenset[str] = frozenset()
    disjoint: bool = True
    #: the highest ``sequence`` of any record of the covered segments (0: none)
    max_sequence: int = 0

    def file_paths(self) -> list[Path]:
        return [self.path.parent / name for name in self.files]


@dataclass
class Snapshot:
    """The visible state of a store at one moment."""

    root: Path
    segments: list[str]
    index: Index | None
    uncovered: list[str] = field(default_factory=list)
    gone: list[str] = field(default_factory=list)
    uncovered_traj: list[str] = field(default_factory=list)

    def segment_dir(self, seg: str) -> Path:
        return self.root / "segments" / seg

    def traj_segments(self) -> list[str]:
        covered = self.index.traj_segments if self.index is not None else frozenset()
        visible = set(self.segments)
        return sorted({s for s in covered if s in visible} | set(self.uncovered_traj))


def list_segments(root: Path) -> list[str]:
    """Names of the entries of ``segments/`` that may be segments (not hidden), sorted."""
    try:
        with os.scandir(root / "segments") as it:
            return sorted(e.name for e in it if not e.name.startswith(".") and e.is_dir())
    except FileNotFoundError:
        return []


def index_files(root: Path) -> list[tuple[int, Path]]:
    """Published index generations ``(generation, path)``, newest first."""
    out = []
    try:
        with os.scandir(root / "index") as it:
            for e in it:
                name = e.name
                if name.startswith("index-") and name.endswith(".json"):
                    try:
                        out.append((int(name[6:-5]), Path(e.path)))
                    except ValueError:
                        continue
    except FileNotFoundError:
        return []
    return sorted(out, reverse=True)


def parse_index(path: Path) -> Index:
    """Read one index file; raises ValueError naming it if it is not a valid index."""
    with open(path, "rb") as fh:
        raw = fh.read()
    try:
        obj = json.loads(raw)
    except ValueError as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None
    if not isinstance(obj, dict) or obj.get("format") != INDEX_FORMAT:
        raise ValueError(f"{path}: not a {INDEX_FORMAT} file")
    integrity.check_seal(obj, path)
    if obj.get("version") not in INDEX_VERSIONS:
        raise ValueError(f"{path}: index version {obj.get('version')!r} is not one of "
                         f"{INDEX_VERSIONS}")
    files = dict(obj["files"])
    segments = frozenset(obj["segments"])
    held = set(segments)
    for entry in files.values():
        held.update(entry.get("segments") or ())
    return Index(generation=int(obj["generation"]), path=path, files=files, segments=segments,
                 traj_segments=frozenset(obj.get("traj_segments", ())), held=frozenset(held),
                 disjoint=bool(obj.get("disjoint", len(files) <= 1)),
                 max_sequence=int(obj.get("max_sequence") or 0))


class IndexCache:
    """Parsed index files by path (an index file never changes once published).

    Holds only generations that are still published (at most :data:`CACHE_GENERATIONS`): an
    index lists every segment it covers, so keeping each generation a long-lived reader ever
    saw (a sweep's progress poller sees thousands) would grow memory with the square of the
    number of segments.
    """

    def __init__(self) -> None:
        self._cache: dict[Path, Index] = {}

    def __len__(self) -> int:
        return len(self._cache)

    def current(self, root: Path) -> Index | None:
        published = index_files(root)
        keep = {path for _, path in published[:CACHE_GENERATIONS]}
        for path in [p for p in self._cache if p not in keep]:
            del self._cache[path]
        for _, path in published:
            idx = self._cache.get(path)
            if idx is None:
                try:
                    idx = parse_index(path)
                except (OSError, ValueError, KeyError, TypeError):
                    continue  # unreadable (verify reports it): fall back to the previous one
                if path in keep:
                    self._cache[path] = idx
            if all(p.exists() for p in idx.file_paths()):
                return idx
        return None


def take_snapshot(root: Path, cache: IndexCache) -> Snapshot:
    """List what a reader may read now (see module docstring)."""
    # the index first: a segment listed after it is either covered or read on its own
    index = cache.current(root)
    segments = list_segments(root)
    covered = index.segments if index is not None else frozenset()
    visible = set(segments)
    uncovered, uncovered_traj = [], []
    for seg in segments:
        if seg in covered:
            continue
        d = root / "segments" / seg
        if not (d / MANIFEST).exists():
            continue  # incomplete: readers ignore it (verify reports it)
        uncovered.append(seg)
        if (d / TRAJECTORIES).exists():
            uncovered_traj.append(seg)
    # rows of a segment no longer visible (or removed before this generation was written, and
    # still in an older tier) are filtered out
    gone = sorted((index.held - (covered & visible)) if index is not None else ())
    segments = sorted(set(uncovered) | (covered & visible))
    return Snapshot(root=root, segments=segments, index=index, uncovered=uncovered,
                    gone=gone, uncovered_traj=uncovered_traj)


def _empty_runs_sql() -> str:
    cols = ", ".join(f"CAST(NULL AS {t}) AS {c}" for c, t in _DUCK_TYPES.items())
    return f"SELECT {cols} WHERE false"


def register_gone(con: duckdb.DuckDBPyConnection, gone) -> None:
    """Create :data:`GONE_TABLE` on ``con`` holding the segment ids ``gone`` (call before
    creating a view from :func:`all_records_sql` of a snapshot whose ``gone`` is not empty)."""
    con.execute(f"CREATE TABLE {GONE_TABLE} AS SELECT unnest($1::VARCHAR[]) AS segment",
                [list(gone)])


def tier_sql(files, gone: bool) -> str:
    """SQL of the rows of compacted files ``files``, without those of gone segments (the
    connection has :data:`GONE_TABLE` when ``gone``)."""
    q = f"SELECT * FROM read_parquet({sql_list(files)}, union_by_name = true)"
    if gone:
        q += f" WHERE segment NOT IN (SELECT segment FROM {GONE_TABLE})"
    return q


def all_records_sql(snap: Snapshot, tiers=None) -> str | None:
    """SQL for every record the snapshot can see: the compacted files' (each deduplicated;
    ``tiers``: only these of them) and every uncovered segment's. Needs :func:`register_gone`
    of ``snap.gone`` on the connection when that is not empty."""
    parts = []
    if snap.index is not None:
        files = snap.index.file_paths() if tiers is None else list(tiers)
        if files:
            parts.append(tier_sql(files, bool(snap.gone)))
    if snap.uncovered:
        files = sql_list(snap.segment_dir(s) / RECORDS for s in snap.uncovered)
        parts.append(f"SELECT * FROM read_parquet({files}, union_by_name = true)")
    if not parts:
        return None
    # the typed empty relation gives every store column (e.g. revision, absent from stores
    # written before it existed) its type, present or not in the files
    parts.append(_empty_runs_sql())
    return " UNION ALL BY NAME ".join(f"({p})" for p in parts)


def records_sql(files) -> str:
    """SQL of every record in the records files ``files``, with every store column typed."""
    return (f"(SELECT * FROM read_parquet({sql_list(files)}, union_by_name = true)) "
            f"UNION ALL BY NAME ({_empty_runs_sql()})")


def runs_sql(snap: Snapshot) -> str:
    """SQL of the ``runs`` view: the latest record per run id."""
    base = all_records_sql(snap)
    if base is None:
        return _empty_runs_sql()
    if snap.index is not None and not snap.uncovered and snap.index.disjoint:
        return base  # compacted files only, disjoint in run ids: already one row per run
    return (f"SELECT * FROM ({base}) QUALIFY row_number() OVER "
            f"(PARTITION BY run_id ORDER BY {LATEST_ORDER}) = 1")


def trajectories_sql(snap: Snapshot) -> str:
    """SQL of the ``trajectories`` view: the rows of each run's latest record only."""
    segs = snap.traj_segments()
    if not segs:
        return "SELECT CAST(NULL AS VARCHAR) AS run_id WHERE false"
    files = sql_list(snap.segment_dir(s) / TRAJECTORIES for s in segs)
    # a superseded run's old rows stay on disk until gc: keep the rows whose segment is the one
    # of the run's latest record
    return (
        f"SELECT t.* EXCLUDE (_nhstab_file) FROM read_parquet({files}, union_by_name = true, "
        "filename = '_nhstab_file') t SEMI JOIN runs r ON t.run_id = r.run_id AND r.segment = "
        r"regexp_extract(t._nhstab_file, '([^/\\]+)[/\\]trajectories\.parquet$', 1)"
    )


#: default limits of a query's DuckDB connection (docs/store.md, "Limits"): a fraction of the
#: physical memory, and seconds after which the query is interrupted
QUERY_MEMORY_FRACTION = 0.25
QUERY_TIMEOUT = 300.0


def physical_memory() -> int | None:
    """Bytes of physical memory, or None where the platform does not say."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def default_memory_limit() -> int | None:
    """:data:`QUERY_MEMORY_FRACTION` of the physical memory, in bytes."""
    ram = physical_memory()
    return None if ram is None else int(ram * QUERY_MEMORY_FRACTION)


def connect(snap: Snapshot, *, trajectories: bool = True,
            memory_limit: int | None = None) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB connection with the view ``runs`` (and ``trajectories``), locked
    down for user text (see :func:`read_only_statement`): it reads only files under the
    store's root, installs and loads no extensions, and its configuration cannot be changed.

    Creating a view binds it, which reads the footer of every file it names; the metadata
    cache makes the query itself reuse those footers instead of reading them again.
    ``memory_limit`` (bytes) is DuckDB's ``memory_limit`` (None: DuckDB's default, 80 % of
    the memory).
    """
    con = duckdb.connect(":memory:")
    try:
        con.execute("SET TimeZone = 'UTC'")  # timestamps come back in UTC whatever the zone
        if memory_limit is not None:
            con.execute(f"SET memory_limit = '{int(memory_limit)}B'")
        con.execute("SET parquet_metadata_cache = true")
        # DuckDB draws a progress bar on stdout for a query past 2 s: it would end up in the
        # query's output (``nhstab query --format csv > file``)
        con.execute("SET enable_progress_bar = false")
        if snap.gone:
            register_gone(con, snap.gone)
        con.execute(f"CREATE VIEW runs AS {runs_sql(snap)}")
        if trajectories:
            con.execute(f"CREATE VIEW trajectories AS {trajectories_sql(snap)}")
        root = str(snap.root).rstrip("/\\") + os.sep
        con.execute(f"SET allowed_directories = [{sql_str(root)}]")
        con.execute("SET enable_external_access = false")
        con.execute("SET autoinstall_known_extensions = false")
        con.execute("SET autoload_known_extensions = false")
        con.execute("SET lock_configuration = true")
    except BaseException:
        con.close()
        raise
    return con


def read_columns(con: duckdb.DuckDBPyConnection, sql: str, params=None) -> str | None:
    """What the Parquet scans of ``sql``'s plan read, as text: the projections and filters of
    every scan (``EXPLAIN (FORMAT JSON)``, planned only), so that a column whose name is not
    in it is read by no scan (a superset: a name seen anywhere counts). None where the plan
    cannot tell (no plan, a scan without its projections): every column may be read."""
    try:
        plan = json.loads(con.execute(f"EXPLAIN (FORMAT JSON) {sql}", params).fetchall()[0][1])
    except (duckdb.Error, ValueError, IndexError, TypeError):
        return None
    texts: list[str] = []
    todo = list(plan) if isinstance(plan, list) else [plan]
    while todo:
        node = todo.pop()
        if not isinstance(node, dict):
            return None
        todo.extend(node.get("children") or ())
        info = node.get("extra_info")
        fn = info.get("Function", "") if isinstance(info, dict) else str(info or "")
        if "PARQUET" not in f"{node.get('name', '')} {fn}".upper():
            continue
        if not isinstance(info, dict) or "Projections" not in info:
            return None
        for key, value in info.items():
            if key not in ("Function", "Estimated Cardinality"):
                texts.extend(map(str, value) if isinstance(value, list) else [str(value)])
    return "\n".join(texts)


#: statement types a query may be (DuckDB's parser classifies SHOW, DESCRIBE and SUMMARIZE as
#: SELECT); EXPLAIN only of a SELECT and never EXPLAIN ANALYZE, which executes its statement
_READ_ONLY = (duckdb.StatementType.SELECT,)
_EXPLAIN_RE = re.compile(r"^\s*explain\s*(\((?P<opts>[^)]*)\))?\s*(?P<rest>.*)$",
                         re.IGNORECASE | re.DOTALL)
_COMMENTS_RE = re.compile(r"--[^\n]*|/\*.*?\*/", re.DOTALL)


def read_only_statement(sql: str) -> str:
    """The one read-only statement in ``sql``; raise :class:`QueryError` otherwise.

    Classified by DuckDB's own parser (``duckdb.extract_statements``): exactly one statement,
    of type SELECT (``WITH ... SELECT``, ``FROM ...``, ``DESCRIBE``, ``SHOW``, ``SUMMARIZE``),
    or an ``EXPLAIN`` of such a statement (not ``EXPLAIN ANALYZE``, which runs it).
    """
    if not isinstance(sql, str) or not sql.strip():
        raise QueryError("the query is empty")
    try:
        stmts = duckdb.extract_statements(sql)
    except duckdb.Error as exc:
        err = QueryError(first_line(exc))
        err.parse_error = True  # the caller may add keyword_hint()
        raise err from None
    if len(stmts) != 1:
        raise QueryError(f"give exactly one statement, got {len(stmts)} (a query is read-only:"
                         " one SELECT, WITH, DESCRIBE, SHOW or EXPLAIN)")
    stmt = stmts[0]
    if stmt.type == duckdb.StatementType.EXPLAIN:
        m = _EXPLAIN_RE.match(_COMMENTS_RE.sub(" ", stmt.query).strip().rstrip(";"))
        rest = m.group("rest") if m else ""
        opts = (m.group("opts") or "") if m else ""
        if re.match(r"analy[sz]e\b", rest, re.IGNORECASE) or re.search(
                r"\banaly[sz]e\b", opts, re.IGNORECASE):
            raise QueryError("EXPLAIN ANALYZE runs its statement; a query is read-only (use "
                             "EXPLAIN without ANALYZE)")
        try:
            inner = duckdb.extract_statements(rest) if rest else []
        except duckdb.Error as exc:
            raise QueryError(first_line(exc)) from None
        if len(inner) != 1 or inner[0].type not in _READ_ONLY:
            raise QueryError("EXPLAIN is accepted only of a SELECT (a query is read-only)")
        return sql
    if stmt.type not in _READ_ONLY:
        kind = str(stmt.type).rsplit(".", 1)[-1]
        if kind == "LOAD" and re.match(r"\s*(force\s+)?install\b", _COMMENTS_RE.sub(
                " ", stmt.query), re.IGNORECASE):
            kind = "INSTALL"  # DuckDB's parser types INSTALL as a LOAD statement
        raise QueryError(f"{kind} statements are not allowed: a query is read-only (one "
                         "SELECT, WITH, DESCRIBE, SHOW or EXPLAIN)")
    return sql


def keyword_hint(con: duckdb.DuckDBPyConnection, sql: str) -> str:
    """For a parse error: which column names of the views used unquoted in ``sql`` are SQL
    reserved words (``case``, ``order``, ...), with the quoting that fixes it; or ''."""
    try:
        reserved = {r[0].lower() for r in con.execute(
            "SELECT keyword_name FROM duckdb_keywords() WHERE keyword_category = 'reserved'"
        ).fetchall()}
        cols = set()
        for view in ("runs", "trajectories"):
            try:
                cols |= {r[0] for r in con.execute(f"DESCRIBE {view}").fetchall()}
            except duckdb.Error:
                continue
    except duckdb.Error:
        return ""
    bare = _COMMENTS_RE.sub(" ", re.sub(r"'(?:[^']|'')*'|\"(?:[^\"]|\"\")*\"", " ", sql))
    words = {w.lower() for w in re.findall(r"[A-Za-z_][A-Za-z0-9_]*", bare)}
    hits = sorted(c for c in cols if c.lower() in reserved and c.lower() in words)
    if not hits:
        return ""
    quoted = ", ".join(f'"{c}"' for c in hits)
    return (f" ({', '.join(hits)} {'is an SQL keyword' if len(hits) == 1 else 'are SQL keywords'}"
            f": quote {'it' if len(hits) == 1 else 'them'} as a column name, {quoted})")


def missing_file_error(exc: BaseException) -> bool:
    """Whether a read failed because a file vanished after the snapshot (retry then)."""
    if _fs.is_missing_error(exc):
        return True
    if isinstance(exc, duckdb.Error):
        text = str(exc)
        return "No such file" in text or "No files found" in text or "Cannot open" in text
    return False
