"""The schema of ``nhstab-run``'s config, and the same checks on plain dicts (docs/configs.md,
"What is checked, and when"). :func:`register` stores the dataclasses below in Hydra's
ConfigStore (each fixed-shape group's YAML names its schema, ``- sim_schema``);
:func:`check_section` applies them to plain dicts without an OmegaConf pass (which costs ~1.5
ms a job), coercing as OmegaConf does, so both give the same run id. ``plant`` and
``controller`` are checked against the nhstab dataclass their ``_target_`` names
(:func:`check_component`): no second registry of plants or laws, nor of their keys."""

import dataclasses
import functools
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from nhstab.store.segments import INT_MAX, INT_MIN

from . import DEFAULT_STORE

__all__ = [
    "SimConfig", "MetricsConfig", "TermConfig", "DisturbanceConfig", "FixedIC", "RandomBoxIC",
    "StoreConfig", "SweepConfig", "ReportConfig", "CaseConfig", "RootConfig", "register",
    "ConfigError", "check_section", "check_component", "IC_KINDS", "NoUncertainty",
    "RandomUncertainty", "UNCERTAINTY_KINDS",
]


class ConfigError(ValueError):
    """Bad input in a config or experiment dict; the message names the key and the value."""


# Fixed-shape groups
@dataclass
class SimConfig:
    """``sim``: integration settings handed to :func:`nhstab.simulate` (notes §7); each key's
    meaning and allowed values: docs/configs.md, "sim". The lists (``Any``) are broadcast and
    checked by :func:`runner.sections.check_sim`."""

    horizon: float = 10.0
    dt: float = 0.001
    method: str = "rk4"
    control: str = "continuous"
    sample_period: float | None = None
    output_dt: float | None = 0.01
    divergence_bound: float = 1.0e6
    store_trajectory: bool = True
    trajectory_dtype: str = "float64"
    v_limit: Any = None
    force_limit: Any = None
    noise_std: Any = 0.0
    noise_seed: int = 0
    input_gain: Any = None
    input_bias: Any = None
    input_delay: int = 0
    rtol: float = 1.0e-9
    atol: float = 1.0e-11


@dataclass
class MetricsConfig:
    """``metrics``: the settling band max(eps_rel ||x(0)||_inf, eps_abs) (notes §6)."""

    eps_rel: float = 0.02
    eps_abs: float = 0.01


@dataclass
class TermConfig:
    """One disturbance term ``coef * state**power * kind(omega t + phase)`` (notes §4)."""

    channel: str = "d1"
    coef: float = 0.0
    kind: str = "const"
    omega: float = 0.0
    phase: float = 0.0
    state: str | None = None
    power: int = 0


@dataclass
class DisturbanceConfig:
    """``disturbance``: terms on the chained channels plus a constant x6 bias (notes §4)."""

    terms: list[TermConfig] = field(default_factory=list)
    bias: float = 0.0
    #: every term's coefficient and the bias times this factor (thesis eq. 5.16, notes §4;
    #: the robustness study's disturbance family; 1 = as given)
    scale: float = 1.0


@dataclass
class FixedIC:
    """``ic=fixed``: thesis notation [x, y, theta, x', y', theta'] and the IC mapping (§1)."""

    kind: str = "fixed"
    values: list[float] = field(default_factory=lambda: [0.0] * 6)
    mapping: str | None = None


@dataclass
class RandomBoxIC:
    """``ic=random_box``: uniform in [low, high] by ``numpy.random.default_rng(seed)``."""

    kind: str = "random_box"
    seed: int = 0
    low: list[float] = field(default_factory=lambda: [-1.0, -1.0, -0.5, -0.5, -0.5, -0.5])
    high: list[float] = field(default_factory=lambda: [1.0, 1.0, 0.5, 0.5, 0.5, 0.5])
    mapping: str | None = None


IC_KINDS = {"fixed": FixedIC, "random_box": RandomBoxIC}


@dataclass
class NoUncertainty:
    """``uncertainty=none``: the plant and the inputs as configured (issue 13)."""

    kind: str = "none"


@dataclass
class RandomUncertainty:
    """``uncertainty=random``: every perturbed quantity times ``1 + delta * u_i``, the unit
    vector ``u`` (uniform on [-1, 1]) drawn from ``seed`` alone (docs/robustness.md)."""

    kind: str = "random"
    delta: float = 0.1
    seed: int = 0
    #: any of ``plant`` (physical parameters, physical fidelity) and ``input_gain``
    perturb: list[str] = field(default_factory=lambda: ["plant"])


UNCERTAINTY_KINDS = {"none": NoUncertainty, "random": RandomUncertainty}


@dataclass
class StoreConfig:
    """``store``: where runs go, whether stored runs are run again, and how long claims last
    (docs/store.md, "Concurrency: claims")."""

    root: str = DEFAULT_STORE
    rerun: bool = False
    #: seconds a claim stays valid without a heartbeat (refreshed every lease / 4 while held)
    lease: float = 600.0
    #: seconds a sweep waits at its end for runs other processes hold (null: no limit)
    wait_timeout: float | None = 3600.0
    #: a sweep warns before it runs past this many trajectory bytes to write (null: never)
    warn_trajectory_bytes: float | None = 1.0e9


@dataclass
class SweepConfig:
    """``sweep``: metadata of a ``-m`` run (never part of a run id)."""

    id: str | None = None
    dry_run: bool = False


@dataclass
class ReportConfig:
    """``report``: a comparison report written when a sweep ends (the reports layer)."""

    enabled: bool = False
    output: str | None = None
    #: :class:`reports.ReportOptions` as a mapping, e.g. ``{sweep_threshold: 50}``
    options: dict[str, Any] = field(default_factory=dict)


@dataclass
class CaseConfig:
    """``case``: the thesis case a preset reproduces, and its claims (notes §4; metadata)."""

    name: str | None = None
    claimed_settling_s: float | None = None
    claimed_surface_s: float | None = None
    trivial_ic: bool | None = None


@dataclass
class RootConfig:
    """The primary config. ``plant``/``controller``/``ic`` are checked by their own schemas."""

    plant: Any = None
    controller: Any = None
    fidelity: str = "thesis"
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    ic: Any = None
    sim: SimConfig = field(default_factory=SimConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    store: StoreConfig = field(default_factory=StoreConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    report: ReportConfig = field(default_factory=ReportConfig)
    case: CaseConfig = field(default_factory=CaseConfig)
    #: the plant parameters the controller believes (a partial plant mapping; {} = the plant)
    belief: Any = None
    #: checked by :data:`UNCERTAINTY_KINDS`
    uncertainty: Any = None


#: each schema node by (group, option ``<name>_schema``): the fixed-shape groups by their own
#: name, ``ic`` and ``uncertainty`` one per kind (:data:`IC_KINDS`, :data:`UNCERTAINTY_KINDS`)
_GROUP_SCHEMAS = {(group, f"{name}_schema"): node for group, kinds in (
    ("sim", {"sim": SimConfig}), ("metrics", {"metrics": MetricsConfig}),
    ("disturbance", {"disturbance": DisturbanceConfig}), ("ic", IC_KINDS),
    ("store", {"store": StoreConfig}), ("report", {"report": ReportConfig}),
    ("uncertainty", UNCERTAINTY_KINDS)) for name, node in kinds.items()}

#: the (group, option) names of the schema nodes above: internal, not options a user picks
SCHEMA_OPTIONS = frozenset(_GROUP_SCHEMAS)

#: the folder of runner/conf that holds ``nhstab tune``'s studies (runner/studies/tune/): not a
#: config group of a run, so ``nhstab-run --help`` does not offer it (docs/configs.md)
TUNE_PRESETS = "tune"


def register() -> None:
    """Store the schemas in Hydra's ConfigStore (idempotent). Only the Hydra path calls this."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="nhstab_schema", node=RootConfig)
    for (group, name), node in _GROUP_SCHEMAS.items():
        cs.store(group=group, name=name, node=node)


# The same checks on plain dicts (no Hydra, no OmegaConf)
def _number(path: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{path} = {value!r}: expected a number")
    return float(value)


def _integer(path: str, value: Any) -> int:
    if isinstance(value, float) and math.isfinite(value) and value == int(value):
        value = int(value)  # an integral float is that integer, in the store's range too
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{path} = {value!r}: expected an integer")
    return _in_int_range(path, value)


def _in_int_range(path: str, value: int) -> int:
    """``value`` if the results store can hold it (a 64-bit signed integer)."""
    if not INT_MIN <= value <= INT_MAX:
        raise ConfigError(f"{path} = {value!r}: out of range (integers must lie in "
                          f"{INT_MIN}..{INT_MAX}, 64-bit)")
    return value


@functools.cache
def _coercer(typ: Any):
    """The coercion function ``(path, value) -> value`` of an annotation, as OmegaConf
    coerces (raising ConfigError), built once per annotation (a 10,000-run sweep checks every
    job's ``ic`` section: reading the annotation again for each value was ~0.1 ms per job)."""
    if typ is Any:
        return plain
    origin = typing.get_origin(typ)
    if origin is typing.Union or origin is types.UnionType:
        inner = _coercer([a for a in typing.get_args(typ) if a is not type(None)][0])
        return lambda path, value: None if value is None else inner(path, value)
    if origin is list:
        (item,) = typing.get_args(typ)
        each = _coercer(item)

        def coerce_list(path: str, value: Any) -> list:
            if not isinstance(value, list | tuple):
                raise ConfigError(f"{path} = {value!r}: expected a list")
            if item is float and all(v.__class__ is float or v.__class__ is int for v in value):
                return [float(v) for v in value]  # what _number gives each, without the path
            return [each(f"{path}[{i}]", v) for i, v in enumerate(value)]

        return coerce_list
    if dataclasses.is_dataclass(typ):
        return lambda path, value: check_section(path, value, typ)
    # a number is checked by _number or _integer, a bool or str by its type (KeyError: no other)
    words = {float: None, int: None, bool: "true or false", str: "a string"}[typ]

    def coerce_scalar(path: str, value: Any) -> Any:
        if value is None:
            raise ConfigError(f"{path} = None: expected a value ({typ.__name__})")
        if words is None:
            return (_number if typ is float else _integer)(path, value)
        if not isinstance(value, typ):
            raise ConfigError(f"{path} = {value!r}: expected {words}")
        return value

    return coerce_scalar


def plain(path: str, value: Any) -> Any:
    """``value`` as plain JSON-like data (tuples become lists); raise ConfigError otherwise."""
    if isinstance(value, int) and not isinstance(value, bool):
        return _in_int_range(path, value)
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, list | tuple):
        return [plain(f"{path}[{i}]", v) for i, v in enumerate(value)]
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ConfigError(f"{path}: key {k!r} must be a string")
            out[k] = plain(f"{path}.{k}", v)
        return out
    if hasattr(value, "item") and getattr(value, "ndim", None) == 0:  # numpy scalar
        return plain(path, value.item())
    raise ConfigError(f"{path} = {value!r}: {type(value).__name__} is not plain data (dict, list,"
                      " str, number, bool or null)")


@functools.cache
def _schema_fields(schema: type) -> tuple[dict, dict]:
    """Type hints and fields of a schema dataclass (cached: get_type_hints is slow and a
    10,000-run sweep checks every section of every run)."""
    return typing.get_type_hints(schema), {f.name: f for f in dataclasses.fields(schema)}


def _default(f: dataclasses.Field) -> Any:
    """A field's default (``dataclasses.MISSING`` when it has none)."""
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def check_section(path: str, data: Any, schema: type) -> dict:
    """Check a plain mapping against a schema dataclass; return it complete (missing keys
    take the defaults) and coerced as OmegaConf coerces (``1`` -> ``1.0`` for a float field).
    Raises :class:`ConfigError` naming ``path.key`` and the value, or the unknown keys."""
    if not isinstance(data, dict):
        raise ConfigError(f"{path} = {data!r}: expected a mapping of keys to values")
    hints, fields = _schema_fields(schema)
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {', '.join(unknown)} (known: "
                          f"{', '.join(fields)})")
    return {name: _coercer(hints[name])(f"{path}.{name}", data[name] if name in data else
                                        _default(f)) for name, f in fields.items()}


# plant and controller: the schema is the nhstab dataclass named by _target_
def resolve_target(path: str, target: Any, base: type) -> type:
    """The class named by ``path._target_``: one of nhstab's (e.g. ``nhstab.PPR``) or a
    registered plug-in (its dotted path or entry-point name, :mod:`nhstab.registry`); nothing
    else is instantiable, and nothing is imported to find out."""
    from nhstab.registry import PluginError, builtin_targets, plugins, resolve

    what = base.__name__.lower()
    if not isinstance(target, str) or not target:
        example = "nhstab.PPR" if what == "plant" else "nhstab.Backstepping"
        raise ConfigError(f"{path}._target_ = {target!r}: expected the dotted name of a nhstab"
                          f" {what} class, e.g. {example}, or a registered plug-in")
    try:
        return resolve(what, target)
    except PluginError as exc:
        raise ConfigError(f"{path}._target_ = {target!r}: {exc}") from None
    except KeyError:
        known = sorted(t for t in builtin_targets(what) if t.count(".") == 1) + sorted(
            {p.name for p in plugins(what).values()})
        raise ConfigError(f"{path}._target_ = {target!r}: not a nhstab {what} class nor a "
                          f"registered plug-in (entry-point group nhstab.{what}s); known: "
                          f"{', '.join(known)}") from None


def canonical_target(cls: type) -> str:
    """``nhstab.<Name>`` when the class is exported by nhstab, else its dotted path."""
    import nhstab

    if getattr(nhstab, cls.__name__, None) is cls:
        return f"nhstab.{cls.__name__}"
    return f"{cls.__module__}.{cls.__qualname__}"


#: the field annotations of nhstab's dataclasses (written as strings) that are plain types
_ANNOTATIONS = {"float": float, "int": int, "bool": bool, "str": str, "float|None": float | None}


def _coerce_annotated(path: str, value: Any, annotation: str) -> Any:
    """Coerce a value to an nhstab field annotation (nhstab writes them as strings)."""
    ann = annotation.replace(" ", "")
    if "Switch" in ann:
        return _switch(path, value)
    if ann == "tuple":
        return _numbers_nested(path, value)
    return _coercer(_ANNOTATIONS.get(ann, Any))(path, value)  # any other: plain data


def _numbers_nested(path: str, value: Any) -> Any:
    if isinstance(value, list | tuple):
        return [_numbers_nested(f"{path}[{i}]", v) for i, v in enumerate(value)]
    return _number(path, value)


def _switch(path: str, value: Any) -> dict:
    """A switching function (:class:`nhstab.controllers.switching.Switch`, whose fields are its
    schema) as ``{kind, width}``: a name is its ``kind``."""
    from nhstab.controllers.switching import Switch

    if isinstance(value, Switch):
        value = dataclasses.asdict(value)
    if isinstance(value, str):
        value = {"kind": value}
    known = ", ".join(f.name for f in dataclasses.fields(Switch))
    if not isinstance(value, dict):
        raise ConfigError(f"{path} = {value!r}: expected sign | sat | tanh or {{{known}}}")
    return check_section(path, value, Switch)


def check_component(path: str, data: Any, base: type) -> tuple[type, dict]:
    """Check ``plant`` or ``controller`` against the nhstab class its ``_target_`` names;
    return the class and the complete, coerced section (``_target_`` canonical, missing
    optional fields the class's defaults). Values are range-checked when the object is built.
    Raises :class:`ConfigError` naming ``path.key`` and the value."""
    if not isinstance(data, dict):
        raise ConfigError(f"{path} = {data!r}: expected a mapping with a _target_ key")
    cls = resolve_target(path, data.get("_target_"), base)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # the constructor's
    unknown = sorted(set(data) - set(fields) - {"_target_"})
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {', '.join(unknown)} for "
                          f"{canonical_target(cls)} (known: {', '.join(fields)})")
    out: dict[str, Any] = {"_target_": canonical_target(cls)}
    for name, f in fields.items():
        value = data[name] if name in data else _default(f)
        if value is dataclasses.MISSING:
            raise ConfigError(f"{path}.{name} is missing ({canonical_target(cls)} needs it)")
        out[name] = (_number(f"{path}.{name}", value) if f.metadata.get("kind") == "number"
                     else _coerce_annotated(f"{path}.{name}", value, str(f.type)))
    return cls, out
