"""Reading a table's cells, whether the table is fresh or its CSV read back (an empty cell,
``"True"`` for a flag): shared by the reports modules."""

from __future__ import annotations

import numpy as np
import pandas as pd


def _missing(v) -> bool:
    """None, NaN, NA or NaT; a list, dict or array is a value, never missing."""
    if v is None:
        return True
    if isinstance(v, list | dict | np.ndarray):
        return False
    try:
        return bool(pd.isna(v))
    except (TypeError, ValueError):
        return False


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
