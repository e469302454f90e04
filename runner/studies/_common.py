"""The pieces every study of ``runner/studies/`` shares, written once: a *study* is a command
that plans many runs, hands them to the runner and writes tables and a report from what is
stored (``nhstab reproduce``, ``nhstab robustness``, ``nhstab tune``).

Nothing here imports Hydra, numba, scipy or matplotlib: ``nhstab`` builds every subcommand's
parser on start, and ``nhstab query`` must stay light (tests/test_imports.py).
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

__all__ = ["study_sweep_id", "command_line", "progress_line", "progress_printer",
           "record_sweep", "StudyResult", "Progress", "comma_list", "command_errors"]

#: ``progress(done, planned)``: distinct runs stored so far, distinct runs planned so far
Progress = Callable[[int, int], None]


def study_sweep_id(kind: str) -> str:
    """``f"{kind}-{new_sweep_id()}"``: a study's sweep id (:func:`runner.sweep.new_sweep_id`,
    sortable by start, unique across concurrent studies), e.g.
    ``robustness-20261224T212200Z-1a2b3c``; ``kind`` may carry more (``"tune-" + spec.name``).
    Nothing else formats a timestamp for it."""
    from ..sweep import new_sweep_id

    if not kind or any(c.isspace() or c == "/" for c in kind):
        raise ValueError(f"kind = {kind!r}: expected a non-empty name without spaces or '/'")
    return f"{kind}-{new_sweep_id()}"


def command_line(name: str, argv: Sequence[str] | None = None) -> str:
    """The study's command line as typed (``argv`` defaults to ``sys.argv``), for the sweep
    manifest and the report's header: ``nhstab`` and the arguments when they start with
    ``name``, else ``nhstab NAME`` (a study called from Python or a test)."""
    argv = list(sys.argv if argv is None else argv)
    if argv[1:2] == [name]:
        return " ".join(["nhstab", *argv[1:]])
    return f"nhstab {name}"


def progress_line(name: str, done: int, planned: int) -> str:
    """``NAME: DONE of PLANNED run(s) planned so far are stored`` (``planned`` grows when a
    study plans a later stage from an earlier one's outcomes)."""
    return f"{name}: {done} of {planned} run(s) planned so far are stored"


def progress_printer(name: str, stream: IO[str] | None = None) -> Progress:
    """A progress callback printing :func:`progress_line` to ``stream``, flushed (default
    stdout, looked up on each call so a redirected stdout is honoured)."""

    def progress(done: int, planned: int) -> None:
        print(progress_line(name, done, planned), file=stream or sys.stdout, flush=True)

    return progress


@dataclass
class StudyResult:
    """The one result shape every study returns; a study subclasses it to add its own fields
    after these, never renames them. ``run_ids``: the distinct stored runs the study read, in
    first-use order; ``ran`` / ``skipped``: runs simulated now / found stored; ``seconds``: wall
    time of the call; ``table``: the study's main table (a DataFrame); ``summary``: the lines
    the command prints and the report repeats; ``notes``: what was left out and why;
    ``paths``: name -> written file."""

    kind: str
    sweep_id: str
    run_ids: list[str] = field(default_factory=list)
    ran: int = 0
    skipped: int = 0
    seconds: float = 0.0
    table: Any = None
    summary: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    paths: dict[str, Path] = field(default_factory=dict)

    @property
    def n_runs(self) -> int:
        """The distinct stored runs the study read."""
        return len(dict.fromkeys(self.run_ids))


def record_sweep(store, result: StudyResult, *, command: str, n_jobs: int,
                 **more: Any) -> None:
    """The finished study's sweep manifest (``store.write_sweep_manifest``), keyed by
    ``result.sweep_id``, listing ``result.run_ids``, with ``state="finished"`` and any ``more``
    (e.g. ``options``)."""
    store.write_sweep_manifest(result.sweep_id, list(dict.fromkeys(result.run_ids)), {
        "command": command, "kind": result.kind, "n_jobs": n_jobs, "state": "finished",
        "ran": result.ran, "skipped": result.skipped, **more})


def comma_list(text: str | None, option: str, kind: type = str) -> tuple | None:
    """The entries of a comma-separated option (``--cases bs_ppr_1,asmc_fl``), each ``kind``
    (None: the option's default); an entry ``kind`` refuses is a
    :class:`runner.cli.CommandError` naming the option."""
    if text is None:
        return None
    try:
        return tuple(kind(v.strip()) for v in text.split(",") if v.strip())
    except ValueError:
        from ..cli import CommandError

        raise CommandError(f"--{option} {text!r}: expected comma-separated "
                           f"{'numbers' if kind is float else 'names'}") from None


@contextlib.contextmanager
def command_errors(name: str, store: str | None = None, *, own: tuple[type, ...] = (),
                   resume: str | None = None) -> Iterator[None]:
    """The error handling of a study's command ``nhstab NAME`` around its block: ``--store``
    checked first (:func:`runner.stores.check_store_root`); a config or Hydra error or one of
    ``own`` a one-line :class:`runner.cli.CommandError`; Ctrl-C in
    ``run_and_store`` reported (:func:`runner.interrupts.report_interrupt`), then a
    :class:`runner.cli.CommandExit` with its code. With ``resume``, any other Ctrl-C is
    "between batches" and ``resume`` follows either report; without, it propagates."""
    from ..cli import CommandError, CommandExit
    from ..compose import COMPOSE_ERRORS, describe_error
    from ..interrupts import EXIT_INTERRUPTED, Interrupted, report_interrupt
    from ..stores import check_store_root

    prog = f"nhstab {name}"
    try:
        if store is not None:
            check_store_root(store, "--store")
        yield
    except own as exc:
        raise CommandError(str(exc)) from None
    except COMPOSE_ERRORS as exc:
        raise CommandError(describe_error(exc)) from None
    except KeyboardInterrupt as exc:
        if isinstance(exc, Interrupted):
            code = report_interrupt(prog, exc.store, exc.run_ids)
        elif resume is None:
            raise
        else:
            print(f"{prog}: interrupted between batches", file=sys.stderr)
            code = EXIT_INTERRUPTED
        if resume is not None:
            print(f"{prog}: {resume}", file=sys.stderr)
        raise CommandExit(code) from None
