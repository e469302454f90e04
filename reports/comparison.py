"""Groups of a sweep and the numbers a reader compares between them (issue 16).

A sweep varies a few configuration keys (the law, the fidelity, a gain) and, as its Monte Carlo
axis, the initial conditions and seeds. The report groups the runs by the former
(:func:`group_keys`), labels each group (:func:`group_labels`), and summarises each group in one
row of a comparison table (:func:`comparison_frame`): n, success rate with its exact 95 %
interval, settling-time median / IQR / p95 over the settled runs, and per-run peaks. Time bands
of ‖x‖∞ and of the inputs per group (:func:`trajectory_bands`) are quantiles computed by DuckDB
in the store, never by loading the trajectories into memory.

Nothing here draws or renders; :mod:`reports.sweep_report` and :mod:`reports.figures` do.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pandas as pd

import nhstab

from ._cells import _hashed
from ._plot import BAND_CHANNELS, BAND_QUANTILES, STATE_CHANNELS
from .stats import clopper_pearson
from .sweep_figures import OUTCOMES, outcomes
from .tables import IDENTITY, format_value, varying_columns

__all__ = ["MAX_GROUP_VALUES", "group_metrics", "group_keys", "group_labels",
           "comparison_frame", "trajectory_bands", "is_monte_carlo_axis", "BAND_CHANNELS",
           "other_group_keys", "per_group_constants"]

#: a key with more distinct values than this is a continuous axis, not a comparison
MAX_GROUP_VALUES = 20


def group_metrics() -> list[tuple[str, str, str]]:
    """(column, statistic over a group's runs, header) of each one declared (``Metric.group``)."""
    from nhstab.metrics import declared  # beside the compiled metrics (numba): read on use

    return [(m.name, stat, m.group_header(stat)) for m in declared() for stat in m.group]


def is_monte_carlo_axis(col: str) -> bool:
    """Initial conditions and seeds: what a Monte Carlo sweep draws, never a group."""
    return col.startswith("ic_") or "seed" in col


def group_keys(runs: pd.DataFrame, group_by: Sequence[str] | None = None) -> list[str]:
    """The configuration keys a selection's groups are made of.

    ``group_by`` given: those columns (each must exist). Otherwise the keys the selection varies,
    other than initial conditions and seeds (:func:`is_monte_carlo_axis`) and keys with more
    than :data:`MAX_GROUP_VALUES` values; identity keys (case, plant, law, fidelity, ...) first;
    a key whose value follows from the keys already chosen (a gain of one law, NaN for the
    other; the IC mapping that follows the fidelity) adds no group and is left out. A
    ``group_by`` column not in the runs table is a ValueError.
    """
    if group_by is not None:
        keys = [str(k) for k in group_by]
        missing = [k for k in keys if k not in runs.columns]
        if missing:
            raise ValueError(f"group_by: no column {missing[0]!r} in the runs (choose among:"
                             f" {', '.join(varying_columns(runs)) or 'none vary'})")
        return list(dict.fromkeys(keys))
    return _independent(runs, _candidates(runs), [])


def _candidates(runs: pd.DataFrame) -> list[str]:
    vary = [c for c in varying_columns(runs) if not is_monte_carlo_axis(c)]
    vary = [c for c in vary if _hashed(runs[c]).nunique(dropna=False) <= MAX_GROUP_VALUES]
    return [c for c in IDENTITY if c in vary] + [c for c in vary if c not in IDENTITY]


def _independent(runs: pd.DataFrame, candidates: Sequence[str], keys: list[str]) -> list[str]:
    """``keys`` extended by each candidate that splits the groups of the keys so far."""
    keys = list(keys)
    n_groups = _hashed(runs[keys]).drop_duplicates().shape[0] if keys else 1
    for c in candidates:
        n = _hashed(runs[[*keys, c]]).drop_duplicates().shape[0]
        if n > n_groups:
            keys.append(c)
            n_groups = n
    return keys


def per_group_constants(runs: pd.DataFrame, keys: Sequence[str],
                        columns: Sequence[str]) -> list[str]:
    """Those of ``columns`` (other than ``keys``) that have one value within every group of
    ``keys``: they follow from the group (a law's gains) and need no per-run column."""
    cols = [c for c in columns if c not in keys and c in runs.columns]
    if not keys or not cols:
        return []
    counts = (_hashed(runs[[*keys, *cols]]).groupby(list(keys), dropna=False, sort=False)[cols]
              .nunique(dropna=False))
    return [c for c in cols if (counts[c] <= 1).all()]


def other_group_keys(runs: pd.DataFrame, keys: Sequence[str]) -> list[str]:
    """Keys that would split the groups of ``keys`` further (choices for ``--group-by``)."""
    return [c for c in _candidates(runs) if c not in keys
            and len(_independent(runs, [c], keys)) > len(keys)]


def _sort_key(col: str, v):
    if col == "fidelity" and v in nhstab.FIDELITIES:
        return (0, nhstab.FIDELITIES.index(v), "")
    if isinstance(v, int | float | np.integer | np.floating) and not pd.isna(v):
        return (1, float(v), "")
    return (2, 0.0, str(v))


def _groups(runs: pd.DataFrame, keys: Sequence[str]) -> tuple[np.ndarray, list[tuple],
                                                             list[str]]:
    """Each run's group number, the groups' value tuples and labels, in display order.

    Groups are told apart by their exact values; a label shows each value as the tables do (4
    significant digits), or at full precision where that would give two groups one label.
    """
    keys = list(keys)
    if not keys:
        return np.zeros(len(runs), dtype=int), [()], ["all runs"]
    codes = _hashed(runs[keys]).groupby(keys, dropna=False, sort=False).ngroup().to_numpy()
    first = pd.Series(np.arange(len(runs))).groupby(codes).first().to_numpy()
    values = [tuple(runs[k].iloc[i] for k in keys) for i in first]
    order = sorted(range(len(values)), key=lambda j: [
        _sort_key(k, v) for k, v in zip(keys, values[j], strict=True)])
    rank = np.argsort(order)  # the inverse permutation: each group's place in the display
    values = [values[j] for j in order]
    labels = [" · ".join(format_value(k, v) for k, v in zip(keys, t, strict=True))
              for t in values]
    if len(set(labels)) < len(labels):
        labels = [" · ".join(str(v) for v in t) for t in values]
    return rank[codes], values, labels


def group_labels(runs: pd.DataFrame, keys: Sequence[str]) -> pd.Series:
    """Each run's group as display text ("sigma_process · physical"; "all runs" without keys)."""
    codes, _, labels = _groups(runs, keys)
    return pd.Series(np.asarray(labels, dtype=object)[codes], index=runs.index)


def comparison_frame(runs: pd.DataFrame, keys: Sequence[str]) -> pd.DataFrame:
    """One row per group: the numbers a reader compares.

    Columns: the group keys, ``group`` (label), ``n``, one count per outcome
    (:data:`reports.sweep_figures.OUTCOMES`), ``success_rate`` (settled / n), ``ci_low``,
    ``ci_high`` (Clopper–Pearson, :func:`reports.stats.clopper_pearson`), ``settling_median``,
    ``settling_iqr`` (q75 − q25), ``settling_p95`` over the group's *settled* runs (settling
    time as defined in technical notes §6; a run that did not settle has none; quantiles by
    linear interpolation, numpy's default), then ``<metric>_<stat>`` for each of
    :func:`group_metrics` present in the runs (NaN-skipping: forces exist at ``physical``
    only).
    """
    codes, groups, names = _groups(runs, keys)
    out_all = outcomes(runs)
    rows = []
    for j, (values, lab) in enumerate(zip(groups, names, strict=True)):
        sel = codes == j
        g = runs.loc[sel]
        oc = out_all[sel]
        n = int(sel.sum())
        k = int((oc == "settled").sum())
        lo, hi = clopper_pearson(k, n)
        st = g.loc[oc == "settled", "settling_s"].to_numpy(dtype=float)
        st = st[np.isfinite(st)]
        row = {**dict(zip(keys, values, strict=True)), "group": lab, "n": n,
               **{o: int((oc == o).sum()) for o in OUTCOMES}}
        q25, q50, q75, q95 = [math.nan] * 4
        if len(st):
            q25, q50, q75, q95 = np.quantile(st, (0.25, 0.5, 0.75, 0.95))
        row.update(success_rate=k / n if n else math.nan, ci_low=lo, ci_high=hi,
                   settling_median=float(q50), settling_iqr=float(q75 - q25),
                   settling_p95=float(q95))
        for col, stat, _ in group_metrics():
            if col not in runs.columns:
                continue
            v = g[col].to_numpy(dtype=float)
            v = v[np.isfinite(v)]
            row[f"{col}_{stat}"] = (float(np.median(v)) if stat == "median" else
                                    float(np.max(v))) if len(v) else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


def trajectory_bands(store, runs: pd.DataFrame, labels: pd.Series, *,
                     max_points: int = 600) -> pd.DataFrame:
    """Per group and time bin, the 10 %, 50 % and 90 % quantiles of ‖x‖∞ and of v₁, v₂.

    Computed by DuckDB over the store's ``trajectories`` view (``Store.query``): the
    trajectories are never loaded one by one. ‖x‖∞ = max |xᵢ| over the six chained states
    (technical notes §6). Time is cut into at most ``max_points`` bins of equal width over the
    longest run; a bin's quantiles are over every sample of the group's runs in it (with one
    sample per run and bin when the output step is at least the bin width). A run that stopped
    early (diverged, left the domain) contributes up to its last sample; ``samples`` says how
    many samples a bin holds (counting distinct runs instead cost DuckDB a third more).
    ``runs``' ``t_end`` sizes the bins when present; ``labels`` is each run's group label
    (:func:`group_labels`), aligned with ``runs``.

    Returns columns ``group``, ``t`` (bin centre), ``samples`` and ``<channel>_q10``,
    ``_q50``, ``_q90`` for each of :data:`BAND_CHANNELS`; empty when no run of the selection
    has a stored trajectory.
    """
    if "t" not in store.query("SELECT * FROM trajectories LIMIT 0").columns:
        return pd.DataFrame()  # no trajectory stored at all (sim.store_trajectory=false)
    if "t_end" in runs.columns and np.isfinite(runs["t_end"].to_numpy(dtype=float)).any():
        t_max = float(np.nanmax(runs["t_end"].to_numpy(dtype=float)))
    else:
        t_max = float(store.query("SELECT max(t) AS t FROM trajectories")["t"].iloc[0] or 0.0)
    if not (t_max > 0):
        return pd.DataFrame()
    width = t_max / max(int(max_points), 1)
    groups = list(dict.fromkeys(labels))
    norm = "greatest(" + ", ".join(f"abs({c})" for c in STATE_CHANNELS) + ")"
    # one list-valued quantile per channel: DuckDB sorts each group's values once
    qlist = "[" + ", ".join(repr(q) for q in BAND_QUANTILES.values()) + "]"
    qcols = ", ".join(f"quantile_cont({ch}, {qlist}) AS {ch}_q" for ch in BAND_CHANNELS)
    picks = ", ".join(f"{ch}_q[{j}] AS {ch}_{name}" for ch in BAND_CHANNELS
                      for j, name in enumerate(BAND_QUANTILES, start=1))
    sql = ("WITH g AS (SELECT unnest(?) AS run_id, unnest(?) AS grp), "
           f"s AS (SELECT g.grp, least(floor(tr.t / {width!r}), {int(max_points) - 1}) AS bin, "
           f"{norm} AS norm_inf, tr.v1, tr.v2 FROM trajectories tr "
           "JOIN g ON tr.run_id = g.run_id), "
           f"b AS (SELECT grp, bin, count(*) AS samples, {qcols} FROM s GROUP BY grp, bin) "
           f'SELECT (?)[grp + 1] AS "group", (bin + 0.5) * {width!r} AS t, samples, {picks} '
           "FROM b ORDER BY grp, bin")  # the bin's centre; the group's label by its number
    return store.query(sql, [[str(r) for r in runs["run_id"]], [groups.index(g) for g in labels],
                             [str(g) for g in groups]])
