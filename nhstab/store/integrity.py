"""Integrity on read: no corrupt byte of a store file is read as a value (docs/store.md,
"Integrity on read").

Each kind of file is protected where it is read:

* Parquet written by the store carries page checksums (CRC32 of every data and dictionary
  page, :data:`WRITE_OPTIONS`), and pyarrow verifies them on every read
  (:func:`parquet_file`, :func:`read_table`). The footer, which page checksums do not cover,
  is covered by ``footer_sha256`` in the manifest or index entry of the file
  (:func:`footer_digest`), checked whenever the metadata are read (:func:`read_metadata`).
* DuckDB does not verify page checksums (measured: a flipped byte in a data page is read as a
  value), so a file a DuckDB query reads is checked whole against the CRC32 (or, for a file
  written without one, the sha256) its manifest or index lists (:func:`check_file`), once
  per process and file (the check is cached by the file's size, mtime and inode: rewriting a
  file in place changes them), in background threads while DuckDB runs (:class:`Checks`):
  no result is returned before its files passed.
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

__all__ = ["WRITE_OPTIONS", "READ_ERRORS", "parquet_file", "read_table", "footer_digest",
           "read_metadata", "check_file", "Checks", "seal", "check_seal", "fault",
           "verified_files"]

#: options every Parquet writer of the store passes (pyarrow): page checksums
WRITE_OPTIONS = {"write_page_checksum": True}
#: what reading a damaged Parquet file raises in pyarrow (a failed page checksum is an OSError)
READ_ERRORS = (OSError, pa.ArrowException, EOFError)
#: the key of a sealed JSON body that holds its checksum
SEAL_KEY = "checksum"

_lock = threading.Lock()
#: path -> (size, mtime_ns, inode, sha256) of every file this process checked whole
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


def footer_digest(path: Path | str) -> str:
    """sha256 of a Parquet file's footer (its metadata, length and magic: the bytes page
    checksums do not cover)."""
    return hashlib.sha256(_footer(path)).hexdigest()


def _checked(key, path: Path | str, expected: Any) -> tuple[int, int, int] | None:
    """None if this process checked ``path`` against ``expected`` and the file is unchanged
    since (size, mtime, inode); else its stamp, to remember once checked."""
    st = os.stat(path)
    stamp = (st.st_size, st.st_mtime_ns, st.st_ino)
    with _lock:
        hit = _verified.get(key)
    return None if hit is not None and hit[:3] == stamp and hit[3] == expected else stamp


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


def check_file(path: Path | str, size: Any, sha256: Any, listed_in: Path | str, *,
               crc32: Any = None) -> None:
    """Check a whole file against the size and digest ``listed_in`` gives for it, once per
    process (cached by size, mtime and inode); raise :class:`StoreFault` naming it if it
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


class Checks:
    """:func:`check_file` of several files in background threads (hashlib and file reads
    release the GIL), so the hashing overlaps the work of the caller, a DuckDB query
    (docs/store.md, "Integrity on read"). The caller must not hand on what it read before
    :meth:`wait` returned: that is what keeps a corrupt byte from becoming a value.

    Files this process checked already (unchanged since) are not submitted again.
    """

    def __init__(self, items) -> None:
        self._futures: list[Future] = []
        for path, size, sha256, listed_in, crc32 in items:
            if _checked(str(path), path, crc32 if isinstance(crc32, str) else sha256) is None:
                continue
            self._futures.append(_pool().submit(check_file, path, size, sha256, listed_in,
                                                crc32=crc32))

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
