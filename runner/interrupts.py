"""Ctrl-C (and SIGTERM) in a command that runs and stores experiments: what is held back,
what stops at once, and the one line that says what the store kept.

Hydra and OmegaConf turn an exception raised while they compose a job into an unrelated
error, so a command holds Ctrl-C back (:func:`deferred_interrupts`) except in nhstab's own
:func:`interruptible` code; :func:`report_interrupt` then says what is stored. A run is
stored whole or not at all (:func:`runner.execute.run_and_store`).
"""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Iterator, Sequence

from nhstab.store import FINAL_STATUSES, Store

from .entry import EXIT_TERMINATED, sigterm_as_interrupt, terminated

__all__ = ["EXIT_INTERRUPTED", "Interrupted", "report_interrupt", "deferred_interrupts",
           "check_interrupt", "interruptible"]


#: exit code of a command stopped by Ctrl-C (128 + SIGINT, as a shell reports it)
EXIT_INTERRUPTED = 128 + signal.SIGINT


class Interrupted(KeyboardInterrupt):
    """Ctrl-C inside :func:`run_and_store`, after its claims were released; ``run_ids`` are
    the distinct runs it was asked for (some of them may be stored in ``store``)."""

    def __init__(self, store: Store, run_ids: Sequence[str]):
        super().__init__()
        self.store, self.run_ids = store, list(run_ids)


def report_interrupt(prog: str, store: Store | None, run_ids: Sequence[str] | None,
                     what: str = "") -> int:
    """Say in one line what an interrupted command left in the store; return 130 (143 if
    SIGTERM interrupted it).

    A run is either stored whole or not at all: a segment becomes visible only when its
    manifest is written, and the claims of the runs cut short are released by
    :func:`run_and_store` (a killed process's claims go stale and are taken over), so the same
    command run again resumes. Temporary entries of this process are removed here; a second
    Ctrl-C while this runs is ignored.
    """
    main = signal.getsignal(signal.SIGINT) if _main_thread() else None
    if main is not None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        code = EXIT_TERMINATED if terminated() else EXIT_INTERRUPTED
        if store is None or not run_ids:
            print(f"{prog}: interrupted; nothing was stored", file=sys.stderr, flush=True)
            return code
        ids = list(dict.fromkeys(run_ids))
        try:
            done = sum(1 for st in store.stored_status(ids).values() if st in FINAL_STATUSES)
            store.remove_leftovers(own=True)
        except OSError:
            done = None
        told = f"{done} of {len(ids)}" if done is not None else f"? of {len(ids)}"
        print(f"{prog}: interrupted: {told} run(s){what} are stored in {store.root}, each one "
              "whole; run the same command again to resume (it skips the stored runs)",
              file=sys.stderr, flush=True)
        return code
    finally:
        if main is not None:
            signal.signal(signal.SIGINT, main)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


class _Gate:
    """State of :func:`deferred_interrupts`: ``open`` inside :func:`interruptible` code,
    ``requested`` once Ctrl-C came while it was closed."""

    open = False
    requested = False


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Ctrl-C inside this block raises KeyboardInterrupt at once only in :func:`interruptible`
    code (nhstab's own: running and storing runs, waiting for workers); elsewhere (Hydra and
    OmegaConf composing a job, which turn an exception raised inside them into an unrelated
    error) it is remembered and raised by the next :func:`check_interrupt` or
    :func:`interruptible`. A second Ctrl-C raises at once. SIGTERM is handled the same way
    (:func:`runner.entry.sigterm_as_interrupt`; the command then exits 143). Main thread
    only."""
    if not _main_thread():
        yield
        return

    def handler(signum, frame):
        if _Gate.open or _Gate.requested:
            raise KeyboardInterrupt
        _Gate.requested = True

    saved = signal.signal(signal.SIGINT, handler)
    try:
        with sigterm_as_interrupt():  # SIGTERM the same
            yield
    finally:
        signal.signal(signal.SIGINT, saved)
        _Gate.requested = _Gate.open = False


def check_interrupt() -> None:
    """Raise the KeyboardInterrupt that :func:`deferred_interrupts` held back, if any."""
    if _Gate.requested:
        raise KeyboardInterrupt


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """Code that Ctrl-C may stop at any point (see :func:`deferred_interrupts`)."""
    check_interrupt()
    was, _Gate.open = _Gate.open, True
    try:
        yield
    finally:
        _Gate.open = was
