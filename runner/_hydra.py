"""Every use of Hydra's private API (Hydra 1.3 has no public one for these), each function
naming what it mirrors; tests/test_hydra_private.py checks each against the installed Hydra
and fails, naming this module, on a Hydra release it was not reviewed for."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["TESTED", "args_parser", "run_once", "convert_value", "LAUNCHER_LOGGERS",
           "apply_value_overrides", "overrides_dirname", "is_basic_launcher", "launch_local",
           "callbacks"]

#: the Hydra releases this module was reviewed against (first, last): pyproject.toml's range
TESTED = ((1, 3, 2), (1, 3, 8))

#: the loggers of Hydra's launchers (their per-job "#N : overrides" lines, shown only at DEBUG
#: by ``runner.app.ConsoleHandler``)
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
    """Run ``task`` (the undecorated task function of an app whose configs are in ``conf``
    beside it) once through ``Hydra.run``, as ``hydra._internal.utils._run_hydra`` does in
    ``hydra.mode=RUN`` but composing the config once (``@hydra.main`` composes it twice and
    turns a bad config into exit code 1); returns the task's return value and lets Hydra's and
    the task's exceptions through. ``config_dir`` (``--config-dir``) is searched first."""
    from hydra._internal.hydra import Hydra
    from hydra._internal.utils import (
        create_automatic_config_search_path,
        detect_calling_file_or_module_from_task_function,
        detect_task_name,
    )
    from hydra.core.config_search_path import SearchPathQuery
    from hydra.core.global_hydra import GlobalHydra

    calling_file, calling_module = detect_calling_file_or_module_from_task_function(task)
    search_path = create_automatic_config_search_path(calling_file, calling_module, "conf")
    if config_dir is not None:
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


def apply_value_overrides(cfg, overrides: Sequence) -> None:
    """Apply parsed value overrides (``key=v``, ``+key=v``, ``++key=v``, ``~key``) to a
    composed config in place, with Hydra's own rules and messages: the step of
    ``ConfigLoaderImpl._load_configuration_impl`` after the defaults list is composed."""
    from hydra._internal.config_loader_impl import ConfigLoaderImpl

    ConfigLoaderImpl._apply_overrides_to_config(list(overrides), cfg)


def overrides_dirname(overrides: Sequence, cfg) -> str:
    """``hydra.job.override_dirname`` of the parsed (non-``hydra``) overrides, as Hydra's
    composition computes it from ``hydra.job.config.override_dirname``."""
    from hydra._internal.config_loader_impl import get_overrides_dirname

    conf = cfg.hydra.job.config.override_dirname
    return get_overrides_dirname(overrides=list(overrides), kv_sep=conf.kv_sep,
                                 item_sep=conf.item_sep, exclude_keys=conf.exclude_keys)


def callbacks(cfg):
    """The callbacks of ``cfg.hydra.callbacks`` (``on_multirun_start(config=, config_name=)``,
    ``on_multirun_end``, ...), as ``Hydra.multirun`` makes them."""
    from hydra._internal.callbacks import Callbacks

    return Callbacks(cfg)


def is_basic_launcher(launcher) -> bool:
    """Whether ``launcher`` is Hydra's local, in-process basic launcher (exactly that class:
    another launcher, even a subclass, may compose its jobs elsewhere)."""
    from hydra._internal.core_plugins.basic_launcher import BasicLauncher

    return type(launcher) is BasicLauncher


def launch_local(launcher, job_overrides: Sequence[Sequence[str]], job_numbers: Sequence[int],
                 job_config: Callable[[list[str]], Any]) -> list:
    """``BasicLauncher.launch`` of Hydra 1.3 (logging, sweep directory, job id and number,
    ``run_job`` with the sweep's output directories), each job's config being
    ``job_config(overrides)``, not ``config_loader.load_sweep_config``, and its number the one
    given (a resume's jobs keep their numbers), not counted from ``initial_job_idx``."""
    from hydra.core.utils import configure_log, filter_overrides, run_job, setup_globals
    from omegaconf import open_dict

    log = logging.getLogger(LAUNCHER_LOGGERS[0])  # the basic launcher's own logger
    setup_globals()
    config = launcher.config
    configure_log(config.hydra.hydra_logging, config.hydra.verbose)
    Path(str(config.hydra.sweep.dir)).mkdir(parents=True, exist_ok=True)
    log.info(f"Launching {len(job_overrides)} jobs locally")
    runs = []
    for idx, overrides in zip(job_numbers, job_overrides, strict=True):
        log.info(f"\t#{idx} : {' '.join(filter_overrides(overrides))}")
        sweep_config = job_config(list(overrides))
        with open_dict(sweep_config):
            sweep_config.hydra.job.id = idx
            sweep_config.hydra.job.num = idx
        runs.append(run_job(hydra_context=launcher.hydra_context,
                            task_function=launcher.task_function, config=sweep_config,
                            job_dir_key="hydra.sweep.dir", job_subdir_key="hydra.sweep.subdir"))
        configure_log(config.hydra.hydra_logging, config.hydra.verbose)
    return runs
