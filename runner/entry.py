"""The console scripts ``nhstab-run`` and ``nhstab`` (pyproject.toml), and what both share:
their exit, SIGTERM, their ``--version`` line. They import their command's module only here,
so that Ctrl-C while Hydra, numpy and numba load is one line and exit code 130, not a traceback
of the import; SIGTERM is handled as Ctrl-C is (exit 143).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import importlib
import os
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import NoReturn

__all__ = ["nhstab_run", "nhstab", "exit_process", "sigterm_as_interrupt", "terminated",
           "EXIT_TERMINATED", "EXIT_INTERRUPTED", "version_text", "VersionAction"]

#: exit code of a command stopped by SIGTERM (128 + 15): what SLURM sends on ``scancel``, a
#: time limit or preemption, and ``kill`` by default
EXIT_TERMINATED = 128 + signal.SIGTERM
#: exit code of a command stopped by Ctrl-C (128 + SIGINT, as a shell reports it)
EXIT_INTERRUPTED = 128 + signal.SIGINT
_TERM = threading.Event()


def _on_sigterm(signum, frame) -> None:
    """SIGTERM does what Ctrl-C does at this moment (the SIGINT handler installed now);
    KeyboardInterrupt where SIGINT has no Python handler."""
    _TERM.set()
    handler = signal.getsignal(signal.SIGINT)
    if handler is signal.SIG_IGN:
        return
    if callable(handler):
        handler(signal.SIGINT, frame)
        return
    raise KeyboardInterrupt


def terminated() -> bool:
    """Whether this process received SIGTERM (handled by :func:`sigterm_as_interrupt`)."""
    return _TERM.is_set()


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Inside this block SIGTERM is handled as Ctrl-C is (:func:`_on_sigterm`): the console
    scripts set it for the whole command, :func:`runner.execute.run_and_store` for the runs it
    stores (also in a submitit job or a local worker). Main thread only (elsewhere a no-op)."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGTERM) is _on_sigterm):
        yield
        return
    saved = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, saved)


def exit_process(code: int) -> NoReturn:
    """``sys.exit(code)`` at the end of a command with the objects alive now frozen
    (``gc.freeze``), so that the last garbage collections skip the objects Hydra, numba and
    pyarrow made (docs/benchmarks.md, "Start-up and exit of a single run").

    An interrupted command (130) exits 143 if SIGTERM stopped it, and at once even while its
    batch's kernel still computes in its thread (its claims are released already)."""
    if code == EXIT_INTERRUPTED and terminated():
        code = EXIT_TERMINATED
    gc.freeze()
    if code in (EXIT_INTERRUPTED, EXIT_TERMINATED) and any(
            t.is_alive() and not t.daemon for t in threading.enumerate()
            if t is not threading.main_thread()):
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(code)
    sys.exit(code)


def version_text(prog: str) -> str:
    """The ``--version`` line: what a run id hashes (version and source hash), the Python and
    Hydra it runs on, and where nhstab was imported from: ``PROG VERSION (source HASH; Python
    X.Y.Z; Hydra X.Y.Z) from DIR``."""
    import platform
    from importlib.metadata import version as dist_version

    import nhstab

    where = Path(nhstab.__file__).resolve().parent
    return (f"{prog} {nhstab.__version__} (source {nhstab.source_hash()}; "
            f"Python {platform.python_version()}; Hydra {dist_version('hydra-core')}) from {where}")


class VersionAction(argparse.Action):
    """``--version``: print :func:`version_text` and exit 0 (computed only when asked, so that
    building the parser does not import the numerics)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="show the version, source hash and installation, and exit"):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        sys.stdout.write(version_text(parser.prog) + "\n")  # stdout, as argparse's own
        parser.exit()


def _main(prog: str, module: str) -> None:
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        main = importlib.import_module(module).main
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; nothing was run", file=sys.stderr, flush=True)
        sys.exit(EXIT_TERMINATED if terminated() else EXIT_INTERRUPTED)
    main()


def nhstab_run() -> None:
    """``nhstab-run``: :func:`runner.app.main`."""
    _main("nhstab-run", "runner.app")


def nhstab() -> None:
    """``nhstab``: :func:`runner.cli.main`."""
    _main("nhstab", "runner.cli")
