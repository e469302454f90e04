"""Run experiments and write them to the store: the one execution path of every sweeper.

:func:`run_experiments` takes plain experiment dicts (docs/architecture.md), groups the valid
ones into batches that :func:`nhstab.simulate` can run together, and returns one flat record
per experiment plus the long trajectory table. It never raises for a bad experiment: an
experiment that fails to build (invalid parameters, singular chart, IC outside the chart
domain) or whose batch raises while simulating becomes a ``failed`` record carrying its message
and traceback, and the others are unaffected.

:func:`run_and_store` adds the store: it skips runs already stored with a final status
(``ok``, ``diverged``, ``left_domain``) unless ``rerun``, claims the rest (exactly once under
concurrent sweeps), and writes each batch as one segment inside its claim.

Record columns (docs/cli.md, "The runs columns"): ``run_id``, ``status``, ``message``,
``traceback``, ``config`` (the experiment as JSON), the flattened config
(:func:`runner.columns.config_columns`), every metric of :data:`nhstab.METRIC_NAMES`,
metadata (``case``, ``claimed_settling_s``, ``claimed_surface_s``, ``trivial_ic``,
``disturbance``, ``overrides``, ``sweep_id``) and provenance (:func:`provenance`).
"""

from __future__ import annotations

import functools
import json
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
from .memory import memory_budget, run_memory_limit
from .messages import say
from .schema import CaseConfig, ConfigError

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "RunOutput", "StoreOutcome", "run_experiments", "run_and_store", "provenance",
    "metadata_columns",
]

_PACKAGES = ("numpy", "scipy", "numba", "pandas", "pyarrow", "duckdb", "hydra-core",
             "omegaconf")


@functools.lru_cache(maxsize=1)
def _versions() -> str:
    out = {"python": platform.python_version(), "nhstab": nhstab.__version__}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return json.dumps(out, sort_keys=True)


def provenance() -> dict:
    """Provenance columns shared by every record of this process (metadata, never in the id).

    ``nhstab_version``, ``source_hash``, ``git_sha`` and ``git_dirty`` (of the checkout nhstab
    runs from; null for an installed copy), ``versions`` (JSON: python and key packages),
    ``host``, ``pid``.
    """
    from nhstab import git_revision

    sha, dirty = git_revision()
    return {
        "nhstab_version": nhstab.__version__, "source_hash": nhstab.source_hash(),
        "git_sha": sha, "git_dirty": dirty, "versions": _versions(),
        "host": hostname(), "pid": os.getpid(),  # the store's name for it (NHSTAB_HOST)
    }


def metadata_columns(meta: Mapping | None) -> dict:
    """Record columns from an experiment's metadata (``case``, ``disturbance``, ``overrides``).

    ``meta`` may hold ``case`` (a dict of :class:`runner.schema.CaseConfig`'s fields, or just
    the name: column ``case``, the others by their names), ``disturbance`` (the label of the
    disturbance preset) and ``overrides`` (list of command-line overrides).
    """
    meta = dict(meta or {})
    case = meta.get("case")
    if not isinstance(case, Mapping):
        case = {"name": case}
    overrides = meta.get("overrides")
    return {**{"case" if f.name == "name" else f.name: case.get(f.name)
               for f in fields(CaseConfig)},
            "disturbance": meta.get("disturbance"),
            "overrides": None if overrides is None else json.dumps(list(overrides))}


@dataclass
class RunOutput:
    """What :func:`run_experiments` returns: one record per experiment, in input order, and
    the trajectories (``run_id`` + ``SimulationResult.to_frame`` columns; None if no run kept
    rows)."""

    records: list[dict]
    trajectories: pd.DataFrame | None


def _simulate(batch: list[Prepared]) -> nhstab.SimulationResult:
    p0 = batch[0]
    return nhstab.simulate(
        [p.model for p in batch], [p.controller for p in batch],
        np.stack([p.x0 for p in batch]), disturbance=[p.disturbance for p in batch],
        **run_kwargs(batch), **p0.sim_kwargs,
    )


def _simulate_timed(batch: list[Prepared]) -> tuple[float, nhstab.SimulationResult, float]:
    """``(start, result, end)`` of :func:`_simulate` (wall-clock seconds since the epoch)."""
    t0 = time.time()
    result = _simulate(batch)
    return t0, result, time.time()


def _run_parts(batch: list[Prepared], cols: RecordColumns | None = None, started=None
               ) -> Iterator[tuple[list[dict], Any]]:
    """Simulate one compatible batch; yield ``(records, trajectory chunk or None)`` as each
    part is done. Normally the batch is one part. When the batch raises, it is retried in
    parts, each yielded (and written by the caller) as soon as it is done, so nothing holds
    every run's rows: after a MemoryError in halves, after any other exception run by run, so
    that only the run that raises is recorded failed. ``started``: the future of
    :func:`_simulate_timed` of this batch, already running (:class:`_Ahead`)."""
    t0 = time.time()  # the failed records' start, should the batch raise
    try:
        t0, result, t1 = _simulate_timed(batch) if started is None else started.result()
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
    """Compile the kernels these runs need that are not cached yet, saying so on stderr
    (a first start on a machine compiles; issue 9). A law whose kernel does not compile is a
    ConfigError naming it, raised before any run is stored."""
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
    """Prepared experiments, or the failed record of each one that cannot be built; the
    kernels the prepared ones need are compiled (if not cached) before this returns.
    ``ids``: the run id of each experiment (:func:`_identify_all`), when known already."""
    out: list[Prepared | dict] = []
    if ids is None:
        experiments = _parse_all(experiments)
        ids = _identify_all(experiments)
    plain = [i for i, exp in enumerate(experiments) if not isinstance(exp, Prepared)]
    t0 = time.time()
    # shared sections built once, each run identified once (runner/experiment.py)
    built = iter(prepare_many([experiments[i] for i in plain], [ids[i] for i in plain]))
    for exp, rid in zip(experiments, ids, strict=True):
        if isinstance(exp, Prepared):
            out.append(exp)
            continue
        item = next(built)
        if isinstance(item, Prepared):
            out.append(item)
        elif isinstance(item, ConfigError):
            out.append(_timed([_failed_record(rid, exp, item, None)], t0, t0, 1)[0])
        else:  # a bug in building must not stop a sweep
            tb = "".join(_tb.format_exception(item))
            out.append(_timed([_failed_record(rid, exp, item, tb)], t0, t0, 1)[0])
    compile_kernels(it for it in out if isinstance(it, Prepared))
    return out


def _batch_runs(p: Prepared, budget: int) -> tuple[int, int]:
    """(runs per batch within ``budget``, bytes per run) for batches like ``p``."""
    if not p.sim_kwargs["store_trajectory"]:
        return 2**62, 0
    from nhstab.trajectories import output_shape, trajectory_bytes

    kw = p.sim_kwargs
    rows, channels = output_shape(p.model, p.controller, horizon=kw["horizon"], dt=kw["dt"],
                                  output_dt=kw["output_dt"])
    per_run = trajectory_bytes(1, rows, channels)
    return max(1, budget // per_run), per_run


def _refuse_too_big(items: list[Prepared | dict], budget: int) -> None:
    """Replace each run whose trajectory alone cannot fit :func:`run_memory_limit` by its
    failed record, naming the keys that size it, before anything is allocated."""
    limit = run_memory_limit(budget)
    seen: dict[tuple, str | None] = {}
    for i, p in enumerate(items):
        if not isinstance(p, Prepared) or not p.sim_kwargs["store_trajectory"]:
            continue
        kw = p.sim_kwargs
        key = (p.batch_key, kw["horizon"], kw["dt"], kw["output_dt"])
        if key not in seen:
            per_run = _batch_runs(p, budget)[1]
            seen[key] = None if per_run <= limit else (
                f"sim.horizon = {kw['horizon']!r}, sim.dt = {kw['dt']!r}, sim.output_dt = "
                f"{kw['output_dt']!r}: one run's trajectory needs {per_run / 2**20:,.0f} MiB, "
                f"more than a run may take ({limit / 2**20:,.0f} MiB: a quarter of the memory"
                ", or hydra.sweeper.memory_budget_mb); raise sim.output_dt, shorten "
                "sim.horizon or set sim.store_trajectory=false")
        if seen[key] is not None:
            items[i] = _failed_record(p.run_id, p.experiment, ConfigError(seen[key]), None,
                                      p.ic)


def _groups(items: list[Prepared | dict], max_batch: int,
            budget: int | None = None) -> list[list[int]]:
    """Indices of failed records (one group), then of compatible batches of at most
    ``max_batch`` runs whose trajectories fit in ``budget`` bytes (:func:`memory_budget`);
    a batch that had to be split for memory is said on stderr. A run too large on its own is
    refused first (:func:`_refuse_too_big`: ``items`` then holds its failed record)."""
    budget = memory_budget() if budget is None else budget
    _refuse_too_big(items, budget)
    failed = [i for i, it in enumerate(items) if isinstance(it, dict)]
    by_key: dict[tuple, list[int]] = {}
    for i, it in enumerate(items):
        if isinstance(it, Prepared):
            by_key.setdefault(it.batch_key, []).append(i)
    out = [failed] if failed else []
    split = [0, 0, 0, 0, 0]  # runs, bytes, requested batch, batches, runs per batch
    for idx in by_key.values():
        fit, per_run = _batch_runs(items[idx[0]], budget)
        size = min(max_batch, fit)
        if size < min(max_batch, len(idx)):
            split = [split[0] + len(idx), split[1] + len(idx) * per_run,
                     max(split[2], min(max_batch, len(idx))),
                     split[3] + -(-len(idx) // size), max(split[4], size)]
        out += [idx[lo:lo + size] for lo in range(0, len(idx), size)]
    if split[0]:  # one line for the whole call, however many laws and plants it batches
        say(f"{split[0]} runs need {split[1] / 2**20:.0f} MiB of trajectories in batches of "
            f"{split[2]}: run as {split[3]} batch(es) of <= {split[4]} runs to stay within the "
            f"memory budget of {budget / 2**20:.3g} MiB (hydra.sweeper.memory_budget_mb)", err=True)
    return out


def _finish(records: list[dict], metas: list, sweep_id: str | None) -> list[dict]:
    prov = provenance()
    seen: dict[int, tuple[Any, dict]] = {}  # a sweep's jobs share their metadata objects
    for rec, meta in zip(records, metas, strict=True):
        hit = seen.get(id(meta))
        if hit is None:
            hit = seen[id(meta)] = (meta, metadata_columns(meta))
        rec.update(hit[1])
        rec.update(prov)
        rec["sweep_id"] = sweep_id
    return records


def run_experiments(experiments: Sequence[Any], metas: Sequence[Mapping | None] | None = None,
                    *, sweep_id: str | None = None, max_batch: int = 4096,
                    memory_budget_mb: float | None = None) -> RunOutput:
    """Run experiments (plain dicts) in compatible batches; never raises for a bad one.

    Parameters
    ----------
    experiments
        Plain experiment dicts (docs/architecture.md), or :class:`~runner.experiment.Prepared`
        objects already built by :func:`~runner.experiment.prepare`.
    metas
        Per-experiment metadata for :func:`metadata_columns` (``case``, ``disturbance``,
        ``overrides``), or None.
    sweep_id
        Written to every record's ``sweep_id`` column.
    max_batch
        Largest number of runs simulated in one call of :func:`nhstab.simulate`.
    memory_budget_mb
        Most MiB a batch's trajectories may take (:func:`memory_budget`; default 512, at most
        an eighth of the RAM): larger batches are split, and the split is said on stderr.

    Returns
    -------
    RunOutput
        Records in the order of ``experiments``. ``utc_start``, ``utc_end`` and ``wall_s`` are
        those of the simulate call a run was part of, ``batch_size`` the size of that call.
    """
    metas = list(metas) if metas is not None else [None] * len(experiments)
    if len(metas) != len(experiments):
        raise ValueError(f"metas: {len(metas)} entries for {len(experiments)} experiments")
    items = _prepare_all(experiments)
    groups = _groups(items, max_batch, memory_budget(memory_budget_mb))  # may refuse a run
    records: list[dict | None] = [it if isinstance(it, dict) else None for it in items]
    tables = []
    for idx in groups:
        if isinstance(items[idx[0]], dict):
            continue
        slots = iter(idx)  # parts come in batch order, each run's record in its slot
        for recs, chunk in _run_parts([items[i] for i in idx]):
            for rec in recs:
                records[next(slots)] = rec
            if chunk is not None:
                tables.append(chunk.plain())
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
    """Run the experiments not yet stored and write them to ``store`` (exactly once).

    Parameters
    ----------
    store
        A :class:`nhstab.store.Store` or its root directory.
    experiments, metas, sweep_id, max_batch, memory_budget_mb
        As :func:`run_experiments`. Experiments with equal run ids run once.
    rerun
        Run even the runs already stored with a final status (``store.rerun=true``).
    identified
        ``(run ids, memo)`` of exactly these experiments, each an :class:`Experiment`, from
        :func:`nhstab.store.run_ids` with that memo (:attr:`runner.sweep.Plan.ids_memo`: the
        batched sweeper's chunks run in the planning process), so they are not identified a
        second time and their ``experiment_hash`` comes from the planner's section texts.
        Ignored unless every experiment is an :class:`Experiment`.
    progress
        Called with the number of runs of each part written (e.g. a progress bar's update).

    Returns
    -------
    StoreOutcome
        ``run_ids`` in input order (one per experiment; an experiment that cannot be
        normalized gets the id of its failed record).

    Notes
    -----
    Runs already stored as ``failed`` are retried. Each batch's segment is written while its
    runs are claimed (a batch retried in parts writes a segment per part, as each is done),
    so a concurrent sweep over the same runs skips them (``busy``) or finds them stored; a
    process killed midway leaves no partial segment and a stale claim that the next sweep
    takes over.
    """
    if not isinstance(store, Store):
        store = Store(store)
    budget = memory_budget(memory_budget_mb)
    metas = list(metas) if metas is not None else [None] * len(experiments)
    if len(metas) != len(experiments):
        raise ValueError(f"metas: {len(metas)} entries for {len(experiments)} experiments")
    trusted = (identified is not None and len(identified[0]) == len(experiments)
               and all(type(e) is Experiment for e in experiments))
    experiments = _parse_all(experiments)  # parsed once: then identified once, prepared as is
    if trusted:
        ids, memo = list(identified[0]), identified[1]
    else:
        memo = {}
        ids = _identify_all(experiments, memo)
    cols = RecordColumns(memo)  # the records' columns: a shared section's made once
    outcome = StoreOutcome(run_ids=ids)
    first: dict[str, int] = {}
    for i, rid in enumerate(ids):
        first.setdefault(rid, i)
    try:
        with interruptible(), sigterm_as_interrupt():  # SIGTERM: scancel, a time limit
            _claim_run_store(store, experiments, metas, ids, first, outcome, sweep_id, rerun,
                             max_batch, budget, cols, progress)
    except KeyboardInterrupt:
        raise Interrupted(store, list(first)) from None
    return outcome


class _Ahead:
    """Each batch's kernel runs in one background thread, so that this thread, waiting for
    it, takes Ctrl-C and SIGTERM at once (a kernel in this thread would hold them back until
    its batch is over: past SLURM's SIGKILL, with the claims still held). With ``pipelined``
    the next batch's kernel starts while this thread turns the batch before it into records
    and writes its segment (the kernel releases the GIL: on two cores the Python work of a
    batch otherwise leaves one idle): one batch ahead at most, and only where two batches'
    trajectories fit the memory budget (:func:`_pipelined`). A batch that raises is retried
    in parts in this thread. Leaving the block cancels a batch not yet started and waits for
    the running one, except on an interrupt (Ctrl-C, SIGTERM): its result is dropped either
    way, nothing of it is stored, and the claims are released without waiting for it."""

    def __init__(self, pipelined: bool) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self.pipelined = pipelined
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="nhstab-batch")
        self.futures: dict[int, Any] = {}

    def start(self, key: int, batch: list[Prepared], *, ahead: bool = False) -> None:
        if (self.pipelined or not ahead) and key not in self.futures:
            self.futures[key] = self.pool.submit(_simulate_timed, batch)

    def take(self, key: int):
        return self.futures.pop(key, None)

    def __enter__(self) -> _Ahead:
        return self

    def __exit__(self, kind, *exc) -> None:
        interrupted = kind is not None and issubclass(kind, KeyboardInterrupt)
        self.pool.shutdown(wait=not interrupted, cancel_futures=True)


def _pipelined(items: list[Prepared | dict], groups: list[list[int]], budget: int) -> bool:
    """Whether to run a batch's kernel while the one before is written (:class:`_Ahead`):
    more than one batch, and two of the largest batches' trajectories within ``budget``."""
    sizes = [(len(idx), items[idx[0]]) for idx in groups if isinstance(items[idx[0]], Prepared)]
    if len(sizes) < 2:
        return False
    need = max(n * _batch_runs(p, budget)[1] for n, p in sizes)
    return 2 * need <= budget


def _claim_run_store(store: Store, experiments, metas, ids, first, outcome: StoreOutcome,
                     sweep_id, rerun: bool, max_batch: int, budget: int,
                     cols: RecordColumns, progress=None) -> None:
    with store.claim(list(first), skip_stored=not rerun) as mine:
        outcome.stored = dict(mine.stored)
        outcome.busy = list(mine.busy)
        todo = [first[rid] for rid in mine]
        items = _prepare_all([experiments[i] for i in todo], [ids[i] for i in todo])
        meta_of = {ids[i]: metas[i] for i in todo}
        groups = _groups(items, max_batch, budget)
        batches = [None if isinstance(items[idx[0]], dict) else [items[i] for i in idx]
                   for idx in groups]
        with _Ahead(_pipelined(items, groups, budget)) as ahead:
            for k, idx in enumerate(groups):
                if batches[k] is None:
                    parts = iter([([items[i] for i in idx], None)])
                else:
                    ahead.start(k, batches[k])
                    if k + 1 < len(groups) and batches[k + 1] is not None:
                        ahead.start(k + 1, batches[k + 1], ahead=True)  # while k is written
                    parts = _run_parts(batches[k], cols, ahead.take(k))
                batches[k] = None
                _write_parts(store, parts, meta_of, sweep_id, mine, outcome, progress)


def _write_parts(store: Store, parts, meta_of: dict, sweep_id, mine, outcome: StoreOutcome,
                 progress) -> None:
    """Write each ``(records, chunk)`` of a batch as its segment, release its claims and
    count it in ``outcome`` (``progress(n)``: after each part, with its number of runs)."""
    for recs, chunk in parts:  # each part written as soon as it is done
        recs = _finish(recs, [meta_of.get(r["run_id"]) for r in recs], sweep_id)
        unstorable = store.write_salvaging(recs, chunk, sweep_id=sweep_id)
        mine.release([r["run_id"] for r in recs])
        for rec in recs:
            outcome.ran[rec["run_id"]] = ("failed" if rec["run_id"] in unstorable
                                          else rec["status"])
        outcome.records += recs
        if progress is not None:
            progress(len(recs))
