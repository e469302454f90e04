"""Reading a table's cells, whether the table is fresh or its CSV read back (an empty cell,
``"True"`` for a flag): shared by the reports modules."""

from __future__ import annotations

import numpy as np
import pandas as pd


def _missing(v) -> bool:
    """None, NaN, NA or NaT; a list, dict or array is a value, never missing."""
    if isinstance(v, list | dict | np.ndarray):
        return False
    try:
        return bool(pd.isna(v))
    except (TypeError, ValueError):
        return False


def _hashed(df):
    """A Series or DataFrame whose values hash and whose missing values are one (None, NaN, NA
    and NaT become one value, None or NaN by the column's dtype): lists, dicts and arrays as
    their repr. Applied to object columns only, so
    pandas counts and deduplicates every other column in C."""
    if isinstance(df, pd.DataFrame):
        return pd.DataFrame({c: _hashed(df[c]) for c in df.columns}, index=df.index)
    if df.dtype != object:
        return df
    return df.map(lambda v: repr(v) if isinstance(v, list | dict | np.ndarray)
                  else None if _missing(v) else v)


def _flag(v) -> bool:
    if _missing(v):
        return False
    if isinstance(v, str):
        return v.strip().lower() in ("true", "1", "yes")
    return bool(v)


def _text(v) -> str:
    return "" if _missing(v) else str(v)


def _rank(value, order) -> tuple:
    """Sort key of a value by its place in ``order``; others after, alphabetically."""
    value = _text(value)
    return (order.index(value), "") if value in order else (len(order), value)
