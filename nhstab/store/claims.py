"""Claims and locks: exclusive files that work on a shared file system (docs/store.md).

A claim on run ``r`` is the file ``claims/r.claim``, holding the owner's host, pid, time and a
random token, created complete: written under a temporary name and hard-linked into place
(``link`` fails on an existing name, on NFS too; see :func:`_create`). Whoever creates it may
run ``r``; it is deleted (after checking the token) once the run's segment is visible. A claim
is *stale* when its process is dead (same host) or its file has not been touched for
``stale_after`` seconds; a stale claim is taken over under a second exclusive file
``r.takeover``, so two processes taking over the same stale claim cannot both win. The
maintenance lock (compaction and gc) is the same mechanism on ``locks/maintenance.lock``.
"""

from __future__ import annotations

import json
import os
import secrets
import time
from pathlib import Path

from . import _fs

__all__ = ["Claimed", "acquire", "release", "holder", "stale_holder"]


def _body(token: str) -> bytes:
    return json.dumps(_fs.owner_record(token)).encode()


def _create(path: Path, body: bytes) -> bool:
    """Create the exclusive file ``path`` complete with ``body``; False if it exists.

    Written to a temporary name and linked into place, so a process killed at any point
    leaves either no file or a complete one (and at most a temporary leftover that gc
    removes): an ``O_CREAT | O_EXCL`` file killed before its write would be an empty claim
    that nobody can judge, blocking its run for ``stale_after`` seconds.
    """
    return _fs.link_bytes_exclusive(path, body, durable=False)


def holder(path: Path) -> tuple[dict | None, float | None]:
    """``(owner record or None if unreadable, age in seconds or None if there is no file)``."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None, None
    return _fs.read_json(path), max(0.0, time.time() - st.st_mtime)


def stale_holder(info: dict | None, age: float, stale_after: float) -> bool:
    """Whether the holder of an exclusive file may be displaced (see module docstring)."""
    if info is None:  # created but never written (killed in between), or not ours
        return age > stale_after
    try:
        host, pid = str(info["host"]), int(info["pid"])
    except (KeyError, TypeError, ValueError):
        return age > stale_after
    return _fs.is_stale(host, pid, age, stale_after)


def acquire(path: Path, token: str, stale_after: float) -> bool:
    """Create the exclusive file ``path`` for ``token``, taking over a stale holder.

    Returns True if this call now holds it.
    """
    body = _body(token)
    for _ in range(3):
        if _create(path, body):
            return True
        info, age = holder(path)
        if age is None:
            continue  # released between our attempt and the look: try again
        if info is not None and info.get("token") == token:
            return True
        if not stale_holder(info, age, stale_after):
            return False
        return _take_over(path, info, token, body)
    return False


def _take_over(path: Path, seen: dict | None, token: str, body: bytes) -> bool:
    lock = path.with_name(path.name + ".takeover")
    if not _create(lock, body):
        return False  # someone else is taking it over right now
    try:
        info, age = holder(path)
        if age is None:
            return _create(path, body)
        if (info or {}).get("token") != (seen or {}).get("token"):
            return False  # it changed hands since we judged it stale
        path.unlink(missing_ok=True)
        return _create(path, body)
    finally:
        lock.unlink(missing_ok=True)


def release(path: Path, token: str) -> bool:
    """Delete ``path`` if ``token`` holds it; True if it was ours."""
    info = _fs.read_json(path)
    if info is None or info.get("token") != token:
        return False
    path.unlink(missing_ok=True)
    return True


def remove_stale(path: Path, stale_after: float) -> bool:
    """Delete ``path`` if its holder is stale (under the takeover lock); True if removed."""
    info, age = holder(path)
    if age is None or not stale_holder(info, age, stale_after):
        return False
    token = secrets.token_hex(8)
    lock = path.with_name(path.name + ".takeover")
    if not _create(lock, _body(token)):
        return False
    try:
        now, age2 = holder(path)
        if age2 is None or (now or {}).get("token") != (info or {}).get("token"):
            return False
        path.unlink(missing_ok=True)
        return True
    finally:
        lock.unlink(missing_ok=True)


class Claimed(list):
    """The run ids this process may run (a list), from :meth:`nhstab.store.Store.claim`.

    Attributes
    ----------
    stored : dict[str, str]
        Requested runs skipped because a final record (ok, diverged, left_domain) is stored.
    busy : list[str]
        Requested runs claimed by another live process.
    """

    def __init__(self, claims_dir: Path, token: str, mine: list[str],
                 stored: dict[str, str], busy: list[str]):
        super().__init__(mine)
        self.stored = stored
        self.busy = busy
        self._dir = claims_dir
        self._token = token
        self._held = set(mine)

    def release(self, run_ids=None) -> None:
        """Give up the claims on ``run_ids`` (default: all still held), e.g. once their segment
        is written. Releasing a run before its segment is visible lets another process run it
        again."""
        ids = list(self._held) if run_ids is None else [r for r in run_ids if r in self._held]
        for rid in ids:
            release(self._dir / f"{rid}.claim", self._token)
            self._held.discard(rid)

    def refresh(self) -> None:
        """Touch every held claim file, so a holder on another host is not judged stale by age
        (call it more often than the store's ``stale_after``)."""
        for rid in list(self._held):
            try:
                os.utime(self._dir / f"{rid}.claim")
            except FileNotFoundError:
                self._held.discard(rid)

    @property
    def held(self) -> frozenset[str]:
        """The run ids still claimed."""
        return frozenset(self._held)
