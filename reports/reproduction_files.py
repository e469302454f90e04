"""The reproduction table's files (:mod:`reports.reproduction`): ``reproduction.csv`` and
``reproduction.md`` (with the thesis's robustness statements, :data:`ROBUSTNESS_CSV`), the
Markdown the README shows and the digest that names it."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from nhstab.store import to_csv

from ._cells import _flag
from .page import write_page
from .reproduction import KEY_COLUMNS, ROBUSTNESS_CSV, robustness_lines, summary_lines
from .tables import format_value, numeric_column

__all__ = ["to_markdown", "write_table", "README_COLUMNS", "readme_markdown", "table_digest"]


def to_markdown(table: pd.DataFrame, columns: Sequence[str] | None = None) -> str:
    """The table as a GitHub Markdown pipe table (4 significant digits, "not settled", "—").

    ``columns`` selects the columns shown (default: all); "not settled" is decided from the
    row's ``settled`` and ``status`` whether or not they are shown.
    """
    cols = list(table.columns if columns is None else columns)
    lines = ["| " + " | ".join(cols) + " |",
             "|" + "|".join("---:" if numeric_column(table, c) else "---" for c in cols) + "|"]

    def cell(r, c: str) -> str:
        unsettled = c == "settling_s" and not _flag(r.get("settled")) \
            and r.get("status") != "failed"
        return ("not settled" if unsettled else format_value(c, r[c])).replace("|", "\\|")

    lines += ["| " + " | ".join(cell(r, c) for c in cols) + " |" for _, r in table.iterrows()]
    return "\n".join(lines) + "\n"


def write_table(table: pd.DataFrame, out_dir: str | Path,
                claims: pd.DataFrame | None = None) -> tuple[Path, Path]:
    """Write ``reproduction.csv`` and ``reproduction.md`` of a :func:`reproduction_table` into
    ``out_dir`` (created if absent) and return their paths; with ``claims``
    (:func:`robustness_claims`) also :data:`ROBUSTNESS_CSV` and its table below the other in
    the Markdown, without them a stale :data:`ROBUSTNESS_CSV` is removed.

    CSV (:func:`nhstab.store.to_csv`): every value at full precision (a float round-trips
    exactly), an empty cell for a run that did not settle and for NaN or infinite values
    (notes §6); booleans as ``True``/``False``."""
    out = Path(out_dir)
    csv_path, md_path = out / "reproduction.csv", out / "reproduction.md"
    write_page(csv_path, to_csv(table))
    md = to_markdown(table)
    if claims is not None and len(claims):
        write_page(out / ROBUSTNESS_CSV, to_csv(claims))
        md += ("\n## The thesis's robustness statements (docs/robustness.md, criterion v2)\n\n"
               + "".join(f"- {line}\n" for line in robustness_lines(claims)) + "\n"
               + to_markdown(claims))
    else:
        (out / ROBUSTNESS_CSV).unlink(missing_ok=True)
    write_page(md_path, md)
    return csv_path, md_path


#: the columns the README's copy of the table shows (all of them are in the CSV)
README_COLUMNS = (*KEY_COLUMNS, "adaptation", "disturbance", "counted", "final_norm",
                  "max_abs_theta_deg", "peak_force")
#: the README's columns of the robustness statements' table (the CSV has all of them)
ROBUSTNESS_README_COLUMNS = ("statement", "controller", "thesis_word", "input_gain_margin_shown",
                             "disturbance_margin_shown", "robust", "verdict")


def readme_markdown(table: pd.DataFrame, claims: pd.DataFrame | None = None) -> str:
    """What the README shows of a reproduction (a :func:`reproduction_table` or its CSV read
    back): the summary as a list, then the table's :data:`README_COLUMNS`
    (``tools/readme_table.py`` writes it; a test compares it with what ``nhstab reproduce``
    produces now); with ``claims`` (:func:`robustness_claims` or its CSV), then the robustness
    statements' lines and table."""
    summary = "\n".join(f"- {line}" for line in summary_lines(table))
    out = f"{summary}\n\n{to_markdown(table, README_COLUMNS)}"
    if claims is not None and len(claims):
        words = "\n".join(f"- {line}" for line in robustness_lines(claims))
        out += f"\n{words}\n\n{to_markdown(claims, ROBUSTNESS_README_COLUMNS)}"
    return out


def table_digest(table: pd.DataFrame) -> str:
    """sha256 of :func:`readme_markdown`: names the table a screenshot was rendered from."""
    return hashlib.sha256(readme_markdown(table).encode("utf-8")).hexdigest()
