"""Copy the verdict table that `nhstab reproduce` wrote into README.md (between the markers).

Usage: python tools/readme_table.py [reproduction/reproduction.md]
The README shows the command's own output, never a hand-typed table.
"""

from __future__ import annotations

import sys
from pathlib import Path

START, END = "<!-- reproduction-table:start -->", "<!-- reproduction-table:end -->"
KEEP = ["case", "controller", "fidelity", "ic_mapping", "adaptation", "trivial_ic",
        "claimed_settling_s", "settling_s", "final_norm", "max_abs_theta_deg", "peak_force",
        "status", "verdict"]


def main(md_path: str = "reproduction/reproduction.md") -> None:
    lines = Path(md_path).read_text().strip().splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    idx = [header.index(c) for c in KEEP]
    rows = []
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows.append("| " + " | ".join(cells[i] for i in idx) + " |")
    table = "\n".join(["| " + " | ".join(KEEP) + " |", "|" + "---|" * len(KEEP), *rows])
    import pandas as pd

    from reports.reproduction import summary_lines

    csv = Path(md_path).with_suffix(".csv")
    summary = "\n".join(f"- {line}" for line in summary_lines(pd.read_csv(csv)))
    readme = Path("README.md")
    text = readme.read_text()
    head, rest = text.split(START)
    _, tail = rest.split(END)
    body = (f"{START}\nWhat `nhstab reproduce` last found (its own summary, then the verdict"
            f" table, selected columns; all of them are in `reproduction/reproduction.csv`):"
            f"\n\n{summary}\n\n{table}\n{END}")
    readme.write_text(head + body + tail)


if __name__ == "__main__":
    main(*sys.argv[1:])
