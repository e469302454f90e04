"""Copy what ``nhstab reproduce`` produces now into README.md and docs/cli.md.

Usage: ``python tools/readme_table.py [--store DIR] [--out DIR]`` (defaults ``results``,
``reproduction``). Runs ``nhstab reproduce`` (stored runs are found, not re-run), then replaces

* README.md between ``<!-- reproduction-table:start -->`` and ``…:end -->``: a line stamped
  with nhstab's source hash and the date, the command's summary, the table's README columns
  (``reports.reproduction_files.readme_markdown``);
* docs/cli.md between ``<!-- reproduce-output:start -->`` and ``…:end -->``: what the command
  printed.

The README and the docs show the command's own output, never hand-typed numbers;
tests/test_reproduce.py fails when they differ from what the command produces now.
"""

from __future__ import annotations

import datetime as _dt
import sys

import _reproduce

README = ("<!-- reproduction-table:start -->", "<!-- reproduction-table:end -->")
CLI = ("<!-- reproduce-output:start -->", "<!-- reproduce-output:end -->")


def replace_block(path, markers: tuple[str, str], body: str) -> None:
    """Replace the text between the two marker lines of ``path`` by ``body``."""
    text = path.read_text(encoding="utf-8")
    start, end = markers
    if text.count(start) != 1 or text.count(end) != 1:
        raise SystemExit(f"{path}: expected one {start} and one {end}")
    head, rest = text.split(start)
    _, tail = rest.split(end)
    path.write_text(f"{head}{start}\n{body}{end}{tail}", encoding="utf-8")


def main(argv: list[str]) -> None:
    store, out = _reproduce.args(argv, __doc__.split("\n\n")[0])
    printed = _reproduce.run_reproduce(store, out)

    import pandas as pd

    import nhstab
    from reports.reproduction import ROBUSTNESS_CSV
    from reports.reproduction_files import readme_markdown

    table = pd.read_csv(_reproduce.ROOT / out / "reproduction.csv")
    words = _reproduce.ROOT / out / ROBUSTNESS_CSV  # the judged robustness words, if judged
    claims = pd.read_csv(words) if words.exists() else None
    today = _dt.datetime.now(_dt.UTC).date().isoformat()
    stamp = (f"What `nhstab reproduce` produced on {today} from nhstab source hash"
             f" `{nhstab.source_hash()}` (`python tools/readme_table.py` writes this block): its"
             f" summary, then the verdict table, selected columns; all of them are in"
             f" `reproduction/reproduction.csv`:\n\n")
    replace_block(_reproduce.ROOT / "README.md", README, stamp + readme_markdown(table, claims))
    shown = "".join(f"    {line}\n" if line else "\n"
                    for line in [_reproduce.command(store, out),
                                 *printed.rstrip("\n").splitlines()])
    replace_block(_reproduce.ROOT / "docs" / "cli.md", CLI, shown)
    print("README.md and docs/cli.md: updated from this output")


if __name__ == "__main__":
    main(sys.argv[1:])
