"""``nhstab-run``: the Hydra app. One run, or a sweep with ``-m`` (docs/cli.md).

The task function (:func:`hydra_app`) runs one job and never raises: Hydra skips a sweep's
later batches after a job that raises (docs ecosystem notes); a job that fails becomes a
``failed`` record. :func:`main` composes every job first, so bad input is one line and exit
code 2 before anything is written; it then counts the runs (``--dry-run`` stops there), writes
the sweep manifest, launches Hydra with a progress bar fed from the store, and ends with the
summary, the compacted store and the report.

Exit codes: 0 all runs stored (ok, diverged or left_domain are results, not errors); 1 a run
failed or was not stored; 2 bad input (config or command line).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import sys
import threading
import time
from collections.abc import Sequence

import hydra
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig, OmegaConf

from nhstab.store import FINAL_STATUSES, Store

from . import _hydra as _hydra_private
from ._job import _LAST, JOB_LOGGER, PROG, run_job
from ._multirun import (
    PER_JOB,
    _finish,
    _interrupted,
    _launcher_problem,
    _per_job_sweeper,
)
from .compose import (
    COMPOSE_ERRORS,
    CONFIG_NAME,
    bad_input,
    compose_job,
    config_dir_override,
    describe_error,
    experiment_from_config,
    hydra_context,
    quote_value,
)
from .entry import exit_process, version_text
from .expand import Expander
from .experiment import prepare
from .interrupts import (
    Interrupted,
    deferred_interrupts,
    interruptible,
    report_interrupt,
)
from .messages import error_line, say
from .schema import register
from .stores import open_store
from .sweep import left_to_launch, new_sweep_id, plan_sweep

__all__ = ["main", "hydra_app", "run_job"]

register()

@hydra.main(version_base="1.3", config_path="conf", config_name=CONFIG_NAME)
def hydra_app(cfg: DictConfig) -> dict:
    """The ``@hydra.main`` task function; see :func:`run_job`."""
    return run_job(cfg)


@contextlib.contextmanager
def _argv(argv: Sequence[str]):
    """``sys.argv`` as Hydra reads it for ``nhstab-run ARGV``, restored on leaving."""
    saved, sys.argv = sys.argv, [PROG, *argv]
    try:
        yield
    finally:
        sys.argv = saved


def _hydra(argv: Sequence[str]) -> int:
    """Run the Hydra app on ``argv``; Hydra's own exit code (0 if it returned)."""
    try:
        with _argv(argv):
            hydra_app()
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 1
    except COMPOSE_ERRORS + (ValueError,) as exc:  # e.g. Hydra refusing a flag combination
        return bad_input(describe_error(exc))
    return 0


def _has_key(overrides: Sequence[str], key: str) -> str | None:
    for o in overrides:
        k, sep, v = o.lstrip("+~").partition("=")
        if sep and k == key:
            return v
    return None


def main(argv: Sequence[str] | None = None) -> None:
    """Console entry point of ``nhstab-run``; exits with the code described in the module."""
    exit_process(run_cli(list(sys.argv[1:] if argv is None else argv)))


def run_cli(argv: list[str]) -> int:
    """:func:`main` without ``sys.exit``: returns the exit code (130 after Ctrl-C)."""
    try:
        with deferred_interrupts():
            return _run_cli(argv)
    except Interrupted as exc:  # a single run: in run_and_store, its claim released
        return report_interrupt(PROG, exc.store, exc.run_ids)
    except KeyboardInterrupt:  # before anything was run
        return report_interrupt(PROG, None, None)


def _run_cli(argv: list[str]) -> int:
    if "--version" in argv:  # ours (nhstab, source hash, Hydra) instead of Hydra's own
        print(version_text(PROG))
        return 0
    dry_run = "--dry-run" in argv
    argv = [a for a in argv if a != "--dry-run"]
    try:
        args = _hydra_private.args_parser().parse_args(argv)
    except SystemExit as exc:  # argparse already printed the usage error
        return 2 if exc.code else 0
    if args.help:
        return _help()
    if (args.hydra_help or args.info or args.cfg or args.shell_completion
            or args.experimental_rerun):
        return _hydra(argv)  # Hydra's own informational modes
    if args.config_path is not None:
        return bad_input("--config-path is not supported by nhstab-run; use --config-dir DIR "
                         "to add a directory of configs and --config-name NAME to pick one")
    config_name = args.config_name or CONFIG_NAME
    overrides = list(args.overrides) + config_dir_override(args.config_dir)
    if args.multirun:
        try:
            return _multirun(argv, overrides, config_name, dry_run)
        except Exception as exc:  # a read-only or unreadable store: one line, exit 1
            from nhstab.store import fault_message

            line = fault_message(exc)
            if line is None:
                raise
            say(error_line(PROG, f"store: {line}"), err=True)
            return 1
    if dry_run:
        return _single_dry_run(overrides, config_name)
    _LAST.clear()  # run_job validates the composed config (exit 2 on bad input) and reports
    code = _hydra_run(argv, list(args.overrides), config_name, args.config_dir)
    return _LAST.get("code", code or 1)


_USAGE = f"""usage: {PROG} [OVERRIDE ...]                one run into the results store
       {PROG} -m [OVERRIDE ...]             a sweep: every combination of a=1,2,3 lists
       {PROG} -m [OVERRIDE ...] --dry-run   count a sweep's runs (and the stored ones); run none

Runs the thesis's controllers on its plants and stores every run (docs/cli.md).

options:
  -m, --multirun        run a sweep (any Hydra launcher; hydra/sweeper=batched for big ones)
  --dry-run             say how many runs there are, how many are stored, how many would run
  --config-dir DIR      add a directory of your own configs (searched before nhstab's)
  --config-name NAME    another primary config (default: {CONFIG_NAME})
  --cfg job             print the composed config and exit (--cfg hydra: Hydra's part)
  --info                Hydra's information about the config search path and defaults
  --hydra-help          Hydra's own options and flags
  --version             nhstab's version and source hash
  -h, --help            this help

config groups (group=option; [default]):
{{groups}}

Any key of the composed config is an override too (key=value; --cfg job lists them), e.g.
  {PROG} case=bs_ppr_1 fidelity=physical
  {PROG} -m controller=asmc controller.k1=0.5,1,2 ic=random_box 'ic.seed=range(20)'

keys set most (one example each):
  sim.store_trajectory=false       metrics only, no trajectory (a big sweep's store stays small)
  sim.trajectory_dtype=float32     channels stored at float32, ~half the bytes (another run id)
  store.root=DIR                   the results store (default ./results)
  sweep.id=NAME                    name a sweep (then: nhstab report --sweep NAME)
  hydra/sweeper=per_job            one Hydra job (directory) per run; a hydra/launcher picks it
  hydra/sweeper=batched            the default sweeper (runs in batches, no job directories):
    hydra.sweeper.max_batch_size=500     most runs per simulate call and store segment
    hydra.sweeper.memory_budget_mb=256   most MiB of one batch's trajectories
    hydra.sweeper.workers=2              local worker processes
    hydra.sweeper.executor=submitit      batches as SLURM jobs (hydra.sweeper.submitit.*)

exit codes: 0 every run stored, 1 a run failed or is missing, 2 bad input, 130 interrupted."""


def _help() -> int:
    """``nhstab-run --help``: nhstab's options and the config groups a user picks from."""
    from hydra.core.object_type import ObjectType

    from .schema import SCHEMA_OPTIONS, TUNE_PRESETS

    lines = []
    with hydra_context():
        loader = GlobalHydra.instance().config_loader()
        choices = compose_job([]).hydra.runtime.choices

        def options(group: str) -> str:
            return ", ".join(
                f"[{n}]" if n == choices.get(group) else n
                for n in loader.get_group_options(group, results_filter=ObjectType.CONFIG)
                if (group, n) not in SCHEMA_OPTIONS)

        for group in loader.list_groups(""):
            if group == "gains":
                lines.append("  gains: picked from case and controller (gains/<case>_<law>.yaml)")
            elif group not in ("hydra", TUNE_PRESETS):
                lines.append(f"  {group}: {options(group)}")
        lines += [f"  {g} (with -m): {options(g)}" for g in ("hydra/sweeper", "hydra/launcher")]
    say(_USAGE.format(groups="\n".join(lines)))
    return 0


def _single_dry_run(overrides: list[str], config_name: str) -> int:
    try:
        with hydra_context():
            cfg = compose_job(overrides, config_name)
        experiment, meta = experiment_from_config(cfg)
        prepared = prepare(experiment)
        store = open_store(meta["store"])
    except COMPOSE_ERRORS as exc:
        return bad_input(describe_error(exc))
    status = store.stored_status([prepared.run_id]).get(prepared.run_id)
    runs = 0 if status in FINAL_STATUSES and not meta["store"]["rerun"] else 1
    say(f"1 run ({prepared.run_id}): {'stored as ' + status if status else 'not stored'};"
        f" {runs} would run (dry run: nothing was run)")
    return 0


def _hydra_run(argv: list[str], overrides: list[str], config_name: str,
               config_dir: str | None) -> int:
    """One run through Hydra's own ``Hydra.run``, composing the config once (``@hydra.main``
    composes it twice and reports a bad config with exit code 1; here it is one line and exit
    code 2, :func:`runner._hydra.run_once`); a run that sets ``hydra.mode`` takes
    ``@hydra.main``'s own path."""
    if _has_key(overrides, "hydra.mode") is not None:
        return _hydra(argv)
    if config_dir is not None and not os.path.isdir(config_dir):
        return bad_input(f"--config-dir {config_dir}: no such directory "
                         f"({os.path.abspath(config_dir)})")
    try:
        with _argv(argv):
            _hydra_private.run_once(hydra_app.__wrapped__, config_name, overrides, config_dir)
    except COMPOSE_ERRORS + (ValueError,) as exc:
        return bad_input(_unknown_key(exc, overrides, config_name) or describe_error(exc))
    except OSError as exc:  # e.g. Hydra cannot create the run's output directory
        say(error_line(PROG, str(exc)), err=True)
        return 1
    return 0


def _unknown_key(exc: BaseException, overrides: list[str], config_name: str) -> str | None:
    """``controller.kk1: unknown key (known: k1, ...)`` for Hydra's "Could not override
    'controller.kk1'. To append to your config use +controller.kk1=2", whose advice leads
    into a second error (nhstab's schema refuses the key); None for any other error."""
    m = re.search(r"Could not override '([\w.]+)'\.\s+To append to your config use", str(exc))
    if m is None:
        return None
    key = m.group(1)
    parent, _, name = key.rpartition(".")
    mine = [o.split("=", 1)[0].lstrip("+~") == key for o in overrides]
    rest = [o for o, bad in zip(overrides, mine, strict=True) if not bad]
    try:
        with hydra_context():
            node = OmegaConf.select(compose_job(rest, config_name), parent) if parent else None
    except Exception:  # noqa: BLE001 - the hint is a courtesy: without it, Hydra's message
        return None
    if not isinstance(node, DictConfig):
        return None
    known = ", ".join(k for k in node if not str(k).startswith("_"))
    given = next((o for o, bad in zip(overrides, mine, strict=True) if bad), key)
    return f"{given}: {parent} has no key {name!r} (known: {known})"


def _multirun(argv: list[str], overrides: list[str], config_name: str, dry_run: bool) -> int:
    t0 = time.perf_counter()
    if _has_key(overrides, "hydra/launcher") not in (None, "basic") \
            and _has_key(overrides, "hydra/sweeper") is None:
        # a Hydra launcher launches Hydra jobs: the per-job sweeper's (the default batched
        # sweeper dispatches its own batches, hydra.sweeper.executor; docs/cli.md)
        argv, overrides = [*argv, PER_JOB], [*overrides, PER_JOB]
    with hydra_context():  # one context: the first job is composed once for everything here
        expander = Expander(GlobalHydra.instance().config_loader(),
                            lambda ov: compose_job(ov, config_name))
        try:
            first = expander.first_config(overrides)
            store = open_store(first.store)
        except COMPOSE_ERRORS as exc:
            return bad_input(_unknown_key(exc, overrides, config_name) or describe_error(exc))
        if problem := _launcher_problem(first):
            return bad_input(problem)
        sweep_id = _has_key(overrides, "sweep.id") or first.sweep.id or new_sweep_id()
        sweep_dir = str(first.hydra.sweep.dir)
        per_job = _per_job_sweeper(first)
        if not per_job and _has_key(overrides, "hydra.mode") is None:
            return _batched(argv, overrides, config_name, first, expander, store, sweep_id,
                            dry_run, t0)
        if per_job:
            try:
                plan = plan_sweep(expander.expand(overrides)[0], sweep_id, dry_run=dry_run,
                                  t0=t0)
            except COMPOSE_ERRORS as exc:
                return bad_input(describe_error(exc))
    extra = [] if _has_key(overrides, "sweep.id") else [f"sweep.id={quote_value(sweep_id)}"]
    if _has_key(overrides, "hydra.sweep.dir") is None:
        extra.append(f"hydra.sweep.dir={quote_value(sweep_dir)}")
    if not per_job:  # another sweeper, or hydra.mode set: Hydra's own path
        try:
            code = _hydra(argv + extra + (["sweep.dry_run=true"] if dry_run else []))
        except KeyboardInterrupt:
            return _interrupted(store, sweep_id, None, None)
        if dry_run or code == 2:  # 2: the sweeper refused bad input and said why
            return code
        return _finish(store, sweep_id, first, None, code)
    plan.announce()
    if dry_run:
        return 0
    store, ids = plan.store, plan.distinct
    choices = first.hydra.runtime.choices
    meta = {"command": " ".join([PROG, *argv]), "overrides": list(overrides),
            "n_jobs": len(plan.run_ids), "launcher": str(choices.get("hydra/launcher")),
            "sweeper": str(choices.get("hydra/sweeper")), "hydra_sweep_dir": sweep_dir}
    plan.write_manifest(meta)
    code = 0
    if plan.todo:
        # the per-job sweeper launches only the jobs left; with another launcher the jobs run
        # in other processes: Ctrl-C may stop this one anywhere (it only waits)
        other = meta["launcher"] != "basic"
        try:
            with _progress(store, sweep_id, len(plan.todo)), left_to_launch(plan), \
                    interruptible() if other else contextlib.nullcontext():
                code = _hydra(argv + extra)
        except KeyboardInterrupt:
            return _interrupted(store, sweep_id, ids, meta)
    return _finish(store, sweep_id, first, ids, code,
                   skipped_before=set(plan.skipped), meta=meta)


def _batched(argv: list[str], overrides: list[str], config_name: str, first: DictConfig,
             expander: Expander, store: Store, sweep_id: str, dry_run: bool, t0: float) -> int:
    """``hydra/sweeper=batched`` in this process: what Hydra's ``multirun`` does for a sweeper
    (logging, callbacks, the sweeper through Hydra's plugin API), with the first job composed
    once where Hydra's own path composes it three more times; then the summary."""
    from hydra.core.plugins import Plugins
    from hydra.core.utils import configure_log
    from hydra.types import HydraContext

    configure_log(first.hydra.hydra_logging, first.hydra.verbose)
    callbacks = _hydra_private.callbacks(first)
    try:
        callbacks.on_multirun_start(config=first, config_name=config_name)
        sweeper = Plugins.instance().instantiate_sweeper(
            config=first, task_function=hydra_app.__wrapped__,
            hydra_context=HydraContext(config_loader=GlobalHydra.instance().config_loader(),
                                       callbacks=callbacks))
        sweeper.plan_and_run(overrides, expander=expander, sweep_id=sweep_id,
                             dry_run=dry_run, t0=t0,
                             command=" ".join([PROG, *argv]))
        callbacks.on_multirun_end(config=first, config_name=config_name)
    except COMPOSE_ERRORS as exc:
        return bad_input(describe_error(exc))
    except SystemExit as exc:  # the sweeper refused bad input and said why
        return exc.code if isinstance(exc.code, int) else 1
    except KeyboardInterrupt:
        return _interrupted(store, sweep_id, None, None)
    if dry_run or first.sweep.dry_run:
        return 0
    return _finish(store, sweep_id, first, None, 0)


class ConsoleHandler(logging.StreamHandler):
    """The console handler of ``nhstab-run``'s logging (conf/config.yaml). While a progress bar
    is on the terminal a line goes through ``tqdm.write`` (never glued onto the bar); a
    sweep's per-job lines (``nhstab.job``, Hydra's launcher's "#N : overrides") show only at
    DEBUG (``hydra.verbose=nhstab.job``); the job's log file keeps them."""

    def filter(self, record: logging.LogRecord) -> bool:
        per_job = record.name == JOB_LOGGER or (
            record.name in _hydra_private.LAUNCHER_LOGGERS
            and record.getMessage().lstrip().startswith("#"))
        if (per_job and record.levelno <= logging.INFO
                and not logging.getLogger(JOB_LOGGER).isEnabledFor(logging.DEBUG)):
            return False
        return bool(super().filter(record))

    def emit(self, record: logging.LogRecord) -> None:
        if not _BAR_SHOWN.is_set():
            super().emit(record)
            return
        try:
            from tqdm import tqdm

            tqdm.write(self.format(record), file=self.stream)
            self.flush()
        except Exception:  # noqa: BLE001 - logging's own convention
            self.handleError(record)


#: set while a progress bar is on the terminal (read by :class:`ConsoleHandler`)
_BAR_SHOWN = threading.Event()


@contextlib.contextmanager
def _progress(store: Store, sweep_id: str, total: int):
    """A tqdm bar (rate, ETA) fed by polling the store for this sweep's records, so it works
    for every launcher, including workers on other machines. Only on a terminal."""
    if not sys.stderr.isatty():
        yield
        return
    from tqdm import tqdm

    bar = tqdm(total=total, unit="run", desc="sweep", dynamic_ncols=True, file=sys.stderr)
    stop = threading.Event()

    def update() -> None:
        """Move the bar to the sweep's stored runs (a store error leaves it where it is: a
        progress bar must never break a sweep)."""
        with contextlib.suppress(Exception):
            df = store.query("SELECT count(DISTINCT run_id) AS n FROM runs WHERE sweep_id = ?",
                             [sweep_id])
            bar.update(max(0, min(int(df["n"].iloc[0]), total) - bar.n))

    def poll() -> None:
        interval = 0.5
        while not stop.wait(interval):
            t0 = time.time()
            update()
            interval = max(0.5, 5 * (time.time() - t0))

    thread = threading.Thread(target=poll, daemon=True)
    _BAR_SHOWN.set()
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=5)
        update()
        _BAR_SHOWN.clear()
        bar.close()


if __name__ == "__main__":  # pragma: no cover
    main()
