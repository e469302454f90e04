"""The records of runs, shared by runner's execution modules: the run id of any experiment
(never raising), the ``failed``/``rejected`` record of a run not simulated, the records and
trajectory chunk of a simulated batch, and their timing columns (docs/cli.md, "The runs
columns")."""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
from collections.abc import Sequence
from typing import Any

import numpy as np

import nhstab
from nhstab.store import run_id, run_ids

from .columns import RecordColumns, config_columns
from .experiment import (
    Experiment,
    Prepared,
    Rejected,
    normalize_experiment,
)
from .schema import ConfigError


def _utc(ts: float) -> _dt.datetime:
    return _dt.datetime.fromtimestamp(ts, _dt.UTC)


def _fallback_id(experiment: Any) -> str:
    """Id of an experiment that cannot be normalized (its failed record needs one)."""
    try:
        return run_id(experiment)
    except (TypeError, ValueError):
        return hashlib.sha256(repr(experiment).encode()).hexdigest()[:16]


def _identify(experiment: Any) -> str:
    """The run id of a plain experiment or a Prepared one; never raises."""
    if isinstance(experiment, Prepared):
        return experiment.run_id
    try:
        return run_id(normalize_experiment(experiment).config)
    except ConfigError:
        return _fallback_id(experiment)


def _identify_all(experiments: Sequence[Any], memo: dict | None = None) -> list[str]:
    """:func:`_identify` of each; the normalized experiments (:func:`normalize_many`) in one
    :func:`nhstab.store.run_ids` call, so a section they share is written as JSON once
    (``memo``: its memo, shared with the records' :class:`~runner.columns.RecordColumns`)."""
    normalized = [i for i, e in enumerate(experiments) if type(e) is Experiment]
    out: list[str | None] = [None] * len(experiments)
    try:
        for i, rid in zip(normalized, run_ids([experiments[i].config for i in normalized], memo),
                          strict=True):
            out[i] = rid
    except TypeError:
        pass
    return [rid if rid is not None else _identify(exp) for rid, exp in zip(out, experiments,
                                                                           strict=True)]


def _failed_record(rid: str, experiment: Any, exc: BaseException, tb: str | None,
                   ic: np.ndarray | None = None) -> dict:
    """The record of a run that was not simulated: ``failed`` with the error, or ``rejected``
    (a random draw whose plant is invalid, :class:`~runner.experiment.Rejected`) with the
    reason and the drawn values as its ``plant_*`` columns."""
    cols: dict[str, Any] = {}
    cfg = None
    rejected = isinstance(exc, Rejected)
    try:
        exp = normalize_experiment(experiment)
        cols = config_columns(exp, ic, exc.realized if rejected else None)
        cfg = json.dumps(exp.config, sort_keys=True, allow_nan=True)
    except ConfigError:  # not an experiment: its config as given, no columns
        try:
            cfg = json.dumps(experiment, sort_keys=True, allow_nan=True, default=repr)
        except (TypeError, ValueError):
            cfg = None
    message = str(exc) if isinstance(exc, ConfigError) else f"{type(exc).__name__}: {exc}"
    rec = {"run_id": rid, "status": "rejected" if rejected else "failed", "message": message,
           "traceback": tb, "config": cfg}
    rec.update(cols)
    for name in nhstab.METRIC_NAMES:
        rec[name] = False if name == "settled" else float("nan")
    return rec


def _ok_records(batch: list[Prepared], result: nhstab.SimulationResult,
                cols: RecordColumns | None = None) -> list[dict]:
    """One record per run of a simulated batch; ``cols`` makes the config columns and JSON of
    a section the runs share once (:class:`~runner.columns.RecordColumns`), and each metric
    is read from the kernel's array once."""
    cols = RecordColumns() if cols is None else cols
    metrics = {name: ([bool(v) for v in result.metrics[name].tolist()] if name == "settled"
                      else [float(v) for v in result.metrics[name].tolist()])
               for name in nhstab.METRIC_NAMES}
    out = []
    for b, p in enumerate(batch):
        rec = {"run_id": p.run_id, "status": result.status[b], "message": result.message[b],
               "traceback": None, "config": cols.config_json(p.experiment)}
        rec.update(cols.columns(p.experiment, p.ic, p.realized))
        for name, values in metrics.items():
            rec[name] = values[b]
        out.append(rec)
    return out


def _chunk(batch: list[Prepared], result: nhstab.SimulationResult):
    """The batch's trajectories as one Arrow chunk with its run boundaries (None: metrics
    only): :func:`nhstab.trajectories.run_chunk`."""
    if not batch[0].sim_kwargs["store_trajectory"]:
        return None
    from nhstab.trajectories import run_chunk

    return run_chunk(result, [p.run_id for p in batch], batch[0].experiment.trajectory_dtype)


def _timed(records: list[dict], t0: float, t1: float, n: int) -> list[dict]:
    for rec in records:
        rec.update({"utc_start": _utc(t0), "utc_end": _utc(t1), "wall_s": t1 - t0,
                    "batch_size": n})
    return records
