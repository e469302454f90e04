"""Tables of stored runs, as cells ready for a template: display text plus an exact sort value.

Each cell keeps the stored value exactly (``repr`` of the float, so ``float(cell.value)`` equals
the number in the store) beside its display text (4 significant digits). A settling time of a
run that did not settle is shown as "not settled", never as a number (technical notes §6); a
missing value (NaN, e.g. forces below ``physical`` fidelity) is shown as "—". The browser's
sort script reads ``value``; empty values sort last.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from nhstab.store import STORE_COLUMNS

from ._cells import _flag, _hashed, _missing

__all__ = ["Cell", "Table", "format_value", "cell", "varying_columns", "config_columns",
           "summary_table", "summary_keys", "frame_table", "numeric_column", "label", "key_metrics",
           "NOT_CONFIG", "is_settling", "RUN_PROVENANCE"]


def key_metrics() -> tuple[str, ...]:
    """Metrics a summary table shows (if recorded for some run): those declared ``summary``."""
    from nhstab.metrics import declared  # beside the compiled metrics (numba): read on use

    return tuple(m.name for m in declared() if m.summary)


#: configuration columns shown first (before status and metrics; other varying config after)
IDENTITY = ("case", "plant", "controller", "fidelity", "ic_mapping", "adaptation", "disturbance")

#: provenance columns of a run, shown in the report when the store has them
RUN_PROVENANCE = ("nhstab_version", "version", "source_hash", "git_sha", "git_dirty",
                  "experiment_hash")

#: columns of the runs table that are never configuration (bookkeeping, metadata of claims)
NOT_CONFIG = frozenset({
    *STORE_COLUMNS, *RUN_PROVENANCE, "settled", "claimed_settling_s", "claimed_surface_s",
    "trivial_ic", "overrides", "created", "created_at", "finished_at", "started_at", "wall_s",
    "elapsed_s", "host", "command", "python_version", "numba_version", "numpy_version",
    "hostname", "user", "schema_version", "versions", "pid", "utc_start", "utc_end", "batch_size",
})
_NOT_CONFIG_PREFIXES = ("prov_", "provenance", "meta_", "_")


def is_settling(key: str) -> bool:
    """True for a column whose infinite value means "did not settle" (``settling_s``,
    ``surface_settling_s`` and the per-state ``settling_x*``)."""
    return key in ("settling_s", "surface_settling_s") or key.startswith(("settling_x",
                                                                          "surface_settling"))


#: headers of the columns that are not metrics (a metric's is its declaration's)
_LABELS = {"run_id": "run id", "ic_mapping": "IC mapping", "claimed_settling_s": "claimed (s)",
           "claimed_surface_s": "claimed surfaces (s)", "trivial_ic": "IC at origin"}


@dataclass(frozen=True)
class Cell:
    """One table cell: what is shown, the exact value the sort uses, and a CSS class."""

    text: str
    value: str
    cls: str = ""


@dataclass(frozen=True)
class Table:
    """Column keys, header labels and rows of cells (one row per run or table row)."""

    keys: tuple[str, ...]
    labels: tuple[str, ...]
    rows: tuple[tuple[Cell, ...], ...]
    numeric: tuple[bool, ...]


def format_value(key: str, v) -> str:
    """Display text of one value of column ``key`` (see the module docstring)."""
    return cell(key, v).text


def cell(key: str, v) -> Cell:
    """A :class:`Cell` for value ``v`` of column ``key``."""
    if _missing(v):
        return Cell("—", "", "na")
    if isinstance(v, bool | np.bool_):
        return Cell("yes" if v else "no", str(int(v)), "num")
    if isinstance(v, int | np.integer):
        return Cell(str(int(v)), str(int(v)), "num")
    if isinstance(v, float | np.floating):
        f = float(v)
        if math.isinf(f):
            text = "not settled" if is_settling(key) and f > 0 else ("∞" if f > 0 else "−∞")
            return Cell(text, "", "ns" if is_settling(key) else "num")
        return Cell(f"{f:.4g}" if f else "0", repr(f), "num")
    return Cell(str(v), str(v), "")


def config_columns(runs: pd.DataFrame) -> list[str]:
    """Columns of a runs table that describe configuration (not metrics or bookkeeping)."""
    from nhstab.metrics import metric_names  # beside the compiled metrics (numba): on use

    metrics = set(metric_names())
    return [c for c in runs.columns if c not in metrics and c not in NOT_CONFIG
            and not c.startswith(_NOT_CONFIG_PREFIXES)]


def varying_columns(runs: pd.DataFrame) -> list[str]:
    """Configuration columns whose value is not the same for every run of ``runs``."""
    return [c for c in config_columns(runs) if _hashed(runs[c]).nunique(dropna=False) > 1]


def frame_table(df: pd.DataFrame, keys: Sequence[str], *, labels: Sequence[str] | None = None,
                settled: Sequence[bool] | None = None) -> Table:
    """Cells of the columns ``keys`` of ``df`` (headers ``labels``, default :func:`label` of
    each); ``settled`` marks rows whose settling is real.

    ``settling_s`` of a row with ``settled`` False is "not settled" whatever is stored.
    """
    keys = tuple(keys)
    labels = tuple(labels) if labels is not None else tuple(label(k) for k in keys)
    rows = []
    flags = list(settled) if settled is not None else [True] * len(df)
    for (_, r), ok in zip(df.iterrows(), flags, strict=True):
        ns = not ok and r.get("status") != "failed"
        rows.append(tuple(Cell("not settled", "", "ns") if k == "settling_s" and ns
                          else cell(k, r[k]) for k in keys))
    return Table(keys, labels, tuple(rows), tuple(numeric_column(df, k) for k in keys))


def numeric_column(df: pd.DataFrame, key: str) -> bool:
    """A column of numbers (not flags) of a non-empty table: right-aligned, sorted as numbers."""
    return (bool(len(df)) and pd.api.types.is_numeric_dtype(df[key].dtype)
            and not pd.api.types.is_bool_dtype(df[key].dtype))


def summary_table(runs: pd.DataFrame) -> Table:
    """The comparison report's summary of a runs table: ``case`` where a run has one, varying
    identity columns (case, plant, law, fidelity, ...), status, the :func:`key_metrics` (one
    that is NaN for every run, e.g. forces without a ``physical`` run, left out), the other
    varying config (gains, IC, ...), run id."""
    if "settled" in runs.columns:
        settled = [_flag(v) for v in runs["settled"]]
    else:  # a table from another writer: a finite settling time is a settled run
        settled = [bool(np.isfinite(v)) for v in runs["settling_s"].to_numpy(dtype=float)]
    return frame_table(runs, summary_keys(runs), settled=settled)


def summary_keys(runs: pd.DataFrame) -> list[str]:
    """The columns of :func:`summary_table`, in its order (without building any cell)."""
    extra = [c for c in ("case",) if c in runs.columns and runs[c].notna().any()]
    vary = [c for c in varying_columns(runs) if c not in extra]
    ident = [c for c in IDENTITY if c in vary]
    rest = [c for c in vary if c not in ident]
    shown_metrics = [m for m in key_metrics() if m in runs.columns and runs[m].notna().any()]
    return [*extra, *ident, "status", *shown_metrics, *rest, "run_id"]


def label(key: str) -> str:
    """Human header of a column: a metric's declared header, else the column name."""
    from nhstab.metrics import declared

    return _LABELS.get(key) or next((m.header for m in declared() if m.name == key), key)
