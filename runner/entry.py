"""The console scripts ``nhstab-run`` and ``nhstab`` (pyproject.toml).

They import their command's module only here, so that Ctrl-C while Hydra, numpy and numba
load (the first second or two) is one line and exit code 130, as it is once the command runs
(:func:`runner.execute.report_interrupt`), not a traceback of the import.
"""

from __future__ import annotations

import importlib
import sys

__all__ = ["nhstab_run", "nhstab"]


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
