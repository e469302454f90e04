"""The private parts of Hydra nhstab uses, all here (tests/test_hydra_private.py checks each
against the installed Hydra and fails, naming this module, on a Hydra release it was not
reviewed for).

Hydra 1.3 has no public API for these:

* :func:`args_parser`: ``nhstab-run``'s command line is Hydra's (``-m``, ``--cfg``,
  ``--config-dir``, ...); the parser is ``hydra._internal.utils.get_args_parser``.
* :func:`run_once`: one run through Hydra's own ``Hydra.run`` (output directory, ``.hydra/``
  files, job logging, callbacks) composing the config once, where ``@hydra.main`` composes it
  twice and turns a bad config into exit code 1 with its own message. It mirrors
  ``hydra._internal.utils._run_hydra`` of Hydra 1.3.
* :func:`convert_value`: a parsed override value as a plain Python value (quoted strings
  unquoted), ``Override._convert_value``, which the basic sweeper's expansion applies too.
* :data:`LAUNCHER_LOGGERS`: the loggers of Hydra's launchers (their per-job "#N : overrides"
  lines, shown only at DEBUG by ``runner.app.ConsoleHandler``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["TESTED", "args_parser", "run_once", "convert_value", "LAUNCHER_LOGGERS"]

#: the Hydra releases this module was reviewed against (first, last): pyproject.toml's range
TESTED = ((1, 3, 2), (1, 3, 8))

LAUNCHER_LOGGERS = ("hydra._internal.core_plugins.basic_launcher",
                    "hydra_plugins.hydra_joblib_launcher._core",
                    "hydra_plugins.hydra_submitit_launcher.submitit_launcher")


def args_parser():
    """Hydra's own argument parser (the options ``@hydra.main`` accepts)."""
    from hydra._internal.utils import get_args_parser

    return get_args_parser()


def convert_value(value: Any) -> Any:
    """A parsed override value as plain Python (what the basic sweeper sets)."""
    from hydra.core.override_parser.types import Override

    return Override._convert_value(value)


def run_once(task: Callable, config_name: str, overrides: Sequence[str],
             config_dir: str | None) -> Any:
    """Run ``task`` (the undecorated task function of a ``@hydra.main`` app whose configs
    are in ``conf`` beside it) once, as ``@hydra.main`` would in ``hydra.mode=RUN``, composing
    the config once; returns the task's return value and lets Hydra's and the task's
    exceptions through. ``config_dir`` (``--config-dir``) is searched before the app's configs.
    """
    from hydra._internal.hydra import Hydra
    from hydra._internal.utils import (
        create_automatic_config_search_path,
        detect_calling_file_or_module_from_task_function,
        detect_task_name,
    )
    from hydra.core.global_hydra import GlobalHydra

    calling_file, calling_module = detect_calling_file_or_module_from_task_function(task)
    search_path = create_automatic_config_search_path(calling_file, calling_module, "conf")
    if config_dir is not None:
        from hydra.core.config_search_path import SearchPathQuery

        search_path.prepend(provider="command-line", path=f"file://{os.path.abspath(config_dir)}",
                            anchor=SearchPathQuery(provider="schema"))
    try:
        app = Hydra.create_main_hydra2(task_name=detect_task_name(calling_file, calling_module),
                                       config_search_path=search_path)
        ret = app.run(config_name=config_name, task_function=task,
                      overrides=[*overrides, "hydra.mode=RUN"])
        return ret.return_value  # re-raises what the task raised
    finally:
        GlobalHydra.instance().clear()
