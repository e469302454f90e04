"""SQL text the store builds for DuckDB itself (file lists, settings) and the one-line form of
a DuckDB error, shared by the store's modules.

Values a caller gives are bound as parameters, never quoted; these literals are only for
what DuckDB cannot bind (``read_parquet`` file lists, ``SET`` values).
"""

from __future__ import annotations

from pathlib import Path


def sql_str(s: str | Path) -> str:
    """``s`` as a SQL string literal (single quotes doubled)."""
    return "'" + str(s).replace("'", "''") + "'"


def sql_list(items) -> str:
    """``items`` as a SQL list of string literals."""
    return "[" + ", ".join(sql_str(x) for x in items) + "]"


def first_line(exc: BaseException) -> str:
    """The first line of an error's message (DuckDB's carry context lines), or its type."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
