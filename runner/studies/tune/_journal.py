"""Where a tuning study lives: Optuna's journal (or an RDB) beside the store, and the study
table ``<store>/tune/<study>/trials/*.parquet`` (:mod:`runner.studies.tune`)."""

from __future__ import annotations

import datetime as _dt
import json
import os
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pandas as pd

from ._spec import TuneError, TuneSpec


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
