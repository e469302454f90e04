"""Package version and a hash of the ``nhstab/`` source (part of every run id, issue 4).

Computed without importing numba, so ``nhstab/__init__`` can key numba's on-disk cache by it:
numba checks a cached kernel against its own file only, not against the functions it calls in
other files, so a cache directory per source hash is what keeps a stale kernel from being used.
"""

from __future__ import annotations

import hashlib
import os
from functools import lru_cache
from pathlib import Path

__version__ = "0.1.0"

_ROOT = Path(__file__).resolve().parent


def _hash_files(paths) -> str:
    h = hashlib.sha256()
    for path in sorted(paths):
        h.update(path.relative_to(_ROOT).as_posix().encode())
        h.update(b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()[:16]


@lru_cache(maxsize=1)
def source_hash() -> str:
    """sha256 (first 16 hex digits) over the relative paths and bytes of nhstab/**/*.py."""
    return _hash_files(_ROOT.rglob("*.py"))


@lru_cache(maxsize=1)
def kernel_source_hash() -> str:
    """Hash of the files whose functions are compiled into the kernel (numba cache key)."""
    files = [_ROOT / name for name in ("kernel.py", "kernel_loop.py", "chunk_loop.py",
                                       "law_part.py", "plant_part.py", "kernels.py", "metrics.py",
                                       "layout.py", "plants.py", "_numba_pipeline.py")]
    files += list((_ROOT / "controllers").glob("*.py"))
    return _hash_files(files)


def configure_numba_cache() -> None:
    """Point numba's cache at a directory keyed by the source hash (unless the user set one)."""
    if "NUMBA_CACHE_DIR" in os.environ:
        return
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    os.environ["NUMBA_CACHE_DIR"] = os.path.join(base, "nhstab", "numba", kernel_source_hash())
    import sys

    if "numba" in sys.modules:  # imported before us: make it re-read the environment
        from numba.core import config

        config.reload_config()


@lru_cache(maxsize=1)
def git_revision() -> tuple[str | None, bool | None]:
    """(HEAD sha, dirty: tracked files changed) of the git checkout nhstab runs from; (None,
    None) for an installed copy (outside a git tree, or inside some other repository). The
    one place provenance asks git (run records, report pages)."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=10, check=True).stdout.strip()
        top = subprocess.run(["git", "-C", str(root), "rev-parse", "--show-toplevel"],
                             capture_output=True, text=True, timeout=10, check=True)
        if Path(top.stdout.strip()).resolve() != root:
            return None, None  # an installed copy inside some other repository
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=10, check=True).stdout.strip() != ""
        return sha, dirty
    except (OSError, subprocess.SubprocessError):
        return None, None
