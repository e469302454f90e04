"""A tuning study's settings (``tune.*``; conf/tune/), the experiments of a trial, and the
objectives and constraints its runs are scored by (docs/tuning.md; :mod:`runner.studies.tune`).
"""

from __future__ import annotations

import copy
import itertools
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

import nhstab

from ...schema import TUNE_PRESETS, ConfigError

#: the settings of a study (``tune.<name>`` on the command line)
SETTINGS = ("study", "params", "over", "objectives", "aggregate", "constraints", "trials",
            "batch", "seed", "sampler", "storage", "wait_timeout")
SAMPLERS = ("auto", "tpe", "nsgaii", "random")
_AGGREGATES = {"max": np.max, "mean": np.mean, "median": np.median}
AGGREGATES = (*_AGGREGATES, "qNN (a quantile in percent, e.g. q90)")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_CONSTRAINT = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(<=|>=)\s*(\S+)\s*$")
_QUANTILE = re.compile(r"^q(\d+(?:\.\d+)?)$")


class TuneError(ConfigError):
    """Bad input to ``nhstab tune``: one line naming the key and value (exit code 2)."""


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
        """What a resumed or shared study must match (budget, batch and seed may change)."""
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
    return Path(__file__).resolve().parents[2] / "conf" / TUNE_PRESETS  # runner/conf/tune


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
    return {key: v for k, sub in node.items()
            for key, v in _flatten(f"{prefix}.{k}" if prefix else str(k), sub).items()}


def load_spec(preset: str, overrides: Sequence[str] = ()) -> TuneSpec:
    """The study of a preset (a name in ``conf/tune/`` or a YAML file) and the command line:
    ``tune.<setting>=VALUE`` overrides change the study (docs/tuning.md), the others are
    appended to the experiment's; a bad setting is a :class:`TuneError` naming key and value."""
    from ...compose import COMPOSE_ERRORS, describe_error, parse_setting

    default_name, data = _load_file(preset)
    experiment = data.get("experiment") or []
    if not isinstance(experiment, list) or not all(isinstance(o, str) for o in experiment):
        raise TuneError(f"experiment = {experiment!r}: expected a list of Hydra overrides")
    settings = data.get("tune") or {}
    if not isinstance(settings, Mapping):
        raise TuneError(f"tune = {settings!r}: expected a mapping of the study's settings "
                        f"({', '.join(SETTINGS)})")
    settings = dict(settings)
    settings.update({k: _flatten("", settings.get(k) or {}) for k in ("params", "over")})
    experiment = [*experiment, *(ov for ov in overrides if not ov.startswith("tune."))]
    for ov in (ov for ov in overrides if ov.startswith("tune.")):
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
    if unknown := sorted(set(settings) - set(SETTINGS)):
        raise TuneError(f"tune.{unknown[0]} = {settings[unknown[0]]!r}: unknown setting "
                        f"(expected one of {', '.join(SETTINGS)})")
    return _validate(settings, experiment, default_name)


def _range(key: str, value: Any) -> dict:
    from ...compose import COMPOSE_ERRORS, describe_error, parse_setting

    text = value
    if isinstance(value, str):
        try:
            _, value = parse_setting(f"x={value}")
        except COMPOSE_ERRORS as exc:
            raise TuneError(f"{key} = {value!r}: {describe_error(exc)}") from None
    if not isinstance(value, dict):
        raise TuneError(f"{key} = {value!r}: expected a search range in Hydra's sweep syntax: "
                        "interval(LOW, HIGH), tag(log, interval(LOW, HIGH)), range(START, STOP"
                        "[, STEP]) or choice(A, B, ...)")
    if value["kind"] != "interval" and not value["values"]:
        shown = repr(text) if isinstance(text, str) else f"{value['kind']}(...)"
        raise TuneError(f"{key} = {shown}: the range is empty")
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
    return Param(key, r["kind"], log=bool(r["log"]), values=tuple(r["values"]))


def _constraint(text: Any) -> Constraint:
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


def _listed(value: Any) -> Any:
    """A setting that takes a list or one entry (``tune.objectives=settling_s``) as a list."""
    value = value or []  # an empty setting (``tune.constraints=``) is an empty list
    return [value] if isinstance(value, str) else value


def _validate(s: dict, experiment: list[str], default_name: str) -> TuneSpec:
    import nhstab.store

    name = s.get("study") or default_name
    if not isinstance(name, str) or not _NAME.match(name):
        raise TuneError(f"tune.study = {name!r}: expected a name of letters, digits, '_', '.', "
                        "'-'")
    if not s["params"]:
        raise TuneError("tune.params = {}: nothing to tune (e.g. "
                        "tune.params.controller.k1=interval(0.1,20))")
    params = tuple(_param(k, v) for k, v in s["params"].items())
    objectives = _listed(s.get("objectives"))
    if not isinstance(objectives, list) or not objectives:
        raise TuneError(f"tune.objectives = {objectives!r}: expected a list of metric names")
    for o in objectives:
        if o not in nhstab.METRIC_NAMES or o == "settled":
            why = " ('settled' is a constraint)" if o == "settled" else ""
            names = ", ".join(n for n in nhstab.METRIC_NAMES if n != "settled")
            raise TuneError(f"tune.objectives: unknown objective {o!r}{why}; a metric to "
                            f"minimize is one of {names}")
    if len(set(objectives)) != len(objectives):
        raise TuneError(f"tune.objectives = {objectives!r}: an objective is listed twice")
    agg = str(s.get("aggregate", "max"))
    q = _QUANTILE.match(agg)
    if agg not in _AGGREGATES and not (q and 0 <= float(q.group(1)) <= 100):
        raise TuneError(f"tune.aggregate = {agg!r}: expected one of {', '.join(AGGREGATES)}")
    constraints = tuple(_constraint(c) for c in _listed(s.get("constraints")))
    over = {}
    for key, value in s["over"].items():
        r = _range(f"tune.over.{key}", value)
        if r["kind"] == "interval":
            raise TuneError(f"tune.over.{key} = interval(...): a set of runs needs listed values"
                            " (range(...) or choice(...))")
        if key.split(".")[0] not in nhstab.store.EXPERIMENT_KEYS or key.startswith(
                "controller."):
            raise TuneError(f"tune.over.{key}: expected an experiment key outside controller "
                            "(e.g. ic.seed)")
        over[key] = tuple(r["values"])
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
        aggregate=agg, constraints=constraints, over=tuple(over.items()),
        trials=_int("trials", s.get("trials", 100), 1), batch=_int("batch", s.get("batch", 32), 1),
        seed=_int("seed", s.get("seed", 0), 0), sampler=sampler, storage=storage,
        wait_timeout=float(wait), over_text=tuple((k, str(v)) for k, v in s["over"].items()))


class Base(NamedTuple):
    """The composed experiment of one IC of the study (``tune.over``), as plain containers."""

    container: dict
    choices: dict
    overrides: list[str]


def _set(container: dict, values: Mapping[str, Any]) -> dict:
    """A copy of ``container`` with the dotted keys of ``values`` set (only the dicts on their
    paths are copied: :func:`runner.expand.set_path`)."""
    from ...expand import set_path

    out = dict(container)
    for key, value in values.items():
        set_path(out, key, value)
    return out


def _has(container: dict, key: str) -> bool:
    node: Any = container
    for p in key.split("."):
        if not isinstance(node, dict) or p not in node:
            return False
        node = node[p]
    return True


def compose_bases(spec: TuneSpec) -> list[Base]:
    """The experiment composed once, one :class:`Base` per combination of ``over``, checked:
    every key exists, and the law accepts each end of every range (a gain that must be > 0
    with interval(-1, 5) stops here, naming the key and value, before anything runs)."""
    from ...compose import compose_container, hydra_context
    from ...experiment import prepare

    with hydra_context():
        plain, choices = compose_container(list(spec.experiment))
    for key, _ in spec.over:
        if not _has(plain, key):
            raise TuneError(f"tune.over.{key}: no such key in the composed experiment")
    ctrl = plain.get("controller") or {}
    for p in spec.params:
        if not _has(plain, p.key):
            gains = ", ".join(k for k in ctrl if k != "_target_")
            raise TuneError(f"tune.params.{p.key}: no such key in the composed experiment "
                            f"(the law {ctrl.get('_target_')} has {gains})")
    bases = []
    for combo in itertools.product(*(vals for _, vals in spec.over)):
        values = dict(zip((key for key, _ in spec.over), combo, strict=True))
        bases.append(Base(_set(plain, copy.deepcopy(values)), choices,
                          [*spec.experiment, *(f"{k}={v}" for k, v in values.items())]))
    ends = {p.key: [p.low, p.high] if p.kind == "interval" else list(p.values)
            for p in spec.params}
    low = {key: values[0] for key, values in ends.items()}
    checks = [({}, "experiment: ")] + [  # the experiment as composed, then each range's ends
        ({**low, key: v}, f"tune.params.{key}: the range reaches {v!r}, which the experiment "
                          "rejects: ") for key, values in ends.items() for v in values]
    for params, what in checks:
        exps, _ = trial_experiments(bases[:1], params)
        try:
            prepare(exps[0])
        except ConfigError as exc:
            raise TuneError(f"{what}{exc}") from None
    return bases


def trial_experiments(bases: Sequence[Base], params: Mapping[str, Any]
                      ) -> tuple[list[dict], list[dict]]:
    """The experiments (one per IC) and their metadata of one trial's parameter values."""
    from ...compose import experiment_from_container

    extra = [f"{k}={v!r}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items()]
    pairs = [experiment_from_container(_set(b.container, params), b.choices, b.overrides + extra)
             for b in bases]
    return [exp for exp, _ in pairs], [meta for _, meta in pairs]


def aggregate(values: Sequence[float], how: str) -> float:
    """The aggregate of one metric over a trial's runs (one per IC): ``max`` (worst case, the
    default), ``mean``, ``median`` or ``qNN`` (the NN % quantile, numpy's linear rule). A NaN
    (a failed run's metric) makes the aggregate NaN; inf (never settled) stays inf."""
    a = np.asarray(values, dtype=float)
    if a.size == 0 or np.isnan(a).any():
        return math.nan
    if how in _AGGREGATES:
        return float(_AGGREGATES[how](a))
    return float(np.quantile(a, float(how[1:]) / 100.0))


def evaluate(spec: TuneSpec, runs: pd.DataFrame) -> tuple[list[float], dict[str, float]]:
    """Objective values and constraint values (feasible <= 0) of one trial's run records."""
    return _evaluate(spec, _columns(spec, runs))


def _columns(spec: TuneSpec, runs: pd.DataFrame) -> dict[str, np.ndarray]:
    """What :func:`evaluate` reads of run records as arrays (built once per ask-batch, sliced
    per trial): each objective's and constraint's metric, ``settled`` (``ok`` and settled)."""
    names = dict.fromkeys([*spec.objectives,
                           *(c.metric for c in spec.constraints if c.metric != "settled")])
    cols = {m: np.asarray(runs[m], dtype=float) for m in names}
    settled = pd.Series(runs["settled"], dtype=object).fillna(False).astype(bool).to_numpy()
    cols["settled"] = (np.asarray(runs["status"], dtype=object) == "ok") & settled
    return cols


def _evaluate(spec: TuneSpec, cols: Mapping[str, np.ndarray]
              ) -> tuple[list[float], dict[str, float]]:
    values = [aggregate(cols[o], spec.aggregate) for o in spec.objectives]
    cons = {}
    for c in spec.constraints:
        if c.metric == "settled":
            cons[c.key] = float((~cols["settled"]).sum())  # the runs that did not settle
        elif math.isnan(v := aggregate(cols[c.metric], spec.aggregate)):
            cons[c.key] = math.inf  # a failed run's metric: not known to hold
        else:
            cons[c.key] = v - c.bound if c.op == "<=" else c.bound - v
    return values, cons


