"""Run experiments and write them to the store: the one execution path of every sweeper.

:func:`run_experiments` groups plain experiment dicts into batches that :func:`nhstab.simulate`
runs together and returns one record per experiment and the trajectories; it never raises for
a bad experiment (one that fails to build or whose batch raises becomes a ``failed`` record).
:func:`run_and_store` adds the store: it skips runs stored with a final status unless
``rerun``, claims the rest (exactly once under concurrent sweeps) and writes each batch as one
segment inside its claim. The record columns: docs/cli.md, "The runs columns".
"""

from __future__ import annotations

import functools
import json
import math
import os
import platform
import time
import traceback as _tb
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from importlib import metadata
from typing import TYPE_CHECKING, Any

import numpy as np

import nhstab
from nhstab.store import Store, hostname
from nhstab.store.query import physical_memory

from ._records import _chunk, _failed_record, _identify_all, _ok_records, _parse_all, _timed
from .columns import RecordColumns
from .entry import sigterm_as_interrupt
from .experiment import (
    Experiment,
    Prepared,
    prepare_many,
    run_kwargs,
)
from .interrupts import Interrupted, interruptible
from .messages import say
from .schema import CaseConfig, ConfigError

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "RunOutput", "StoreOutcome", "run_experiments", "run_and_store", "provenance",
    "metadata_columns", "DEFAULT_MEMORY_BUDGET_MB", "memory_budget", "run_memory_limit",
]

_PACKAGES = ("numpy", "scipy", "numba", "pandas", "pyarrow", "duckdb", "hydra-core",
             "omegaconf")


@functools.lru_cache(maxsize=1)
def _versions() -> str:
    out = {"python": platform.python_version(), "nhstab": nhstab.__version__}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:  # a vendored or renamed copy: unknown, not fatal
            out[name] = None
    return json.dumps(out, sort_keys=True)


def provenance() -> dict:
    """Provenance columns shared by every record of this process (never in the id):
    ``nhstab_version``, ``source_hash``, ``git_sha`` and ``git_dirty`` (null for an installed
    copy), ``versions`` (JSON: python and key packages), ``host``, ``pid``."""
    sha, dirty = nhstab.git_revision()
    return {
        "nhstab_version": nhstab.__version__, "source_hash": nhstab.source_hash(),
        "git_sha": sha, "git_dirty": dirty, "versions": _versions(),
        "host": hostname(), "pid": os.getpid(),  # the store's name for it (NHSTAB_HOST)
    }


def metadata_columns(meta: Mapping | None) -> dict:
    """Record columns from an experiment's metadata: ``case`` (a dict of
    :class:`runner.schema.CaseConfig`'s fields, or just its name), ``disturbance`` (the preset's
    label) and ``overrides`` (the command-line overrides)."""
    meta = dict(meta or {})
    case = meta.get("case")
    if not isinstance(case, Mapping):
        case = {"name": case}
    overrides = meta.get("overrides")
    return {**{"case" if f.name == "name" else f.name: case.get(f.name)
               for f in fields(CaseConfig)},
            "disturbance": meta.get("disturbance"),
            "overrides": None if overrides is None else json.dumps(list(overrides))}


def _metas(metas: Sequence[Mapping | None] | None, n: int) -> list:
    """Each of ``n`` experiments' metadata (None: none)."""
    metas = list(metas) if metas is not None else [None] * n
    if len(metas) != n:
        raise ValueError(f"metas: {len(metas)} entries for {n} experiments")
    return metas


@dataclass
class RunOutput:
    """What :func:`run_experiments` returns: one record per experiment, in input order, and
    the trajectories (``run_id`` + ``SimulationResult.to_frame`` columns; None if no run kept
    rows)."""

    records: list[dict]
    trajectories: pd.DataFrame | None


def _simulate(batch: list[Prepared]) -> tuple[float, nhstab.SimulationResult, float]:
    """``(start, result, end)`` of simulating a batch (wall-clock seconds since the epoch)."""
    t0 = time.time()
    result = nhstab.simulate(
        [p.model for p in batch], [p.controller for p in batch],
        np.stack([p.x0 for p in batch]), disturbance=[p.disturbance for p in batch],
        **run_kwargs(batch), **batch[0].sim_kwargs,
    )
    return t0, result, time.time()


def _run_parts(batch: list[Prepared], cols: RecordColumns | None = None, started=None
               ) -> Iterator[tuple[list[dict], Any]]:
    """Simulate one compatible batch; yield ``(records, trajectory chunk or None)`` as each
    part is done. A batch that raises is retried in parts, each yielded as soon as it is done:
    in halves after a MemoryError, else run by run, so that only the run that raises is
    recorded failed. ``started``: this batch's :func:`_simulate`, running."""
    t0 = time.time()  # the failed records' start, should the batch raise
    try:
        t0, result, t1 = _simulate(batch) if started is None else started.result()
    except Exception as exc:  # noqa: BLE001 - isolate the failing run(s) below
        if len(batch) == 1:
            p = batch[0]
            yield _timed([_failed_record(p.run_id, p.experiment, exc, _tb.format_exc(), p.ic)],
                         t0, time.time(), 1), None
            return
        if isinstance(exc, MemoryError):
            half = (len(batch) + 1) // 2
            say(f"a batch of {len(batch)} runs ran out of memory: running it in batches of "
                f"{half} (hydra.sweeper.memory_budget_mb sets the batch memory)", err=True)
            parts = [batch[:half], batch[half:]]
        else:
            parts = [[p] for p in batch]
        for part in parts:
            yield from _run_parts(part, cols)
        return
    records = _timed(_ok_records(batch, result, cols), t0, t1, len(batch))
    chunk = _chunk(batch, result)
    del result  # the chunk holds the rows now: the kernel's array can go before the write
    yield records, chunk


def compile_kernels(prepared: Iterable[Prepared]) -> None:
    """Compile the kernels these runs need that are not cached yet, saying so on stderr (a
    first start on a machine compiles; issue 9); a law whose kernel does not compile is a
    ConfigError naming it, before any run is stored."""
    from nhstab.kernels import KernelError, features_for
    from nhstab.kernels import compile_kernels as _compile

    def spec(p: Prepared) -> tuple:
        kw = p.sim_kwargs
        return (type(p.controller), type(p.model.plant),
                features_for(kw["method"], kw["control"], kw["noise_std"], p.controller))

    try:
        _compile((spec(p) for p in prepared), progress=functools.partial(say, err=True))
    except KernelError as exc:
        raise ConfigError(str(exc)) from None


def _prepare_all(experiments: Sequence[Any], ids: Sequence[str] | None = None
                 ) -> list[Prepared | dict]:
    """Prepared experiments, or the failed record of each one that cannot be built, their
    kernels compiled. ``ids``: each experiment's run id, when known already."""
    out: list[Prepared | dict] = []
    if ids is None:
        experiments = _parse_all(experiments)
        ids = _identify_all(experiments)
    plain = [i for i, exp in enumerate(experiments) if not isinstance(exp, Prepared)]
    t0 = time.time()
    # shared sections built once, each run identified once (runner/experiment.py)
    built = iter(prepare_many([experiments[i] for i in plain], [ids[i] for i in plain]))
    for exp, rid in zip(experiments, ids, strict=True):
        item = exp if isinstance(exp, Prepared) else next(built)
        if isinstance(item, Prepared):
            out.append(item)
        else:  # a ConfigError, or a bug in building (which must not stop a sweep)
            tb = None if isinstance(item, ConfigError) else "".join(_tb.format_exception(item))
            out.append(_timed([_failed_record(rid, exp, item, tb)], t0, t0, 1)[0])
    compile_kernels(it for it in out if isinstance(it, Prepared))
    return out


#: default memory budget of one batch's trajectories (MiB; at most 1/8 of the machine's RAM)
DEFAULT_MEMORY_BUDGET_MB = 512.0


def memory_budget(mb: float | None = None) -> int:
    """The memory budget of a batch's trajectories (``hydra.sweeper.memory_budget_mb``) in
    bytes: ``mb`` MiB, or the default (:data:`DEFAULT_MEMORY_BUDGET_MB`, at most an eighth of
    the physical memory)."""
    if mb is not None:
        if not (isinstance(mb, int | float) and math.isfinite(mb) and mb > 0):
            raise ConfigError(f"hydra.sweeper.memory_budget_mb = {mb!r}: expected a number of "
                              "MiB > 0 (or null for the default)")
        return int(mb * 2**20)
    budget = int(DEFAULT_MEMORY_BUDGET_MB * 2**20)
    ram = physical_memory()
    return budget if ram is None else min(budget, ram // 8)


def run_memory_limit(budget: int) -> int:
    """The most bytes one run's trajectory may take: the batch budget, or a quarter of the
    physical memory if that is more (a batch splits down to one run; a run is not split)."""
    ram = physical_memory()
    return budget if ram is None else max(budget, ram // 4)


def _run_bytes(p: Prepared) -> int:
    """The bytes of one run's trajectory in batches like ``p`` (0: it stores none)."""
    if not p.sim_kwargs["store_trajectory"]:
        return 0
    from nhstab.trajectories import output_shape, trajectory_bytes

    kw = p.sim_kwargs
    rows, channels = output_shape(p.model, p.controller, horizon=kw["horizon"], dt=kw["dt"],
                                  output_dt=kw["output_dt"])
    return trajectory_bytes(1, rows, channels)


def _groups(items: list[Prepared | dict], max_batch: int, budget: int) -> list[list[int]]:
    """Indices of failed records (one group), then of compatible batches of at most
    ``max_batch`` runs whose trajectories fit in ``budget`` bytes (a split said on stderr).
    Each run whose trajectory alone exceeds :func:`run_memory_limit` is replaced by its failed
    record naming the keys that size it first, before anything is allocated."""
    limit = run_memory_limit(budget)
    by_key: dict[tuple, list[int]] = {}
    for i, it in enumerate(items):
        if isinstance(it, Prepared):
            by_key.setdefault(it.batch_key, []).append(i)
    batches = []
    split = [0, 0, 0, 0, 0]  # runs, bytes, requested batch, batches, runs per batch
    for idx in by_key.values():
        per_run = _run_bytes(items[idx[0]])
        if per_run > limit:  # the batch key holds the sim settings that size a run
            kw = items[idx[0]].sim_kwargs
            why = (f"sim.horizon = {kw['horizon']!r}, sim.dt = {kw['dt']!r}, sim.output_dt = "
                   f"{kw['output_dt']!r}: one run's trajectory needs {per_run / 2**20:,.0f} MiB, "
                   f"more than a run may take ({limit / 2**20:,.0f} MiB: a quarter of the memory"
                   ", or hydra.sweeper.memory_budget_mb); raise sim.output_dt, shorten "
                   "sim.horizon or set sim.store_trajectory=false")
            for i in idx:
                p = items[i]
                items[i] = _failed_record(p.run_id, p.experiment, ConfigError(why), None, p.ic)
            continue
        size = min(max_batch, max(1, budget // per_run)) if per_run else max_batch
        if size < min(max_batch, len(idx)):
            split = [split[0] + len(idx), split[1] + len(idx) * per_run,
                     max(split[2], min(max_batch, len(idx))),
                     split[3] + -(-len(idx) // size), max(split[4], size)]
        batches += [idx[lo:lo + size] for lo in range(0, len(idx), size)]
    if split[0]:  # one line for the whole call, however many laws and plants it batches
        say(f"{split[0]} runs need {split[1] / 2**20:.0f} MiB of trajectories in batches of "
            f"{split[2]}: run as {split[3]} batch(es) of <= {split[4]} runs to stay within the "
            f"memory budget of {budget / 2**20:.3g} MiB (hydra.sweeper.memory_budget_mb)", err=True)
    failed = [i for i, it in enumerate(items) if isinstance(it, dict)]
    return ([failed] if failed else []) + batches


def _finish(records: list[dict], metas: list, sweep_id: str | None) -> list[dict]:
    prov = provenance()
    seen: dict[int, dict] = {}  # a sweep's jobs share their metadata objects (alive in metas)
    for rec, meta in zip(records, metas, strict=True):
        if id(meta) not in seen:
            seen[id(meta)] = metadata_columns(meta)
        rec.update(seen[id(meta)])
        rec.update(prov)
        rec["sweep_id"] = sweep_id
    return records


def run_experiments(experiments: Sequence[Any], metas: Sequence[Mapping | None] | None = None,
                    *, sweep_id: str | None = None, max_batch: int = 4096,
                    memory_budget_mb: float | None = None) -> RunOutput:
    """Run experiments (plain dicts, or :class:`~runner.experiment.Prepared` objects) in
    compatible batches; never raises for a bad one.

    ``metas``: each experiment's metadata for :func:`metadata_columns`; ``sweep_id``: every
    record's ``sweep_id``; ``max_batch``: most runs in one :func:`nhstab.simulate` call;
    ``memory_budget_mb``: most MiB a batch's trajectories may take (:func:`memory_budget`;
    default 512, at most an eighth of the RAM), larger batches split. Every batch runs in this
    thread. The records come in input order; ``utc_start``, ``utc_end``, ``wall_s`` and
    ``batch_size`` are those of the simulate call a run was part of.
    """
    metas = _metas(metas, len(experiments))
    items = _prepare_all(experiments)
    budget = memory_budget(memory_budget_mb)
    groups = _groups(items, max_batch, budget)  # may refuse a run
    slots = iter([i for idx in groups for i in idx])  # the order the parts' records come in
    records: list[dict | None] = [None] * len(items)
    tables = []

    def keep(recs: list[dict], chunk) -> None:
        for rec in recs:
            records[next(slots)] = rec
        if chunk is not None:
            tables.append(chunk.plain())

    _run_groups(items, groups, budget, None, keep, threaded=False)
    traj = None
    if tables:
        import pyarrow as pa

        traj = pa.concat_tables(tables, promote_options="permissive").to_pandas()
    return RunOutput(_finish(records, metas, sweep_id), traj)


@dataclass
class StoreOutcome:
    """What :func:`run_and_store` did with each requested run id.

    ``ran`` maps run id -> status of the record this call wrote; ``stored`` maps run id ->
    status of the final record found already stored (skipped); ``busy`` lists ids another
    live process was running (skipped); ``records`` are the records written.
    """

    run_ids: list[str]
    ran: dict[str, str] = field(default_factory=dict)
    stored: dict[str, str] = field(default_factory=dict)
    busy: list[str] = field(default_factory=list)
    records: list[dict] = field(default_factory=list)


def run_and_store(store: Store | str | os.PathLike, experiments: Sequence[Any],
                  metas: Sequence[Mapping | None] | None = None, *, sweep_id: str | None = None,
                  rerun: bool = False, max_batch: int = 4096,
                  memory_budget_mb: float | None = None,
                  identified: tuple[Sequence[str], dict] | None = None,
                  progress: Callable[[int], Any] | None = None) -> StoreOutcome:
    """Run the experiments not yet stored and write them to ``store`` (a Store or its root),
    exactly once; equal run ids run once, and ``failed`` runs are retried.

    The other arguments are :func:`run_experiments`'s, and ``rerun`` (``store.rerun=true``:
    run even runs stored with a final status), ``identified`` (``(run ids, memo)`` of exactly
    these :class:`Experiment` objects from the planner, :attr:`runner.sweep.Plan.ids_memo`,
    so they are not identified again), ``progress`` (called with each written part's number
    of runs). Each part's segment is written while its runs are claimed, so a concurrent
    sweep skips them (``busy``) or finds them stored, and a killed process leaves no partial
    segment, only a stale claim the next sweep takes over.
    """
    if not isinstance(store, Store):
        store = Store(store)
    budget = memory_budget(memory_budget_mb)
    metas = _metas(metas, len(experiments))
    trusted = (identified is not None and len(identified[0]) == len(experiments)
               and all(type(e) is Experiment for e in experiments))
    experiments = _parse_all(experiments)  # parsed once: then identified once, prepared as is
    memo = identified[1] if trusted else {}
    ids = list(identified[0]) if trusted else _identify_all(experiments, memo)
    cols = RecordColumns(memo)  # the records' columns: a shared section's made once
    outcome = StoreOutcome(run_ids=ids)
    first: dict[str, int] = {}
    for i, rid in enumerate(ids):
        first.setdefault(rid, i)
    try:  # SIGTERM: scancel, a time limit
        with interruptible(), sigterm_as_interrupt(), \
                store.claim(list(first), skip_stored=not rerun) as mine:
            outcome.stored, outcome.busy = dict(mine.stored), list(mine.busy)
            todo = [first[rid] for rid in mine]
            items = _prepare_all([experiments[i] for i in todo], [ids[i] for i in todo])
            meta_of = {ids[i]: metas[i] for i in todo}

            def write(recs: list[dict], chunk) -> None:
                """Write a part as its segment, release its claims, count it in ``outcome``."""
                recs = _finish(recs, [meta_of.get(r["run_id"]) for r in recs], sweep_id)
                unstorable = store.write_salvaging(recs, chunk, sweep_id=sweep_id)
                mine.release([r["run_id"] for r in recs])
                for rec in recs:
                    outcome.ran[rec["run_id"]] = ("failed" if rec["run_id"] in unstorable
                                                  else rec["status"])
                outcome.records += recs
                if progress is not None:
                    progress(len(recs))

            _run_groups(items, _groups(items, max_batch, budget), budget, cols, write)
    except KeyboardInterrupt:
        raise Interrupted(store, list(first)) from None
    return outcome


def _pipelined(items: list[Prepared | dict], groups: list[list[int]], budget: int) -> bool:
    """Whether to run a batch's kernel while the one before is written (:func:`_run_groups`):
    more than one batch, and two of the largest batches' trajectories within ``budget``."""
    need = [len(idx) * _run_bytes(items[idx[0]]) for idx in groups
            if isinstance(items[idx[0]], Prepared)]
    return len(need) > 1 and 2 * max(need) <= budget


def _run_groups(items: list[Prepared | dict], groups: list[list[int]], budget: int,
                cols: RecordColumns | None, write: Callable[[list[dict], Any], None], *,
                threaded: bool = True) -> None:
    """``write(records, chunk)`` of each part of ``groups`` as soon as it is done, in order:
    a group of failed records as it is, each batch as :func:`_run_parts` simulates it.

    ``threaded`` (the store's path): each batch's kernel runs in a background thread, so that
    this thread takes Ctrl-C and SIGTERM at once (not after the batch: past SLURM's SIGKILL,
    claims held); where :func:`_pipelined`, the next batch's kernel (which releases the GIL)
    runs while this thread writes the one before. At the end a batch not yet started is
    cancelled and the running one waited for, except on an interrupt: its result is dropped
    and the claims are released without waiting. Otherwise every batch runs in this thread,
    one after the other."""
    from concurrent.futures import ThreadPoolExecutor

    batches = [[items[i] for i in idx] for idx in groups]
    pipelined = _pipelined(items, groups, budget)
    pool = (ThreadPoolExecutor(max_workers=1, thread_name_prefix="nhstab-batch")
            if threaded else None)
    ahead = None  # the next batch's kernel, started while this one is written
    interrupted = False
    try:
        for k, batch in enumerate(batches):
            if isinstance(batch[0], dict):  # the failed records (the first group)
                parts = [(batch, None)]
            elif pool is None:
                parts = _run_parts(batch, cols)
            else:
                started = ahead or pool.submit(_simulate, batch)
                ahead = (pool.submit(_simulate, batches[k + 1])
                         if pipelined and k + 1 < len(batches) else None)
                parts = _run_parts(batch, cols, started)
            for recs, chunk in parts:
                write(recs, chunk)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        if pool is not None:
            pool.shutdown(wait=not interrupted, cancel_futures=True)
