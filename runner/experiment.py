"""The experiment: a plain dict in, validated nhstab objects out (docs/architecture.md).

An *experiment* is a plain dict with exactly the keys ``plant, controller, fidelity,
disturbance, ic, sim, metrics`` (:data:`nhstab.store.EXPERIMENT_KEYS`); its run id hashes
exactly that. Everything else (case, store, sweep, report, Hydra) is metadata kept beside the
run. Nothing here imports Hydra or OmegaConf: the batched sweeper and ``nhstab reproduce`` call
it with plain dicts and get the same experiments, hence the same ids, as the Hydra app.

Two steps, two kinds of error:

* :func:`normalize_experiment` checks structure (keys and types; :mod:`runner.schema`),
  fills defaults, coerces numbers and resolves ``ic.mapping: null`` to the fidelity's default
  (notes §1). It is idempotent, and it is what the run id is computed from.
* :func:`prepare` builds the nhstab objects (which check values: positive masses and gains,
  a non-singular PPR, an IC inside the chart domain, ...) and the ``simulate`` keywords.

Both raise :class:`~runner.schema.ConfigError`, a ``ValueError`` whose one-line message names
the config key and the value.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import nhstab
from nhstab.controllers.base import Controller
from nhstab.models import FIDELITIES, MAPPINGS
from nhstab.plants import Plant
from nhstab.simulate import ADAPTIVE_METHODS, CONTROL_MODES, FIXED_METHODS
from nhstab.store import EXPERIMENT_KEYS, OPTIONAL_KEYS, experiment_hashes, run_id, run_ids
from nhstab.trajectories import TRAJECTORY_DTYPES
from nhstab.uncertainty import (
    PHYSICAL,
    TARGETS,
    input_channels,
    perturb,
    plant_params,
    unit_vector,
)

from .schema import (
    IC_KINDS,
    UNCERTAINTY_KINDS,
    ConfigError,
    DisturbanceConfig,
    MetricsConfig,
    SimConfig,
    check_component,
    check_section,
    resolve_target,
)

__all__ = [
    "EXPERIMENT_KEYS", "normalize_experiment", "normalize_many", "experiment_id",
    "experiment_ids", "Prepared", "prepare", "prepare_many", "ic_values", "config_columns",
    "RecordColumns", "ConfigError", "Rejected", "Realized", "realize", "run_kwargs",
]

#: names of the six thesis-notation IC entries, as record columns ic_<name>
IC_NAMES = ("x", "y", "theta", "dx", "dy", "dtheta")


def _finite_positive(path: str, value: float | None, *, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if value is None or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{path} = {value!r}: must be a finite number > 0")


def _vector(path: str, value: Any, n: int, *, allow_none: bool) -> list[float] | None:
    """A scalar broadcast to ``n`` floats, or a list of ``n`` floats (None if allowed)."""
    if value is None:
        if allow_none:
            return None
        raise ConfigError(f"{path} = None: expected one number or {n}")
    if isinstance(value, bool):
        raise ConfigError(f"{path} = {value!r}: expected one number or a list of {n}")
    if isinstance(value, int | float):
        return [float(value)] * n
    if isinstance(value, list) and len(value) == n and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        return [float(v) for v in value]
    raise ConfigError(f"{path} = {value!r}: expected one number or a list of {n} numbers")


#: the per-channel sim keys (issue 13) and their nominal value
INPUT_KEYS = {"input_gain": 1.0, "input_bias": 0.0}


def _channels(path: str, value: Any, names: tuple[str, ...], nominal: float) -> list[float]:
    """An input-channel setting as one float per channel (null: the nominal value)."""
    n = len(names)
    if value is None:
        return [nominal] * n
    if isinstance(value, int | float) and not isinstance(value, bool):
        return [float(value)] * n
    if isinstance(value, list) and len(value) == n and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        return [float(v) for v in value]
    raise ConfigError(f"{path} = {value!r}: expected null, one number or a list of {n} numbers,"
                      f" one per input channel ({', '.join(names)})")


def _check_ic(ic: Any, fidelity: str) -> dict:
    if not isinstance(ic, dict):
        raise ConfigError(f"ic = {ic!r}: expected a mapping with a 'kind' key")
    kind = ic.get("kind", "fixed")
    schema = IC_KINDS.get(kind)
    if schema is None:
        raise ConfigError(f"ic.kind = {kind!r}: expected one of {', '.join(IC_KINDS)}")
    out = check_section("ic", ic, schema)
    for key in ("values", "low", "high"):
        if key in out and len(out[key]) != 6:
            raise ConfigError(
                f"ic.{key} = {out[key]!r}: expected 6 entries [x, y, theta, x', y', theta']"
            )
    if kind == "random_box":
        if out["seed"] < 0:
            raise ConfigError(f"ic.seed = {out['seed']!r}: must be an integer >= 0")
        bad = [i for i in range(6) if not out["low"][i] <= out["high"][i]]
        if bad:
            raise ConfigError(
                f"ic.low = {out['low']!r}, ic.high = {out['high']!r}: low must not exceed high"
                f" (entry {IC_NAMES[bad[0]]})"
            )
    mapping = out["mapping"]
    if mapping is None:
        mapping = "chart" if fidelity == "physical" else "positional"
    if mapping not in MAPPINGS:
        raise ConfigError(f"ic.mapping = {mapping!r}: expected one of {', '.join(MAPPINGS)}"
                          " or null (the fidelity's default)")
    out["mapping"] = mapping
    return out


class Normalized(dict):
    """A normalized experiment (:func:`normalize_experiment`'s result): a plain dict that also
    knows the plant and law classes its ``_target_`` names, so that nothing checks it again
    (normalizing it returns it as is; :func:`prepare` and :func:`config_columns` read the
    classes). Like every experiment it is not mutated after it is made."""

    plant_cls: type
    controller_cls: type


def _component_class(exp: dict, section: str) -> type:
    """The class that ``exp[section]``'s ``_target_`` names (``section``: plant or controller):
    read from a :class:`Normalized` experiment, whose sections were checked once already, else
    checked now (raising :class:`~runner.schema.ConfigError` naming the key)."""
    if type(exp) is Normalized:
        return exp.plant_cls if section == "plant" else exp.controller_cls
    return check_component(section, exp[section], Plant if section == "plant" else Controller)[0]


def normalize_experiment(experiment: Any) -> dict:
    """Check an experiment's structure and return its canonical plain form.

    Parameters
    ----------
    experiment
        A plain dict with exactly the keys :data:`EXPERIMENT_KEYS`. Sections may omit keys
        that have defaults (``sim: {}`` is the default ``sim``); ``plant`` and ``controller``
        need ``_target_`` (e.g. ``nhstab.PPR``) and, for controllers, every gain without a
        default.

    Returns
    -------
    dict
        A new dict: every key present, numbers coerced to the schema's types, ``_target_``
        canonical, ``ic.mapping`` resolved, ``sim.v_limit``/``force_limit``/``noise_std``
        broadcast to lists, ``sim.input_gain``/``input_bias`` to one float per input channel
        of the fidelity (null: 1 and 0, so an explicit nominal value is the same run).
        ``normalize_experiment(normalize_experiment(e)) == normalize_experiment(e)``.

    Raises
    ------
    ConfigError
        An unknown, missing or mistyped key, naming it and its value.
    """
    if type(experiment) is Normalized:  # checked already: the same dict, not checked again
        return experiment
    _check_keys(experiment)
    return _normalized(experiment, None)


def _check_keys(experiment: Any) -> None:
    if not isinstance(experiment, dict):
        raise ConfigError(f"experiment = {experiment!r}: expected a dict")
    unknown = sorted(set(experiment) - set(EXPERIMENT_KEYS) - set(OPTIONAL_KEYS))
    missing = [k for k in EXPERIMENT_KEYS if k not in experiment]
    if unknown:
        raise ConfigError(
            f"experiment: unknown key(s) {', '.join(unknown)} (an experiment has exactly "
            f"{', '.join(EXPERIMENT_KEYS)}; metadata such as case or store goes beside it)"
        )
    if missing:
        raise ConfigError(f"experiment: missing key(s) {', '.join(missing)}")


def _shared_lists(source: dict, out: dict, memo: dict | None) -> dict:
    """``out`` (the normalized ``source`` section) with each list value that equals the one
    normalized before from the same source list object replaced by that object: a sweep's
    swept section (its ``ic``, a new dict per job) shares its unswept lists (``low``,
    ``high``), so :func:`nhstab.store.run_ids` writes their JSON once, as for a shared
    section. ``memo``: :func:`_normalized`'s (None: nothing shared)."""
    if memo is None:
        return out
    for key, value in out.items():
        src = source.get(key)
        if type(value) is list and type(src) is list:
            k = ("list", id(src))
            hit = memo.get(k)
            if hit is not None and hit[0] is src and hit[1] == value:
                out[key] = hit[1]
            else:  # the memo holds src, so its id is not reused
                memo[k] = (src, value)
    return out


def _normalized(experiment: dict, memo: dict | None) -> dict:
    """:func:`normalize_experiment` after its top-level checks. With a ``memo`` (a dict), a
    section object seen before in the same call of :func:`experiment_ids` gives the same
    normalized section object (the jobs of a sweep share every section but the swept ones)."""
    fidelity = experiment["fidelity"]
    if fidelity not in FIDELITIES:
        raise ConfigError(f"fidelity = {fidelity!r}: expected one of {', '.join(FIDELITIES)}")

    def section(key: str, check, *depends):
        obj = experiment[key]
        if memo is None:
            return check(obj)
        k = (key, id(obj), *depends)
        hit = memo.get(k)
        if hit is None or hit[0] is not obj:  # the memo holds obj, so its id is not reused
            hit = memo[k] = (obj, check(obj))
        return hit[1]

    plant_cls, plant = section("plant", lambda v: check_component("plant", v, Plant))
    ctrl_cls, controller = section("controller",
                                   lambda v: check_component("controller", v, Controller))
    sim = section("sim", lambda v: _check_sim_section(v, fidelity, plant_cls), fidelity,
                  plant_cls)
    out = Normalized(
        plant=plant,
        controller=controller,
        fidelity=fidelity,
        disturbance=section("disturbance", _check_disturbance),
        ic=section("ic", lambda v: _shared_lists(v, _check_ic(v, fidelity), memo), fidelity),
        sim=sim,
        metrics=section("metrics", lambda v: check_section("metrics", v, MetricsConfig)),
    )
    out.plant_cls, out.controller_cls = plant_cls, ctrl_cls
    belief = _check_belief(experiment.get("belief"), plant, plant_cls, fidelity)
    if belief is not None:
        out["belief"] = belief
    uncertainty = _check_uncertainty(experiment.get("uncertainty"), fidelity)
    if uncertainty is not None:
        out["uncertainty"] = uncertainty
    return out


def _check_disturbance(value: Any) -> dict:
    dist = check_section("disturbance", value, DisturbanceConfig)
    if not (math.isfinite(dist["scale"]) and dist["scale"] >= 0):
        raise ConfigError(f"disturbance.scale = {dist['scale']!r}: must be a finite number >= 0")
    if dist["scale"] == 1.0:  # as given: not part of the id, so nominal runs hash as before
        del dist["scale"]
    return dist


def _check_belief(belief: Any, plant: dict, plant_cls: type, fidelity: str) -> dict | None:
    """The complete belief section (the plant's keys, the believed values), or None when the
    controller believes the plant (issue 13; docs/robustness.md)."""
    if belief is None or belief == {}:
        return None
    if not isinstance(belief, dict):
        raise ConfigError(f"belief = {belief!r}: expected a mapping of the plant's parameters "
                          "(e.g. belief.m=1.2) or {} (the controller believes the plant)")
    target = belief.get("_target_", plant["_target_"])
    if resolve_target("belief", target, Plant) is not plant_cls:
        raise ConfigError(f"belief._target_ = {target!r}: a belief is of the plant's class "
                          f"(plant._target_ = {plant['_target_']}); set belief to {{}} or to "
                          f"parameters of {plant['_target_']}")
    _, merged = check_component("belief", {**plant, **belief, "_target_": plant["_target_"]},
                                Plant)
    if merged == plant:
        return None
    if fidelity != "physical":
        key = next(k for k in merged if merged[k] != plant[k])
        raise ConfigError(
            f"belief.{key} = {merged[key]!r}: a belief has no meaning at {fidelity} fidelity "
            f"(its loop has no plant parameters; plant.{key} = {plant[key]!r}); a belief acts "
            "through the chart and the input map at fidelity=physical")
    return merged


def _check_uncertainty(unc: Any, fidelity: str) -> dict | None:
    """The checked ``uncertainty`` section, or None when nothing is perturbed (kind ``none``,
    or ``delta = 0``, whose draws are all the nominal run; docs/robustness.md)."""
    if unc is None:
        return None
    if not isinstance(unc, dict):
        raise ConfigError(f"uncertainty = {unc!r}: expected a mapping with a 'kind' key")
    kind = unc.get("kind", "none")
    schema = UNCERTAINTY_KINDS.get(kind)
    if schema is None:
        raise ConfigError(f"uncertainty.kind = {kind!r}: expected one of "
                          f"{', '.join(UNCERTAINTY_KINDS)}")
    out = check_section("uncertainty", unc, schema)
    if kind == "none":
        return None
    delta = out["delta"]
    if not (math.isfinite(delta) and 0 <= delta < 1):
        raise ConfigError(f"uncertainty.delta = {delta!r}: must be a number in [0, 1) (the "
                          "relative error; 1 would allow a zero parameter or gain)")
    if out["seed"] < 0:
        raise ConfigError(f"uncertainty.seed = {out['seed']!r}: must be an integer >= 0")
    perturb = out["perturb"]
    bad = [t for t in perturb if t not in TARGETS]
    if bad or not perturb or len(set(perturb)) != len(perturb):
        raise ConfigError(f"uncertainty.perturb = {perturb!r}: expected a non-empty list of "
                          f"distinct entries from {', '.join(TARGETS)}")
    if "plant" in perturb and fidelity != "physical":
        raise ConfigError(
            f"uncertainty.perturb = {perturb!r}: the plant's parameters have no meaning at "
            f"{fidelity} fidelity (its loop has none); perturb them at fidelity=physical, or "
            "set uncertainty.perturb=[input_gain]")
    out["perturb"] = [t for t in TARGETS if t in perturb]
    if delta == 0:
        return None
    return out


def _check_sim_section(value: Any, fidelity: str, plant_cls: type) -> dict:
    sim = check_section("sim", value, SimConfig)
    sim["v_limit"] = _vector("sim.v_limit", sim["v_limit"], 3, allow_none=True)
    sim["force_limit"] = _vector("sim.force_limit", sim["force_limit"], 2, allow_none=True)
    sim["noise_std"] = _vector("sim.noise_std", sim["noise_std"], 6, allow_none=False)
    channels = input_channels(fidelity, plant_cls)  # the input channels the loop applies
    for key, nominal in INPUT_KEYS.items():
        sim[key] = _channels(f"sim.{key}", sim[key], channels, nominal)
    if sim["trajectory_dtype"] not in TRAJECTORY_DTYPES:
        raise ConfigError(f"sim.trajectory_dtype = {sim['trajectory_dtype']!r}: one of "
                          + ", ".join(TRAJECTORY_DTYPES))
    if sim["trajectory_dtype"] == "float64":  # the default: not part of the id (ids as before)
        del sim["trajectory_dtype"]
    return sim


def experiment_id(experiment: dict) -> str:
    """The run id of an experiment (normalized first): :func:`nhstab.store.run_id`."""
    return run_id(normalize_experiment(experiment))


def experiment_ids(experiments: Sequence[dict]) -> list[str]:
    """:func:`experiment_id` of each experiment, equal to it one by one, but a section object
    that several experiments share (a sweep's jobs share every section but the swept ones,
    runner/sweep.py) is checked and written as canonical JSON once: identifying a 10,000-run
    sweep cost ~1 ms per job, most of it re-checking identical sections.

    Raises
    ------
    ConfigError
        As :func:`normalize_experiment`, for the first bad experiment.
    """
    memo: dict = {}
    normalized = []
    for exp in experiments:
        if type(exp) is not Normalized:  # a Normalized one is checked already
            _check_keys(exp)
            exp = _normalized(exp, memo)
        normalized.append(exp)
    return run_ids(normalized)


def normalize_many(experiments: Sequence[Any]) -> list[Any]:
    """:func:`normalize_experiment` of each experiment — the :class:`Normalized` dict, or the
    :class:`~runner.schema.ConfigError` it raises — with a section object several experiments
    share checked once and its normalized section shared (as :func:`experiment_ids` does), so
    that :func:`run_ids` and :func:`prepare_many` then write, build and hash it once too.
    A :class:`Normalized` experiment is kept as is; anything that is not a dict is returned as
    given (its failed record says why)."""
    memo: dict = {}
    out: list[Any] = []
    for exp in experiments:
        if type(exp) is Normalized or not isinstance(exp, dict):
            out.append(exp)
            continue
        try:
            _check_keys(exp)
            out.append(_normalized(exp, memo))
        except ConfigError as exc:
            out.append(exc)
    return out


def ic_values(ic: dict) -> np.ndarray:
    """The thesis-notation IC [x, y, theta, x', y', theta'] of a normalized ``ic`` section.

    ``random_box`` draws ``numpy.random.default_rng(seed).uniform(low, high)``: the same seed
    and bounds give the same IC on every machine and in every process.
    """
    if ic["kind"] == "random_box":
        rng = np.random.default_rng(ic["seed"])
        return rng.uniform(np.asarray(ic["low"], float), np.asarray(ic["high"], float))
    return np.asarray(ic["values"], dtype=float)


@dataclass(frozen=True, eq=False)
class Prepared:
    """An experiment ready to simulate: its id, the nhstab objects and the ``simulate`` keywords.

    ``batch_key`` is equal for experiments that :func:`nhstab.simulate` can run as one batch
    (same fidelity, plant class, law and parameter layout, and identical batch-wide settings).
    """

    experiment: dict
    run_id: str
    model: nhstab.Model
    controller: Controller
    disturbance: nhstab.Disturbance
    ic: np.ndarray
    x0: np.ndarray
    sim_kwargs: dict
    noise_seed: int
    batch_key: tuple = field(repr=False)
    #: the true and believed plant sections (:func:`realize`), for the record's columns
    realized: Realized | None = field(default=None, repr=False)
    #: the run's input-channel gains and biases, one per channel: sim.input_gain times the
    #: drawn gains of ``uncertainty.perturb=[input_gain]`` (:func:`realize`), sim.input_bias;
    #: per run, like noise_seed, so that runs differing only in them share a batch
    input_gain: tuple[float, ...] = ()
    input_bias: tuple[float, ...] = ()


def _applied_gains(configured: list[float], drawn: tuple[float, ...] | None
                   ) -> tuple[float, ...]:
    """The gains the loop applies: ``sim.input_gain`` times the drawn gains, channel by
    channel (docs/robustness.md)."""
    if drawn is None:
        return tuple(configured)
    return tuple(c * d for c, d in zip(configured, drawn, strict=True))


def run_kwargs(batch: list[Prepared]) -> dict:
    """The per-run keywords of :func:`nhstab.simulate` for a batch of prepared experiments
    (the batch-wide ones are ``batch[0].sim_kwargs``)."""
    return dict(noise_seed=[p.noise_seed for p in batch],
                input_gain=[list(p.input_gain) for p in batch],
                input_bias=[list(p.input_bias) for p in batch])


def _check_sim(sim: dict, metrics: dict) -> None:
    """Range checks of ``sim`` and ``metrics`` with config-key names (what simulate would say
    later, said before any job runs)."""
    methods = FIXED_METHODS + ADAPTIVE_METHODS
    if sim["method"] not in methods:
        raise ConfigError(f"sim.method = {sim['method']!r}: expected one of {', '.join(methods)}")
    if sim["control"] not in CONTROL_MODES:
        raise ConfigError(
            f"sim.control = {sim['control']!r}: expected one of {', '.join(CONTROL_MODES)}"
        )
    _finite_positive("sim.dt", sim["dt"])
    dt = sim["dt"]
    for key in ("horizon", "output_dt", "sample_period"):
        value = sim[key]
        if value is None and key != "horizon":
            continue
        _finite_positive(f"sim.{key}", value)
        n = round(value / dt)
        if n < 1 or abs(n * dt - value) > 1e-9 * max(1.0, value):
            raise ConfigError(f"sim.{key} = {value!r}: must be a whole multiple of sim.dt = {dt!r}")
    if sim["control"] == "sampled" and sim["sample_period"] is None:
        raise ConfigError("sim.sample_period = None: sim.control = sampled needs a sample period")
    if sim["method"] in ADAPTIVE_METHODS and sim["control"] != "continuous":
        raise ConfigError(
            f"sim.method = {sim['method']!r} (adaptive) needs sim.control = continuous, got "
            f"{sim['control']!r}"
        )
    for key in ("divergence_bound", "rtol", "atol"):
        _finite_positive(f"sim.{key}", sim[key])
    for key in ("v_limit", "force_limit"):
        if sim[key] is not None and any(not v > 0 for v in sim[key]):
            raise ConfigError(f"sim.{key} = {sim[key]!r}: every limit must be > 0 (or null)")
    if any(not (math.isfinite(v) and v >= 0) for v in sim["noise_std"]):
        raise ConfigError(f"sim.noise_std = {sim['noise_std']!r}: must be finite and >= 0")
    if sim["noise_seed"] < 0:
        raise ConfigError(f"sim.noise_seed = {sim['noise_seed']!r}: must be >= 0")
    for key in INPUT_KEYS:
        if not all(math.isfinite(v) for v in sim[key]):
            raise ConfigError(f"sim.{key} = {sim[key]!r}: every entry must be finite")
    if sim["input_delay"] < 0:
        raise ConfigError(f"sim.input_delay = {sim['input_delay']!r}: must be a whole number"
                          " of control periods >= 0")
    if sim["input_delay"] > 0 and sim["control"] != "sampled":
        raise ConfigError(f"sim.input_delay = {sim['input_delay']!r}: needs sim.control ="
                          f" sampled (a delay counts control periods), got {sim['control']!r}")
    for key in ("eps_rel", "eps_abs"):
        _finite_positive(f"metrics.{key}", metrics[key])


def _build(section: str, target: str, fn):
    try:
        return fn()
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{section} ({target}): {exc}") from None


class Rejected(ConfigError):
    """A random draw whose plant is invalid (docs/robustness.md): recorded as a run of status
    ``rejected`` with the reason, never simulated and never scored as the law's failure."""

    def __init__(self, message: str, realized: Realized):
        super().__init__(message)
        self.realized = realized

    @classmethod
    def of(cls, exp: dict, why: str, realized: Realized) -> Rejected:
        unc = exp["uncertainty"]
        return cls(f"uncertainty: the draw of uncertainty.seed = {unc['seed']} at "
                   f"uncertainty.delta = {unc['delta']!r} {why}", realized)


@dataclass(frozen=True)
class Realized:
    """What a normalized experiment's belief and uncertainty make of its plant (issue 13).

    ``plant`` is the true plant's section (the config's, or the random draw's values);
    ``belief`` the section the controller believes (the ``belief`` key, else the config's
    plant: a draw lies around the belief); ``input_gain`` the drawn gains of the input
    channels, or None; ``reason`` says why the drawn plant is invalid (None: valid).
    """

    plant: dict
    belief: dict
    input_gain: tuple[float, ...] | None = None
    reason: str | None = None


def _plant_kwargs(section: dict) -> dict:
    return {k: v for k, v in section.items() if k != "_target_"}


def realize(exp: dict, nominal=None) -> Realized:
    """The true and believed plant sections (and drawn input gains) of a normalized
    experiment: each perturbed physical parameter is its nominal value times ``1 + delta *
    u_i``, ``u = nhstab.uncertainty.unit_vector(seed, k, "plant")`` (docs/robustness.md).

    ``nominal``: a function returning the nominal plant object built already (a batch's
    draws share it), else it is built here.

    Raises
    ------
    ConfigError
        The nominal plant cannot be built or has no declared physical parameters.
    """
    plant = exp["plant"]
    belief = exp.get("belief") or plant
    unc = exp.get("uncertainty")
    if unc is None:
        return Realized(plant, belief)
    cls = _component_class(exp, "plant")
    gains = None
    if "input_gain" in unc["perturb"]:  # every channel the loop applies, 1 + delta * u_i
        unit = unit_vector(unc["seed"], len(input_channels(exp["fidelity"], cls)), "input_gain")
        gains = tuple((1.0 + unc["delta"] * unit).tolist())
    if "plant" not in unc["perturb"]:
        return Realized(plant, belief, gains)
    base = nominal() if nominal is not None else _build(
        "plant", plant["_target_"], lambda: cls(**_plant_kwargs(plant)))
    names = PHYSICAL.get(cls.name)
    if names is None:
        raise ConfigError(f"uncertainty.perturb = {unc['perturb']!r}: the plant {cls.name} "
                          f"declares no physical parameters to perturb (known: "
                          f"{', '.join(PHYSICAL)})")
    unit = unit_vector(unc["seed"], len(names), "plant")
    draws = _build("uncertainty", "random", lambda: perturb(base, unit[None, :], unc["delta"]))
    drawn = plant_params(cls.name, dict(zip(draws.names, draws.params[0], strict=True)))
    return Realized({**plant, **drawn}, belief, gains, draws.reasons[0])


@functools.lru_cache(maxsize=256)
def _pack_cached(controller: Controller, disturbance: nhstab.Disturbance) -> np.ndarray:
    packed = np.asarray(controller.pack(disturbance))
    packed.setflags(write=False)  # shared by every run of this law and disturbance
    return packed


def _pack(controller: Controller, disturbance: nhstab.Disturbance) -> np.ndarray:
    """``controller.pack(disturbance)``, computed once per distinct law and disturbance: the
    runs of a robustness study differ in their plant or gains only, and a law's parameters
    can be costly to derive (sigma_process places poles)."""
    try:
        return _pack_cached(controller, disturbance)
    except TypeError:  # an unhashable field (a plug-in law's list, say): no cache
        return controller.pack(disturbance)


def prepare(experiment: dict) -> Prepared:
    """Normalize an experiment and build what :func:`nhstab.simulate` needs.

    Raises
    ------
    ConfigError
        Bad structure (see :func:`normalize_experiment`) or a bad value: a non-positive mass,
        step or horizon, singular PPR parameters, an IC outside the chart domain, ...; the
        message names the key and the value.
    """
    return _Preparer(share=False).prepare(experiment)


def prepare_many(experiments: Sequence[dict], ids: Sequence[str] | None = None
                 ) -> list[Prepared | Exception]:
    """:func:`prepare` of each experiment — the :class:`Prepared` or the exception ``prepare``
    raises for it (its traceback kept) — but a section object several experiments share (a
    sweep's jobs share all but the swept ones) is checked, built and hashed once: preparing
    ~1 ms per job was, beside the simulation, most of a 10,000-run sweep. The nhstab objects
    built once are immutable (frozen dataclasses) and shared; the arrays are copied. A drawn
    plant or belief (issue 13) is built per run. ``ids``: the run id of each experiment, when
    the caller has computed them already (:func:`experiment_ids` of the same experiments)."""
    preparer = _Preparer(share=True)
    out: list[Prepared | Exception] = []
    if ids is not None and len(ids) != len(experiments):
        raise ValueError(f"ids: {len(ids)} run ids for {len(experiments)} experiments")
    for i, exp in enumerate(experiments):
        try:
            out.append(preparer.prepare(exp, None if ids is None else ids[i]))
        except Exception as exc:  # noqa: BLE001 - the caller records it as the run's failure
            out.append(exc)
    return out


def _memoized(memo: dict, key: tuple, keep: tuple, build):
    """``build()``, or what it returned for the same ``key`` before (``keep``: the objects
    whose ids are in ``key``, held in ``memo`` so that the ids are not reused)."""
    hit = memo.get(key)
    if hit is not None:
        for a, b in zip(hit[0], keep, strict=True):  # a loop: ~18 lookups per prepared run
            if a is not b:
                break
        else:
            return hit[1]
    hit = memo[key] = (keep, build())
    return hit[1]


class _Preparer:
    """:func:`prepare`, remembering (with ``share``) what it built from each section object."""

    def __init__(self, share: bool) -> None:
        self.share = share
        self.memo: dict = {}   # built objects
        self.norm: dict = {}   # normalized sections (_normalized)
        self.ids: dict = {}    # run_ids' memo

    def _once(self, key: tuple, keep: tuple, build):
        """:func:`_memoized` in this preparer's memo (when it shares)."""
        return _memoized(self.memo, key, keep, build) if self.share else build()

    def prepare(self, experiment: dict, rid: str | None = None) -> Prepared:
        if type(experiment) is Normalized:
            exp = experiment
        else:
            _check_keys(experiment)
            exp = _normalized(experiment, self.norm if self.share else None)
        if rid is None:
            rid = run_ids([exp], self.ids)[0]
        plant_cls, ctrl_cls = exp.plant_cls, exp.controller_cls
        p_target, c_target = exp["plant"]["_target_"], exp["controller"]["_target_"]
        ps, cs, ds = exp["plant"], exp["controller"], exp["disturbance"]

        def configured():  # the configured plant, shared by the runs that name it
            return self._once(("plant", id(ps)), (ps,), lambda: _build(
                "plant", p_target, lambda: plant_cls(**_plant_kwargs(ps))))

        real = realize(exp, configured)  # a draw lies around the configured plant
        if real.reason is not None:
            raise Rejected.of(exp, f"is not a valid plant: {real.reason}", real)
        if real.plant is ps:
            plant = configured()
        else:  # a random draw's plant: its own
            plant = _build("plant", p_target, lambda: plant_cls(**_plant_kwargs(real.plant)))
        bs = real.belief  # the belief section (a draw's: the configured plant), shared
        if bs == real.plant:
            belief = None
        elif bs is ps:
            belief = configured()
        else:
            belief = self._once(("belief", id(bs)), (bs,), lambda: _build(
                "belief", p_target, lambda: plant_cls(**_plant_kwargs(bs))))
        controller = self._once(("controller", id(cs)), (cs,), lambda: _build(
            "controller", c_target, lambda: ctrl_cls.from_config(
                {k: v for k, v in cs.items() if k != "_target_"})))
        disturbance = self._once(("disturbance", id(ds)), (ds,), lambda: _build(
            "disturbance", "terms", lambda: nhstab.Disturbance.from_config(ds)))
        if belief is None:
            model = self._once(("model", id(plant), exp["fidelity"]), (plant,),
                               lambda: _build("belief", p_target,
                                              lambda: nhstab.Model(plant, exp["fidelity"])))
        else:
            model = _build("belief", p_target,
                           lambda: nhstab.Model(plant, exp["fidelity"], belief=belief))
        sim, metrics = exp["sim"], exp["metrics"]
        self._once(("check_sim", id(sim), id(metrics)), (sim, metrics),
                   lambda: _check_sim(sim, metrics))
        if sim["method"] in ADAPTIVE_METHODS and (controller.discrete or any(sim["noise_std"])):
            raise ConfigError(
                f"sim.method = {sim['method']!r} (adaptive) needs a law without discrete state"
                f" and no measurement noise; controller {ctrl_cls.name} / sim.noise_std ="
                f" {sim['noise_std']!r} do not qualify"
            )
        ics = exp["ic"]
        try:
            ic, x0 = self._once(("ic", id(ics), id(model)), (ics, model),
                                lambda: _initial(ics, model))
        except ConfigError as exc:
            if real.plant == exp["plant"]:
                raise
            # the drawn plant's chart cannot take the case's IC: the draw's fault, not the law's
            raise Rejected.of(exp, f"cannot start from the IC: {exc}", real) from None
        packed = self._once(("pack", id(controller), id(disturbance)), (controller, disturbance),
                            lambda: _build("controller", c_target,
                                           lambda: _pack(controller, disturbance)))
        kwargs, text = self._once(("sim_kwargs", id(sim), id(metrics)), (sim, metrics),
                                  lambda: _sim_kwargs(sim, metrics))
        key = (exp["fidelity"], plant_cls, ctrl_cls, controller.n_state, len(packed),
               controller.n_work, text, trajectory_dtype(exp))
        return Prepared(experiment=exp, run_id=rid, model=model, controller=controller,
                        disturbance=disturbance, ic=ic.copy(), x0=np.array(x0, copy=True),
                        sim_kwargs=dict(kwargs), noise_seed=sim["noise_seed"], batch_key=key,
                        realized=real,
                        input_gain=_applied_gains(sim["input_gain"], real.input_gain),
                        input_bias=tuple(sim["input_bias"]))


def trajectory_dtype(exp: Mapping) -> str:
    """The stored precision of a normalized experiment's trajectory (``sim.trajectory_dtype``;
    the default float64 is not kept in the normalized section)."""
    return (exp.get("sim") or {}).get("trajectory_dtype", "float64")


def _initial(ic_section: dict, model) -> tuple[np.ndarray, np.ndarray]:
    ic = ic_values(ic_section)
    x0 = _build("ic", ic_section["kind"],
                lambda: model.initial_state(ic, ic_section["mapping"]))
    return ic, x0


def _sim_kwargs(sim: dict, metrics: dict) -> tuple[dict, str]:
    """The ``simulate`` keywords of a run and their JSON (part of its batch key)."""
    kwargs = dict(
        horizon=sim["horizon"], dt=sim["dt"], method=sim["method"], control=sim["control"],
        sample_period=sim["sample_period"], output_dt=sim["output_dt"],
        eps_rel=metrics["eps_rel"], eps_abs=metrics["eps_abs"],
        divergence_bound=sim["divergence_bound"], v_limit=sim["v_limit"],
        force_limit=sim["force_limit"], noise_std=sim["noise_std"],
        store_trajectory=sim["store_trajectory"], rtol=sim["rtol"], atol=sim["atol"],
        input_delay=sim["input_delay"],
    )
    return kwargs, json.dumps(kwargs, sort_keys=True)


def _column_value(value: Any) -> Any:
    if isinstance(value, list | dict):
        return json.dumps(value)
    return value


def _realized_or_config(exp: dict) -> Realized | None:
    """:func:`realize` of a normalized experiment; None where it cannot be realized (a failed
    record's columns then show the config's values)."""
    try:
        return realize(exp)
    except (ConfigError, KeyError, TypeError, ValueError):
        return None


def _input_columns(exp: dict) -> dict:
    """``sim_input_gain_<channel>`` and ``sim_input_bias_<channel>`` as numbers, one per input
    channel of the run's fidelity (``sim_input_gain_v1``, ``sim_input_bias_f_x``), so that a
    query selects runs by one channel's gain. The channel name is lower-cased: SQL names are
    case-insensitive, so the PPR's ``F_x`` and the free link's ``f_x`` are one column, and its
    spelling must not depend on which run DuckDB reads first."""
    sim = exp.get("sim") or {}
    try:
        names = input_channels(exp.get("fidelity"), _component_class(exp, "plant"))
    except (ConfigError, KeyError, TypeError, ValueError):
        return {}
    cols = {}
    for key in INPUT_KEYS:
        values = sim.get(key)
        if isinstance(values, list) and len(values) == len(names):
            cols.update({f"sim_{key}_{name.lower()}": v
                         for name, v in zip(names, values, strict=True)})
    return cols


def config_columns(experiment: dict, ic: np.ndarray | None = None,
                   realized: Realized | None = None) -> dict:
    """The flattened config columns of a run record (docs/cli.md, "The runs columns").

    ``plant``/``controller`` are the class's short names (``ppr``, ``asmc_bf``); gains keep
    their names (``k1``, ``c``, ``M``, ``lam``; ``switch`` becomes ``switch_kind`` and
    ``switch_width``; list-valued gains are JSON text); plant parameters are ``plant_<name>``
    (the **true** values: a random draw's, :func:`realize`), the believed ones ``belief_<name>``
    (equal to ``plant_<name>`` when the controller knows the plant), the uncertainty
    ``uncertainty_kind``, ``uncertainty_delta`` (0 when none), ``uncertainty_seed``,
    ``uncertainty_perturb`` (JSON text) and the drawn gains ``uncertainty_gain_<channel>``,
    sim settings ``sim_<name>`` (and the input channels' gains and biases one by one,
    ``sim_input_gain_v1`` ...), band parameters ``metrics_<name>``; the IC is ``ic_kind``,
    ``ic_mapping``, ``seed`` (random_box) and the drawn or given values ``ic_x`` ...
    ``ic_dtheta``.
    """
    return RecordColumns().columns(experiment, ic, realized)


class RecordColumns:
    """:func:`config_columns` and the ``config`` JSON text of the runs of a batch, equal to them
    run by run, but the columns and the JSON of a section object several runs share (a sweep's
    jobs share all but the swept sections, :func:`normalize_many`) made once; ``memo`` is a
    :func:`nhstab.store.run_ids` memo of the same experiments (their sections' canonical JSON,
    from which each run's ``experiment_hash`` follows)."""

    def __init__(self, memo: dict | None = None) -> None:
        self.ids_memo = {} if memo is None else memo
        self._memo: dict = {}
        self._keys: dict[str, str] = {}  # a top-level key's JSON text and separator

    def _once(self, key: tuple, keep: tuple, build):
        return _memoized(self._memo, key, keep, build)

    def config_json(self, experiment: dict) -> str:
        """``json.dumps(experiment, sort_keys=True)``, each section object written once."""
        parts = []
        for key in sorted(experiment):
            value = experiment[key]
            text = self._once(("json", id(value)), (value,),
                              lambda v=value: json.dumps(v, sort_keys=True))
            name = self._keys.get(key)
            if name is None:
                name = self._keys[key] = json.dumps(key) + ": "
            parts.append(name + text)
        return "{" + ", ".join(parts) + "}"

    def columns(self, experiment: dict, ic: np.ndarray | None = None,
                realized: Realized | None = None) -> dict:
        """:func:`config_columns` of one run."""
        exp = experiment
        cols: dict[str, Any] = {"experiment_hash": experiment_hashes([exp], self.ids_memo)[0]}
        ps, cs, fid = exp.get("plant"), exp.get("controller"), exp.get("fidelity")
        cols.update(self._once(("head", id(ps), id(cs), fid), (ps, cs),
                               lambda: _head_columns(exp)))
        real = realized
        if real is None and any(k in exp for k in OPTIONAL_KEYS):
            real = _realized_or_config(exp)
        plant_sec = real.plant if real is not None else (ps or {})
        belief_sec = real.belief if real is not None else plant_sec
        cols.update(self._once(("plant", id(plant_sec), id(belief_sec)), (plant_sec, belief_sec),
                               lambda: _plant_columns(plant_sec, belief_sec)))
        unc = exp.get("uncertainty") or {}
        cols["uncertainty_kind"] = unc.get("kind", "none")
        cols["uncertainty_delta"] = float(unc.get("delta", 0.0))
        cols["uncertainty_seed"] = unc.get("seed")
        cols["uncertainty_perturb"] = _column_value(unc["perturb"]) if "perturb" in unc else None
        if real is not None and real.input_gain is not None and cols["plant"] is not None:
            names = input_channels(exp["fidelity"], _component_class(exp, "plant"))
            for name, g in zip(names, real.input_gain, strict=True):  # lower-cased: sim_input_*
                cols[f"uncertainty_gain_{name.lower()}"] = g
        icd = exp.get("ic") or {}
        cols["ic_kind"] = icd.get("kind")
        cols["ic_mapping"] = icd.get("mapping")
        cols["seed"] = icd.get("seed")
        if ic is not None:
            for name, v in zip(IC_NAMES, np.asarray(ic, float).tolist(), strict=True):
                cols[f"ic_{name}"] = v
        ds, sim, met = exp.get("disturbance"), exp.get("sim"), exp.get("metrics")
        cols.update(self._once(("tail", id(ds), id(sim), id(met), id(ps), fid), (ds, sim, met, ps),
                               lambda: _tail_columns(exp)))
        return cols


def _head_columns(exp: dict) -> dict:
    """The class names, the fidelity and the gains of a run's columns (:func:`config_columns`)."""
    cols: dict[str, Any] = {}
    for section in ("plant", "controller"):
        try:
            cols[section] = _component_class(exp, section).name
        except (ConfigError, KeyError, TypeError):
            cols[section] = None
    cols["fidelity"] = exp.get("fidelity")
    ctrl = exp.get("controller") or {}
    cols["adaptation"] = ctrl.get("adaptation")
    for k, v in ctrl.items():
        if k in ("_target_", "adaptation"):
            continue
        if k == "switch" and isinstance(v, dict):
            cols["switch_kind"] = v.get("kind")
            cols["switch_width"] = v.get("width")
        else:
            cols[k] = _column_value(v)
    return cols


def _plant_columns(plant_sec: dict, belief_sec: dict) -> dict:
    cols = {}
    for prefix, section in (("plant", plant_sec), ("belief", belief_sec)):
        for k, v in section.items():
            if k != "_target_":
                cols[f"{prefix}_{k}"] = _column_value(v)
    return cols


def _tail_columns(exp: dict) -> dict:
    """The disturbance, sim and metrics columns of a run (:func:`config_columns`)."""
    cols: dict[str, Any] = {}
    dist = exp.get("disturbance") or {}
    cols["disturbance_terms"] = len(dist.get("terms") or ())
    cols["disturbance_bias"] = dist.get("bias")
    cols["disturbance_scale"] = float(dist.get("scale", 1.0))
    for k, v in (exp.get("sim") or {}).items():
        cols[f"sim_{k}"] = _column_value(v)
    cols.update(_input_columns(exp))
    for k, v in (exp.get("metrics") or {}).items():
        cols[f"metrics_{k}"] = v
    return cols
