"""Sweep planning: the one place where a ``-m`` sweep's jobs (:mod:`runner.expand`) are
identified, deduplicated against the store, recorded in its manifest and summed up, for both
``-m`` paths: ``nhstab-run -m`` with any Hydra launcher and ``hydra/sweeper=batched``
(docs/architecture.md, "Sweeps").
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import secrets
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field

from nhstab.store import FINAL_STATUSES, STATUSES, QueryError, Store, run_ids
from nhstab.vocabulary import REJECTED

from .experiment import Experiment, normalize_many
from .messages import fidelity_note, say
from .schema import ConfigError
from .stores import open_store

__all__ = ["new_sweep_id", "Job", "Plan", "plan_sweep", "sweep_summary", "left_to_launch",
           "jobs_left", "wait_for_busy", "finish_sweep", "remove_leftovers", "SUMMARY_KEYS"]

#: the counts of a sweep's summary: every record status, then the runs it did not run itself
SUMMARY_KEYS = (*STATUSES, "skipped", "missing")


def new_sweep_id() -> str:
    """A new sweep id: UTC time to the second and 6 random hex digits,
    ``20261216T093500Z-1a2b3c`` (sortable by start, unique across concurrent sweeps)."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ") + "-" + secrets.token_hex(3)


@dataclass
class Job:
    """One job of a sweep: its plain experiment and metadata (:mod:`runner.compose`) and its
    override strings, in the basic sweeper's form ``key=value``."""

    experiment: dict
    meta: dict
    overrides: list[str]


@dataclass
class Plan:
    """A sweep identified against its store: every job's run id, the distinct runs, those
    already stored (skipped) and those to run."""

    sweep_id: str
    store: Store
    run_ids: list[str]
    distinct: list[str]
    skipped: list[str]
    retried: list[str]
    todo: list[str]
    seconds: float = 0.0
    dry_run: bool = False
    #: each job's experiment as identified (:func:`runner.experiment.normalize_many`)
    experiments: list[dict] = field(default_factory=list, repr=False)
    #: the :func:`nhstab.store.run_ids` memo of :attr:`experiments`, which run_and_store in
    #: this process takes with the ids (``identified``) instead of identifying them again
    ids_memo: dict = field(default_factory=dict, repr=False)
    #: ``store.warn_trajectory_bytes`` (checked): :meth:`announce` warns past it
    warn_trajectory_bytes: float | None = None

    def count_line(self) -> str:
        """The line a sweep starts with."""
        dup = len(self.run_ids) - len(self.distinct)
        return (f"sweep {self.sweep_id}: {len(self.run_ids)} job(s), {len(self.distinct)} "
                "distinct run(s)" + (f" ({dup} job(s) repeat another's experiment)" if dup else "")
                + f"; {len(self.skipped)} already stored (skipped), {len(self.todo)} to run"
                + (f" ({len(self.retried)} failed before, retried)" if self.retried else "")
                + (f"; store {self.store.root}" if not self.dry_run else "")
                + f" (planned in {self.seconds:.2f} s)")

    def announce(self, prog: str = "nhstab-run") -> None:
        """Print the count line, what the sweep will write as trajectories (a warning on
        stderr past ``store.warn_trajectory_bytes``), and the dry-run line or, when every run
        is stored, that there is nothing to run."""
        say(self.count_line())
        n, total = self._trajectory_bytes()
        limit = self.warn_trajectory_bytes
        if n:
            say(f"trajectories: {n} run(s) to write, at most {_size(total)} of values before "
                "compression (sim.store_trajectory=false stores metrics only; "
                "sim.trajectory_dtype=float32 halves the channels' bytes)")
        if n and limit is not None and total > limit:
            say(f"{prog}: warning: this sweep's trajectories ({_size(total)} before "
                f"compression) exceed store.warn_trajectory_bytes = {limit:g}; set "
                "sim.store_trajectory=false or sim.trajectory_dtype=float32 to write less, or "
                "raise store.warn_trajectory_bytes", err=True)
        if self.dry_run:
            say(f"dry run: nothing was run ({len(self.distinct)} runs in the sweep, "
                f"{len(self.skipped)} stored, {len(self.todo)} would run)")
        elif not self.todo:
            say("nothing to run: every run of the sweep is already stored")

    def _trajectory_bytes(self) -> tuple[int, int]:
        """``(runs, bytes)``: the runs to run that store a trajectory and their values' bytes
        before compression, each at most its full output grid
        (:func:`nhstab.trajectories.stored_bytes`; ``sim.trajectory_dtype``)."""
        from nhstab.trajectories import output_columns, output_rows, stored_bytes

        experiment = dict(zip(self.run_ids, self.experiments, strict=True))
        # each an Experiment (plan_sweep checks)
        stored = [e for e in map(experiment.get, self.todo) if e.sim["store_trajectory"]]
        return len(stored), sum(
            stored_bytes(output_rows(horizon=e.sim["horizon"], dt=e.sim["dt"],
                                     output_dt=e.sim["output_dt"]),
                         output_columns(e.plant_cls, e.controller_cls, e["fidelity"]),
                         e.trajectory_dtype) for e in stored)

    def write_manifest(self, meta: Mapping):
        """Write the sweep manifest: the distinct run ids and ``meta``, state ``running``."""
        from .compose import plain_meta  # loads Hydra: not at import

        return self.store.write_sweep_manifest(self.sweep_id, list(self.distinct),
                                               plain_meta(dict(meta, state="running")))


def _size(n: int) -> str:
    """Bytes in decimal units, three significant digits (1.23 GB)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n} bytes"


#: the indices of the jobs left to run of a per-job sweep, by its number of jobs, while
#: ``nhstab-run -m`` has Hydra run it in this process (:func:`left_to_launch`)
_JOBS_LEFT: dict[int, list[int]] = {}


@contextlib.contextmanager
def left_to_launch(plan: Plan) -> Iterator[None]:
    """Inside this block the per-job sweeper that Hydra starts in this process launches only
    the jobs of ``plan`` left to run (:func:`jobs_left`)."""
    todo = set(plan.todo)
    _JOBS_LEFT[len(plan.run_ids)] = [i for i, rid in enumerate(plan.run_ids) if rid in todo]
    try:
        yield
    finally:
        _JOBS_LEFT.clear()


def jobs_left(n_jobs: int) -> list[int]:
    """The indices of the jobs to launch of a per-job sweep of ``n_jobs`` jobs: those
    :func:`left_to_launch` recorded (a resume launches only the jobs left), or all of them when
    nothing was recorded or the count differs."""
    return list(_JOBS_LEFT.get(n_jobs, range(n_jobs)))


def plan_sweep(jobs: Sequence[Job], sweep_id: str | None = None, *, dry_run: bool = False,
               t0: float | None = None) -> Plan:
    """Identify every job, check that they share one store, and dedupe against it. A
    ConfigError names the first bad job and its overrides, or the jobs' different stores."""
    t0 = time.perf_counter() if t0 is None else t0
    normalized = normalize_many([job.experiment for job in jobs])
    for i, (job, n) in enumerate(zip(jobs, normalized, strict=True)):
        if type(n) is not Experiment:  # the first bad job, named
            why = n if isinstance(n, ConfigError) else f"experiment = {n!r}: expected a dict"
            raise ConfigError(
                f"{why} [job {i}: {' '.join(job.overrides) or 'no overrides'}]") from None
    memo: dict = {}
    ids = run_ids([n.config for n in normalized], memo)
    roots = {os.path.abspath(str(j.meta["store"]["root"])) for j in jobs}
    if len(roots) > 1:
        raise ConfigError("store.root differs between the jobs of one sweep ("
                          + ", ".join(sorted(roots)) + "); a sweep writes one store")
    store = open_store(jobs[0].meta["store"])
    warn = jobs[0].meta["store"].get("warn_trajectory_bytes")  # null or a float: the schema's
    if warn is not None and not warn >= 0:
        raise ConfigError(f"store.warn_trajectory_bytes = {warn!r}: expected a number of bytes"
                          " >= 0 (e.g. 2e9) or null (never warn)")
    distinct = list(dict.fromkeys(ids))
    rerun = {r for r, j in zip(ids, jobs, strict=True) if j.meta["store"].get("rerun")}
    before = store.stored_status(distinct)
    skipped = [r for r in distinct if before.get(r) in FINAL_STATUSES and r not in rerun]
    retried = [r for r in distinct if before.get(r) == "failed"]
    skip = set(skipped)
    todo = [r for r in distinct if r not in skip]
    return Plan(sweep_id or new_sweep_id(), store, ids, distinct, skipped, retried, todo,
                time.perf_counter() - t0, dry_run, normalized, memo, warn)


def _fidelity_note(store: Store, ids: Sequence[str]) -> str:
    """:func:`runner.messages.fidelity_note` of the sweep's stored runs."""
    try:
        rows = store.query("SELECT DISTINCT fidelity FROM runs WHERE list_contains(?, run_id)",
                           [list(ids)], rows=True)
    except QueryError:  # records written without a fidelity (not by the runner): none to name
        return ""
    return fidelity_note([f for (f,) in rows])


def wait_for_busy(store: Store, missing: list[str], timeout: float | None,
                  prog: str = "nhstab-run") -> None:
    """Wait (at most ``timeout`` s, ``store.wait_timeout``) while other live processes hold
    runs of this sweep; on time-out say whose claims and what to do."""
    from nhstab.store.claims import describe_holders

    def started(held):
        say(f"waiting for {len(held)} run(s) of this sweep that another process is running "
            f"({describe_holders(held)})" + (f"; at most {timeout:g} s (store.wait_timeout)"
                                              if timeout is not None else ""))

    _, held = store.wait_for(missing, timeout=timeout, on_wait=started)
    if held:
        hosts = sorted({str(h["host"]) for h in held.values()})
        say(f"{prog}: gave up waiting after {timeout:g} s (store.wait_timeout) for "
            f"{len(held)} run(s) claimed by other processes: {describe_holders(held)}. If "
            "those jobs are still running, re-run this sweep later to pick their runs up; if "
            "they are dead (scancel, time limit, preemption), free their claims with "
            f"`nhstab runs gc --store {store.root} --release-host "
            f"{hosts[0] if len(hosts) == 1 else 'HOST'}` and re-run", err=True)


def sweep_summary(store: Store, sweep_id: str, run_ids: Sequence[str],
                  skipped_before: set[str] | frozenset = frozenset(),
                  status: Mapping[str, str] | None = None) -> dict:
    """A sweep's ``counts`` (:data:`SUMMARY_KEYS`; ``skipped``: stored before or by another
    process), its ``failed`` runs' ``(run_id, message)`` and its ``missing`` run ids.
    ``status``: the stored status of ``run_ids``, if just read."""
    ids = list(run_ids)
    if status is None:
        status = store.stored_status(ids)
    ran = {r for (r,) in store.query("SELECT run_id FROM runs WHERE sweep_id = ?", [sweep_id],
                                     rows=True)}
    counts = dict.fromkeys(SUMMARY_KEYS, 0)
    for rid in ids:
        st = status.get(rid, "missing")
        ours = st in ("missing", "failed") or (rid in ran and rid not in skipped_before)
        counts[st if ours else "skipped"] += 1
    failed = [r for r in ids if status.get(r) == "failed"]
    messages = []
    if failed:
        df = store.load_runs(run_ids=failed[:50])
        msg = dict(zip(df["run_id"].astype(str), df["message"], strict=True))
        messages = [(r, msg.get(r)) for r in failed]
    return {"counts": counts, "failed": messages,
            "missing": [r for r in ids if r not in status]}


def remove_leftovers(store: Store, prog: str) -> None:
    """Remove killed writers' temporary entries and stale claims at the end of a command,
    saying how many; a store fault is a warning (the runs are stored), not an error."""
    try:
        removed = store.remove_leftovers()
    except OSError as exc:
        say(f"{prog}: warning: could not remove temporary leftovers ({exc}); run "
            "`nhstab runs gc` later", err=True)
        return
    if removed:
        say(f"removed {removed} temporary entr{'y' if removed == 1 else 'ies'} left by killed "
            "writers")


def finish_sweep(store: Store, sweep_id: str, ids: list[str], meta: Mapping | None,
                 hydra_code: int, wait_timeout: float | None, *,
                 skipped_before=frozenset(), prog: str = "nhstab-run") -> int:
    """The end of every sweep: wait for runs other processes hold, print the summary, rewrite
    the manifest with the counts, remove leftovers, compact. 1 when a run failed or is
    missing (or ``hydra_code`` is non-zero), else 0."""
    from .compose import plain_meta  # loads Hydra: not at import

    status = store.stored_status(ids)  # once: it reads the store
    missing = [r for r in ids if r not in status]
    if missing:
        wait_for_busy(store, missing, wait_timeout, prog)
    summary = sweep_summary(store, sweep_id, ids, set(skipped_before),
                            None if missing else status)  # else read again: runs may have come
    c = summary["counts"]
    say(f"sweep {sweep_id}: " + ", ".join(f"{c[s]} {s}" for s in STATUSES
                                            if s != REJECTED or c[s])
         + f", {c['skipped']} skipped (already stored)"
         + (f", {c['missing']} missing (not stored: a job crashed or was killed)"
            if c["missing"] else "") + (";" + note if (note := _fidelity_note(store, ids)) else ""))
    for rid, msg in summary["failed"]:
        say(f"  failed {rid}: {msg}")
    for rid in summary["missing"][:20]:
        say(f"  missing {rid}")
    meta = dict(meta or {}, state="finished", counts=c, hydra_exit_code=hydra_code)
    path = store.write_sweep_manifest(sweep_id, list(ids), plain_meta(meta))
    say(f"sweep manifest: {path}")
    remove_leftovers(store, prog)
    try:
        store.compact()
    except Exception as exc:  # noqa: BLE001 - compaction is an optimization, runs are stored
        say(f"{prog}: warning: compaction failed ({type(exc).__name__}: {exc}); run "
            "`nhstab compact` later", err=True)
    return 1 if (c["failed"] or c["missing"] or hydra_code) else 0
