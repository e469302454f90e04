"""Claims and locks: exclusive files that work on a shared file system (docs/store.md).

A claim on run ``r`` is the file ``claims/r.claim``, holding the owner's host, pid, time and a
random token, created complete: written under a temporary name and hard-linked into place
(``link`` fails on an existing name, on NFS too; see :func:`_create`). Whoever creates it may
run ``r``; it is deleted (after checking the token) once the run's segment is visible.

A claim is a *lease*: its file's modification time is its holder's last heartbeat
(:class:`Heartbeat` touches it every ``lease / 4`` seconds while the claim is held). It is
*stale* when its process is dead (same host) or it has not been touched for ``lease`` seconds
by the file system's clock (:func:`holder`);
a stale claim is taken over under a second exclusive file ``r.takeover``, so two processes
taking over the same stale claim cannot both win. The maintenance lock (compaction and gc) is
the same mechanism on ``locks/maintenance.lock``.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import secrets
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from . import _fs

__all__ = ["Claimed", "Heartbeat", "acquire", "body_file", "release", "release_linked", "holder",
           "stale_holder", "release_matching", "describe_holders"]


def _body(token: str) -> bytes:
    return json.dumps(_fs.owner_record(token)).encode()


def _create(path: Path, body: bytes | Callable[[], bytes], body_file: Path | None = None
            ) -> bool:
    """Create the exclusive file ``path`` complete with ``body``; False if it exists.

    Written to a temporary name and linked into place, so a process killed at any point
    leaves either no file or a complete one (and at most a temporary leftover that gc
    removes): an ``O_CREAT | O_EXCL`` file killed before its write would be an empty claim
    that nobody can judge, blocking its run for ``lease`` seconds. ``body_file``: that
    temporary file written once already (:func:`body_file`), linked to every claim of a batch;
    ``body`` may then be a function, called only where the link cannot be made.
    """
    if body_file is not None:
        linked = _fs.link_exclusive(body_file, path)
        if linked is not None:
            return linked
    return _fs.link_bytes_exclusive(path, body() if callable(body) else body, durable=False)


def body_file(directory: Path, token: str) -> Path:
    """A temporary file in ``directory`` holding the owner record of ``token``: the one source
    that :func:`acquire` links each claim of a batch to (so a claim costs one ``link``, not a
    file written, linked and removed). The claims are then names of one file: a heartbeat's
    touch of one refreshes them all, which is right, since they have one holder; releasing or
    taking over one removes only its name. The caller deletes it when the batch is claimed
    (a killed caller's is a temporary leftover that gc removes)."""
    path = directory / _fs.tmp_name("claim")
    _fs.create_exclusive(path, _body(token))
    return path


def holder(path: Path) -> tuple[dict | None, float | None]:
    """``(owner record or None if unreadable, age in seconds or None if there is no file)``.

    The age is judged by the file system's clock (:func:`nhstab.store._fs.fs_now`), not this
    host's: a skew between the holder's, the observer's and the file server's clocks does not
    make a live lease look expired or a dead one look alive."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None, None
    return _fs.read_json(path), max(0.0, _fs.fs_now(path.parent) - st.st_mtime)


def stale_holder(info: dict | None, age: float, lease: float) -> bool:
    """Whether the holder of an exclusive file may be displaced (see module docstring)."""
    if info is None:  # created but never written (killed in between), or not ours
        return age > lease
    try:
        host, pid = str(info["host"]), int(info["pid"])
    except (KeyError, TypeError, ValueError):
        return age > lease
    return _fs.is_stale(host, pid, age, lease)


def acquire(path: Path, token: str, lease: float, *, body_file: Path | None = None) -> bool:
    """Create the exclusive file ``path`` for ``token``, taking over a stale holder
    (``body_file``: the owner record of ``token`` written once, :func:`body_file`).

    Returns True if this call now holds it.
    """
    body = functools.partial(_body, token)  # written only where a claim is not a link
    for _ in range(3):
        if _create(path, body, body_file):
            return True
        info, age = holder(path)
        if age is None:
            # released between our attempt and the look, or (no hard links) a claimer was
            # killed after its marker and before its claim: judge the marker like a claim
            marker = _fs.excl_marker(path)
            release_matching(marker, lambda i, a: stale_holder(i, a, lease))
            continue
        if info is not None and info.get("token") == token:
            return True
        if not stale_holder(info, age, lease):
            return False
        return _take_over(path, info, token, body())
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
        _unlink(path)
        return _create(path, body)
    finally:
        _unlink(lock)


def _unlink(path: Path) -> None:
    """Delete an exclusive file and the ``.excl`` marker the no-hardlink fallback of
    :func:`nhstab.store._fs.link_bytes_exclusive` leaves beside it (else the name could never
    be created again)."""
    path.unlink(missing_ok=True)
    _fs.excl_marker(path).unlink(missing_ok=True)


def _delete_if_ours(path: str, aside: str, ours: Callable[[str], bool]) -> bool:
    """Rename ``path`` to the private name ``aside``, check it there (``ours(aside)``) and
    delete it if it is ours; else link it back (where a new claim has been made meanwhile,
    that one stays). False if it was gone or not ours."""
    try:
        os.rename(path, aside)
    except FileNotFoundError:
        return False
    try:
        if ours(aside):
            return True
        try:
            os.link(aside, path)  # not ours any more: put it back
        except OSError:
            pass
        return False
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(aside)


def release(path: Path, token: str) -> bool:
    """Delete ``path`` if ``token`` holds it; True if it was ours.

    The file is first renamed to a private name and its token checked there, so a process
    that took the claim over between our look and our delete keeps it
    (:func:`_delete_if_ours`).
    """
    info = _fs.read_json(path)
    if info is None or info.get("token") != token:
        return False
    aside = path.with_name(_fs.tmp_name(path.name))
    if not _delete_if_ours(str(path), str(aside),
                           lambda a: (_fs.read_json(a) or {}).get("token") == token):
        return False
    _fs.excl_marker(path).unlink(missing_ok=True)
    return True


def release_linked(path: str, aside: str, ident: tuple[int, int]) -> bool | None:
    """Delete ``path`` if it is a name of the file ``ident`` (``(st_dev, st_ino)`` of a
    batch's :func:`body_file`, kept open by its holder so the inode cannot be reused): True
    if it was; False if it is gone or changed hands; None if it is another file, to be judged
    by its token (:func:`release`: a claim taken over, or made without a hard link).

    The same protocol as :func:`release` (``aside``: a private name for ``path``), with the
    file's identity in place of reading its token twice (a hard link of ours: no ``.excl``
    marker beside it). Plain strings: :meth:`Claimed.release` calls it for every claim of a
    batch."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    if (st.st_dev, st.st_ino) != ident:
        return None

    def ours(a: str) -> bool:
        st = os.stat(a)
        return (st.st_dev, st.st_ino) == ident

    return _delete_if_ours(path, aside, ours)


def remove_stale(path: Path, lease: float) -> bool:
    """Delete ``path`` if its holder is stale (under the takeover lock); True if removed."""
    return release_matching(path, lambda info, age: stale_holder(info, age, lease))


def release_matching(path: Path, judge) -> bool:
    """Delete ``path`` if ``judge(owner record or None, age in s)`` says so, under the takeover
    lock and only if it did not change hands meanwhile; True if removed."""
    info, age = holder(path)
    if age is None or not judge(info, age):
        return False
    token = secrets.token_hex(8)
    lock = path.with_name(path.name + ".takeover")
    if not _create(lock, _body(token)):
        return False
    try:
        now, age2 = holder(path)
        if age2 is None or (now or {}).get("token") != (info or {}).get("token"):
            return False
        _unlink(path)
        return True
    finally:
        _unlink(lock)


def describe_holders(held: dict[str, dict], limit: int = 3) -> str:
    """``held`` (run id -> {host, pid, age_s}, from :meth:`Store.claim_holders`) as one
    phrase: who holds how many runs, with a few run ids each."""
    by: dict[tuple, list[str]] = {}
    age: dict[tuple, float] = {}
    for rid, h in held.items():
        key = (h.get("host"), h.get("pid"))
        by.setdefault(key, []).append(rid)
        age[key] = min(age.get(key, float("inf")), float(h.get("age_s") or 0.0))
    parts = []
    for (host, pid), rids in sorted(by.items(), key=lambda kv: (str(kv[0][0]), str(kv[0][1]))):
        more = ", ..." if len(rids) > limit else ""
        parts.append(f"host {host} pid {pid}: {len(rids)} run(s) ({', '.join(rids[:limit])}"
                     f"{more}), last heartbeat {age[(host, pid)]:.0f} s ago")
    return "; ".join(parts)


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
        self._source: int | None = None  # an open descriptor of the claims' body file
        self._ident: tuple[int, int] | None = None

    def linked_to(self, source: Path) -> None:
        """Hold ``source`` (the batch's :func:`body_file`, which its claims are hard links of)
        open until every claim is released, so that :meth:`release` knows a claim of ours by
        its inode (:func:`release_linked`) and the inode cannot be reused meanwhile."""
        fd = os.open(source, os.O_RDONLY)
        st = os.fstat(fd)
        self._source, self._ident = fd, (st.st_dev, st.st_ino)

    def hold(self, run_id: str) -> None:
        """Record that this object now holds the claim of ``run_id`` (released with it)."""
        self._held.add(run_id)

    def release(self, run_ids=None) -> None:
        """Give up the claims on ``run_ids`` (default: all still held), e.g. once their segment
        is written. Releasing a run before its segment is visible lets another process run it
        again."""
        ids = list(self._held) if run_ids is None else [r for r in run_ids if r in self._held]
        ident = self._ident
        d = str(self._dir)
        aside = f"{d}/{_fs.tmp_name('')}"  # + each claim's name: unique within this call
        for rid in ids:
            path = f"{d}/{rid}.claim"
            if ident is None or release_linked(path, f"{aside}{rid}.claim", ident) is None:
                release(self._dir / f"{rid}.claim", self._token)
            self._held.discard(rid)
        if not self._held and self._source is not None:
            os.close(self._source)
            self._source = self._ident = None

    def refresh(self) -> None:
        """Touch every held claim file, so a holder on another host is not judged stale by age
        (call it more often than the store's ``lease``)."""
        for rid in list(self._held):
            try:
                os.utime(self._dir / f"{rid}.claim")
            except FileNotFoundError:
                self._held.discard(rid)

    @property
    def held(self) -> frozenset[str]:
        """The run ids still claimed."""
        return frozenset(self._held)


#: the heartbeat process: touches each (path, token) it is given while the file still holds
#: that token; exits when its stdin closes (the parent finished, or was killed)
_HEARTBEAT_CODE = r"""
import json, os, select, signal, sys, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
interval = float(sys.argv[1])
held, buf, fd = {}, b"", sys.stdin.fileno()
deadline = time.monotonic() + interval
while True:
    ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
    if ready:
        data = os.read(fd, 65536)
        if not data:
            break
        buf += data
        *lines, buf = buf.split(b"\n")
        for line in lines:
            token, _, path = line.decode().partition(" ")
            held[path] = token
        continue
    for path, token in list(held.items()):
        try:
            with open(path, "rb") as fh:
                ours = json.loads(fh.read()).get("token") == token
            if ours:
                os.utime(path)
            else:
                del held[path]
        except (OSError, ValueError, AttributeError):
            del held[path]
    deadline = time.monotonic() + interval
"""


class Heartbeat:
    """Keeps leases alive: touches the claim and lock files it is given every ``interval``
    seconds while this object is open, from a small child process.

    A child process rather than a thread because the simulation kernel holds the GIL for a
    whole batch: a thread would not run until the batch is over, and a batch longer than the
    lease would be taken over and run twice. The child exits when its stdin closes, so a
    parent that is killed stops refreshing and its leases expire. Only files that still hold
    the given token are touched (a released or taken-over claim is left alone).
    """

    def __init__(self, interval: float):
        self.interval = float(interval)
        self._proc: subprocess.Popen | None = None

    def add(self, paths, token: str) -> None:
        """Keep ``paths`` (held with ``token``) alive from now on."""
        lines = "".join(f"{token} {p}\n" for p in paths)
        if not lines:
            return
        if self._proc is None:
            self._proc = subprocess.Popen(
                [sys.executable, "-I", "-S", "-c", _HEARTBEAT_CODE, repr(self.interval)],
                stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                close_fds=True)
        try:
            self._proc.stdin.write(lines.encode())
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError):
            pass  # the child died: the leases expire, which is what a dead holder's do

    def close(self) -> None:
        """Stop refreshing: the child exits when it reads the end of its input.

        Not waited for (its interpreter may still be starting, ~tens of ms that a per-job
        sweep would pay per job); :mod:`subprocess` reaps it later. It touches nothing after
        the end of input, and only files that still hold our token before it.
        """
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            proc.stdin.close()
        except OSError:
            pass
        proc.poll()

    def __enter__(self) -> Heartbeat:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
