"""The console scripts ``nhstab-run`` and ``nhstab`` (pyproject.toml).

They import their command's module only here, so that Ctrl-C while Hydra, numpy and numba
load (the first second or two) is one line and exit code 130, as it is once the command runs
(:func:`runner.execute.report_interrupt`), not a traceback of the import.
"""

from __future__ import annotations

import gc
import importlib
import sys
from typing import NoReturn

__all__ = ["nhstab_run", "nhstab", "exit_process"]


def exit_process(code: int) -> NoReturn:
    """``sys.exit(code)`` at the end of a command (its stores written, synced and closed),
    with the objects alive now frozen (``gc.freeze``): the interpreter's last garbage
    collections then skip the million or so objects Hydra, numba and pyarrow made, which took
    0.3 s of a 1.5 s single run here (docs/benchmarks.md, "After merging session 7"). Files,
    logs and child processes are still closed and flushed as on any exit."""
    gc.freeze()
    sys.exit(code)


def _main(prog: str, module: str) -> None:
    try:
        main = importlib.import_module(module).main
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; nothing was run", file=sys.stderr, flush=True)
        sys.exit(130)
    main()


def nhstab_run() -> None:
    """``nhstab-run``: :func:`runner.app.main`."""
    _main("nhstab-run", "runner.app")


def nhstab() -> None:
    """``nhstab``: :func:`runner.cli.main`."""
    _main("nhstab", "runner.cli")
