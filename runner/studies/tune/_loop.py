"""A tuning study's storage and loop (:mod:`runner.studies.tune`): Optuna's journal (or an
RDB) and the study table ``<store>/tune/<study>/trials/*.parquet``; ask a batch of trials, run
their experiments in one run_and_store call, tell Optuna the scores, write the table."""

from __future__ import annotations

import datetime as _dt
import functools
import json
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pandas as pd

from ...messages import say
from ._spec import TuneError, TuneSpec, _columns, _evaluate, compose_bases, trial_experiments

#: seconds after which a running trial that never got its host and pid is taken as stale
#: (its process was killed between Optuna's ask and the next call, milliseconds apart)
ORPHAN_AFTER_S = 10.0
#: study user-attribute prefix of a trial failed because its process was killed
_REQUEUED = "nhstab_requeued_"
#: the default progress of :func:`run_study`: each line on stderr
_on_stderr = functools.partial(say, err=True)


def study_dir(store_root: str | os.PathLike, name: str) -> Path:
    """``<store>/tune/<study>``: the journal and the study table."""
    return Path(store_root) / "tune" / name


def journal_backend(path: str | os.PathLike):
    """Optuna's journal file and lock, each operation appended as Optuna writes it but made
    durable by one ``fsync`` per :meth:`sync` (once per ask-batch; docs/tuning.md, "Where a
    study lives"). It counts its ``writes`` and ``syncs`` and their seconds (``tune: time:``)."""
    from optuna.storages.journal import JournalFileBackend, JournalFileSymlinkLock

    path = str(path)
    lock = JournalFileSymlinkLock(path)

    class BatchSyncedJournal(JournalFileBackend):
        writes = syncs = 0
        write_s = sync_s = 0.0

        def append_logs(self, logs: list[dict[str, Any]]) -> None:
            t0 = time.perf_counter()
            data = ("\n".join(json.dumps(log, separators=(",", ":")) for log in logs)
                    + "\n").encode("utf-8")
            lock.acquire()
            try:
                with open(path, "ab") as f:
                    f.write(data)
            finally:
                lock.release()
            self.writes += 1
            self.write_s += time.perf_counter() - t0

        def sync(self) -> None:
            """fsync the journal: every operation appended so far survives a crash."""
            t0 = time.perf_counter()
            with open(path, "ab") as f:
                os.fsync(f.fileno())
            self.syncs += 1
            self.sync_s += time.perf_counter() - t0

    return BatchSyncedJournal(path, lock_obj=lock)


def _storage(spec: TuneSpec, store_root: str):
    """The study's Optuna storage and its journal (:func:`journal_backend`; a stand-in with
    the same ``sync`` and counts for a database)."""
    import optuna

    if spec.storage is not None:  # a database commits each operation: nothing to sync or count
        return spec.storage, SimpleNamespace(sync=lambda: None, writes=0, syncs=0, write_s=0.0,
                                             sync_s=0.0)
    d = study_dir(store_root, spec.name).absolute()
    d.mkdir(parents=True, exist_ok=True)
    # absolute: Optuna's lock is a symlink to it, and finds a killed holder's stale lock (30 s)
    # by stat()-ing through the link, which a relative target breaks (the next one waits forever)
    backend = journal_backend(d / "journal.log")
    return optuna.storages.JournalStorage(backend), backend


def _sampler(spec: TuneSpec):
    import optuna

    kind = spec.sampler_name()
    if kind == "nsgaii":  # a generation per ask-batch
        return optuna.samplers.NSGAIISampler(seed=spec.seed, population_size=max(spec.batch, 2))
    return {"tpe": optuna.samplers.TPESampler,
            "random": optuna.samplers.RandomSampler}[kind](seed=spec.seed)


def _open_study(spec: TuneSpec, store_root: str):
    """The study (created, or loaded and checked against ``spec``) and its journal
    (:func:`_storage`), synced once the study's settings are written."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage, journal = _storage(spec, store_root)
    try:
        study = optuna.create_study(study_name=spec.name, storage=storage,
                                    sampler=_sampler(spec), load_if_exists=True,
                                    directions=["minimize"] * len(spec.objectives))
    except ValueError as exc:  # e.g. stored with other directions
        raise TuneError(f"tune.study = {spec.name!r}: {exc}") from None
    new = spec.identity()
    ident = json.dumps(new, sort_keys=True)
    stored = study.user_attrs.get("nhstab_spec")
    if stored is None:
        study.set_user_attr("nhstab_spec", ident)
    elif stored != ident:
        old = json.loads(stored)
        diff = next(k for k in new if old.get(k) != new[k])
        raise TuneError(f"tune.study = {spec.name!r}: this study exists with another {diff} "
                        f"({old.get(diff)!r}, now {new[diff]!r}); name a new study with "
                        "tune.study=NAME")
    journal.sync()
    return study, journal


def trial_table(store_root: str | os.PathLike, name: str) -> pd.DataFrame:
    """The study table, one row per trial x IC (columns: docs/tuning.md); the last row written
    wins for a trial that was evaluated twice (a resumed batch)."""
    files = sorted((study_dir(store_root, name) / "trials").glob("*.parquet"))
    if not files:
        return pd.DataFrame()
    df = pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)
    return df.drop_duplicates(["trial", "ic"], keep="last").sort_values(
        ["trial", "ic"]).reset_index(drop=True)


def _write_rows(store_root: str, spec: TuneSpec, trials: list, evaluated: list,
                states: list[str], run_ids: list[str], status: list[str], sweep_id: str) -> None:
    """The study table's rows of ``trials`` (one per trial x IC, with their ``(values,
    constraints)`` and states) as one new file ``trials/<stamp>-<host>-<pid>.parquet``."""
    from nhstab.store import hostname

    now = _dt.datetime.now(_dt.UTC)
    n_ic = len(run_ids) // max(len(trials), 1)
    tail = {"sweep_id": sweep_id, "host": hostname(), "pid": os.getpid(), "recorded_at": now}
    rows = []
    for i, (t, (values, cons), state) in enumerate(zip(trials, evaluated, states, strict=True)):
        scores = {**{f"value_{o}": v for o, v in zip(spec.objectives, values, strict=True)},
                  **{p.column: t.params[p.key] for p in spec.params},
                  **{f"constraint_{k}": v for k, v in cons.items()}}
        feasible = all(v <= 0 for v in cons.values())
        rows += [{"study": spec.name, "trial": t.number, "ic": j, "run_id": run_ids[i * n_ic + j],
                  "state": state, "feasible": feasible, "status": status[i * n_ic + j],
                  **scores, **tail} for j in range(n_ic)]
    d = study_dir(store_root, spec.name) / "trials"
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{now.strftime('%Y%m%dT%H%M%S%fZ')}-{tail['host']}-{tail['pid']}.parquet"
    tmp = d / f".{path.name}.tmp"
    pd.DataFrame(rows).to_parquet(tmp, index=False)
    tmp.replace(path)


def _owner_alive(trial) -> bool | None:
    """Whether the other process on this host that asked ``trial`` (user attribute ``owner``,
    ``host:pid`` as the store's claims name hosts) is alive; None if none such owns it."""
    from nhstab.store import hostname, pid_alive

    host, _, pid = str(trial.user_attrs.get("owner", "")).rpartition(":")
    if host != hostname() or int(pid) == os.getpid():
        return None
    return pid_alive(int(pid))


def _runs_of(store, ids: Sequence[str]) -> pd.DataFrame:
    return store.load_runs(run_ids=ids).drop_duplicates("run_id", keep="last").set_index(
        "run_id")


def _batch_records(store, out) -> pd.DataFrame:
    """An ask-batch's run records, one row per ``out.run_ids`` entry: this call's own records,
    the others (stored before, by another process, not storable) read from the store."""
    mine = {r["run_id"]: r for r in out.records if out.ran.get(r["run_id"]) == r["status"]}
    rest = [rid for rid in dict.fromkeys(out.run_ids) if rid not in mine]
    frames = [_runs_of(store, rest)] if rest else []
    if mine:
        frames.append(pd.DataFrame.from_records(list(mine.values())).set_index("run_id"))
    return pd.concat(frames).reindex(out.run_ids)


def _tell(study, trial, values: list[float], cons: dict[str, float]) -> str:
    """Tell Optuna a trial's constraints and objective values (FAIL when one is NaN); returns
    the trial's state."""
    from optuna.trial import TrialState

    for key, v in cons.items():
        trial.set_constraint(key, v)
    failed = any(math.isnan(v) for v in values)
    return study.tell(trial, None if failed else values,
                      TrialState.FAIL if failed else None).state.name


def _evaluate_batch(study, spec: TuneSpec, store, bases, trials: list, sweep_id: str,
                    all_ids: list[str], sync=None) -> dict:
    """Run ``trials``' runs in one run_and_store call, tell Optuna, ``sync`` the journal, write
    the table (``sync=None``: told before, rows only). Returns counts and seconds: ``seconds``
    (simulate + store), ``tell_s`` (tells and sync), ``own_s`` (experiments, evaluation, table)."""
    from ...execute import run_and_store

    t_start = time.perf_counter()
    made = [trial_experiments(bases, t.params) for t in trials]
    exps, metas = [e for es, _ in made for e in es], [m for _, ms in made for m in ms]
    t_run = time.perf_counter()
    out = run_and_store(store, exps, metas, sweep_id=sweep_id)
    missing, _ = store.wait_for(out.busy, timeout=spec.wait_timeout)  # none busy: at once
    if missing:
        raise TuneError(f"tune.wait_timeout = {spec.wait_timeout:g}: {len(missing)} run(s) "
                        "held by another process are still not stored")
    sim_s = time.perf_counter() - t_run
    all_ids += out.run_ids
    runs = _batch_records(store, out)
    cols = _columns(spec, runs)
    n_ic = len(bases)
    evaluated = [_evaluate(spec, {k: v[i * n_ic:(i + 1) * n_ic] for k, v in cols.items()})
                 for i in range(len(trials))]
    t_tell = time.perf_counter()
    if sync is None:
        states = [t.state.name for t in trials]
    else:
        states = [_tell(study, t, *e) for t, e in zip(trials, evaluated, strict=True)]
        sync()
    tell_s = time.perf_counter() - t_tell
    _write_rows(store.root, spec, trials, evaluated, states, out.run_ids,
                runs["status"].tolist(), sweep_id)
    return {"trials": len(trials), "runs": len(out.run_ids), "ran": len(out.ran),
            "stored": len(out.stored), "seconds": sim_s, "tell_s": tell_s,
            "own_s": time.perf_counter() - t_start - sim_s - tell_s}


def _mend_table(study, spec: TuneSpec, store, bases, sweep_id: str) -> int:
    """Write the table rows of finished trials that have none (a process killed between a
    batch's tells and its table) from their stored runs, running nothing; trials of a live
    process on this host are left to it. Returns the trials mended."""
    from optuna.trial import TrialState

    have = set(trial_table(store.root, spec.name).get("trial", []))
    finished = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.FAIL))
    # not written, not failed because its process was killed (asked again), not being written
    todo = [t for t in finished if t.number not in have
            and f"{_REQUEUED}{t.number}" not in study.user_attrs and not _owner_alive(t)]
    if todo:
        _evaluate_batch(study, spec, store, bases, todo, sweep_id, [])
    return len(todo)


def _count(study) -> int:
    """Trials that count against the budget: finished or running, less those failed only
    because their process was killed (each was asked again, :func:`_requeue_stale`)."""
    from optuna.trial import TrialState

    states = (TrialState.COMPLETE, TrialState.FAIL, TrialState.RUNNING, TrialState.PRUNED)
    requeued = sum(1 for k in study.user_attrs if k.startswith(_REQUEUED))
    return len(study.get_trials(deepcopy=False, states=states)) - requeued


def _requeue_stale(study) -> int:
    """Fail the running trials whose process is gone (this host's with a dead pid, any without
    an owner after :data:`ORPHAN_AFTER_S`) and enqueue their parameters again, for the next
    ask-batch to evaluate first from their stored runs. Returns how many there were."""
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.trial import TrialState

    now = _dt.datetime.now()
    running = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
    stale = [t for t in running if _owner_alive(t) is False or (
        "owner" not in t.user_attrs and t.datetime_start is not None
        and (now - t.datetime_start).total_seconds() > ORPHAN_AFTER_S)]
    for t in stale:
        try:
            study.tell(t.number, state=TrialState.FAIL)
        except (UpdateFinishedTrialError, ValueError, RuntimeError):
            continue  # another process recovered it first
        study.set_user_attr(f"{_REQUEUED}{t.number}", True)
        study.enqueue_trial(t.params, user_attrs={"requeued_from": t.number})
    return len(stale)


def best_trials(study, spec: TuneSpec) -> list:
    """The best feasible trial (one objective) or the feasible Pareto set (by first
    objective); [] when no trial met the constraints."""
    try:
        if len(spec.objectives) == 1:
            return [study.best_trial]
        return sorted(study.best_trials, key=lambda t: (t.values[0], t.number))
    except ValueError:
        return []


def best_text(study, spec: TuneSpec) -> str:
    """The study's best so far, as the progress and summary lines say it."""
    best = best_trials(study, spec)
    if len(spec.objectives) > 1:
        return f"Pareto set {len(best)} trial(s)"
    if not best:
        return "no feasible trial yet"
    return f"best {spec.objectives[0]} {best[0].values[0]:.4g} (trial {best[0].number})"


def run_study(store_root: str, spec: TuneSpec, *, progress=_on_stderr) -> dict:
    """Run (or resume, or join) the study until it holds ``spec.trials`` trials: ``study``,
    ``store``, ``bases``, ``sweep_id``, ``batches`` (:func:`_evaluate_batch`'s and ``ask_s``),
    ``journal`` (its counts), ``loop_s`` and ``seconds``."""
    from nhstab.store import Store, hostname

    from ...interrupts import check_interrupt
    from ...sweep import remove_leftovers
    from .._common import command_line, study_sweep_id

    t0 = time.perf_counter()
    bases = compose_bases(spec)
    store = Store(store_root)
    study, journal = _open_study(spec, store_root)
    sweep_id = study_sweep_id(f"tune-{spec.name}")
    dists = {p.key: p.distribution() for p in spec.params}
    ids: list[str] = []
    batches = []
    owner = f"{hostname()}:{os.getpid()}"

    def manifest(state: str) -> None:
        store.write_sweep_manifest(sweep_id, list(dict.fromkeys(ids)), {
            "command": command_line("tune"), "kind": "tune",
            "study": spec.name, "state": state, "n_jobs": len(ids)})

    t_loop = time.perf_counter()
    try:
        if stale := _requeue_stale(study):
            progress(f"tune: {spec.name}: {stale} trial(s) of a killed process are asked "
                     "again (their stored runs are reused)")
        if mended := _mend_table(study, spec, store, bases, sweep_id):
            progress(f"tune: {spec.name}: the table rows of {mended} trial(s) a killed process "
                     "had told Optuna are written from the stored runs")
        while True:
            check_interrupt()
            k = min(spec.batch, spec.trials - _count(study))
            if k <= 0:
                break
            trials = []
            t_ask = time.perf_counter()
            for _ in range(k):
                trials.append(study.ask(dists))
                trials[-1].set_user_attr("owner", owner)  # one journal write (no fsync)
            t_ask = time.perf_counter() - t_ask
            info = _evaluate_batch(study, spec, store, bases, trials, sweep_id, ids, journal.sync)
            batches.append({**info, "ask_s": t_ask})
            manifest("running")
            progress(f"tune: {spec.name}: trials {trials[0].number}-{trials[-1].number} "
                     f"({info['runs']} runs, {info['ran']} ran, {info['stored']} already "
                     f"stored) in {info['seconds']:.1f} s; {_count(study)}/{spec.trials} "
                     f"trials; {best_text(study, spec)}")
    finally:
        journal.sync()  # what was asked before an interrupt is durable too
        if ids:
            manifest("running")
    manifest("finished")
    remove_leftovers(store, "nhstab")  # a killed process's unpublished segments (like a sweep)
    return {"study": study, "store": store, "bases": bases, "sweep_id": sweep_id,
            "batches": batches, "journal": journal, "loop_s": time.perf_counter() - t_loop,
            "seconds": time.perf_counter() - t0}
