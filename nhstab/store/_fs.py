"""File-system primitives of the store: owner tags, temporary names, atomic publication.

Only operations that are atomic on a local POSIX file system and on NFS (v3 and later) are relied
on: ``rename`` within one directory, ``open(O_CREAT | O_EXCL)`` and ``link``. No ``fcntl``/``flock``
locks: on a cluster's shared file system they are advisory, often unimplemented or silently
local to one node.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import secrets
import shutil
import socket
import time
from dataclasses import dataclass
from pathlib import Path

from .errors import naming

TMP_PREFIX = ".tmp_"
TRASH_PREFIX = ".trash_"
_HOST_RE = re.compile(r"[^A-Za-z0-9.-]")
#: environment variable that overrides the host name the store records (docs/cluster.md)
HOST_ENV = "NHSTAB_HOST"


def hostname() -> str:
    """The name this process writes into claims and temporary names: ``$NHSTAB_HOST`` if set,
    else the machine's name; every character outside ``[A-Za-z0-9.-]`` replaced by ``-``.

    Processes with the same name judge each other's claims by process id (dead pid: stale at
    once); processes with different names only by the lease. Give workers that share a machine
    but not a process namespace (containers, tests posing as other hosts) distinct names.
    """
    name = os.environ.get(HOST_ENV) or socket.gethostname()
    return _HOST_RE.sub("-", name) or "unknown-host"


def owner_tag() -> str:
    """``<host>_<pid>_<random>``: names a writer, so leftovers can be judged stale."""
    return f"{hostname()}_{os.getpid()}_{secrets.token_hex(4)}"


def tmp_name(final_name: str) -> str:
    """The temporary name of ``final_name`` in the same directory (hidden, owner-tagged)."""
    return f"{TMP_PREFIX}{owner_tag()}_{final_name}"


@dataclass(frozen=True)
class Owner:
    """Who made a temporary entry or a claim: host, process id and a time (seconds, epoch)."""

    host: str
    pid: int
    time: float


def parse_tmp_owner(name: str) -> tuple[str, int] | None:
    """``(host, pid)`` of a ``.tmp_<host>_<pid>_<rand>_<final>`` name, or None."""
    if not name.startswith(TMP_PREFIX):
        return None
    parts = name[len(TMP_PREFIX):].split("_", 3)
    if len(parts) < 3:
        return None
    try:
        return parts[0], int(parts[1])
    except ValueError:
        return None


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine and is not a zombie."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a killed child that nobody has reaped yet still answers kill(0)
        with open(f"/proc/{pid}/stat", "rb") as fh:
            stat = fh.read()
        return stat[stat.rindex(b")") + 2: stat.rindex(b")") + 3] != b"Z"
    except (OSError, ValueError):
        return True


_BOOT_ID: list[str] = []


def _boot_id() -> str:
    """This machine's boot id (Linux), '' where unknown: a start time is only comparable
    within one boot."""
    if not _BOOT_ID:
        try:
            with open("/proc/sys/kernel/random/boot_id") as fh:
                _BOOT_ID.append(fh.read().strip())
        except OSError:
            _BOOT_ID.append("")
    return _BOOT_ID[0]


def process_start(pid: int) -> str | None:
    """``"<boot id>:<start time in clock ticks>"`` of process ``pid`` (Linux ``/proc``), or
    None where it cannot be read: with the pid, it names one process for the life of the
    machine (a pid is reused, its start time is not)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            stat = fh.read()
        return f"{_boot_id()}:{int(stat[stat.rindex(b')') + 2:].split()[19])}"
    except (OSError, ValueError, IndexError):
        return None


_OWN_START: dict[int, str | None] = {}


def own_start() -> str | None:
    """:func:`process_start` of this process (read once per process)."""
    pid = os.getpid()
    if pid not in _OWN_START:
        _OWN_START[pid] = process_start(pid)
    return _OWN_START[pid]


def holder_alive(host: str, pid: int, start: str | None) -> bool | None:
    """Whether the process that wrote an owner record (``host``, ``pid``, ``start``: its
    :func:`process_start`, None if not recorded) still runs: True or False where this process
    can tell (same host name), None where it cannot (another host).

    False when the pid is gone, a zombie, or another process now (its start time differs)."""
    if host != hostname():
        return None
    if pid == os.getpid():
        return start is None or start == own_start()
    if pid <= 0 or not pid_alive(pid):
        return False
    if start is not None:
        now = process_start(pid)
        if now is not None and now != start:
            return False
    return True


def is_stale(host: str, pid: int, age: float, stale_after: float) -> bool:
    """The staleness rule for temporary entries, claims and locks.

    Made by this process: never stale. Made by another process on this host: stale once that
    process is dead. Otherwise (another host, or no owner known): stale when older than
    ``stale_after`` seconds, the only test possible across hosts.
    """
    if host == hostname():
        if pid == os.getpid():
            return False
        if pid > 0 and not pid_alive(pid):
            return True
    return age > stale_after


#: seconds a reading of the file system's clock is extrapolated (with this process's monotonic
#: clock) before it is read again
CLOCK_PROBE_EVERY = 5.0
_clock_probes: dict[str, tuple[float, float]] = {}


def fs_now(directory: Path) -> float:
    """Now, by the clock that stamps modification times in ``directory``: on NFS the file
    server's, locally the kernel's; the local wall clock only where nothing can be written.

    A lease's age is ``fs_now(dir) - st_mtime`` of its file: both stamps come from that one
    clock (a heartbeat touches with ``utime(path)``, no times given, which NFS sets to the
    server's time), so the clocks of the holder's and the observer's hosts do not enter
    (docs/store.md, "Claims"). Read by creating, touching and removing a hidden file of this
    process, at most every :data:`CLOCK_PROBE_EVERY` seconds per directory; in between it
    advances with ``time.monotonic()``, which the wall clock's jumps do not move.
    """
    key = str(directory)
    mono = time.monotonic()
    hit = _clock_probes.get(key)
    if hit is not None and mono - hit[1] < CLOCK_PROBE_EVERY:
        return hit[0] + (mono - hit[1])
    probe = Path(directory) / f"{TMP_PREFIX}{owner_tag()}_clock"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        try:
            os.close(fd)
            os.utime(probe)
            stamp = os.stat(probe).st_mtime
        finally:
            probe.unlink(missing_ok=True)
    except OSError:  # read-only or missing directory: nobody can hold a lease written here
        return time.time()
    _clock_probes[key] = (stamp, time.monotonic())
    return stamp


#: errors of fsync on a directory that mean "not supported here", not "not written"
_NO_DIR_FSYNC = (errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EBADF, errno.EISDIR)


def fsync_dir(path: Path) -> None:
    """Make a rename or new entry in ``path`` durable.

    A no-op where directories cannot be opened or fsynced (some platforms and FUSE mounts
    answer EINVAL or ENOTSUP); any other error (EIO, ENOSPC, ...) is raised: the entry may not
    be on disk, and the caller must not report it written.
    """
    try:
        fd = os.open(path, os.O_RDONLY)
    except (PermissionError, IsADirectoryError):
        return
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in _NO_DIR_FSYNC:
            raise
    finally:
        os.close(fd)


def make_dir(path: Path, *, durable: bool = True) -> None:
    """``mkdir -p path``; with ``durable``, each directory created is fsynced into its parent
    (a new directory's entry is not on disk until its parent is)."""
    path = Path(path)
    missing = []
    p = path
    while not p.exists():
        missing.append(p)
        if p.parent == p:
            break
        p = p.parent
    for d in reversed(missing):
        try:
            d.mkdir()
        except FileExistsError:
            continue
        if durable:
            fsync_dir(d.parent)


def _write_file(path: Path, data: bytes, durable: bool) -> None:
    """Write ``data`` to a new file ``path``, flushed to disk if ``durable`` (an error, e.g.
    a full disk, names ``path``)."""
    with naming(path), open(path, "wb") as fh:
        fh.write(data)
        if durable:
            fh.flush()
            os.fsync(fh.fileno())


def write_bytes_atomic(path: Path, data: bytes, *, durable: bool = True) -> None:
    """Write ``data`` to a temporary name beside ``path``, then rename it into place."""
    tmp = path.with_name(tmp_name(path.name))
    try:
        _write_file(tmp, data, durable)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if durable:
        fsync_dir(path.parent)


#: errors of ``link`` that mean "no hard links here" (some FUSE or SMB mounts), not a failure
NO_LINK_ERRNOS = (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.ENOSYS, errno.EXDEV,
                  errno.EMLINK)


def link_bytes_exclusive(path: Path, data: bytes, *, durable: bool = True) -> bool:
    """Publish ``data`` at ``path`` only if nothing is there yet; False if something is.

    ``link`` is atomic and fails on an existing name, on NFS too. Where hard links are not
    supported (some FUSE or SMB mounts), an ``O_EXCL`` marker ``<path>.excl`` decides the
    winner, who then renames the complete file into place.
    """
    tmp = path.with_name(tmp_name(path.name))
    try:
        _write_file(tmp, data, durable)
        linked = link_exclusive(tmp, path)
        if linked is False:
            return False
        if linked is None:
            if path.exists() or not create_exclusive(excl_marker(path), data):
                return False
            os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    if durable:
        fsync_dir(path.parent)
    return True


def link_exclusive(src: Path, path: Path) -> bool | None:
    """Hard-link ``src`` at ``path`` if nothing is there: True; False if something is; None
    where hard links are not supported (:data:`NO_LINK_ERRNOS`)."""
    try:
        os.link(src, path)
    except FileExistsError:
        return False
    except OSError as exc:
        if exc.errno not in NO_LINK_ERRNOS:
            raise
        return None
    return True


def excl_marker(path: Path) -> Path:
    """The ``O_EXCL`` marker :func:`link_bytes_exclusive` uses beside ``path`` where hard links
    are not supported; whoever deletes ``path`` deletes it too."""
    return path.with_name(path.name + ".excl")


def create_exclusive(path: Path, data: bytes) -> bool:
    """Create ``path`` holding ``data`` with ``O_CREAT | O_EXCL``; False if it already exists."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return False
    try:
        with naming(path):
            os.write(fd, data)
    except BaseException:  # e.g. a full disk: leave no empty file behind (verify reports one)
        os.close(fd)
        path.unlink(missing_ok=True)
        raise
    os.close(fd)
    return True


def owner_record(token: str, lease: float | None = None) -> dict:
    """The JSON body of a claim or lock file: host, pid, the process's start
    (:func:`own_start`), time (this host's clock), a unique token and, where given, the lease
    in seconds the holder keeps it alive for (docs/store.md, "Claims")."""
    rec = {"host": hostname(), "pid": os.getpid(), "start": own_start(), "time": time.time(),
           "token": token}
    if lease is not None:
        rec["lease"] = float(lease)
    return rec


def read_json(path: Path) -> dict | None:
    """A JSON object from ``path``, or None if it is missing or unreadable."""
    try:
        with open(path, "rb") as fh:
            obj = json.loads(fh.read())
    except (OSError, ValueError):
        return None
    return obj if isinstance(obj, dict) else None


def file_digest(path: Path) -> tuple[int, str]:
    """``(size in bytes, sha256 hex)`` of a file, read in 8 MiB blocks."""
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as fh:
        while block := fh.read(8 << 20):
            size += len(block)
            h.update(block)
    return size, h.hexdigest()


def remove_tree(path: Path) -> None:
    """Delete a directory tree: first rename it to a hidden trash name (one atomic step that
    takes it out of every reader's view), then remove the files."""
    trash = path.with_name(f"{TRASH_PREFIX}{owner_tag()}_{path.name}")
    try:
        os.rename(path, trash)
    except FileNotFoundError:
        return
    shutil.rmtree(trash, ignore_errors=True)


def is_missing_error(exc: BaseException) -> bool:
    """Whether an exception means a file vanished under us (a concurrent gc or compaction)."""
    if isinstance(exc, FileNotFoundError):
        return True
    if isinstance(exc, OSError) and exc.errno == errno.ENOENT:
        return True
    return "No such file" in str(exc)
