"""The experiment: a composed config parsed once into a frozen, typed :class:`Experiment`
(docs/architecture.md, "The experiment").

An experiment's plain form has exactly the keys ``plant, controller, fidelity, disturbance,
ic, sim, metrics`` (:data:`nhstab.store.EXPERIMENT_KEYS`), plus ``belief`` and ``uncertainty``
when set; its run id hashes exactly that. Everything else (case, store, sweep, report, Hydra)
is metadata kept beside the run. Nothing here imports Hydra or OmegaConf: the batched sweeper
and the studies call it with plain dicts and get the same experiments, hence the same ids.

* :func:`normalize_experiment` parses a plain dict into an :class:`Experiment`: the plant and
  law classes its ``_target_`` names, every section complete and coerced by its declaration
  (the plant's and the law's dataclass fields, :mod:`runner.schema`'s ``SimConfig`` ...), the
  ``ic.mapping`` resolved (notes §1). Parsing an :class:`Experiment` returns it.
* Everything else is derived from that value: its id (:func:`experiment_id`), the true and
  believed plants (:func:`realize`), the nhstab objects, packing and arrays (:func:`prepare`),
  the record columns (:class:`RecordColumns`). Building an object checks its values (positive
  masses and gains, a non-singular PPR, an IC inside the chart domain, ...).

Both steps raise :class:`~runner.schema.ConfigError`, a ``ValueError`` whose one-line message
names the config key and the value.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import nhstab
from nhstab.controllers.base import Controller
from nhstab.models import FIDELITIES, MAPPINGS
from nhstab.plants import Plant
from nhstab.simulate import ADAPTIVE_METHODS, CONTROL_MODES, FIXED_METHODS
from nhstab.store import EXPERIMENT_KEYS, OPTIONAL_KEYS, experiment_hashes, run_ids
from nhstab.trajectories import TRAJECTORY_DTYPES
from nhstab.uncertainty import PHYSICAL, TARGETS, input_channels, perturb, plant_params, unit_vector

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
    "EXPERIMENT_KEYS", "Experiment", "normalize_experiment", "normalize_many", "experiment_id",
    "experiment_ids", "Prepared", "prepare", "prepare_many", "ic_values", "config_columns",
    "RecordColumns", "ConfigError", "Rejected", "Realized", "realize", "run_kwargs",
]

#: names of the six thesis-notation IC entries, as record columns ic_<name>
IC_NAMES = ("x", "y", "theta", "dx", "dy", "dtheta")
#: the per-channel sim keys (issue 13) and their nominal value
INPUT_KEYS = {"input_gain": 1.0, "input_bias": 0.0}


@dataclass(frozen=True, eq=False)
class Experiment(Mapping):
    """A parsed experiment (:func:`normalize_experiment`): the classes its targets name, the
    fidelity and the checked sections, never mutated. As a mapping it is its plain form
    (:attr:`config`, what the run id hashes and a record's ``config`` JSON holds); a section
    several experiments share (a sweep's unswept ones) is one object, so what is derived from
    it is made once per batch (:func:`prepare_many`, :class:`RecordColumns`)."""

    plant_cls: type[Plant]
    controller_cls: type[Controller]
    fidelity: str
    plant: dict
    controller: dict
    disturbance: dict
    ic: dict
    sim: dict
    metrics: dict
    #: the believed plant's complete section, or None: the controller believes the plant
    belief: dict | None = None
    #: the ``uncertainty=random`` section, or None: nothing is perturbed
    uncertainty: dict | None = None

    @functools.cached_property
    def config(self) -> dict:
        """The plain form: :data:`EXPERIMENT_KEYS`, and ``belief``/``uncertainty`` when set."""
        out = {k: getattr(self, k) for k in EXPERIMENT_KEYS}
        out.update({k: getattr(self, k) for k in OPTIONAL_KEYS if getattr(self, k) is not None})
        return out

    def __getitem__(self, key: str) -> Any:
        return self.config[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.config)

    def __len__(self) -> int:
        return len(self.config)

    @functools.cached_property
    def channels(self) -> tuple[str, ...]:
        """The input channels the loop applies (:func:`nhstab.uncertainty.input_channels`)."""
        return input_channels(self.fidelity, self.plant_cls)

    @property
    def trajectory_dtype(self) -> str:
        """The stored trajectory's precision (the default float64 is left out of ``sim``)."""
        return self.sim.get("trajectory_dtype", "float64")


# --------------------------------------------------------------------------------------------
# Parsing: a plain dict -> Experiment
# --------------------------------------------------------------------------------------------
def _finite_positive(path: str, value: float | None) -> None:
    if value is None or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{path} = {value!r}: must be a finite number > 0")


def _floats(path: str, value: Any, n: int, *, none: Any, words: str) -> Any:
    """One number broadcast to ``n`` floats or a list of ``n`` numbers; ``None`` is ``none``
    (a ValueError: refused with ``words``' message)."""
    if value is None and none is not ValueError:
        return none
    if isinstance(value, int | float) and not isinstance(value, bool):
        return [float(value)] * n
    if isinstance(value, list) and len(value) == n and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        return [float(v) for v in value]
    raise ConfigError(f"{path} = {value!r}: {words}")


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
                f"ic.{key} = {out[key]!r}: expected 6 entries [x, y, theta, x', y', theta']")
    if kind == "random_box":
        if out["seed"] < 0:
            raise ConfigError(f"ic.seed = {out['seed']!r}: must be an integer >= 0")
        bad = [i for i in range(6) if not out["low"][i] <= out["high"][i]]
        if bad:
            raise ConfigError(
                f"ic.low = {out['low']!r}, ic.high = {out['high']!r}: low must not exceed high"
                f" (entry {IC_NAMES[bad[0]]})")
    if out["mapping"] is None:
        out["mapping"] = "chart" if fidelity == "physical" else "positional"
    if out["mapping"] not in MAPPINGS:
        raise ConfigError(f"ic.mapping = {out['mapping']!r}: expected one of "
                          f"{', '.join(MAPPINGS)} or null (the fidelity's default)")
    return out


def _check_disturbance(value: Any) -> dict:
    dist = check_section("disturbance", value, DisturbanceConfig)
    if not (math.isfinite(dist["scale"]) and dist["scale"] >= 0):
        raise ConfigError(f"disturbance.scale = {dist['scale']!r}: must be a finite number >= 0")
    if dist["scale"] == 1.0:  # as given: not part of the id, so nominal runs hash as before
        del dist["scale"]
    return dist


def _check_sim_section(value: Any, fidelity: str, plant_cls: type) -> dict:
    sim = check_section("sim", value, SimConfig)
    for key, n, none in (("v_limit", 3, None), ("force_limit", 2, None),
                         ("noise_std", 6, ValueError)):
        sim[key] = _floats(f"sim.{key}", sim[key], n, none=none, words=(
            f"expected one number or {n}" if sim[key] is None else
            f"expected one number or a list of {n}" if isinstance(sim[key], bool) else
            f"expected one number or a list of {n} numbers"))
    names = input_channels(fidelity, plant_cls)  # the input channels the loop applies
    for key, nominal in INPUT_KEYS.items():
        sim[key] = _floats(f"sim.{key}", sim[key], len(names), none=[nominal] * len(names),
                           words=f"expected null, one number or a list of {len(names)} numbers,"
                                 f" one per input channel ({', '.join(names)})")
    if sim["trajectory_dtype"] not in TRAJECTORY_DTYPES:
        raise ConfigError(f"sim.trajectory_dtype = {sim['trajectory_dtype']!r}: one of "
                          + ", ".join(TRAJECTORY_DTYPES))
    if sim["trajectory_dtype"] == "float64":  # the default: not part of the id (ids as before)
        del sim["trajectory_dtype"]
    return sim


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
    if kind not in UNCERTAINTY_KINDS:
        raise ConfigError(f"uncertainty.kind = {kind!r}: expected one of "
                          f"{', '.join(UNCERTAINTY_KINDS)}")
    out = check_section("uncertainty", unc, UNCERTAINTY_KINDS[kind])
    if kind == "none":
        return None
    delta, chosen = out["delta"], out["perturb"]
    if not (math.isfinite(delta) and 0 <= delta < 1):
        raise ConfigError(f"uncertainty.delta = {delta!r}: must be a number in [0, 1) (the "
                          "relative error; 1 would allow a zero parameter or gain)")
    if out["seed"] < 0:
        raise ConfigError(f"uncertainty.seed = {out['seed']!r}: must be an integer >= 0")
    if any(t not in TARGETS for t in chosen) or not chosen or len(set(chosen)) != len(chosen):
        raise ConfigError(f"uncertainty.perturb = {chosen!r}: expected a non-empty list of "
                          f"distinct entries from {', '.join(TARGETS)}")
    if "plant" in chosen and fidelity != "physical":
        raise ConfigError(
            f"uncertainty.perturb = {chosen!r}: the plant's parameters have no meaning at "
            f"{fidelity} fidelity (its loop has none); perturb them at fidelity=physical, or "
            "set uncertainty.perturb=[input_gain]")
    out["perturb"] = [t for t in TARGETS if t in chosen]
    return None if delta == 0 else out


def _check_keys(experiment: Any) -> None:
    if not isinstance(experiment, dict):
        raise ConfigError(f"experiment = {experiment!r}: expected a dict")
    unknown = sorted(set(experiment) - set(EXPERIMENT_KEYS) - set(OPTIONAL_KEYS))
    missing = [k for k in EXPERIMENT_KEYS if k not in experiment]
    if unknown:
        raise ConfigError(
            f"experiment: unknown key(s) {', '.join(unknown)} (an experiment has exactly "
            f"{', '.join(EXPERIMENT_KEYS)}; metadata such as case or store goes beside it)")
    if missing:
        raise ConfigError(f"experiment: missing key(s) {', '.join(missing)}")


def _shared_lists(source: dict, out: dict, memo: dict | None) -> dict:
    """``out`` (the parsed ``source`` section) with each list equal to the one parsed before
    from the same source list object replaced by that object: a sweep's swept section (its
    ``ic``, a new dict per job) shares its unswept lists (``low``, ``high``), so
    :func:`nhstab.store.run_ids` writes their JSON once. ``memo``: :func:`_normalized`'s."""
    for key, value in out.items() if memo is not None else ():
        src = source.get(key)
        if type(value) is list and type(src) is list:
            hit = memo.get(("list", id(src)))
            if hit is not None and hit[0] is src and hit[1] == value:
                out[key] = hit[1]
            else:  # the memo holds src, so its id is not reused
                memo[("list", id(src))] = (src, value)
    return out


def _normalized(experiment: dict, memo: dict | None) -> Experiment:
    """:func:`normalize_experiment` after its top-level checks. With a ``memo`` (a dict), a
    section object seen before gives the same parsed section object (the jobs of a sweep
    share every section but the swept ones)."""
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
    disturbance = section("disturbance", _check_disturbance)
    ic = section("ic", lambda v: _shared_lists(v, _check_ic(v, fidelity), memo), fidelity)
    metrics = section("metrics", lambda v: check_section("metrics", v, MetricsConfig))
    return Experiment(plant_cls, ctrl_cls, fidelity, plant, controller, disturbance, ic, sim,
                      metrics, _check_belief(experiment.get("belief"), plant, plant_cls, fidelity),
                      _check_uncertainty(experiment.get("uncertainty"), fidelity))


def normalize_experiment(experiment: Any) -> Experiment:
    """Parse an experiment: check its structure and return the :class:`Experiment`.

    ``experiment``: a plain dict with the keys :data:`EXPERIMENT_KEYS` (sections may omit keys
    that have defaults; ``plant`` and ``controller`` need ``_target_``, e.g. ``nhstab.PPR``,
    and every gain without a default), or an :class:`Experiment`, returned as it is. The result
    has every key present, numbers coerced to the declared types, ``_target_`` canonical,
    ``ic.mapping`` resolved, ``sim.v_limit``/``force_limit``/``noise_std`` broadcast to lists,
    ``sim.input_gain``/``input_bias`` to one float per input channel (null: 1 and 0, so an
    explicit nominal value is the same run).

    Raises
    ------
    ConfigError
        An unknown, missing or mistyped key, naming it and its value.
    """
    if type(experiment) is Experiment:
        return experiment
    _check_keys(experiment)
    return _normalized(experiment, None)


def normalize_many(experiments: Sequence[Any]) -> list[Any]:
    """:func:`normalize_experiment` of each experiment — the :class:`Experiment`, or the
    :class:`~runner.schema.ConfigError` it raises — a section object several experiments share
    checked once and its parsed section shared, so that :func:`nhstab.store.run_ids` and
    :func:`prepare_many` write, build and hash it once too. Anything that is not a dict is
    returned as given (its failed record says why)."""
    memo: dict = {}
    out: list[Any] = []
    for exp in experiments:
        if not isinstance(exp, dict):
            out.append(exp)
            continue
        try:
            _check_keys(exp)
            out.append(_normalized(exp, memo))
        except ConfigError as exc:
            out.append(exc)
    return out


def experiment_id(experiment: Any) -> str:
    """The run id of an experiment (parsed first): :func:`nhstab.store.run_id`."""
    return experiment_ids([experiment])[0]


def experiment_ids(experiments: Sequence[Any], memo: dict | None = None) -> list[str]:
    """:func:`experiment_id` of each experiment, a section several share checked and written
    as canonical JSON once (``memo``: :func:`nhstab.store.run_ids`'s, kept by the caller).

    Raises
    ------
    ConfigError
        As :func:`normalize_experiment`, for the first bad experiment.
    """
    parsed = normalize_many(experiments)
    for exp, p in zip(experiments, parsed, strict=True):
        if type(p) is not Experiment:
            raise p if isinstance(p, ConfigError) else ConfigError(
                f"experiment = {exp!r}: expected a dict")
    return run_ids([p.config for p in parsed], memo)


def ic_values(ic: Mapping) -> np.ndarray:
    """The thesis-notation IC [x, y, theta, x', y', theta'] of a parsed ``ic`` section.

    ``random_box`` draws ``numpy.random.default_rng(seed).uniform(low, high)``: the same seed
    and bounds give the same IC on every machine and in every process.
    """
    if ic["kind"] == "random_box":
        rng = np.random.default_rng(ic["seed"])
        return rng.uniform(np.asarray(ic["low"], float), np.asarray(ic["high"], float))
    return np.asarray(ic["values"], dtype=float)


# --------------------------------------------------------------------------------------------
# Realizing: the true and believed plants
# --------------------------------------------------------------------------------------------
def _build(section: str, target: str, fn):
    try:
        return fn()
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{section} ({target}): {exc}") from None


@dataclass(frozen=True)
class Realized:
    """What an experiment's belief and uncertainty make of its plant (issue 13).

    ``plant`` is the true plant's section (the config's, or the random draw's values);
    ``belief`` the section the controller believes (the ``belief`` key, else the config's
    plant: a draw lies around the belief); ``input_gain`` the drawn gains of the input
    channels, or None; ``reason`` says why the drawn plant is invalid (None: valid).
    """

    plant: dict
    belief: dict
    input_gain: tuple[float, ...] | None = None
    reason: str | None = None


class Rejected(ConfigError):
    """A random draw whose plant is invalid (docs/robustness.md): recorded as a run of status
    ``rejected`` with the reason, never simulated and never scored as the law's failure."""

    def __init__(self, message: str, realized: Realized):
        super().__init__(message)
        self.realized = realized

    @classmethod
    def of(cls, exp: Experiment, why: str, realized: Realized) -> Rejected:
        unc = exp.uncertainty
        return cls(f"uncertainty: the draw of uncertainty.seed = {unc['seed']} at "
                   f"uncertainty.delta = {unc['delta']!r} {why}", realized)


def _make(cls: type, section: dict, what: str = "plant"):
    """The plant (or belief) object of a complete plant section."""
    return _build(what, section["_target_"],
                  lambda: cls(**{k: v for k, v in section.items() if k != "_target_"}))


def realize(exp: Experiment, nominal=None) -> Realized:
    """The true and believed plant sections (and drawn input gains) of an experiment: each
    perturbed physical parameter is its nominal value times ``1 + delta * u_i``, ``u =
    nhstab.uncertainty.unit_vector(seed, k, "plant")`` (docs/robustness.md).

    ``nominal``: a function returning the nominal plant object built already (a batch's
    draws share it), else it is built here.

    Raises
    ------
    ConfigError
        The nominal plant cannot be built or has no declared physical parameters.
    """
    plant, unc, cls = exp.plant, exp.uncertainty, exp.plant_cls
    belief = exp.belief or plant
    if unc is None:
        return Realized(plant, belief)
    gains = None
    if "input_gain" in unc["perturb"]:  # every channel the loop applies, 1 + delta * u_i
        unit = unit_vector(unc["seed"], len(exp.channels), "input_gain")
        gains = tuple((1.0 + unc["delta"] * unit).tolist())
    if "plant" not in unc["perturb"]:
        return Realized(plant, belief, gains)
    base = nominal() if nominal is not None else _make(cls, plant)
    names = PHYSICAL.get(cls.name)
    if names is None:
        raise ConfigError(f"uncertainty.perturb = {unc['perturb']!r}: the plant {cls.name} "
                          f"declares no physical parameters to perturb (known: "
                          f"{', '.join(PHYSICAL)})")
    unit = unit_vector(unc["seed"], len(names), "plant")
    draws = _build("uncertainty", "random", lambda: perturb(base, unit[None, :], unc["delta"]))
    drawn = plant_params(cls.name, dict(zip(draws.names, draws.params[0], strict=True)))
    return Realized({**plant, **drawn}, belief, gains, draws.reasons[0])


# --------------------------------------------------------------------------------------------
# Preparing: the nhstab objects, the packed parameters and the arrays of a run
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Prepared:
    """An experiment ready to simulate: its id, the nhstab objects and the ``simulate`` keywords.

    ``batch_key`` is equal for experiments that :func:`nhstab.simulate` can run as one batch
    (same fidelity, plant class, law and parameter layout, and identical batch-wide settings).
    """

    experiment: Experiment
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


def run_kwargs(batch: list[Prepared]) -> dict:
    """The per-run keywords of :func:`nhstab.simulate` for a batch of prepared experiments
    (the batch-wide ones are ``batch[0].sim_kwargs``)."""
    return dict(noise_seed=[p.noise_seed for p in batch],
                input_gain=[list(p.input_gain) for p in batch],
                input_bias=[list(p.input_bias) for p in batch])


def _check_sim(sim: dict, metrics: dict) -> None:
    """Range checks of ``sim`` and ``metrics`` with config-key names (what simulate would say
    later, said before any job runs)."""
    for key, known in (("method", FIXED_METHODS + ADAPTIVE_METHODS), ("control", CONTROL_MODES)):
        if sim[key] not in known:
            raise ConfigError(f"sim.{key} = {sim[key]!r}: expected one of {', '.join(known)}")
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
        raise ConfigError(f"sim.method = {sim['method']!r} (adaptive) needs sim.control = "
                          f"continuous, got {sim['control']!r}")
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


#: the ``simulate`` keywords a run's sim and metrics sections give, batch-wide
_SIM_KWARGS = ("horizon", "dt", "method", "control", "sample_period", "output_dt",
               "divergence_bound", "v_limit", "force_limit", "noise_std", "store_trajectory",
               "rtol", "atol", "input_delay")


def _sim_kwargs(sim: dict, metrics: dict) -> tuple[dict, str]:
    """The ``simulate`` keywords of a run and their JSON (part of its batch key), after the
    range checks (:func:`_check_sim`)."""
    _check_sim(sim, metrics)
    kwargs = {k: sim[k] for k in _SIM_KWARGS}
    kwargs.update(eps_rel=metrics["eps_rel"], eps_abs=metrics["eps_abs"])
    return kwargs, json.dumps(kwargs, sort_keys=True)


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


def _memoized(memo: dict | None, key: tuple, keep: tuple, build):
    """``build()``, or what it returned for the same ``key`` before (``keep``: the objects
    whose ids are in ``key``, held in ``memo`` so that the ids are not reused; None: no
    memo)."""
    if memo is None:
        return build()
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
        self.memo: dict | None = {} if share else None  # built objects
        self.norm: dict | None = {} if share else None  # parsed sections (_normalized)
        self.ids: dict = {}                             # run_ids' memo

    def prepare(self, experiment: Any, rid: str | None = None) -> Prepared:
        if type(experiment) is Experiment:
            exp = experiment
        else:
            _check_keys(experiment)
            exp = _normalized(experiment, self.norm)
        if rid is None:
            rid = run_ids([exp.config], self.ids)[0]
        memo, ps, cs, ds, fid = self.memo, exp.plant, exp.controller, exp.disturbance, exp.fidelity
        ctrl_cls, c_target = exp.controller_cls, cs["_target_"]

        def configured():  # the configured plant, shared by the runs that name it
            return _memoized(memo, ("plant", id(ps)), (ps,), lambda: _make(exp.plant_cls, ps))

        real = realize(exp, configured)  # a draw lies around the configured plant
        if real.reason is not None:
            raise Rejected.of(exp, f"is not a valid plant: {real.reason}", real)
        # a random draw's plant is its own; the belief (a draw's: the configured plant) shared
        plant = configured() if real.plant is ps else _make(exp.plant_cls, real.plant)
        bs = real.belief
        belief = None if bs == real.plant else configured() if bs is ps else _memoized(
            memo, ("belief", id(bs)), (bs,), lambda: _make(exp.plant_cls, bs, "belief"))
        controller = _memoized(memo, ("controller", id(cs)), (cs,), lambda: _build(
            "controller", c_target, lambda: ctrl_cls.from_config(
                {k: v for k, v in cs.items() if k != "_target_"})))
        disturbance = _memoized(memo, ("disturbance", id(ds)), (ds,), lambda: _build(
            "disturbance", "terms", lambda: nhstab.Disturbance.from_config(ds)))
        model = _memoized(
            memo if belief is None else None, ("model", id(plant), fid), (plant,),
            lambda: _build("belief", ps["_target_"], lambda: nhstab.Model(plant, fid,
                                                                          belief=belief)))
        sim, metrics = exp.sim, exp.metrics
        kwargs, text = _memoized(memo, ("sim_kwargs", id(sim), id(metrics)), (sim, metrics),
                                 lambda: _sim_kwargs(sim, metrics))
        if sim["method"] in ADAPTIVE_METHODS and (controller.discrete or any(sim["noise_std"])):
            raise ConfigError(
                f"sim.method = {sim['method']!r} (adaptive) needs a law without discrete state"
                f" and no measurement noise; controller {ctrl_cls.name} / sim.noise_std ="
                f" {sim['noise_std']!r} do not qualify")
        ics = exp.ic
        try:
            ic, x0 = _memoized(memo, ("ic", id(ics), id(model)), (ics, model),
                               lambda: _initial(ics, model))
        except ConfigError as exc:
            if real.plant == ps:
                raise
            # the drawn plant's chart cannot take the case's IC: the draw's fault, not the law's
            raise Rejected.of(exp, f"cannot start from the IC: {exc}", real) from None
        packed = _memoized(memo, ("pack", id(controller), id(disturbance)),
                           (controller, disturbance), lambda: _build(
                               "controller", c_target, lambda: _pack(controller, disturbance)))
        key = (fid, exp.plant_cls, ctrl_cls, controller.n_state, len(packed),
               controller.n_work, text, exp.trajectory_dtype)
        drawn = real.input_gain  # the loop applies sim.input_gain times the drawn gains
        gains = sim["input_gain"] if drawn is None else [
            c * d for c, d in zip(sim["input_gain"], drawn, strict=True)]
        return Prepared(experiment=exp, run_id=rid, model=model, controller=controller,
                        disturbance=disturbance, ic=ic.copy(), x0=np.array(x0, copy=True),
                        sim_kwargs=dict(kwargs), noise_seed=sim["noise_seed"], batch_key=key,
                        realized=real, input_gain=tuple(gains),
                        input_bias=tuple(sim["input_bias"]))


def _initial(ics: dict, model: nhstab.Model) -> tuple[np.ndarray, np.ndarray]:
    ic = ic_values(ics)
    return ic, _build("ic", ics["kind"], lambda: model.initial_state(ic, ics["mapping"]))


def prepare(experiment: Any) -> Prepared:
    """Parse an experiment and build what :func:`nhstab.simulate` needs.

    Raises
    ------
    ConfigError
        Bad structure (see :func:`normalize_experiment`) or a bad value: a non-positive mass,
        step or horizon, singular PPR parameters, an IC outside the chart domain, ...; the
        message names the key and the value.
    """
    return _Preparer(share=False).prepare(experiment)


def prepare_many(experiments: Sequence[Any], ids: Sequence[str] | None = None
                 ) -> list[Prepared | Exception]:
    """:func:`prepare` of each experiment — the :class:`Prepared` or the exception ``prepare``
    raises for it (its traceback kept) — but a section object several experiments share (a
    sweep's jobs share all but the swept ones) is checked, built and hashed once: preparing
    ~1 ms per job was, beside the simulation, most of a 10,000-run sweep. The nhstab objects
    built once are immutable (frozen dataclasses) and shared; the arrays are copied. A drawn
    plant or belief (issue 13) is built per run. ``ids``: the run id of each experiment, when
    the caller has computed them already (:func:`experiment_ids` of the same experiments)."""
    preparer = _Preparer(share=True)
    if ids is not None and len(ids) != len(experiments):
        raise ValueError(f"ids: {len(ids)} run ids for {len(experiments)} experiments")
    out: list[Prepared | Exception] = []
    for i, exp in enumerate(experiments):
        try:
            out.append(preparer.prepare(exp, None if ids is None else ids[i]))
        except Exception as exc:  # noqa: BLE001 - the caller records it as the run's failure
            out.append(exc)
    return out


# --------------------------------------------------------------------------------------------
# Record columns
# --------------------------------------------------------------------------------------------
def _column_value(value: Any) -> Any:
    return json.dumps(value) if isinstance(value, list | dict) else value


def config_columns(experiment: Any, ic: np.ndarray | None = None,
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
    ``ic_dtheta``. A channel's name is lower-cased: SQL names are case-insensitive, so the
    PPR's ``F_x`` and the free link's ``f_x`` are one column.
    """
    return RecordColumns().columns(normalize_experiment(experiment), ic, realized)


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

    def config_json(self, exp: Experiment) -> str:
        """``json.dumps(exp.config, sort_keys=True)``, each section object written once."""
        parts = []
        for key in sorted(exp.config):
            value = exp.config[key]
            text = _memoized(self._memo, ("json", id(value)), (value,),
                             lambda v=value: json.dumps(v, sort_keys=True))
            name = self._keys.get(key)
            if name is None:
                name = self._keys[key] = json.dumps(key) + ": "
            parts.append(name + text)
        return "{" + ", ".join(parts) + "}"

    def columns(self, exp: Experiment, ic: np.ndarray | None = None,
                realized: Realized | None = None) -> dict:
        """:func:`config_columns` of one run."""
        cols: dict[str, Any] = {"experiment_hash": experiment_hashes([exp.config],
                                                                     self.ids_memo)[0]}
        ps, cs = exp.plant, exp.controller
        cols.update(_memoized(self._memo, ("head", id(ps), id(cs), exp.fidelity), (ps, cs),
                              lambda: _head_columns(exp)))
        real = realized
        if real is None and (exp.belief is not None or exp.uncertainty is not None):
            try:
                real = realize(exp)
            except ConfigError:  # cannot be realized: the config's values
                pass
        plant_sec = ps if real is None else real.plant
        belief_sec = plant_sec if real is None else real.belief
        cols.update(_memoized(self._memo, ("plant", id(plant_sec), id(belief_sec)),
                              (plant_sec, belief_sec), lambda: {
            f"{prefix}_{k}": _column_value(v) for prefix, section in (
                ("plant", plant_sec), ("belief", belief_sec))
            for k, v in section.items() if k != "_target_"}))
        unc = exp.uncertainty or {}
        cols["uncertainty_kind"] = unc.get("kind", "none")
        cols["uncertainty_delta"] = float(unc.get("delta", 0.0))
        cols["uncertainty_seed"] = unc.get("seed")
        cols["uncertainty_perturb"] = _column_value(unc["perturb"]) if unc else None
        if real is not None and real.input_gain is not None:
            for name, g in zip(exp.channels, real.input_gain, strict=True):
                cols[f"uncertainty_gain_{name.lower()}"] = g
        cols.update(ic_kind=exp.ic["kind"], ic_mapping=exp.ic["mapping"],
                    seed=exp.ic.get("seed"))
        if ic is not None:
            for name, v in zip(IC_NAMES, np.asarray(ic, float).tolist(), strict=True):
                cols[f"ic_{name}"] = v
        ds, sim, met = exp.disturbance, exp.sim, exp.metrics
        cols.update(_memoized(self._memo, ("tail", id(ds), id(sim), id(met), id(ps), exp.fidelity),
                              (ds, sim, met, ps), lambda: _tail_columns(exp)))
        return cols


def _head_columns(exp: Experiment) -> dict:
    """The class names, the fidelity and the gains of a run's columns (:func:`config_columns`)."""
    cols: dict[str, Any] = {"plant": exp.plant_cls.name, "controller": exp.controller_cls.name,
                            "fidelity": exp.fidelity,
                            "adaptation": exp.controller.get("adaptation")}
    for k, v in exp.controller.items():
        if k in ("_target_", "adaptation"):
            continue
        if k == "switch" and isinstance(v, dict):
            cols["switch_kind"], cols["switch_width"] = v.get("kind"), v.get("width")
        else:
            cols[k] = _column_value(v)
    return cols


def _tail_columns(exp: Experiment) -> dict:
    """The disturbance, sim and metrics columns of a run (:func:`config_columns`)."""
    dist = exp.disturbance
    cols: dict[str, Any] = {"disturbance_terms": len(dist["terms"]),
                            "disturbance_bias": dist["bias"],
                            "disturbance_scale": float(dist.get("scale", 1.0))}
    cols.update({f"sim_{k}": _column_value(v) for k, v in exp.sim.items()})
    for key in INPUT_KEYS:  # one number per channel, so that a query selects by one
        cols.update({f"sim_{key}_{name.lower()}": v
                     for name, v in zip(exp.channels, exp.sim[key], strict=True)})
    cols.update({f"metrics_{k}": v for k, v in exp.metrics.items()})
    return cols
