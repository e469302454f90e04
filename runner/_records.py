"""The records of runs (docs/cli.md, "The runs columns") for runner's execution modules: run
ids never raising, the record of a run not simulated, the records and trajectory chunk of a
simulated batch."""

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
from .experiment import Experiment, Prepared, Rejected, normalize_experiment, normalize_many
from .schema import ConfigError


def _fallback_id(experiment: Any) -> str:
    """Id of an experiment that cannot be parsed (its failed record needs one)."""
    try:
        return run_id(experiment)
    except (TypeError, ValueError):
        return hashlib.sha256(repr(experiment).encode()).hexdigest()[:16]


def _parse_all(experiments: Sequence[Any]) -> list[Any]:
    """Each experiment parsed (:func:`~runner.experiment.normalize_many`: a shared section
    checked once), or as given where it cannot be (its preparation then raises why)."""
    return [exp if isinstance(parsed, ConfigError) else parsed
            for exp, parsed in zip(experiments, normalize_many(experiments), strict=True)]


def _identify_all(experiments: Sequence[Any], memo: dict | None = None) -> list[str]:
    """The run id of each item of :func:`_parse_all`, never raising: each :class:`Experiment`'s
    from one :func:`nhstab.store.run_ids` call (``memo``: its memo, shared with the records'
    :class:`~runner.columns.RecordColumns`), a :class:`Prepared` one's, else a fallback."""
    ids = iter(run_ids([e.config for e in experiments if type(e) is Experiment], memo))
    return [next(ids) if type(e) is Experiment else e.run_id if isinstance(e, Prepared)
            else _fallback_id(e) for e in experiments]


def _failed_record(rid: str, experiment: Any, exc: BaseException, tb: str | None,
                   ic: np.ndarray | None = None) -> dict:
    """The record of a run that was not simulated: ``failed`` with the error, or ``rejected``
    (a random draw whose plant is invalid, :class:`~runner.experiment.Rejected`) with the
    reason and the drawn values as its ``plant_*`` columns."""
    cols: dict[str, Any] = {}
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
    return {"run_id": rid, "status": "rejected" if rejected else "failed", "message": message,
            "traceback": tb, "config": cfg, **cols,
            **{name: False if name == "settled" else float("nan") for name in nhstab.METRIC_NAMES}}


def _ok_records(batch: list[Prepared], result: nhstab.SimulationResult,
                cols: RecordColumns | None = None) -> list[dict]:
    """One record per run of a simulated batch; ``cols`` makes the config columns and JSON of
    a section the runs share once (:class:`~runner.columns.RecordColumns`), and each metric
    is read from the kernel's array once."""
    cols = RecordColumns() if cols is None else cols
    metrics = {name: list(map(bool if name == "settled" else float,
                              result.metrics[name].tolist())) for name in nhstab.METRIC_NAMES}
    return [{"run_id": p.run_id, "status": result.status[b], "message": result.message[b],
             "traceback": None, "config": cols.config_json(p.experiment),
             **cols.columns(p.experiment, p.ic, p.realized),
             **{name: values[b] for name, values in metrics.items()}}
            for b, p in enumerate(batch)]


def _chunk(batch: list[Prepared], result: nhstab.SimulationResult):
    """The batch's trajectories as one Arrow chunk with its run boundaries (None: metrics
    only): :func:`nhstab.trajectories.run_chunk`."""
    if not batch[0].sim_kwargs["store_trajectory"]:
        return None
    from nhstab.trajectories import run_chunk

    return run_chunk(result, [p.run_id for p in batch], batch[0].experiment.trajectory_dtype)


def _timed(records: list[dict], t0: float, t1: float, n: int) -> list[dict]:
    """``records`` with the timing columns of the simulate call of ``n`` runs they were in."""
    start, end = (_dt.datetime.fromtimestamp(t, _dt.UTC) for t in (t0, t1))
    for rec in records:
        rec.update({"utc_start": start, "utc_end": end, "wall_s": t1 - t0, "batch_size": n})
    return records
