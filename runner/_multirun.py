"""The pieces of ``nhstab-run -m`` around the launch (:func:`runner.app.main`): the launcher
check, and after the launch the sweep's summary, its report and the line an interrupted sweep
prints."""

from __future__ import annotations

import importlib
import os
import signal
import sys

from omegaconf import DictConfig, OmegaConf

from nhstab.store import Store

from ._job import PROG
from .compose import plain_meta
from .interrupts import report_interrupt
from .messages import say
from .sweep import finish_sweep

#: the override that makes a sweep one Hydra job per run (the default sweeper is batched)
PER_JOB = "hydra/sweeper=per_job"


def _launcher_problem(first: DictConfig) -> str | None:
    """Why the sweep's Hydra launcher cannot run it (None: it can): its class cannot be
    imported, or the batched sweeper, which does not use a Hydra launcher, would ignore it."""
    target = str(first.hydra.launcher.get("_target_", ""))
    launcher = str(first.hydra.runtime.choices.get("hydra/launcher"))
    module, _, name = target.rpartition(".")
    try:
        getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError):
        return (f"hydra/launcher={launcher}: its launcher class {target!r} cannot be imported;"
                " install its plugin or choose basic, joblib, submitit_local or submitit_slurm")
    if launcher == "basic" or _per_job_sweeper(first):
        return None
    return (f"hydra/launcher={launcher}: the batched sweeper dispatches its own batches "
            "(hydra.sweeper.executor=local|submitit) and does not use a Hydra launcher; add "
            f"{PER_JOB} to launch one Hydra job per run through it")


def _per_job_sweeper(first: DictConfig) -> bool:
    """Whether the sweeper launches one Hydra job per run (then nhstab-run plans the sweep);
    the batched sweeper plans it itself, with the same planner."""
    return str(first.hydra.sweeper.get("_target_", "")).endswith(("BasicSweeper",
                                                                  "PerJobSweeper"))


def _manifest(store: Store, sweep_id: str) -> tuple[list[str] | None, dict | None]:
    """The run ids and metadata of the manifest the sweeper wrote (None: it wrote none)."""
    try:
        return store.sweep_run_ids(sweep_id), store.sweep_meta(sweep_id)
    except KeyError:
        return None, None


def _interrupted(store: Store, sweep_id: str, ids: list[str] | None, meta: dict | None) -> int:
    """Ctrl-C during a sweep: mark its manifest ``interrupted``, say what is stored, 130."""
    saved = signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut this
    try:
        if ids is None:  # the sweeper wrote the manifest (or was stopped before it did)
            ids, meta = _manifest(store, sweep_id)
        if ids is not None:
            store.write_sweep_manifest(sweep_id, ids, plain_meta(dict(meta or {},
                                                                      state="interrupted")))
    finally:
        signal.signal(signal.SIGINT, saved)
    return report_interrupt(PROG, store, ids, f" of sweep {sweep_id}")


def _finish(store: Store, sweep_id: str, first: DictConfig, ids: list[str] | None,
            hydra_code: int, *, skipped_before=frozenset(), meta: dict | None = None) -> int:
    """:func:`runner.sweep.finish_sweep`, then the sweep's report if ``report.enabled``;
    ``ids is None``: the sweeper wrote the manifest (read it)."""
    if ids is None:
        ids, meta = _manifest(store, sweep_id)
        if ids is None:
            say(f"{PROG}: the sweeper wrote no manifest for sweep {sweep_id}", err=True)
            return hydra_code or 1
    code = finish_sweep(store, sweep_id, ids, meta, hydra_code, first.store.get("wait_timeout"),
                        skipped_before=skipped_before, prog=PROG)
    if not first.report.enabled:
        return code
    import reports  # the reports layer, only when a report is asked for

    status = store.stored_status(ids)
    try:
        path = reports.build_report(
            store, [r for r in ids if r in status], title=f"Sweep {sweep_id}",
            command=" ".join([PROG, *sys.argv[1:]]),
            out_path=first.report.output or os.path.join(str(first.hydra.sweep.dir), "report.html"),
            sweep_id=sweep_id, options=OmegaConf.to_container(first.report.options, resolve=True))
    except ValueError as exc:
        say(f"{PROG}: report not written: {exc}", err=True)
        return max(code, 1)
    say(f"report: {path}")
    return code
