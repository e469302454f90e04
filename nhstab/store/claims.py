"""Claims and locks: exclusive files that work on a shared file system (docs/store.md).

A claim on run ``r`` is the file ``claims/r.claim``, holding the owner's host, pid, process start
time, clock time, lease and a random token, created complete: written under a temporary name and
hard-linked into place (``link`` fails on an existing name, on NFS too; see :func:`_create`).
Whoever creates it may run ``r``; it is deleted (after checking the token) once the run's segment
is visible.

A claim is a *lease*, kept alive by a **heartbeat**: while the claim is held, a small child
process (:class:`Heartbeat`) rewrites the holder's lease file ``<token>.lease`` beside it every
``lease / 4`` seconds, stamped with the holder's clock. A claim is *stale* only when its holder
is known dead (same host name: its pid is gone or is another process, by the process's start
time) or its last heartbeat is older than the lease on both clocks that see it: the holder's
stamp against this process's clock, and the file's modification time against the file system's
(:class:`Holder`). A stamp in the future is clock skew (or a touched file): it proves nothing,
is reported by ``verify`` and the other clock decides. A stale claim is taken over under a
second exclusive file ``r.takeover``, so two processes taking over the same stale claim cannot
both win. The maintenance lock (compaction and gc) is the same mechanism on
``locks/maintenance.lock``.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import re
import secrets
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from . import _fs

__all__ = ["Claimed", "Heartbeat", "Holder", "acquire", "body_file", "release",
           "release_linked", "holder", "lease_path", "release_matching", "describe_holders",
           "LEASE_SUFFIX", "SKEW_TOLERANCE"]

#: the name ending of a holder's lease file, ``<token>.lease``, beside its claims
LEASE_SUFFIX = ".lease"
#: seconds a stamp may lie in the future of the clock it is compared with before it counts as
#: clock skew (a stamp that far ahead proves nothing about the holder)
SKEW_TOLERANCE = 30.0
_TOKEN_RE = re.compile(r"^[0-9a-f]{1,64}$")


def _body(token: str, lease: float | None = None) -> bytes:
    return json.dumps(_fs.owner_record(token, lease)).encode()


def lease_path(directory: Path, token: str) -> Path:
    """The lease file the heartbeat of ``token``'s holder rewrites in ``directory``."""
    return Path(directory) / f"{token}{LEASE_SUFFIX}"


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


def body_file(directory: Path, token: str, lease: float | None = None) -> Path:
    """A temporary file in ``directory`` holding the owner record of ``token`` (held for
    ``lease`` s): the one source that :func:`acquire` links each claim of a batch to (so a
    claim costs one ``link``, not a file written, linked and removed). The claims are then
    names of one file with one holder and one lease file; releasing or taking over one removes
    only its name. The caller deletes it when the batch is claimed (a killed caller's is a
    temporary leftover that gc removes)."""
    path = directory / _fs.tmp_name("claim")
    _fs.create_exclusive(path, _body(token, lease))
    return path


def _stamp(value) -> float | None:
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return out if math.isfinite(out) else None


@dataclass(frozen=True)
class Holder:
    """What a reader can tell of the holder of a claim, lock or lease file (:func:`holder`).

    Attributes
    ----------
    info
        The owner record (host, pid, start, time, token, lease), or None if unreadable.
    alive
        True or False where the holder's liveness is known (same host name: its pid runs and
        is the same process, by its start time), None where it is not (another host).
    ours
        Held by this very process.
    age
        Seconds since the last heartbeat: the younger of the holder's stamp (the lease file's
        ``beat``, else the record's ``time``) read on this process's clock and the files'
        modification time read on the file system's clock (:func:`nhstab.store._fs.fs_now`),
        each counted only if not in the future; None if every stamp is in the future.
    skew
        One phrase per clock whose stamp lies more than :data:`SKEW_TOLERANCE` s in the
        future (clock skew, or a touched file).
    lease
        The lease the holder recorded (seconds), or None.
    """

    info: dict | None
    alive: bool | None
    ours: bool
    age: float | None
    skew: tuple[str, ...]
    lease: float | None

    def _lease(self, lease: float) -> float:
        return max(float(lease), self.lease or 0.0)

    def stale(self, lease: float) -> bool:
        """Whether the holder may be displaced: known dead, or its last heartbeat older than
        ``lease`` (or the holder's own, if longer) on every clock that can tell."""
        if self.alive is False:
            return True
        if self.ours or self.age is None:  # every stamp in the future: verify reports it
            return False
        return self.age > self._lease(lease)

    def beating(self, lease: float) -> bool:
        """Alive on the evidence: known alive, or a heartbeat within two of its intervals
        (half the lease: the holder beats every quarter). Nothing frees such a claim."""
        if self.alive or self.ours:
            return True
        return self.age is None or self.age < self._lease(lease) / 2

    def releasable(self, lease: float, host: str | None = None,
                   older_than: float | None = None) -> bool:
        """The rule ``gc`` frees a claim by: stale; or, not beating (:meth:`beating`), held
        under host name ``host`` or silent for more than ``older_than`` seconds. A claim of
        ``host`` whose every stamp is in the future (``age`` None: no clock can date it) is
        freed too, unless its holder is known alive: the operator named the host as gone."""
        if self.stale(lease):
            return True
        named = (host is not None and self.info is not None
                 and str(self.info.get("host")) == host)
        if named and self.age is None and not (self.alive or self.ours):
            return True
        if self.beating(lease):
            return False
        if older_than is not None and self.age > older_than:
            return True
        return named


def _lease_of(directory: Path, token, cache: dict | None) -> tuple[dict | None, float | None]:
    """``(record, mtime)`` of the lease file of ``token`` in ``directory``; Nones if none."""
    if not isinstance(token, str) or not _TOKEN_RE.match(token):
        return None, None
    key = (str(directory), token)
    if cache is not None and key in cache:
        return cache[key]
    path = lease_path(directory, token)
    info = _fs.read_json(path)
    try:
        mtime = os.stat(path).st_mtime if info is not None else None
    except FileNotFoundError:
        info, mtime = None, None
    if info is not None and info.get("token") != token:
        info, mtime = None, None
    if cache is not None:
        cache[key] = (info, mtime)
    return info, mtime


def _age(stamps: list[float], now: float, clock: str, skew: list[str]) -> float | None:
    """Seconds since the newest of ``stamps`` not in the future of ``now`` (None if none is);
    a stamp further ahead than :data:`SKEW_TOLERANCE` is noted in ``skew``."""
    ahead = [t for t in stamps if t > now + SKEW_TOLERANCE]
    if ahead:
        skew.append(f"stamped {max(ahead) - now:.0f} s in the future by {clock}")
    past = [t for t in stamps if t <= now + SKEW_TOLERANCE]
    return max(0.0, now - max(past)) if past else None


def holder(path: Path, cache: dict | None = None) -> Holder | None:
    """The :class:`Holder` of the exclusive file ``path``, or None if there is no file.

    Read: the file (its owner record and modification time) and its holder's lease file
    (``<token>.lease`` beside it; a lease file is its own). ``cache``: a dict reused across
    the calls of one look at many claims (they share a few lease files)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    info = _fs.read_json(path)
    held = [_stamp(info.get("time"))] if info is not None else []
    files = [st.st_mtime]
    if info is not None and path.name.endswith(LEASE_SUFFIX):
        held.append(_stamp(info.get("beat")))
    elif info is not None:
        lease, mtime = _lease_of(path.parent, info.get("token"), cache)
        if lease is not None:
            held.append(_stamp(lease.get("beat")))
            files.append(mtime)
    skew: list[str] = []
    ages = [_age([t for t in held if t is not None], time.time(), "this host's clock", skew),
            _age(files, _fs.fs_now(path.parent), "the file system's clock", skew)]
    ages = [a for a in ages if a is not None]
    alive, ours, lease_s = None, False, None
    if info is not None:
        try:
            host, pid = str(info["host"]), int(info["pid"])
        except (KeyError, TypeError, ValueError):
            pass
        else:
            start = info.get("start")
            alive = _fs.holder_alive(host, pid, start if isinstance(start, str) else None)
            ours = bool(alive) and host == _fs.hostname() and pid == os.getpid()
        lease_s = _stamp(info.get("lease"))
    return Holder(info, alive, ours, min(ages) if ages else None, tuple(skew), lease_s)


def acquire(path: Path, token: str, lease: float, *, body_file: Path | None = None) -> bool:
    """Create the exclusive file ``path`` for ``token`` (held for ``lease`` s), taking over a
    stale holder (``body_file``: the owner record of ``token`` written once, :func:`body_file`).

    Returns True if this call now holds it.
    """
    body = functools.partial(_body, token, lease)  # written only where a claim is not a link
    for _ in range(3):
        if _create(path, body, body_file):
            return True
        h = holder(path)
        if h is None:
            # released between our attempt and the look, or (no hard links) a claimer was
            # killed after its marker and before its claim: judge the marker like a claim
            marker = _fs.excl_marker(path)
            release_matching(marker, lambda m: m.stale(lease))
            continue
        if h.info is not None and h.info.get("token") == token:
            return True
        if not h.stale(lease):
            return False
        return _take_over(path, h.info, token, body())
    return False


def _take_over(path: Path, seen: dict | None, token: str, body: bytes) -> bool:
    lock = path.with_name(path.name + ".takeover")
    if not _create(lock, body):
        return False  # someone else is taking it over right now
    try:
        h = holder(path)
        if h is None:
            return _create(path, body)
        if (h.info or {}).get("token") != (seen or {}).get("token"):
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


def release_matching(path: Path, judge: Callable[[Holder], bool],
                     cache: dict | None = None) -> bool:
    """Delete ``path`` if ``judge(its Holder)`` says so, under the takeover lock and only if
    it did not change hands meanwhile; True if removed (``cache``: as :func:`holder`)."""
    h = holder(path, cache)
    if h is None or not judge(h):
        return False
    token = secrets.token_hex(8)
    lock = path.with_name(path.name + ".takeover")
    if not _create(lock, _body(token)):
        return False
    try:
        now = holder(path)
        if now is None or (now.info or {}).get("token") != (h.info or {}).get("token"):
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

    @property
    def held(self) -> frozenset[str]:
        """The run ids still claimed."""
        return frozenset(self._held)


#: the heartbeat process: every ``interval`` s rewrites each lease file it was given (one JSON
#: line per lease: path, temporary name, owner record), stamped ``beat`` by this host's clock;
#: exits when its stdin closes (the parent finished, or was killed), removing those files
_HEARTBEAT_CODE = r"""
import json, os, select, signal, sys, time
signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C, SIGTERM: the parent releases, then
signal.signal(signal.SIGTERM, signal.SIG_IGN)  # closes our input
interval = float(sys.argv[1])
leases, written, buf, fd = {}, set(), b"", sys.stdin.fileno()
deadline = float(sys.argv[2]) + interval  # from the parent's start (a slow start beats at once)
while True:
    ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
    if ready:
        data = os.read(fd, 65536)
        if not data:
            break
        buf += data
        *lines, buf = buf.split(b"\n")
        for line in lines:
            msg = json.loads(line)
            leases[msg["path"]] = (msg["tmp"], msg["record"])
        continue
    for path, (tmp, record) in leases.items():
        try:
            with open(tmp, "w") as fh:
                fh.write(json.dumps(dict(record, beat=time.time())))
            os.replace(tmp, path)
            written.add(path)
        except OSError:
            try:
                os.unlink(tmp)
            except OSError:
                pass
    deadline = time.monotonic() + interval
for path in written:
    try:
        os.unlink(path)
    except OSError:
        pass
"""


class Heartbeat:
    """Keeps leases alive: rewrites the lease files it is given every ``interval`` seconds
    while this object is open, from a small child process.

    A child process rather than a thread because the simulation kernel may hold the GIL for a
    whole batch: a thread would not run until the batch is over, and a batch longer than the
    lease would be taken over and run twice. The child exits when its stdin closes, removing
    the lease files it wrote: a parent that is killed stops the heartbeat, and its claims are
    then judged by their own record (its time, their modification time), as before the first
    beat.
    """

    def __init__(self, interval: float):
        self.interval = float(interval)
        self._proc: subprocess.Popen | None = None
        self._leases: list[Path] = []
        self._since = 0.0

    def add(self, path: Path, record: dict) -> None:
        """Keep the lease file ``path`` (``record``: its holder's owner record) beating from
        the next interval on; until then the claims' own record is their heartbeat."""
        path = Path(path)
        msg = json.dumps({"path": str(path), "tmp": str(path.with_name(_fs.tmp_name(path.name))),
                          "record": record}) + "\n"
        if self._proc is None:
            self._since = time.monotonic()  # one clock for both processes (CLOCK_MONOTONIC)
            self._proc = subprocess.Popen(
                [sys.executable, "-I", "-S", "-c", _HEARTBEAT_CODE, repr(self.interval),
                 repr(self._since)],
                stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                close_fds=True)
        self._leases.append(path)
        try:
            self._proc.stdin.write(msg.encode())
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError):
            pass  # the child died: the leases expire, which is what a dead holder's do

    def close(self) -> None:
        """Stop the heartbeat: the child exits when it reads the end of its input.

        Waited for only once it may have written a lease file (an interval after this
        object started it: the child's first beat is due then, by the same monotonic clock),
        then the files are removed; a shorter block does not wait (the child's interpreter may
        still be starting, ~tens of ms that a per-job sweep would pay per job), and its child
        writes nothing after the end of input.
        """
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            proc.stdin.close()
        except OSError:
            pass
        if time.monotonic() - self._since < self.interval:
            proc.poll()
            return
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            pass
        for path in self._leases:
            path.unlink(missing_ok=True)

    def __enter__(self) -> Heartbeat:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
