"""``nhstab tune``: gain tuning with Optuna at batch speed (docs/tuning.md).

A *study* searches a law's gains (``controller.*`` keys) for an experiment composed like any
``nhstab-run`` job, optionally over a set of ICs (``tune.over``, e.g. ``ic.seed: range(100)``
with ``ic=random_box``: the 100-IC box). It uses Optuna's ask/tell interface: every *ask-batch*
of ``tune.batch`` trials x ICs is one call of :func:`runner.execute.run_and_store`, which runs
the new runs in compatible batches of the compiled kernel and stores every run like any other
(identical trials are one run id, run once). The objectives are metrics aggregated over the
ICs (``max`` = worst case, ``mean``, ``median`` or a quantile ``q90``); constraints
(``settled``, ``METRIC <= VALUE``, ``METRIC >= VALUE``) are Optuna constraints
(``Trial.set_constraint``, the successor of ``constraints_func`` since Optuna 5.0), never a
penalty added to an objective. TPE for one objective, NSGA-II (one generation per batch) for
several; seeded.

The study lives with the store: ``<store>/tune/<study>/journal.log`` (Optuna's journal
storage; ``tune.storage`` may name an RDB URL instead, e.g. PostgreSQL on a cluster), and the
study table ``<store>/tune/<study>/trials/*.parquet`` (one file per batch: trial -> run ids,
params, objective and constraint values) that ``nhstab query`` reads beside ``runs``. A killed
``nhstab tune`` resumes where it stopped (the trials it had asked are evaluated again; their
stored runs are found, not re-run); several processes share one study. Outputs: the best gains
(one objective) or the Pareto set as ``gains/<name>.yaml`` files that ``nhstab-run --config-dir
OUT ... gains=<name>`` accepts as they are, and an HTML report (:mod:`reports.tune`).
"""

from __future__ import annotations

import argparse
import copy
import datetime as _dt
import json
import math
import os
import re
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..schema import ConfigError

__all__ = ["TuneSpec", "TuneError", "load_spec", "run_study", "aggregate", "add_parser",
           "study_dir", "trial_table", "SETTINGS", "AGGREGATES"]

#: the settings of a study (``tune.<name>`` on the command line)
SETTINGS = ("study", "params", "over", "objectives", "aggregate", "constraints", "trials",
            "batch", "seed", "sampler", "storage", "wait_timeout")
SAMPLERS = ("auto", "tpe", "nsgaii", "random")
AGGREGATES = ("max", "mean", "median", "qNN (a quantile in percent, e.g. q90)")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_CONSTRAINT = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(<=|>=)\s*(\S+)\s*$")
_QUANTILE = re.compile(r"^q(\d+(?:\.\d+)?)$")
#: the states of trials that count against the budget (others' running trials included)
_COUNTED = ("COMPLETE", "FAIL", "RUNNING", "PRUNED")
#: study user-attribute prefix of a trial failed because its process was killed
_REQUEUED = "nhstab_requeued_"


class TuneError(ConfigError):
    """Bad input to ``nhstab tune``: one line naming the key and value (exit code 2)."""


# --------------------------------------------------------------------------------------------
# The study's settings
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Param:
    """One search dimension: a ``controller.*`` key and its range (Hydra sweep syntax)."""

    key: str
    kind: str                    # interval | range | choice
    low: float | None = None
    high: float | None = None
    log: bool = False
    values: tuple = ()

    @property
    def column(self) -> str:
        """Its column in the study table: ``param_`` + the gain's path under controller."""
        return "param_" + self.key.split(".", 1)[1].replace(".", "_")

    def distribution(self):
        """The Optuna distribution (interval -> float, integer range -> int, else categorical)."""
        import optuna

        if self.kind == "interval":
            return optuna.distributions.FloatDistribution(self.low, self.high, log=self.log)
        vals = list(self.values)
        if self.kind == "range" and all(isinstance(v, int) for v in vals) and len(vals) > 1:
            step = vals[1] - vals[0]
            return optuna.distributions.IntDistribution(vals[0], vals[-1], step=step,
                                                        log=self.log and step == 1)
        return optuna.distributions.CategoricalDistribution(vals)

    def extremes(self) -> list:
        """The values that bound the range (checked against the law before anything runs)."""
        if self.kind == "interval":
            return [self.low, self.high]
        return list(self.values)


@dataclass(frozen=True)
class Constraint:
    """``settled`` (every run ok and settled) or ``metric <= bound`` / ``metric >= bound`` on
    the aggregate over the ICs; its Optuna value is feasible when <= 0."""

    text: str
    metric: str
    op: str = ""
    bound: float = 0.0

    @property
    def key(self) -> str:
        """Its name in Optuna and its study-table column (``constraint_<key>``)."""
        if self.metric == "settled":
            return "settled"
        return f"{self.metric}_{'le' if self.op == '<=' else 'ge'}_{self.bound:g}".replace(
            ".", "p").replace("-", "m")


@dataclass(frozen=True)
class TuneSpec:
    """A validated study: what ``conf/tune/<preset>.yaml`` plus the command line say."""

    name: str
    experiment: tuple[str, ...]          # Hydra overrides of the experiment (nhstab-run's)
    params: tuple[Param, ...]
    objectives: tuple[str, ...]
    aggregate: str = "max"
    constraints: tuple[Constraint, ...] = ()
    over: tuple[tuple[str, tuple], ...] = ()   # key -> the values each trial runs over
    trials: int = 100
    batch: int = 32
    seed: int = 0
    sampler: str = "auto"
    storage: str | None = None
    wait_timeout: float = 3600.0
    over_text: tuple[tuple[str, str], ...] = field(default=(), compare=False)

    def identity(self) -> dict:
        """What a study is (a resumed or shared study must match it): search space, objectives,
        constraints and the experiment; budget, batch and seed may change between runs."""
        return {"experiment": list(self.experiment), "over": [[k, list(v)] for k, v in self.over],
                "params": [[p.key, p.kind, p.low, p.high, p.log, list(p.values)]
                           for p in self.params],
                "objectives": list(self.objectives), "aggregate": self.aggregate,
                "constraints": [c.text for c in self.constraints]}

    def sampler_name(self) -> str:
        if self.sampler != "auto":
            return self.sampler
        return "tpe" if len(self.objectives) == 1 else "nsgaii"


def _presets_dir() -> Path:
    from ..schema import TUNE_PRESETS

    return Path(__file__).resolve().parents[1] / "conf" / TUNE_PRESETS


def preset_names() -> list[str]:
    """The presets shipped in ``conf/tune/``."""
    return sorted(p.stem for p in _presets_dir().glob("*.yaml"))


def _load_file(preset: str) -> tuple[str, dict]:
    import yaml

    path = Path(preset)
    if not (preset.endswith((".yaml", ".yml")) and path.is_file()):
        path = _presets_dir() / f"{preset}.yaml"
        if not path.is_file():
            raise TuneError(f"PRESET {preset!r}: no such tuning preset (one of "
                            f"{', '.join(preset_names())}, or a .yaml file)")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        first = str(exc).strip().splitlines()[0]
        raise TuneError(f"PRESET {preset!r}: not YAML ({first})") from None
    if not isinstance(data, dict) or set(data) - {"experiment", "tune"}:
        raise TuneError(f"PRESET {preset!r}: expected a mapping with the keys 'experiment' "
                        "(Hydra overrides) and 'tune' (the study's settings)")
    return path.stem, data


def _flatten(prefix: str, node: Any) -> dict:
    """``{controller: {k1: r}}`` and ``{controller.k1: r}`` both -> ``{"controller.k1": r}``."""
    if not isinstance(node, Mapping):
        return {prefix: node}
    out = {}
    for k, v in node.items():
        out.update(_flatten(f"{prefix}.{k}" if prefix else str(k), v))
    return out


def load_spec(preset: str, overrides: Sequence[str] = ()) -> TuneSpec:
    """The study of a preset (a name in ``conf/tune/`` or a YAML file) and the command line.

    ``overrides`` starting with ``tune.`` change the study's settings (``tune.trials=200``,
    ``tune.params.controller.k2=interval(0.5,5)``, ``tune.objectives=[settling_s,peak_v2]``);
    the others are appended to the experiment's Hydra overrides.

    Raises
    ------
    TuneError
        Naming the key and value of the first bad setting.
    """
    from ..compose import COMPOSE_ERRORS, describe_error, parse_setting

    default_name, data = _load_file(preset)
    experiment = data.get("experiment") or []
    if not isinstance(experiment, list) or not all(isinstance(o, str) for o in experiment):
        raise TuneError(f"experiment = {experiment!r}: expected a list of Hydra overrides")
    settings = dict(data.get("tune") or {})
    settings["params"] = _flatten("", settings.get("params") or {})
    settings["over"] = _flatten("", settings.get("over") or {})
    experiment = list(experiment)
    for ov in overrides:
        if not ov.startswith("tune."):
            experiment.append(ov)
            continue
        try:
            key, value = parse_setting(ov)
        except COMPOSE_ERRORS as exc:
            raise TuneError(f"{ov}: {describe_error(exc)}") from None
        parts = key.split(".", 2)
        if len(parts) == 3 and parts[1] in ("params", "over"):
            settings[parts[1]][parts[2]] = value
        elif len(parts) == 2:
            settings[parts[1]] = value
        else:
            raise TuneError(f"{ov}: unknown setting {key!r} (tune.<setting> with <setting> one "
                            f"of {', '.join(SETTINGS)})")
    unknown = sorted(set(settings) - set(SETTINGS))
    if unknown:
        raise TuneError(f"tune.{unknown[0]} = {settings[unknown[0]]!r}: unknown setting "
                        f"(expected one of {', '.join(SETTINGS)})")
    return _validate(settings, experiment, default_name)


def _range(key: str, value: Any) -> dict:
    from ..compose import COMPOSE_ERRORS, describe_error, parse_setting

    if isinstance(value, str):
        try:
            _, value = parse_setting(f"x={value}")
        except COMPOSE_ERRORS as exc:
            raise TuneError(f"{key} = {value!r}: {describe_error(exc)}") from None
    if not isinstance(value, dict):
        raise TuneError(f"{key} = {value!r}: expected a search range in Hydra's sweep syntax: "
                        "interval(LOW, HIGH), tag(log, interval(LOW, HIGH)), range(START, STOP"
                        "[, STEP]) or choice(A, B, ...)")
    return value


def _param(key: str, value: Any) -> Param:
    path = f"tune.params.{key}"
    if not key.startswith("controller.") or key == "controller._target_":
        raise TuneError(f"{path}: only the law's gains (controller.<gain>) can be tuned: the "
                        "result is a gains file; set other keys in the experiment")
    r = _range(path, value)
    if r["kind"] == "interval":
        low, high = float(r["low"]), float(r["high"])
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise TuneError(f"{path} = interval({r['low']}, {r['high']}): expected finite "
                            "LOW < HIGH")
        if r["log"] and low <= 0:
            raise TuneError(f"{path} = tag(log, interval({r['low']}, {r['high']})): a log "
                            "range needs LOW > 0")
        return Param(key, "interval", low, high, bool(r["log"]))
    values = tuple(r["values"])
    if not values:
        raise TuneError(f"{path} = {value!r}: the range is empty")
    return Param(key, r["kind"], log=bool(r["log"]), values=values)


def _constraint(text: Any) -> Constraint:
    import nhstab

    if text == "settled":
        return Constraint("settled", "settled")
    m = _CONSTRAINT.match(str(text))
    if not m:
        raise TuneError(f"tune.constraints: {text!r}: expected 'settled', 'METRIC <= VALUE' or "
                        "'METRIC >= VALUE'")
    metric, op, bound = m.groups()
    if metric not in nhstab.METRIC_NAMES:
        raise TuneError(f"tune.constraints: {text!r}: unknown metric {metric!r} (one of "
                        f"{', '.join(nhstab.METRIC_NAMES)})")
    try:
        b = float(bound)
    except ValueError:
        b = math.nan
    if not math.isfinite(b):
        raise TuneError(f"tune.constraints: {text!r}: {bound!r} is not a finite number")
    return Constraint(str(text).strip(), metric, op, b)


def _int(key: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise TuneError(f"tune.{key} = {value!r}: expected an integer >= {low}")
    return value


def _validate(s: dict, experiment: list[str], default_name: str) -> TuneSpec:
    import nhstab
    import nhstab.store

    name = s.get("study") or default_name
    if not isinstance(name, str) or not _NAME.match(name):
        raise TuneError(f"tune.study = {name!r}: expected a name of letters, digits, '_', '.', "
                        "'-'")
    if not s["params"]:
        raise TuneError("tune.params = {}: nothing to tune (e.g. "
                        "tune.params.controller.k1=interval(0.1,20))")
    params = tuple(_param(k, v) for k, v in s["params"].items())
    objectives = s.get("objectives") or []
    if isinstance(objectives, str):
        objectives = [objectives]
    if not isinstance(objectives, list) or not objectives:
        raise TuneError(f"tune.objectives = {objectives!r}: expected a list of metric names")
    for o in objectives:
        if o not in nhstab.METRIC_NAMES or o == "settled":
            raise TuneError(f"tune.objectives: unknown objective {o!r} (a metric to minimize: "
                            f"{', '.join(n for n in nhstab.METRIC_NAMES if n != 'settled')}; "
                            "'settled' is a constraint)")
    if len(set(objectives)) != len(objectives):
        raise TuneError(f"tune.objectives = {objectives!r}: an objective is listed twice")
    agg = str(s.get("aggregate", "max"))
    q = _QUANTILE.match(agg)
    if agg not in ("max", "mean", "median") and not (q and 0 <= float(q.group(1)) <= 100):
        raise TuneError(f"tune.aggregate = {agg!r}: expected one of {', '.join(AGGREGATES)}")
    cons = s.get("constraints") or []
    if isinstance(cons, str):
        cons = [cons]
    constraints = tuple(_constraint(c) for c in cons)
    over = []
    over_text = []
    for key, value in s["over"].items():
        r = _range(f"tune.over.{key}", value)
        if r["kind"] == "interval":
            raise TuneError(f"tune.over.{key} = interval(...): a set of runs needs listed values"
                            " (range(...) or choice(...))")
        if key.split(".")[0] not in nhstab.store.EXPERIMENT_KEYS or key.startswith(
                "controller."):
            raise TuneError(f"tune.over.{key}: expected an experiment key outside controller "
                            "(e.g. ic.seed)")
        over.append((key, tuple(r["values"])))
        over_text.append((key, str(value)))
    sampler = s.get("sampler", "auto")
    if sampler not in SAMPLERS:
        raise TuneError(f"tune.sampler = {sampler!r}: expected one of {', '.join(SAMPLERS)}")
    storage = s.get("storage")
    if storage is not None and not (isinstance(storage, str) and "://" in storage):
        raise TuneError(f"tune.storage = {storage!r}: expected null (the journal in the store) "
                        "or a database URL (sqlite:///FILE, postgresql://USER@HOST/DB)")
    wait = s.get("wait_timeout", 3600.0)
    if isinstance(wait, bool) or not isinstance(wait, int | float) or not wait >= 0:
        raise TuneError(f"tune.wait_timeout = {wait!r}: expected seconds >= 0")
    return TuneSpec(
        name=name, experiment=tuple(experiment), params=params, objectives=tuple(objectives),
        aggregate=agg, constraints=constraints, over=tuple(over),
        trials=_int("trials", s.get("trials", 100), 1), batch=_int("batch", s.get("batch", 32), 1),
        seed=_int("seed", s.get("seed", 0), 0), sampler=sampler, storage=storage,
        wait_timeout=float(wait), over_text=tuple(over_text))


# --------------------------------------------------------------------------------------------
# Experiments of a trial
# --------------------------------------------------------------------------------------------
@dataclass
class Base:
    """The composed experiment of one IC of the study (``tune.over``), as plain containers."""

    container: dict
    choices: dict
    overrides: list[str]


def _set(container: dict, key: str, value: Any) -> dict:
    """A copy of ``container`` with the dotted ``key`` set (only the dicts on its path are
    copied; nothing downstream mutates an experiment)."""
    out = dict(container)
    node = out
    parts = key.split(".")
    for p in parts[:-1]:
        node[p] = dict(node.get(p) or {})
        node = node[p]
    node[parts[-1]] = value
    return out


def _has(container: dict, key: str) -> bool:
    node: Any = container
    for p in key.split("."):
        if not isinstance(node, dict) or p not in node:
            return False
        node = node[p]
    return True


def compose_bases(spec: TuneSpec) -> list[Base]:
    """Compose the experiment once, then one :class:`Base` per combination of ``over``."""
    import itertools

    from ..compose import compose_container, hydra_context

    with hydra_context():
        plain, choices = compose_container(list(spec.experiment))
    bases = []
    for combo in itertools.product(*(vals for _, vals in spec.over)):
        container = plain
        ovs = list(spec.experiment)
        for (key, _), value in zip(spec.over, combo, strict=True):
            if not _has(plain, key):
                raise TuneError(f"tune.over.{key}: no such key in the composed experiment")
            container = _set(container, key, copy.deepcopy(value))
            ovs.append(f"{key}={value}")
        bases.append(Base(container, choices, ovs))
    return bases


def _params_overrides(params: Mapping[str, Any]) -> list[str]:
    return [f"{k}={v!r}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items()]


def trial_experiments(bases: Sequence[Base], params: Mapping[str, Any]
                      ) -> tuple[list[dict], list[dict]]:
    """The experiments (one per IC) and their metadata of one trial's parameter values."""
    from ..compose import experiment_from_container

    exps, metas = [], []
    extra = _params_overrides(params)
    for b in bases:
        container = b.container
        for key, value in params.items():
            container = _set(container, key, value)
        exp, meta = experiment_from_container(container, b.choices, b.overrides + extra)
        exps.append(exp)
        metas.append(meta)
    return exps, metas


def check_space(spec: TuneSpec, bases: Sequence[Base]) -> None:
    """Every tuned key exists, and the law accepts each end of every range (a gain that must
    be > 0 with interval(-1, 5) stops here, naming the key and value, before anything runs)."""
    from ..experiment import prepare

    ctrl = bases[0].container.get("controller") or {}
    for p in spec.params:
        if not _has(bases[0].container, p.key):
            gains = ", ".join(k for k in ctrl if k != "_target_")
            raise TuneError(f"tune.params.{p.key}: no such key in the composed experiment "
                            f"(the law {ctrl.get('_target_')} has {gains})")
    mid = {p.key: (p.low if p.kind == "interval" else p.values[0]) for p in spec.params}
    exps, _ = trial_experiments(bases[:1], {})  # the experiment as composed
    try:
        prepare(exps[0])
    except ConfigError as exc:
        raise TuneError(f"experiment: {exc}") from None
    for p in spec.params:
        for v in p.extremes():
            exps, _ = trial_experiments(bases[:1], {**mid, p.key: v})
            try:
                prepare(exps[0])
            except ConfigError as exc:
                raise TuneError(f"tune.params.{p.key}: the range reaches {v!r}, which the "
                                f"experiment rejects: {exc}") from None


# --------------------------------------------------------------------------------------------
# Aggregates, objectives, constraints
# --------------------------------------------------------------------------------------------
def aggregate(values: Sequence[float], how: str) -> float:
    """The aggregate of one metric over a trial's runs (one per IC): ``max`` (worst case, the
    default), ``mean``, ``median`` or ``qNN`` (the NN % quantile, numpy's linear rule). A NaN
    (a failed run's metric) makes the aggregate NaN; inf (never settled) stays inf."""
    a = np.asarray(values, dtype=float)
    if a.size == 0 or np.isnan(a).any():
        return math.nan
    if how == "max":
        return float(a.max())
    if how == "mean":
        return float(a.mean())
    if how == "median":
        return float(np.median(a))
    return float(np.quantile(a, float(how[1:]) / 100.0))


def evaluate(spec: TuneSpec, runs: pd.DataFrame) -> tuple[list[float], dict[str, float]]:
    """Objective values and constraint values (feasible <= 0) of one trial's run records."""
    return _evaluate(spec, _columns(spec, runs))


#: the column of :func:`_columns` that says a run ended ``ok`` and settled
_SETTLED_OK = "settled_ok"


def _columns(spec: TuneSpec, runs: pd.DataFrame) -> dict[str, np.ndarray]:
    """What :func:`evaluate` reads of run records, as arrays (built once per ask-batch, then
    sliced per trial): each objective's and constraint's metric, and ``settled_ok``."""
    names = dict.fromkeys([*spec.objectives,
                           *(c.metric for c in spec.constraints if c.metric != "settled")])
    cols = {m: np.asarray(runs[m], dtype=float) for m in names}
    settled = pd.Series(runs["settled"], dtype=object).fillna(False).astype(bool).to_numpy()
    cols[_SETTLED_OK] = (np.asarray(runs["status"], dtype=object) == "ok") & settled
    return cols


def _evaluate(spec: TuneSpec, cols: Mapping[str, np.ndarray]
              ) -> tuple[list[float], dict[str, float]]:
    values = [aggregate(cols[o], spec.aggregate) for o in spec.objectives]
    cons = {}
    for c in spec.constraints:
        if c.metric == "settled":
            cons[c.key] = float((~cols[_SETTLED_OK]).sum())  # the runs that did not settle
            continue
        v = aggregate(cols[c.metric], spec.aggregate)
        if math.isnan(v):
            cons[c.key] = math.inf  # a failed run's metric: not known to hold
        else:
            cons[c.key] = v - c.bound if c.op == "<=" else c.bound - v
    return values, cons


# --------------------------------------------------------------------------------------------
# Storage
# --------------------------------------------------------------------------------------------
def study_dir(store_root: str | os.PathLike, name: str) -> Path:
    """``<store>/tune/<study>``: the journal and the study table."""
    return Path(store_root) / "tune" / name


def journal_backend(path: str | os.PathLike):
    """Optuna's journal file (``JournalFileBackend``, its ``JournalFileSymlinkLock``), each
    operation appended under the lock exactly as Optuna writes it, but made durable with one
    ``fsync`` per :meth:`sync` (nhstab calls it once per ask-batch) instead of one per
    operation (about ten per trial: the trial, each parameter, attributes, the tell).

    A killed process loses nothing (its writes are in the OS's page cache, and on NFS the
    ``close`` before the lock's release sends them to the server, so other hosts see them);
    only a machine crash can lose the operations since the last :meth:`sync`, which the next
    ``nhstab tune`` treats like a killed batch (docs/tuning.md, "Where a study lives"). The
    file stays Optuna's format: ``JournalFileBackend`` reads and shares it.
    """
    from optuna.storages.journal import JournalFileBackend, JournalFileSymlinkLock

    class BatchSyncedJournal(JournalFileBackend):
        def __init__(self, file_path: str) -> None:
            self.lock = JournalFileSymlinkLock(file_path)
            self.path = file_path
            self.stats = JournalStats()
            super().__init__(file_path, lock_obj=self.lock)

        def append_logs(self, logs: list[dict[str, Any]]) -> None:
            t0 = time.perf_counter()
            data = ("\n".join(json.dumps(log, separators=(",", ":")) for log in logs)
                    + "\n").encode("utf-8")
            self.lock.acquire()
            try:
                with open(self.path, "ab") as f:
                    f.write(data)
            finally:
                self.lock.release()
            self.stats.writes += 1
            self.stats.write_s += time.perf_counter() - t0

        def sync(self) -> None:
            """fsync the journal: every operation appended so far survives a crash."""
            t0 = time.perf_counter()
            with open(self.path, "ab") as f:
                os.fsync(f.fileno())
            self.stats.syncs += 1
            self.stats.sync_s += time.perf_counter() - t0

    return BatchSyncedJournal(str(path))


@dataclass
class JournalStats:
    """What the journal cost this process: appended operations (each under the lock) and
    fsyncs, with their seconds (the storage's share of Optuna's time, ``tune: time:``)."""

    writes: int = 0
    write_s: float = 0.0
    syncs: int = 0
    sync_s: float = 0.0


class _Database:
    """The journal's stand-in for a database storage (``tune.storage``), which commits each
    operation itself: nothing to sync, nothing counted."""

    stats = JournalStats()

    def sync(self) -> None:
        pass


def _storage(spec: TuneSpec, store_root: str):
    """The study's Optuna storage and its journal (:func:`journal_backend`; a stand-in with
    the same ``sync`` and ``stats`` for a database)."""
    import optuna

    if spec.storage is not None:
        return spec.storage, _Database()
    d = study_dir(store_root, spec.name).absolute()
    d.mkdir(parents=True, exist_ok=True)
    # an absolute path: Optuna's lock is a symlink to it, and it finds a killed holder's stale
    # lock (grace period 30 s) by stat()-ing through the link, which a relative target breaks
    # (the next process then waits forever)
    backend = journal_backend(d / "journal.log")
    return optuna.storages.JournalStorage(backend), backend


def _sampler(spec: TuneSpec):
    import optuna

    kind = spec.sampler_name()
    if kind == "tpe":
        return optuna.samplers.TPESampler(seed=spec.seed)
    if kind == "nsgaii":
        return optuna.samplers.NSGAIISampler(seed=spec.seed, population_size=max(spec.batch, 2))
    return optuna.samplers.RandomSampler(seed=spec.seed)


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
    ident = json.dumps(spec.identity(), sort_keys=True)
    stored = study.user_attrs.get("nhstab_spec")
    if stored is None:
        study.set_user_attr("nhstab_spec", ident)
    elif stored != ident:
        old, new = json.loads(stored), spec.identity()
        diff = next(k for k in new if old.get(k) != new[k])
        raise TuneError(f"tune.study = {spec.name!r}: this study exists with another {diff} "
                        f"({old.get(diff)!r}, now {new[diff]!r}); name a new study with "
                        "tune.study=NAME")
    journal.sync()
    return study, journal


#: seconds after which a running trial that never got its host and pid is taken as stale
#: (its process was killed between Optuna's ask and the next call, milliseconds apart)
ORPHAN_AFTER_S = 10.0


def _owner_pid(trial, host: str) -> int | None:
    """The pid of the process on ``host`` that asked ``trial`` (its user attribute ``owner``
    is ``host:pid``); None if another host asked it, or it has no owner yet."""
    o_host, _, o_pid = str(trial.user_attrs.get("owner", "")).rpartition(":")
    return int(o_pid) if o_host == host else None


def _stale(study) -> list:
    """Running trials whose process is gone: this host's with a dead pid (a killed ``nhstab
    tune``; the user attribute ``owner`` is ``host:pid``), and any that never got an owner
    within :data:`ORPHAN_AFTER_S`. Hosts are named as the store's claims name them
    (``$NHSTAB_HOST`` or the machine's name)."""
    from optuna.trial import TrialState

    from nhstab.store import hostname, pid_alive

    host = hostname()
    now = _dt.datetime.now()
    out = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if t.user_attrs.get("owner") is None:
            start = t.datetime_start
            if start is not None and (now - start).total_seconds() > ORPHAN_AFTER_S:
                out.append(t)
            continue
        pid = _owner_pid(t, host)
        if pid is not None and pid != os.getpid() and not pid_alive(pid):
            out.append(t)
    return out


def trial_table(store_root: str | os.PathLike, name: str) -> pd.DataFrame:
    """The study table: one row per trial x IC (``trial``, ``ic``, ``run_id``, ``state``,
    ``feasible``, ``value_<objective>``, ``param_<gain>``, ``constraint_<key>``, ...); the
    last row written wins for a trial that was evaluated twice (a resumed batch)."""
    files = sorted((study_dir(store_root, name) / "trials").glob("*.parquet"))
    if not files:
        return pd.DataFrame()
    df = pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)
    return df.drop_duplicates(["trial", "ic"], keep="last").sort_values(
        ["trial", "ic"]).reset_index(drop=True)


def _write_table(store_root: str, name: str, rows: list[dict]) -> Path:
    from nhstab.store import hostname

    d = study_dir(store_root, name) / "trials"
    d.mkdir(parents=True, exist_ok=True)
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S%fZ")
    path = d / f"{stamp}-{hostname()}-{os.getpid()}.parquet"
    tmp = d / f".{path.name}.tmp"
    pd.DataFrame(rows).to_parquet(tmp, index=False)
    tmp.replace(path)
    return path


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------
def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _runs_of(store, ids: Sequence[str]) -> pd.DataFrame:
    return store.load_runs(run_ids=ids).drop_duplicates("run_id", keep="last").set_index(
        "run_id")


def _batch_records(store, out) -> pd.DataFrame:
    """The records of an ask-batch's runs, one row per entry of ``out.run_ids``: the runs
    this call wrote from its own records (no read of the store), the others (stored before,
    run by another process, or not storable) from the store."""
    mine = {r["run_id"]: r for r in out.records if out.ran.get(r["run_id"]) == r["status"]}
    rest = [rid for rid in dict.fromkeys(out.run_ids) if rid not in mine]
    frames = [_runs_of(store, rest)] if rest else []
    if mine:
        frames.append(pd.DataFrame.from_records(list(mine.values())).set_index("run_id"))
    runs = frames[0] if len(frames) == 1 else pd.concat(frames)
    return runs.reindex(out.run_ids)


def _run_trials(spec: TuneSpec, store, bases, trials: list, sweep_id: str):
    """Run (or find stored) the runs of ``trials`` (one run_and_store call) and evaluate each
    trial. Returns ``(out, status, evaluated, sim_s, own_s)``: run_and_store's outcome, the
    runs' statuses, per trial ``(values, constraints)``, the seconds of the runs (simulate +
    store) and nhstab's own seconds (the trials' experiments, their evaluation)."""
    from ..execute import run_and_store

    t_own = time.perf_counter()
    exps, metas = [], []
    for t in trials:
        e, m = trial_experiments(bases, t.params)
        exps += e
        metas += m
    t0 = time.perf_counter()
    own_s = t0 - t_own
    out = run_and_store(store, exps, metas, sweep_id=sweep_id)
    if out.busy:
        missing, held = store.wait_for(out.busy, timeout=spec.wait_timeout)
        if missing:
            raise TuneError(f"tune.wait_timeout = {spec.wait_timeout:g}: {len(missing)} run(s) "
                            "held by another process are still not stored")
    t_own = time.perf_counter()
    sim_s = t_own - t0
    runs = _batch_records(store, out)
    cols = _columns(spec, runs)
    status = runs["status"].tolist()
    n_ic = len(bases)
    evaluated = [_evaluate(spec, {k: v[i * n_ic:(i + 1) * n_ic] for k, v in cols.items()})
                 for i in range(len(trials))]
    return out, status, evaluated, sim_s, own_s + time.perf_counter() - t_own


def _write_rows(store_root: str, spec: TuneSpec, trials: list, evaluated: list,
                states: list[str], run_ids: list[str], status: list[str], sweep_id: str) -> None:
    """The study table's rows of ``trials`` (one per trial x IC), as one file."""
    from nhstab.store import hostname

    rows = []
    n_ic = len(run_ids) // max(len(trials), 1)
    host, pid = hostname(), os.getpid()
    now = _dt.datetime.now(_dt.UTC)
    for i, (t, (values, cons), state) in enumerate(zip(trials, evaluated, states, strict=True)):
        feasible = all(v <= 0 for v in cons.values())
        for j, rid in enumerate(run_ids[i * n_ic:(i + 1) * n_ic]):
            row = {"study": spec.name, "trial": t.number, "ic": j, "run_id": rid,
                   "state": state, "feasible": feasible, "status": status[i * n_ic + j]}
            row.update({f"value_{o}": v for o, v in zip(spec.objectives, values, strict=True)})
            row.update({p.column: t.params[p.key] for p in spec.params})
            row.update({f"constraint_{k}": v for k, v in cons.items()})
            row.update({"sweep_id": sweep_id, "host": host, "pid": pid, "recorded_at": now})
            rows.append(row)
    _write_table(store_root, spec.name, rows)


def _evaluate_batch(study, spec: TuneSpec, store, bases, trials: list, sweep_id: str,
                    all_ids: list[str], sync) -> dict:
    """Run one ask-batch's runs (one run_and_store call), tell Optuna, make the journal
    durable (``sync``: one fsync for the batch's operations), write the table. Returns the
    batch's counts and seconds: ``seconds`` (runs: simulate + store), ``tell_s`` (Optuna's
    constraints and tells, the sync), ``own_s`` (nhstab's: the trials' experiments, their
    evaluation, the study table). A kill between the tells and the table leaves told trials
    without rows: the next ``nhstab tune`` writes them (:func:`_mend_table`)."""
    from optuna.trial import TrialState

    out, status, evaluated, sim_s, own_s = _run_trials(spec, store, bases, trials, sweep_id)
    all_ids += out.run_ids
    t_tell = time.perf_counter()
    states = []
    for t, (values, cons) in zip(trials, evaluated, strict=True):
        for key, v in cons.items():
            t.set_constraint(key, v)
        if any(math.isnan(v) for v in values):
            study.tell(t, state=TrialState.FAIL)
            states.append("FAIL")
        else:
            study.tell(t, values)
            states.append("COMPLETE")
    sync()
    t_own = time.perf_counter()
    tell_s = t_own - t_tell
    _write_rows(store.root, spec, trials, evaluated, states, out.run_ids, status, sweep_id)
    own_s += time.perf_counter() - t_own
    return {"trials": len(trials), "runs": len(out.run_ids),
            "distinct": len(set(out.run_ids)), "ran": len(out.ran), "stored": len(out.stored),
            "seconds": sim_s, "tell_s": tell_s, "own_s": own_s}


def _mend_table(study, spec: TuneSpec, store, bases, sweep_id: str) -> int:
    """Write the table rows of finished trials that have none: a process killed after
    telling Optuna and before writing its table (the tells of a batch come first, so that a
    kill never leaves rows for a trial Optuna does not hold as finished). Their runs are
    stored (a trial is told after its runs are), so this reads them back and runs nothing;
    trials of a live process on this host are left to it. Returns the trials mended."""
    from optuna.trial import TrialState

    from nhstab.store import hostname, pid_alive

    table = trial_table(store.root, spec.name)
    have = set(table["trial"]) if len(table) else set()
    host = hostname()
    todo = []
    for t in study.get_trials(deepcopy=False,
                              states=(TrialState.COMPLETE, TrialState.FAIL)):
        if t.number in have or f"{_REQUEUED}{t.number}" in study.user_attrs:
            continue  # written, or failed only because its process was killed (asked again)
        pid = _owner_pid(t, host)
        if pid is not None and pid != os.getpid() and pid_alive(pid):
            continue  # its process is writing it now
        todo.append(t)
    if todo:
        out, status, evaluated, _, _ = _run_trials(spec, store, bases, todo, sweep_id)
        states = [t.state.name for t in todo]
        _write_rows(store.root, spec, todo, evaluated, states, out.run_ids, status, sweep_id)
    return len(todo)


def _count(study) -> int:
    """Trials that count against the budget: finished or running, less those failed only
    because their process was killed (each was asked again, :func:`_requeue`)."""
    from optuna.trial import TrialState

    states = tuple(getattr(TrialState, s) for s in _COUNTED)
    requeued = sum(1 for k in study.user_attrs if k.startswith(_REQUEUED))
    return len(study.get_trials(deepcopy=False, states=states)) - requeued


def _requeue(study, stale: list) -> None:
    """Fail the trials of a killed process and enqueue their parameters again (Optuna's
    public API: only the process that asked a trial holds it; ``tell`` by number and
    ``enqueue_trial`` work from any process). The next ask-batch evaluates them first; their
    runs are found in the store, not re-run."""
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.trial import TrialState

    for t in stale:
        try:
            study.tell(t.number, state=TrialState.FAIL)
        except (UpdateFinishedTrialError, ValueError, RuntimeError):
            continue  # another process recovered it first
        study.set_user_attr(f"{_REQUEUED}{t.number}", True)
        study.enqueue_trial(t.params, user_attrs={"requeued_from": t.number})


def _best_text(study, spec: TuneSpec) -> str:
    try:
        if len(spec.objectives) == 1:
            b = study.best_trial
            return f"best {spec.objectives[0]} {b.values[0]:.4g} (trial {b.number})"
        return f"Pareto set {len(study.best_trials)} trial(s)"
    except ValueError:
        return "no feasible trial yet"


def run_study(store_root: str, spec: TuneSpec, *, progress=_say) -> dict:
    """Run (or resume, or join) the study until it holds ``spec.trials`` trials.

    Returns a dict: ``study`` (the Optuna study), ``bases``, ``sweep_id``, ``run_ids`` (of this
    call), ``recovered`` (trials of a killed process evaluated again), ``batches`` (per batch:
    runs, distinct, ran, stored, seconds) and ``seconds``.
    """
    from nhstab.store import Store, hostname

    from ..execute import check_interrupt
    from ..sweep import new_sweep_id, remove_leftovers

    t0 = time.perf_counter()
    bases = compose_bases(spec)
    check_space(spec, bases)
    store = Store(store_root)
    study, journal = _open_study(spec, store_root)
    sync = journal.sync
    sweep_id = f"tune-{spec.name}-{new_sweep_id()}"  # the planner's format, named
    dists = {p.key: p.distribution() for p in spec.params}
    ids: list[str] = []
    batches = []
    stale = _stale(study)
    host, pid = hostname(), os.getpid()
    res = {"study": study, "bases": bases, "sweep_id": sweep_id, "run_ids": ids,
           "recovered": len(stale), "batches": batches}

    def manifest(state: str) -> None:
        store.write_sweep_manifest(sweep_id, list(dict.fromkeys(ids)), {
            "command": " ".join(["nhstab", *sys.argv[1:]]), "kind": "tune",
            "study": spec.name, "state": state, "n_jobs": len(ids)})

    t_loop = time.perf_counter()
    try:
        if stale:
            _requeue(study, stale)
            progress(f"tune: {spec.name}: {len(stale)} trial(s) of a killed process are asked "
                     "again (their stored runs are reused)")
        mended = _mend_table(study, spec, store, bases, sweep_id)
        if mended:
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
                t = study.ask(dists)
                t.set_user_attr("owner", f"{host}:{pid}")  # one journal write (~0.2 ms, no fsync)
                trials.append(t)
            t_ask = time.perf_counter() - t_ask
            info = _evaluate_batch(study, spec, store, bases, trials, sweep_id, ids, sync)
            info["ask_s"] = t_ask
            batches.append(info)
            manifest("running")
            progress(f"tune: {spec.name}: trials {trials[0].number}-{trials[-1].number} "
                     f"({info['runs']} runs, {info['ran']} ran, {info['stored']} already "
                     f"stored) in {info['seconds']:.1f} s; {_count(study)}/{spec.trials} "
                     f"trials; {_best_text(study, spec)}")
    finally:
        sync()  # what was asked before an interrupt is durable too
        if ids:
            manifest("running")
    manifest("finished")
    remove_leftovers(store, "nhstab")  # a killed process's unpublished segments (like a sweep)
    res["loop_s"] = time.perf_counter() - t_loop
    res["journal"] = journal.stats
    res["seconds"] = time.perf_counter() - t0
    return res


# --------------------------------------------------------------------------------------------
# Outputs: gains files, the shown runs, the report
# --------------------------------------------------------------------------------------------
def best_trials(study, spec: TuneSpec) -> list:
    """The best feasible trial (one objective) or the feasible Pareto set (by first
    objective); [] when no trial met the constraints."""
    try:
        if len(spec.objectives) == 1:
            return [study.best_trial]
        return sorted(study.best_trials, key=lambda t: (t.values[0], t.number))
    except ValueError:
        return []


def gains_name(spec: TuneSpec, trial, n_best: int) -> str:
    """``<study>`` for the single best trial, ``<study>_t<number>`` for a Pareto member."""
    return spec.name if n_best == 1 and len(spec.objectives) == 1 else \
        f"{spec.name}_t{trial.number}"


def _yaml_value(v: Any) -> str:
    return json.dumps(v) if not isinstance(v, float) else repr(v)


def write_gains(out_dir: Path, spec: TuneSpec, base: Base, trial, name: str) -> Path:
    """``OUT/gains/<name>.yaml``: the whole controller section of the trial (every gain, the
    tuned ones set), so that ``gains=<name>`` alone gives the trial's law whatever the case's
    own gains file says; header comments say where it came from and how to run it."""
    exps, _ = trial_experiments([base], trial.params)
    ctrl = exps[0]["controller"]
    overrides = " ".join(o for o in spec.experiment)
    over = " ".join(f"'{k}={v}'" for k, v in spec.over_text)
    vals = ", ".join(f"{o} {v:.6g}" for o, v in zip(spec.objectives, trial.values, strict=True))
    lines = [
        "# @package controller",
        f"# Tuned by `nhstab tune` (study {spec.name}, trial {trial.number}): {vals}",
        f"# ({spec.aggregate} over {len_over(spec)} run(s); constraints: "
        f"{', '.join(c.text for c in spec.constraints) or 'none'}).",
        f"# Run it: nhstab-run {'-m ' if spec.over else ''}--config-dir {out_dir} {overrides} "
        f"gains={name}{(' ' + over) if over else ''}",
    ]
    for k, v in ctrl.items():
        if k == "_target_":
            continue
        if isinstance(v, dict):
            lines.append(f"{k}:")
            lines += [f"  {kk}: {_yaml_value(vv)}" for kk, vv in v.items()]
        else:
            lines.append(f"{k}: {_yaml_value(v)}")
    path = out_dir / "gains" / f"{name}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
    return path


def len_over(spec: TuneSpec) -> int:
    """The number of runs per trial (the product of the ``over`` value counts)."""
    return int(np.prod([len(v) for _, v in spec.over])) if spec.over else 1


def importances(study, spec: TuneSpec) -> dict[str, dict[str, float]]:
    """Optuna's parameter importances per objective (its default evaluator), on the completed
    trials; an objective it cannot rate (too few trials, one parameter value) is left out."""
    import warnings

    import optuna

    out = {}
    if len(spec.params) < 2:
        return out
    # PED-ANOVA says it rates importance for low values: what minimized objectives are
    warnings.filterwarnings("ignore", message="PedAnovaImportanceEvaluator computes",
                            category=UserWarning)
    for i, o in enumerate(spec.objectives):
        done = [t for t in study.get_trials(deepcopy=False)
                if t.state == optuna.trial.TrialState.COMPLETE and math.isfinite(t.values[i])]
        if len(done) < 2:
            continue
        try:
            imp = optuna.importance.get_param_importances(
                study, target=lambda t, i=i: t.values[i] if math.isfinite(t.values[i])
                else math.nan)
        except (ValueError, RuntimeError, ZeroDivisionError):
            continue
        out[o] = {k: float(v) for k, v in imp.items() if math.isfinite(v)}
    return out


def shown_runs(store, spec: TuneSpec, bases: Sequence[Base], best: list, sweep_id: str
               ) -> list[tuple[str, str]]:
    """(label, run id) of the runs whose trajectories the report draws: up to four of the best
    trials, each at the IC where its first objective is worst, beside the experiment's own
    gains (the thesis's for a case) at that IC. Runs stored without trajectories
    (``sim.store_trajectory=false``, the box studies) are run again with them (new run ids)."""
    from ..execute import run_and_store

    if not best:
        return []
    table = trial_table(store.root, spec.name)
    picks = best[:4]
    exps, metas, labels = [], [], []
    for t in picks:
        rows = table[table["trial"] == t.number]
        runs = _runs_of(store, rows["run_id"].tolist()).reindex(rows["run_id"])
        worst = int(np.nanargmax(np.where(np.isfinite(runs[spec.objectives[0]].astype(float)),
                                          runs[spec.objectives[0]].astype(float), np.inf)))
        e, m = trial_experiments([bases[worst]], t.params)
        ref, ref_m = trial_experiments([bases[worst]], {})
        for exp, meta, label in ((e[0], m[0], f"trial {t.number}"),
                                 (ref[0], ref_m[0], "experiment's own gains")):
            exp = _set(exp, "sim.store_trajectory", True)
            ic = f" (IC {worst})" if len(bases) > 1 else ""
            exps.append(exp)
            metas.append(meta)
            labels.append(label + ic)
    out = run_and_store(store, exps, metas, sweep_id=sweep_id + "-shown")
    seen, shown = set(), []
    for label, rid in zip(labels, out.run_ids, strict=True):
        if rid not in seen:
            seen.add(rid)
            shown.append((label, rid))
    return shown


def write_outputs(store_root: str, spec: TuneSpec, res: dict, out_dir: str | Path,
                  command: str) -> dict:
    """Gains files of the best trial or the Pareto set, and the HTML report."""
    import reports.tune
    from nhstab.store import Store

    store = Store(store_root)
    out = Path(out_dir)
    study, bases = res["study"], res["bases"]
    best = best_trials(study, spec)
    gains = [(t.number, write_gains(out, spec, bases[0], t, gains_name(spec, t, len(best))))
             for t in best]
    shown = shown_runs(store, spec, bases, best, res["sweep_id"])
    table = trial_table(store_root, spec.name)
    html = reports.tune.build_tune_report(
        store, table, objectives=list(spec.objectives), params=[p.column for p in spec.params],
        best=[t.number for t in best], gains={n: str(p) for n, p in gains},
        importances=importances(study, spec), shown=shown, title=f"Tuning study {spec.name}",
        command=command, settings=_settings_rows(spec), out_path=out / "report.html")
    return {"best": best, "gains": gains, "report": html, "shown": shown}


def _settings_rows(spec: TuneSpec) -> list[tuple[str, str]]:
    sampler = spec.sampler_name()
    return [
        ("experiment", " ".join(spec.experiment) or "(nhstab-run's defaults)"),
        ("runs per trial", f"{len_over(spec)}" + (
            f" ({', '.join(f'{k}={v}' for k, v in spec.over_text)})" if spec.over else "")),
        ("search space", "; ".join(
            f"{p.key}: " + (f"{'log ' if p.log else ''}interval({p.low:g}, {p.high:g})"
                            if p.kind == "interval" else f"{p.kind}{list(p.values)}")
            for p in spec.params)),
        ("objectives", ", ".join(f"minimize {spec.aggregate} {o}" for o in spec.objectives)),
        ("constraints", ", ".join(c.text for c in spec.constraints) or "none"),
        ("sampler", f"{sampler} (seed {spec.seed}"
         + (f", population {max(spec.batch, 2)}" if sampler == "nsgaii" else "") + ")"),
        ("budget", f"{spec.trials} trials in ask-batches of {spec.batch}"),
    ]


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------
def add_parser(sub, parents) -> None:
    """The ``tune`` subcommand of ``nhstab`` (runner/cli.py)."""
    p = sub.add_parser(
        "tune", parents=parents,
        help="tune a law's gains with Optuna (batched trials, stored runs, resumable study)",
        description="Tune a law's gains with Optuna: every ask-batch of trials is one batched "
                    "simulation; every run is stored; the study lives with the store and "
                    "resumes (docs/tuning.md). Presets: " + ", ".join(preset_names()) + ".")
    p.add_argument("preset", metavar="PRESET", help="a study in conf/tune/ (e.g. "
                   "asmc_fl_1_surface_fixed) or a YAML file of the same form")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                   help="tune.<setting>=VALUE changes the study (tune.trials=200, "
                        "tune.params.controller.k1=interval(0.1,20)); anything else is a Hydra "
                        "override of the experiment (sim.horizon=20)")
    p.add_argument("--out", metavar="DIR", help="where gains/<name>.yaml and report.html go "
                   "(default ./tune/<study>)")
    p.add_argument("--no-report", action="store_true", help="write the gains files only")
    p.set_defaults(func=cmd_tune)


def cmd_tune(args: argparse.Namespace) -> int:
    from ..cli import CommandError
    from ..compose import COMPOSE_ERRORS, describe_error
    from ..execute import (
        EXIT_INTERRUPTED,
        Interrupted,
        deferred_interrupts,
        report_interrupt,
    )
    from ..schema import check_store_root

    try:
        import optuna  # noqa: F401
    except ModuleNotFoundError:
        print("nhstab: error: nhstab tune needs Optuna: pip install 'nhstab[tune]'",
              file=sys.stderr)
        return 1
    command = " ".join(["nhstab", *sys.argv[1:]]) if sys.argv[1:2] == ["tune"] else \
        "nhstab tune " + " ".join([args.preset, *args.overrides])
    try:
        check_store_root(args.store, "--store")
        spec = load_spec(args.preset, args.overrides)
        with deferred_interrupts():
            res = run_study(args.store, spec)
            out = None if args.no_report else write_outputs(
                args.store, spec, res, args.out or f"./tune/{spec.name}", command)
    except TuneError as exc:
        raise CommandError(str(exc)) from None
    except COMPOSE_ERRORS as exc:
        raise CommandError(describe_error(exc)) from None
    except KeyboardInterrupt as exc:  # Interrupted inside run_and_store, else between batches
        if isinstance(exc, Interrupted):
            code = report_interrupt("nhstab tune", exc.store, exc.run_ids)
        else:
            print("nhstab tune: interrupted between batches", file=sys.stderr)
            code = EXIT_INTERRUPTED
        print("nhstab tune: the study is kept (every finished batch is stored and told); run "
              "the same command again to resume it", file=sys.stderr)
        return code
    study = res["study"]
    b = res["batches"]
    if b:
        n_t = sum(x["trials"] for x in b)
        optuna_s = sum(x["ask_s"] + x["tell_s"] for x in b)
        ask_s, tell_s = sum(x["ask_s"] for x in b), sum(x["tell_s"] for x in b)
        js = res["journal"]
        print(f"tune: time: runs (simulate + store) {sum(x['seconds'] for x in b):.2f} s, "
              f"Optuna ask + tell {optuna_s:.2f} s ({1000 * optuna_s / n_t:.1f} ms per trial: "
              f"ask {1000 * ask_s / n_t:.1f}, tell {1000 * tell_s / n_t:.1f}; the journal "
              f"{1000 * (js.write_s + js.sync_s) / n_t:.1f} of it, {js.writes} writes and "
              f"{js.syncs} fsyncs in {js.write_s + js.sync_s:.2f} s), nhstab's own "
              f"{sum(x['own_s'] for x in b):.2f} s (experiments, evaluation, study table), "
              f"whole study loop {res['loop_s']:.2f} s for {n_t} trial(s)")
    print(f"tune: study {spec.name}: {len(study.trials)} trial(s) in the study, "
          f"{sum(b['runs'] for b in res['batches'])} run(s) this call "
          f"({sum(b['ran'] for b in res['batches'])} ran) in {res['seconds']:.1f} s; "
          f"{_best_text(study, spec)}; store {args.store}")
    if out is not None:
        if not out["best"]:
            print("tune: no trial met the constraints: no gains file written")
        for number, path in out["gains"]:
            print(f"gains:  {path} (trial {number})")
        print(f"report: {out['report']}")
    return 0
