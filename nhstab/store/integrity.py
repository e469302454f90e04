"""Integrity on read: no corrupt byte of a store file is read as a value (docs/store.md,
"Integrity on read").

Each kind of file is protected where it is read:

* Parquet written by the store carries page checksums (CRC32 of every data and dictionary
  page, :data:`WRITE_OPTIONS`), and pyarrow verifies them on every read
  (:func:`parquet_file`, :func:`read_table`). The footer, which page checksums do not cover,
  is covered by ``footer_sha256`` in the manifest or index entry of the file
  (:func:`parquet_digests`), checked whenever the metadata are read (:func:`read_metadata`).
* DuckDB does not verify page checksums (measured: a flipped byte in a data page is read as a
  value), so the bytes a DuckDB query reads are checked against the CRC32s the manifest or
  index lists for the file: the chunks of each column the query's plan reads, and every byte
  outside column chunks (:func:`check_columns`), or the whole file (:func:`check_file`; the
  sha256 for a file written without CRC32s), once per process and part (cached by the file's
  size, mtime, inode and ctime: rewriting a file in place changes its ctime), in background
  threads while DuckDB runs (:class:`Checks`): no result is returned before its files passed.
* JSON manifests and index files carry ``checksum``, the sha256 of their canonical body
  (:func:`seal`, :func:`check_seal`): one whose body was changed is not a valid manifest.

A failed check is a :class:`~nhstab.store.errors.StoreFault` naming the file (:func:`fault`).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import zlib
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from .errors import StoreFault

__all__ = ["WRITE_OPTIONS", "READ_ERRORS", "COLUMN_CHECK_BYTES", "parquet_file", "read_table",
           "read_metadata", "parquet_digests", "check_file", "check_columns", "unchecked_bytes",
           "Checks", "seal", "check_seal", "fault", "verified_files"]

#: options every Parquet writer of the store passes (pyarrow): page checksums
WRITE_OPTIONS = {"write_page_checksum": True}
#: what reading a damaged Parquet file raises in pyarrow (a failed page checksum is an OSError)
READ_ERRORS = (OSError, pa.ArrowException, EOFError)
#: below this many bytes left to check, a query checks its files whole rather than planning
#: which columns it reads (:func:`nhstab.store.query.read_columns` plans it a second time)
COLUMN_CHECK_BYTES = 64 << 20
#: the key of a sealed JSON body that holds its checksum
SEAL_KEY = "checksum"

_lock = threading.Lock()
#: path (or path, NUL, column name: a part, :func:`check_columns`) -> (size, mtime_ns, inode,
#: ctime_ns, digest) of every file or part this process checked
_verified: dict = {}
_VERIFIED_MAX = 100_000


def fault(path: Path | str, exc: BaseException | str, *, what: str = "cannot be read"
          ) -> StoreFault:
    """One line for a damaged store file: the file, what is wrong, and the way out."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return StoreFault(f"{path} {what} ({text}); `nhstab runs verify` lists every damaged "
                      "file, `nhstab runs verify --repair` moves it aside")


def parquet_file(path: Path | str, metadata: pq.FileMetaData | None = None) -> pq.ParquetFile:
    """A ``ParquetFile`` that verifies page checksums as it decodes."""
    return pq.ParquetFile(path, metadata=metadata, page_checksum_verification=True)


def read_table(path: Path | str, columns: list[str] | None = None) -> pa.Table:
    """The whole table of one Parquet file (page checksums verified), or a :class:`StoreFault`
    naming the file; ``pq.read_table`` without pyarrow.dataset (which imports pandas)."""
    try:
        return parquet_file(path).read(columns=columns)
    except READ_ERRORS as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise fault(path, exc) from None


def _footer(path: Path | str) -> bytes:
    """The bytes of a Parquet file's footer: its metadata, their length and the magic (what
    page checksums do not cover)."""
    with open(path, "rb") as fh:
        fh.seek(0, os.SEEK_END)
        size = fh.tell()
        if size < 12:
            return b""
        fh.seek(size - 8)
        tail = fh.read(8)
        n = min(int.from_bytes(tail[:4], "little"), size - 8)
        fh.seek(size - 8 - n)
        return fh.read(n) + tail


def _checked(key, path: Path | str, expected: Any) -> tuple[int, int, int, int] | None:
    """None if this process checked ``path`` against ``expected`` and the file is unchanged
    since (size, mtime, inode, ctime: a write or ``utime`` sets the ctime to the kernel's
    clock, so a file rewritten in place with its size and mtime restored counts as changed);
    else its stamp, to remember once checked."""
    st = os.stat(path)
    stamp = (st.st_size, st.st_mtime_ns, st.st_ino, st.st_ctime_ns)
    with _lock:
        hit = _verified.get(key)
    return None if hit is not None and hit[:-1] == stamp and hit[-1] == expected else stamp


def read_metadata(path: Path | str, expected: str | None) -> pq.FileMetaData:
    """The metadata of a Parquet file, parsed from footer bytes that hash to ``expected``
    (its manifest's ``footer_sha256``; None: a file written before footers were recorded,
    nothing to check): one read of the footer both checks and parses it. A
    :class:`StoreFault` naming the file if they differ or do not parse."""
    try:
        raw = _footer(path)
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise fault(path, exc) from None
    if expected:
        got = hashlib.sha256(raw).hexdigest()
        if got != expected:
            raise fault(path, f"footer sha256 {got[:12]}... differs from {expected[:12]}... "
                              "listed for it", what="is corrupt")
    try:
        return pq.read_metadata(pa.BufferReader(raw))
    except READ_ERRORS as exc:
        raise fault(path, exc) from None


def _chunks(md: pq.FileMetaData, columns=None) -> list[tuple[int, int, str]]:
    """``(start, end, column)`` of the column chunks (pages and their headers) of the columns
    ``columns`` (all: None), in file order."""
    leaves = [(i, md.schema.column(i).path) for i in range(md.num_columns)]
    leaves = [(i, name) for i, name in leaves if columns is None or name in columns]
    out = []
    for r in range(md.num_row_groups):
        rg = md.row_group(r)
        for i, name in leaves:
            c = rg.column(i)
            start = c.data_page_offset
            if c.has_dictionary_page and c.dictionary_page_offset:
                start = min(start, c.dictionary_page_offset)
            out.append((start, start + c.total_compressed_size, name))
    return sorted(out)


def _rest(size: int, md: pq.FileMetaData) -> list[tuple[int, int, None]]:
    """The bytes outside the column chunks of a file laid out as the store writes it: the
    leading magic, and the footer (metadata, their length, the magic)."""
    return [(0, 4, None), (size - md.serialized_size - 8, size, None)]


def _spans(md: pq.FileMetaData, size: int) -> list[tuple[int, int, str | None]] | None:
    """The file cut into consecutive byte ranges ``(start, end, column)``: the column chunks
    named by their column, and the magic and footer as ``None``; None unless the chunks fill
    the file from the magic to the footer without a gap or an overlap (then a reader checks
    the file whole)."""
    spans = _chunks(md)
    head, foot = _rest(size, md)
    pos = head[1]
    for start, end, _ in spans:
        if start != pos or end <= start:
            return None
        pos = end
    return [head, *spans, foot] if pos == foot[0] else None


def parquet_digests(path: Path | str) -> dict:
    """What a manifest or index lists for a Parquet file the store wrote, from one read of
    it: ``size``, ``sha256``, ``crc32`` (of the whole file), ``footer_sha256``, and
    ``column_crc32`` (per column: the CRC32 of its chunks, pages and page headers, in file
    order) with ``rest_crc32`` (every other byte: magic, footer), so that a query checks only
    the columns it reads (:func:`check_columns`)."""
    raw = _footer(path)
    size = os.path.getsize(path)
    parts: dict[str | None, int] = {}
    try:
        md = pq.read_metadata(pa.BufferReader(raw))
        spans = _spans(md, size)
    except READ_ERRORS:
        spans = None
    if spans is not None:  # a column without chunks (no row groups) has the CRC32 of nothing
        parts = {md.schema.column(i).path: 0 for i in range(md.num_columns)}
    sha, whole = hashlib.sha256(), 0
    j, pos = 0, 0
    with open(path, "rb") as fh:
        while block := fh.read(8 << 20):
            sha.update(block)
            whole = zlib.crc32(block, whole)
            lo, hi = pos, pos + len(block)
            while spans is not None and j < len(spans) and spans[j][0] < hi:
                start, end, name = spans[j]
                a, b = max(start, lo), min(end, hi)
                parts[name] = zlib.crc32(block[a - lo:b - lo], parts.get(name, 0))
                if end > hi:
                    break
                j += 1
            pos = hi
    out = {"size": pos, "sha256": sha.hexdigest(), "crc32": f"{whole:08x}",
           "footer_sha256": hashlib.sha256(raw).hexdigest()}
    if spans is not None and pos == size:
        out["column_crc32"] = {k: f"{v:08x}" for k, v in parts.items() if k is not None}
        out["rest_crc32"] = f"{parts.get(None, 0):08x}"
    return out


def check_file(path: Path | str, size: Any, sha256: Any, listed_in: Path | str, *,
               crc32: Any = None) -> None:
    """Check a whole file against the size and digest ``listed_in`` gives for it, once per
    process (cached by size, mtime, inode and ctime); raise :class:`StoreFault` naming it if it
    differs. The digest is ``crc32`` (8 hex digits) when the file's entry has one, else
    ``sha256``. A missing file raises ``FileNotFoundError`` (the store's readers retry then).

    CRC32 (zlib, ~1.6x the speed of sha256 here) detects accidental damage: every burst of up
    to 32 flipped bits, and any other change but with probability 2**-32. It is no defence
    against a deliberate forgery; ``nhstab runs verify`` compares sha256."""
    key = str(path)
    expected = crc32 if isinstance(crc32, str) else sha256
    stamp = _checked(key, path, expected)
    if stamp is None:
        return
    if not isinstance(expected, str) or size is None:
        raise fault(path, f"{listed_in} lists no sha256 for it", what="cannot be checked")
    if stamp[0] != int(size):
        raise fault(path, f"{stamp[0]} bytes on disk, {size} in {listed_in}",
                    what="is corrupt")
    kind = "crc32" if expected is crc32 else "sha256"
    digest = _digest(path, kind)
    if digest != expected:
        raise fault(path, f"{kind} {digest[:12]}... differs from {expected[:12]}... in "
                          f"{listed_in}", what="is corrupt")
    with _lock:
        if len(_verified) > _VERIFIED_MAX:
            _verified.clear()
        _verified[key] = (*stamp, digest)


def _wanted(name: str, columns) -> bool:
    return name in columns or name.split(".", 1)[0] in columns


def check_columns(path: Path | str, size: Any, sha256: Any, listed_in: Path | str, *,
                  crc32: Any = None, parts: Any = None, columns=None) -> None:
    """:func:`check_file` of only the bytes a reader of ``columns`` (names) uses: the chunks
    of those columns against ``parts[0]`` (``column_crc32`` of the file's entry) and every
    byte outside any column chunk (magic, footer) against ``parts[1]`` (``rest_crc32``), the
    chunks located by the footer once it is checked against ``parts[2]``
    (``footer_sha256``). Checked once per process and part (cached like whole files). The
    whole file is checked instead where ``columns`` is None, the entry has no such digests,
    or the footer does not describe the file as they do."""
    col_crc, rest_crc, footer = parts if isinstance(parts, tuple | list) else (None,) * 3
    if columns is None or not (isinstance(col_crc, dict) and isinstance(rest_crc, str)
                               and isinstance(footer, str)):
        return check_file(path, size, sha256, listed_in, crc32=crc32)
    whole = crc32 if isinstance(crc32, str) else sha256
    stamp = _checked(str(path), path, whole)
    if stamp is None:
        return  # checked whole already
    if size is None or stamp[0] != int(size):
        raise fault(path, f"{stamp[0]} bytes on disk, {size} in {listed_in}",
                    what="is corrupt")
    todo = [(name, want) for name, want in [*sorted(col_crc.items()), (None, rest_crc)]
            if (name is None or _wanted(name, columns))
            and _checked(f"{path}\0{name or ''}", path, want) is not None]
    if not todo:
        return
    # the footer is the writer's (its sha256), so the chunks lie as the writer found them:
    # filling the file from the magic to the footer (else it recorded no column digests)
    md = read_metadata(path, footer)
    if {md.schema.column(i).path for i in range(md.num_columns)} != set(col_crc):
        return check_file(path, size, sha256, listed_in, crc32=crc32)
    spans = [*_chunks(md, {n for n, _ in todo}), *_rest(stamp[0], md)]
    with open(path, "rb") as fh:
        for name, want in todo:
            c = 0
            for start, end, _ in (sp for sp in spans if sp[2] == name):
                fh.seek(start)
                while start < end:
                    block = fh.read(min(end - start, 8 << 20))
                    if not block:
                        raise fault(path, f"ends at byte {start}", what="is corrupt")
                    c = zlib.crc32(block, c)
                    start += len(block)
            got = f"{c:08x}"
            if got != want:
                part = f"column {name}" if name is not None else "the bytes outside its columns"
                raise fault(path, f"crc32 of {part} {got} differs from {want} in {listed_in}",
                            what="is corrupt")
            with _lock:
                if len(_verified) > _VERIFIED_MAX:
                    _verified.clear()
                _verified[f"{path}\0{name or ''}"] = (*stamp, got)
    # every part checked (they cover the file): the file is checked whole
    if all(_checked(f"{path}\0{n or ''}", path, w) is None
           for n, w in [*col_crc.items(), (None, rest_crc)]):
        with _lock:
            _verified[str(path)] = (*stamp, whole)


def unchecked_bytes(items) -> int:
    """Bytes of the files of ``items`` (as for :class:`Checks`) this process has not checked
    whole (unchanged since)."""
    return sum(int(size or 0) for path, size, sha256, _, crc32, *_ in items
               if _checked(str(path), path, crc32 if isinstance(crc32, str) else sha256)
               is not None)


class Checks:
    """:func:`check_columns` of several files in background threads (zlib and file reads
    release the GIL), so the hashing overlaps the work of the caller, a DuckDB query
    (docs/store.md, "Integrity on read"). The caller must not hand on what it read before
    :meth:`wait` returned: that is what keeps a corrupt byte from becoming a value.

    ``items``: ``(path, size, sha256, listed in, crc32[, parts])`` per file (``parts``: see
    :func:`check_columns`); ``columns``: the names of the columns the caller reads (None:
    every byte of every file). Files this process checked already (unchanged since) are not
    submitted again.
    """

    def __init__(self, items, columns=None) -> None:
        self._futures: list[Future] = []
        for path, size, sha256, listed_in, crc32, *parts in items:
            if _checked(str(path), path, crc32 if isinstance(crc32, str) else sha256) is None:
                continue
            self._futures.append(_pool().submit(
                check_columns, path, size, sha256, listed_in, crc32=crc32,
                parts=parts[0] if parts else None, columns=columns))

    def failure(self) -> BaseException | None:
        """Wait for every check; the first one's exception (a :class:`StoreFault`, or
        ``FileNotFoundError`` for a file gone since the snapshot), or None."""
        first = None
        for fut in self._futures:
            exc = fut.exception()
            if exc is not None and first is None:
                first = exc
        return first

    def wait(self) -> None:
        """Wait for every check; raise the first one's exception."""
        exc = self.failure()
        if exc is not None:
            raise exc

    def cancel(self) -> None:
        for fut in self._futures:
            fut.cancel()


#: (pid, pool): a forked child has none of its parent's threads, so it makes its own
_executor: tuple[int, ThreadPoolExecutor] | None = None


def _pool() -> ThreadPoolExecutor:
    global _executor
    with _lock:
        if _executor is None or _executor[0] != os.getpid():
            _executor = (os.getpid(), ThreadPoolExecutor(
                max_workers=min(4, os.cpu_count() or 1), thread_name_prefix="nhstab-integrity"))
        return _executor[1]


def _digest(path: Path | str, kind: str) -> str:
    if kind == "crc32":
        c = 0
        with open(path, "rb") as fh:
            while block := fh.read(8 << 20):
                c = zlib.crc32(block, c)
        return f"{c:08x}"
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(8 << 20):
            h.update(block)
    return h.hexdigest()


def verified_files() -> dict:
    """The process's cache of files (and footers) checked (tests clear it to read a file as a new
    process would)."""
    return _verified


def _canonical(body: dict) -> bytes:
    return json.dumps({k: v for k, v in body.items() if k != SEAL_KEY}, sort_keys=True,
                      separators=(",", ":"), allow_nan=False).encode()


def seal(body: dict) -> bytes:
    """``body`` as JSON with :data:`SEAL_KEY`: the sha256 of its canonical form."""
    sealed = dict(body)
    sealed[SEAL_KEY] = hashlib.sha256(_canonical(body)).hexdigest()
    return json.dumps(sealed, separators=(",", ":"), allow_nan=False).encode()


def check_seal(body: dict, path: Path | str) -> dict:
    """``body`` if its checksum matches (or it has none: written before seals existed);
    ValueError naming ``path`` otherwise."""
    want = body.get(SEAL_KEY)
    if want is None:
        return body
    if hashlib.sha256(_canonical(body)).hexdigest() != want:
        raise ValueError(f"{path}: checksum mismatch (the file was changed after it was "
                         "written)")
    return body
