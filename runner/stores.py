"""Opening the results store a command names (:func:`open_store`, after
:func:`check_store_root`)."""

from __future__ import annotations

import os
from pathlib import Path

from .schema import ConfigError

__all__ = ["check_store_root", "open_store"]


def check_store_root(root: str | os.PathLike, key: str = "store.root") -> Path:
    """The absolute path of a results-store root, after checking that a store can live there:
    every command that opens a store calls this first, so that a root that is an existing file,
    or lies under one, is a :class:`ConfigError` naming ``key`` and the value before anything
    is run or written."""
    path = Path(root).expanduser().absolute()
    parent = next(p for p in (path, *path.parents) if p.exists())  # "/" exists
    if not parent.is_dir():
        where = "is an existing file" if parent == path else f"lies under the file {parent}"
        named = f"{key} {root}" if key.startswith("--") else f"{key}={root}"
        raise ConfigError(f"{named}: {where}, not a directory; a results store is a "
                          f"directory (choose another {key}).")
    return path


def open_store(settings):
    """The store of the runner's plain ``store`` settings (a mapping with ``root`` and
    optionally ``lease``; conf/store) after :func:`check_store_root`: the one way the runner
    opens the store a config names."""
    from nhstab.store import Store

    check_store_root(settings["root"])
    return Store.from_settings(settings)
