"""Opening the results store a command names (:func:`open_store`, after
:func:`check_store_root`), and the checks of the ``store`` settings beyond their schema
(:class:`runner.schema.StoreConfig`)."""

from __future__ import annotations

import os
from pathlib import Path

from .schema import ConfigError

__all__ = ["check_store_root", "open_store", "check_warn_trajectory_bytes"]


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


def check_warn_trajectory_bytes(value: float | None) -> float | None:
    """``store.warn_trajectory_bytes`` (null or a float: the schema's) if it is null or >= 0."""
    if value is not None and not value >= 0:
        raise ConfigError(f"store.warn_trajectory_bytes = {value!r}: expected a number of bytes"
                          " >= 0 (e.g. 2e9) or null (never warn)")
    return value
