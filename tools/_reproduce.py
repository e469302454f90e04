"""Shared by the tools that copy ``nhstab reproduce``'s output into tracked files: run it."""

from __future__ import annotations

import contextlib
import io
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run_reproduce(store: str, out: str) -> str:
    """Run ``nhstab reproduce --store STORE --out OUT`` from the repository root (runs already
    stored are found, not re-run); return what it printed. Exits on failure."""
    import os

    from runner.cli import run

    os.chdir(ROOT)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = run(["reproduce", "--store", store, "--out", out])
    sys.stdout.write(buf.getvalue())
    if code != 0:
        raise SystemExit(f"nhstab reproduce exited with {code}; nothing was written")
    return buf.getvalue()


def args(argv: list[str], usage: str) -> tuple[str, str]:
    """``[--store DIR] [--out DIR]`` (defaults ``./results`` and ``./reproduction``, as the
    command's own)."""
    import argparse

    p = argparse.ArgumentParser(description=usage)
    p.add_argument("--store", default="./results", help="results store (default ./results)")
    p.add_argument("--out", default="./reproduction",
                   help="where reproduce writes its table and report (default ./reproduction)")
    a = p.parse_args(argv)
    return a.store, a.out


def command(store: str, out: str) -> str:
    """The command line as a user types it (defaults left out)."""
    return ("$ nhstab reproduce" + (f" --store {store}" if store != "./results" else "")
            + (f" --out {out}" if out != "./reproduction" else ""))
