"""Ctrl-C (and SIGTERM) in a command that runs and stores experiments: held back while Hydra
composes (:func:`deferred_interrupts`; Hydra turns an exception raised inside it into an
unrelated error), at once in nhstab's own :func:`interruptible` code, and one line that says
what the store kept (:func:`report_interrupt`).
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator, Sequence

from nhstab.store import FINAL_STATUSES, Store

from .entry import EXIT_INTERRUPTED, EXIT_TERMINATED, sigterm_as_interrupt, terminated

__all__ = ["EXIT_INTERRUPTED", "Interrupted", "report_interrupt", "deferred_interrupts",
           "check_interrupt", "interruptible"]


class Interrupted(KeyboardInterrupt):
    """Ctrl-C inside :func:`run_and_store`, after its claims were released; ``run_ids`` are
    the distinct runs it was asked for (some of them may be stored in ``store``)."""

    def __init__(self, store: Store, run_ids: Sequence[str]):
        super().__init__()
        self.store, self.run_ids = store, list(run_ids)


def report_interrupt(prog: str, store: Store | None, run_ids: Sequence[str] | None,
                     what: str = "") -> int:
    """Say in one line what an interrupted command left in the store (each run whole or not
    at all: the same command resumes), remove this process's temporary entries; return 130
    (143 after SIGTERM). A second Ctrl-C meanwhile is ignored."""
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
            done = "?"
        print(f"{prog}: interrupted: {done} of {len(ids)} run(s){what} are stored in "
              f"{store.root}, each one whole; run the same command again to resume (it skips "
              "the stored runs)", file=sys.stderr, flush=True)
        return code
    finally:
        if main is not None:
            signal.signal(signal.SIGINT, main)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


#: the state of :func:`deferred_interrupts`: ``open`` inside :func:`interruptible` code,
#: ``requested`` once Ctrl-C came while it was closed
_GATE = {"open": False, "requested": False}


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Ctrl-C inside this block raises at once only in :func:`interruptible` code; elsewhere it
    is remembered and raised by the next :func:`check_interrupt` or :func:`interruptible` (a
    second Ctrl-C raises at once). SIGTERM the same (exit 143). Main thread only."""
    if not _main_thread():
        yield
        return

    def handler(signum, frame):
        if _GATE["open"] or _GATE["requested"]:
            raise KeyboardInterrupt
        _GATE["requested"] = True

    saved = signal.signal(signal.SIGINT, handler)
    try:
        with sigterm_as_interrupt():  # SIGTERM the same
            yield
    finally:
        signal.signal(signal.SIGINT, saved)
        _GATE.update(open=False, requested=False)


def check_interrupt() -> None:
    """Raise the KeyboardInterrupt that :func:`deferred_interrupts` held back, if any."""
    if _GATE["requested"]:
        raise KeyboardInterrupt


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """Code that Ctrl-C may stop at any point (see :func:`deferred_interrupts`)."""
    check_interrupt()
    was, _GATE["open"] = _GATE["open"], True
    try:
        yield
    finally:
        _GATE["open"] = was
