"""Rendered report parts, reused while exactly what they draw is unchanged.

A warm ``nhstab reproduce`` (every run stored) spent most of its time drawing the same figures
again. A part of a page (a section: its note and its figures' SVG) is stored under a key that
hashes exactly what it is drawn from — the stored rows of its runs (their ids, which hash the
experiment and the simulator's source, and where and when each was written, so a rerun or a
rewritten segment draws afresh), the table rows it shows, the drawing options — and the
renderer: the bytes of every ``reports/*.py`` and the versions of matplotlib, numpy and pandas.
Entries live beside the report they belong to (``<out>/.figures/``, one JSON file each), are
written atomically, and a build removes those it did not use, so the directory holds one
report's parts. An unreadable entry is drawn again, never trusted.
"""

from __future__ import annotations

import hashlib
import json
import os
from contextlib import suppress
from functools import lru_cache
from pathlib import Path
from typing import Any

from .page import write_page

__all__ = ["FigureCache", "renderer_hash"]

_HERE = Path(__file__).resolve().parent


@lru_cache(maxsize=1)
def renderer_hash() -> str:
    """sha256 over the reports package's source and the versions of what draws with it."""
    import matplotlib
    import numpy
    import pandas

    h = hashlib.sha256()
    for path in sorted(_HERE.rglob("*.py")) + sorted((_HERE / "templates").glob("*")):
        h.update(path.relative_to(_HERE).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(f"{matplotlib.__version__} {numpy.__version__} {pandas.__version__}".encode())
    return h.hexdigest()


class FigureCache:
    """Report parts by key in ``directory`` (None: nothing is kept, every part is drawn)."""

    def __init__(self, directory: str | os.PathLike | None) -> None:
        self.dir = Path(directory) if directory is not None else None
        self.used: set[str] = set()
        self.hits = self.misses = 0

    def key(self, *parts: Any) -> str:
        """Key of a part drawn from ``parts`` (JSON-able; pandas frames as their JSON)."""
        h = hashlib.sha256(renderer_hash().encode())
        for p in parts:
            text = (p.to_json(orient="split", date_format="iso", double_precision=15,
                              default_handler=str)
                    if hasattr(p, "to_json") else json.dumps(p, sort_keys=True, default=str))
            h.update(text.encode() + b"\0")
        return h.hexdigest()[:32]

    def get(self, key: str) -> dict | None:
        if self.dir is None:
            return None
        self.used.add(key)
        try:
            value = json.loads((self.dir / f"{key}.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):  # absent or unreadable: drawn again
            value = None
        if not isinstance(value, dict) or value.get("key") != key:
            self.misses += 1
            return None
        self.hits += 1
        return value

    def put(self, key: str, value: dict) -> None:
        if self.dir is None:
            return
        self.used.add(key)
        with suppress(OSError):  # a cache that cannot be written only costs the next build time
            write_page(self.dir / f"{key}.json", json.dumps(dict(value, key=key)))

    def prune(self) -> None:
        """Remove the entries this build did not use (another report's, or stale ones)."""
        if self.dir is None or not self.dir.is_dir():
            return
        for path in self.dir.iterdir():
            if path.suffix == ".json" and path.stem not in self.used:
                path.unlink(missing_ok=True)
