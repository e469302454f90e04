"""The two kinds of store failure a caller handles differently (docs/store.md, "Errors").

:class:`QueryError` is bad input (SQL that does not parse or bind, or is not a read-only
statement): the caller's to fix; the CLI exits 2. :class:`StoreFault` is the store's own
problem (a file that cannot be read or written): the CLI exits 1 and names the file and the way
out. Both carry a one-line message.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

__all__ = ["QueryError", "StoreFault", "SettingError", "fault_message", "naming"]


class QueryError(ValueError):
    """User SQL that cannot run here (parse or bind error, or not one read-only statement)."""


class StoreFault(RuntimeError):
    """A store file that cannot be read (corrupt, truncated) or written (read-only store)."""


class SettingError(ValueError):
    """A store setting out of range (``store.lease=0``); the message names the key and the
    value. Bad input: the runner exits 2."""


def fault_message(exc: BaseException) -> str | None:
    """One line for a store fault (a :class:`StoreFault`, or an ``OSError`` such as a
    read-only or full file system, naming the file); None for any other exception."""
    if isinstance(exc, StoreFault):
        return str(exc)
    if isinstance(exc, OSError):
        where = f": {exc.filename}" if exc.filename else ""
        return f"{exc.strerror or exc}{where}"
    return None


@contextlib.contextmanager
def naming(path: str | os.PathLike) -> Iterator[None]:
    """Re-raise an ``OSError`` that names no file (a full disk as pyarrow or ``write`` reports
    it) as one naming ``path``, so that :func:`fault_message` can say where."""
    try:
        yield
    except OSError as exc:
        if exc.filename is not None or isinstance(exc, FileNotFoundError):
            raise
        raise OSError(exc.errno, exc.strerror or str(exc), os.fspath(path)) from exc
