"""The reproduction table: each thesis claim against the measurement, with a verdict (issue 5).

One row per (case, law, fidelity, IC mapping, adaptation) of the stored runs. The claim values
(``claimed_settling_s``, ``claimed_surface_s``, ``trivial_ic``) are metadata columns the runner
stores beside each run, from the case presets of technical notes §4; nothing here knows the
thesis's numbers. The verdict rules, applied in this order (issue 5):

1. status ``failed`` → ``failed``; ``diverged`` → ``diverged``; ``left_domain`` →
   ``left domain``;
2. the added law (``sigma_process``, notes §5) → ``no claim``;
3. a ``thesis``-fidelity row → ``claim holds`` if it settled with settling_s ≤ the claimed time,
   else ``claim fails``;
4. a ``chained``/``physical`` row → ``claim holds`` if it passes the same test,
   ``holds only with the virtual input`` if it fails while the case's ``thesis`` row holds, else
   ``claim fails``.

A row of a thesis law without a claimed time (the runner stored none) cannot be judged and gets
``no claim`` as well. The surface claims ("s → 0 in ≈ 5 s") are shown beside the measurement,
not judged. ``settling_s`` is empty (NaN) when the run did not settle, never a made-up number;
``surface_settling_s`` keeps ``inf`` for surfaces that never settled (NaN: the law has none).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

import nhstab

from .figures import THESIS_FIGURES
from .tables import format_value

__all__ = ["COLUMNS", "VERDICTS", "JUDGED", "ADDED_LAWS", "verdict", "passes",
           "reproduction_table", "write_table", "verdict_counts", "summary_lines",
           "to_markdown"]

#: columns of the reproduction table, in order (issue 5)
COLUMNS = (
    "case", "plant", "controller", "fidelity", "ic_mapping", "adaptation", "trivial_ic",
    "claimed_settling_s", "settling_s", "settled", "claimed_surface_s", "surface_settling_s",
    "final_norm", "max_abs_theta_deg", "peak_v1", "peak_v2", "peak_force", "force_energy",
    "energy", "chattering_tv_v2", "status", "verdict",
)

HOLDS = "claim holds"
FAILS = "claim fails"
VIRTUAL = "holds only with the virtual input"
NO_CLAIM = "no claim"

#: every verdict, in display order
VERDICTS = (HOLDS, VIRTUAL, FAILS, NO_CLAIM, "diverged", "left domain", "failed")
#: verdicts that judge a claim (the rest say why none was judged)
JUDGED = (HOLDS, VIRTUAL, FAILS)

#: laws the project adds beyond the thesis: they make no claim (notes §5)
ADDED_LAWS = frozenset({"sigma_process"})

_STATUS_VERDICT = {"failed": "failed", "diverged": "diverged", "left_domain": "left domain"}
_MAPPING_ORDER = ("positional", "chart")
_ADAPTATION_ORDER = ("leakage", "oracle")


def _missing(v) -> bool:
    if v is None:
        return True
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


def passes(row: Mapping) -> bool:
    """The claim test: the run settled and ``settling_s <= claimed_settling_s``.

    Parameters
    ----------
    row : mapping
        Needs ``settled``, ``settling_s`` and ``claimed_settling_s``.

    Returns
    -------
    bool
        False when the run did not settle or either time is missing.
    """
    if not _flag(row.get("settled")):
        return False
    s, c = row.get("settling_s"), row.get("claimed_settling_s")
    if _missing(s) or _missing(c):
        return False
    s, c = float(s), float(c)
    return math.isfinite(s) and s <= c


def verdict(row: Mapping, thesis_row_verdict: str | None = None) -> str:
    """The verdict of one row by the rules of the module docstring (issue 5), in their order.

    Parameters
    ----------
    row : mapping
        A run's values: ``status``, ``controller``, ``fidelity``, ``settled``, ``settling_s``,
        ``claimed_settling_s`` (a pandas Series or a dict).
    thesis_row_verdict : str, optional
        The verdict of the same case's (same law and adaptation) ``thesis``-fidelity row; only
        read for ``chained``/``physical`` rows. None when there is no such row.

    Returns
    -------
    str
        One of :data:`VERDICTS`.

    Raises
    ------
    ValueError
        If ``fidelity`` is not one of ``nhstab.FIDELITIES``.
    """
    status = row.get("status")
    if status in _STATUS_VERDICT:
        return _STATUS_VERDICT[status]
    if row.get("controller") in ADDED_LAWS:
        return NO_CLAIM
    fidelity = row.get("fidelity")
    if fidelity not in nhstab.FIDELITIES:
        raise ValueError(f"reproduction row: fidelity must be one of"
                         f" {', '.join(nhstab.FIDELITIES)}, got {fidelity!r}")
    if _missing(row.get("claimed_settling_s")):
        return NO_CLAIM
    ok = passes(row)
    if fidelity == "thesis":
        return HOLDS if ok else FAILS
    if ok:
        return HOLDS
    return VIRTUAL if thesis_row_verdict == HOLDS else FAILS


def _key(row: Mapping) -> tuple:
    return tuple("" if _missing(row.get(k)) else str(row.get(k))
                 for k in ("case", "controller", "fidelity", "ic_mapping", "adaptation"))


def _rank(value, order) -> tuple:
    value = "" if _missing(value) else str(value)
    return (order.index(value), "") if value in order else (len(order), value)


def reproduction_table(runs: pd.DataFrame) -> pd.DataFrame:
    """The reproduction table (columns :data:`COLUMNS`) of a set of stored runs.

    Parameters
    ----------
    runs : pandas.DataFrame
        Rows of ``Store.load_runs`` (one per run): the thesis cases at each fidelity and the
        added law from the same ICs. Must hold every column of :data:`COLUMNS` but
        ``verdict``.

    Returns
    -------
    pandas.DataFrame
        One row per (case, controller, fidelity, ic_mapping, adaptation), ordered by case (the
        thesis's order), law (thesis law first), fidelity, mapping and adaptation.

    Raises
    ------
    ValueError
        If a column is missing or two runs share one row's key.
    """
    need = [c for c in COLUMNS if c != "verdict"]
    missing = [c for c in need if c not in runs.columns]
    if missing:
        raise ValueError(
            f"reproduction_table: the runs lack column(s) {', '.join(missing)} (the runner"
            " stores the claim metadata claimed_settling_s, claimed_surface_s, trivial_ic"
            " beside each run of a case preset)")
    df = runs[need].copy().reset_index(drop=True)
    keys = [_key(r) for _, r in df.iterrows()]
    seen: dict[tuple, int] = {}
    for i, k in enumerate(keys):
        if k in seen:
            raise ValueError(
                "reproduction_table: two runs for one row (case, controller, fidelity,"
                f" ic_mapping, adaptation) = {k}: select one run per row")
        seen[k] = i
    df["settled"] = [_flag(v) for v in df["settled"]]
    df["trivial_ic"] = [_flag(v) for v in df["trivial_ic"]]
    for c in ("claimed_settling_s", "settling_s", "claimed_surface_s", "surface_settling_s",
              "final_norm", "max_abs_theta_deg", "peak_v1", "peak_v2", "peak_force",
              "force_energy", "energy", "chattering_tv_v2"):
        df[c] = pd.to_numeric(df[c], errors="coerce").astype(float)
    # not settled: empty, never a number (issue 5)
    df.loc[~df["settled"], "settling_s"] = np.nan
    # the thesis rows first: the others' verdict depends on them
    thesis_verdict: dict[tuple, list[tuple[str, str]]] = {}
    verdicts: list[str | None] = [None] * len(df)
    for i, r in df.iterrows():
        if r["fidelity"] == "thesis":
            v = verdict(r)
            verdicts[i] = v
            k = _key(r)
            thesis_verdict.setdefault((k[0], k[1], k[4]), []).append((k[3], v))
    for i, r in df.iterrows():
        if verdicts[i] is None:
            k = _key(r)
            cands = sorted(thesis_verdict.get((k[0], k[1], k[4]), []),
                           key=lambda mv: _rank(mv[0], _MAPPING_ORDER))
            verdicts[i] = verdict(r, cands[0][1] if cands else None)
    df["verdict"] = verdicts
    case_order = tuple(THESIS_FIGURES)
    order = sorted(range(len(df)), key=lambda i: (
        _rank(df.at[i, "case"], case_order),
        (1 if df.at[i, "controller"] in ADDED_LAWS else 0, str(df.at[i, "controller"])),
        _rank(df.at[i, "fidelity"], nhstab.FIDELITIES),
        _rank(df.at[i, "ic_mapping"], _MAPPING_ORDER),
        _rank(df.at[i, "adaptation"], _ADAPTATION_ORDER),
    ))
    return df.loc[order, list(COLUMNS)].reset_index(drop=True)


def _csv_frame(table: pd.DataFrame) -> pd.DataFrame:
    out = table.copy()
    for c in out.columns:
        if pd.api.types.is_float_dtype(out[c].dtype):
            out[c] = out[c].where(np.isfinite(out[c]), np.nan)
    return out


def to_markdown(table: pd.DataFrame) -> str:
    """The table as a GitHub Markdown pipe table (4 significant digits, "not settled", "—")."""
    cols = list(table.columns)
    lines = ["| " + " | ".join(cols) + " |",
             "|" + "|".join("---:" if pd.api.types.is_numeric_dtype(table[c].dtype)
                            and not pd.api.types.is_bool_dtype(table[c].dtype) else "---"
                            for c in cols) + "|"]
    for _, r in table.iterrows():
        cells = []
        for c in cols:
            v = r[c]
            if c == "settling_s" and not _flag(r.get("settled")) and r.get("status") != "failed":
                text = "not settled"
            else:
                text = format_value(c, v)
            cells.append(text.replace("|", "\\|"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_table(table: pd.DataFrame, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``reproduction.csv`` and ``reproduction.md`` into ``out_dir``.

    CSV: every value at full precision (a float round-trips exactly), an empty cell for a
    run that did not settle and for NaN or infinite values (notes §6); ``settled`` and
    ``trivial_ic`` as ``True``/``False``. Markdown: the same rows for reading.

    Parameters
    ----------
    table : pandas.DataFrame
        A :func:`reproduction_table`.
    out_dir : str or pathlib.Path
        Directory (created if absent).

    Returns
    -------
    (pathlib.Path, pathlib.Path)
        The CSV and Markdown paths.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out / "reproduction.csv", out / "reproduction.md"
    _atomic_write(csv_path, _csv_frame(table).to_csv(index=False, na_rep="",
                                                     lineterminator="\n"))
    _atomic_write(md_path, to_markdown(table))
    return csv_path, md_path


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def verdict_counts(table: pd.DataFrame) -> pd.DataFrame:
    """Counts of each verdict per fidelity (rows: fidelities in order; columns: verdicts)."""
    fids = [f for f in nhstab.FIDELITIES if (table["fidelity"] == f).any()]
    data = {v: [int(((table["fidelity"] == f) & (table["verdict"] == v)).sum()) for f in fids]
            for v in VERDICTS}
    return pd.DataFrame(data, index=pd.Index(fids, name="fidelity"))


def summary_lines(table: pd.DataFrame) -> list[str]:
    """A short plain-language summary computed from the table: claims that hold per fidelity.

    Parameters
    ----------
    table : pandas.DataFrame
        A :func:`reproduction_table`.

    Returns
    -------
    list of str
        One sentence per fidelity level, then one for the added law(s).
    """
    lines = []
    for fid, counts in verdict_counts(table).iterrows():
        rows = table[table["fidelity"] == fid]
        claim_rows = rows[~rows["controller"].isin(ADDED_LAWS)]
        n_claims = len(claim_rows)
        if not n_claims:
            continue
        holds = claim_rows[claim_rows["verdict"] == HOLDS]
        trivial = int(holds["trivial_ic"].sum())
        parts = [f"{fid}: {counts[HOLDS]} of {n_claims} thesis claims hold"
                 + (f" ({trivial} trivially: the run starts at the origin)" if trivial else "")]
        for v in (VIRTUAL, FAILS, "diverged", "left domain", "failed", NO_CLAIM):
            k = int((claim_rows["verdict"] == v).sum())
            if k:
                parts.append(f"{k} {v}")
        lines.append("; ".join(parts) + ".")
    added = table[table["controller"].isin(ADDED_LAWS)]
    for law in sorted(set(added["controller"])):
        rows = added[added["controller"] == law]
        per_fid = []
        for fid in nhstab.FIDELITIES:
            r = rows[rows["fidelity"] == fid]
            if len(r):
                per_fid.append(f"{int(r['settled'].sum())} of {len(r)} at {fid}")
        lines.append(f"{law} (added law, no thesis claim) settled in " + ", ".join(per_fid)
                     + ".")
    return lines
