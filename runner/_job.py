"""One job of ``nhstab-run`` (the body of its task function, :func:`runner.app.hydra_app`),
and what the command's modules share: its program name, logger and last single run's code."""

from __future__ import annotations

import contextlib
import itertools
import logging
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from .compose import COMPOSE_ERRORS, bad_input, describe_error, experiment_from_config
from .execute import run_and_store
from .experiment import prepare
from .interrupts import check_interrupt
from .messages import error_line, fidelity_note, say
from .stores import open_store

log = logging.getLogger("nhstab")
#: the logger of the one line each job of a sweep logs (see :class:`runner.app.ConsoleHandler`)
JOB_LOGGER = "nhstab.job"

PROG = "nhstab-run"
#: outcome of the last single (non -m) run in this process, read by :func:`runner.app.main`
_LAST: dict[str, Any] = {}


def run_job(cfg: DictConfig) -> dict:
    """Run one composed job into the store; return ``{run_id, status, action}``, never raise.
    In a sweep (``-m``) a problem is a ``failed`` record, or logged if the store cannot be
    written (:func:`runner.app.main` then exits 1); a single run's bad input is printed and
    nothing is stored (exit code 2)."""
    multirun = HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN
    check_interrupt()  # Ctrl-C while Hydra composed this job: stop before it runs
    try:
        try:
            experiment, meta = experiment_from_config(cfg)
            if not multirun:  # in a sweep a bad experiment becomes a failed record instead
                experiment = prepare(experiment)  # built once: run_and_store takes it as is
            store = open_store(meta["store"])
        except COMPOSE_ERRORS as exc:
            if multirun:
                raise
            _LAST.update(code=bad_input(describe_error(exc)))
            _remove_run_dir(HydraConfig.get())
            return {"run_id": None, "status": None, "action": "bad_input"}
        outcome = run_and_store(store, [experiment], [meta],
                                sweep_id=meta["sweep"]["id"] if multirun else None,
                                rerun=bool(meta["store"]["rerun"]))
        rid = outcome.run_ids[0]
        action = "ran" if rid in outcome.ran else "skipped" if rid in outcome.stored else "busy"
        status = outcome.ran.get(rid, outcome.stored.get(rid))
        rec = next((r for r in outcome.records if r["run_id"] == rid), None)
        if multirun:
            logging.getLogger(JOB_LOGGER).info("run %s: %s%s", rid, action,
                                               f" ({status})" if status else "")
        else:
            _report_single(rid, action, status, rec, meta["store"]["root"])
            _LAST.update(code=1 if status in (None, "failed") else 0)
        return {"run_id": rid, "status": status, "action": action}
    except Exception as exc:  # noqa: BLE001 - a job must never raise (see run_job)
        log.error("job failed outside any run: %s: %s", type(exc).__name__, exc)
        if not multirun:
            say(error_line(PROG, f"{type(exc).__name__}: {exc}"), err=True)
            _LAST.update(code=1)
        return {"run_id": None, "status": None, "action": "error", "message": str(exc)}


def _remove_run_dir(hydra_cfg) -> None:
    """Remove the output directory Hydra made for a single run that is refused as bad input:
    the files Hydra wrote there (``.hydra/``, the job's log), the directory, and its parents
    that are left empty below the working directory (``outputs/<date>/``, ``outputs/``).
    Anything else in them (another run's files) is left alone."""
    out = Path(hydra_cfg.runtime.output_dir)
    cwd = Path(hydra_cfg.runtime.cwd).resolve()  # where nhstab-run started (hydra.job.chdir)
    dirs = [out, *itertools.takewhile(lambda d: cwd in d.resolve().parents, out.parents)]
    if (out / ".hydra").is_dir():
        dirs.insert(0, out / ".hydra")
    with contextlib.suppress(OSError):  # something else is in there: it and its parents stay
        for name in (".hydra/config.yaml", ".hydra/hydra.yaml", ".hydra/overrides.yaml",
                     f"{hydra_cfg.job.name}.log"):  # what Hydra wrote before the task ran
            (out / name).unlink(missing_ok=True)
        for d in dirs:  # innermost first, up to the first one that is not left empty
            d.rmdir()


def _report_single(rid: str, action: str, status: str | None, rec: dict | None,
                   root: str) -> None:
    if action == "skipped":
        say(f"run {rid}: already stored ({status}) in {root}; skipped "
            "(store.rerun=true runs it again)")
    elif action == "busy":
        say(f"run {rid}: being run by another process right now; skipped")
    elif status == "failed":
        say(f"run {rid}: failed: {rec['message'] if rec else ''}", err=True)
    elif status == "rejected":  # a random draw whose plant is invalid: a result, not an error
        say(f"run {rid}: rejected ({rec['message'] if rec else ''}); stored in {root}")
    else:
        settle = rec.get("settling_s") if rec else None
        extra = (f"settling_s = {settle:.4g} s" if settle is not None and settle != float("inf")
                 else "not settled")
        at = fidelity_note([rec.get("fidelity") if rec else None])  # "settled" needs it
        say(f"run {rid}: {status}{at} ({extra}); stored in {root}")
