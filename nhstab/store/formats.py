"""Text formats of query results: JSON and CSV with the store's conventions for inf and NaN.

In Parquet (and in every DataFrame the store returns) a metric that does not exist is a float:
``inf`` for "not settled" (with the boolean ``settled`` beside it) and ``NaN`` for "not
defined" (e.g. surface settling of a law without surfaces). Neither JSON nor CSV has such
values, so:

* JSON (:func:`to_json`): ``inf``, ``-inf`` and ``NaN`` become ``null``; timestamps become ISO
  8601 strings; the output is strict JSON (``json.loads`` with any parser reads it).
* CSV (:func:`to_csv`): ``inf``, ``-inf``, ``NaN`` and missing values become an empty field.

A reader recovers "not settled" from ``settled`` (false), not from the empty/null time.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import sys
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["to_json", "to_csv", "to_records"]


def _plain(value):
    if value is None:
        return None
    if isinstance(value, (np.generic,)):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (_dt.datetime, _dt.date)):  # pd.Timestamp is a datetime
        return None if value != value else value.isoformat()  # NaT != NaT
    pd = sys.modules.get("pandas")  # a pandas value exists only if pandas is loaded
    if pd is not None and (value is pd.NaT or value is pd.NA):
        return None
    if isinstance(value, bytes):
        return value.hex()
    return value


def to_records(df: pd.DataFrame) -> list[dict]:
    """The rows of ``df`` as JSON-ready dicts (inf/NaN/NaT/NA -> None, timestamps -> ISO)."""
    cols = list(df.columns)
    return [{c: _plain(v) for c, v in zip(cols, row, strict=True)}
            for row in df.itertuples(index=False, name=None)]


def to_json(df: pd.DataFrame, *, indent: int | None = None) -> str:
    """``df`` as a JSON array of row objects; non-finite floats become ``null``.

    Parameters
    ----------
    df
        Any frame, e.g. from :meth:`nhstab.store.Store.query`.
    indent
        Passed to :func:`json.dumps`.
    """
    return json.dumps(to_records(df), indent=indent, allow_nan=False, ensure_ascii=False)


def to_csv(df: pd.DataFrame) -> str:
    """``df`` as CSV text with a header row; inf, -inf, NaN and missing values are empty."""
    import pandas as pd

    out = df.copy()
    for c in out.columns:
        if pd.api.types.is_float_dtype(out[c].dtype):
            col = out[c].to_numpy(dtype=float, na_value=np.nan)
            out[c] = np.where(np.isfinite(col), col, np.nan)
    return out.to_csv(index=False, na_rep="", lineterminator="\n")
