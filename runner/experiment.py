"""The experiment: a composed config parsed once into a frozen :class:`Experiment`, and what
is derived from it: its run id, its true and believed plants (:func:`realize`), the nhstab
objects and arrays of a run (:func:`prepare`); docs/architecture.md, "The experiment". No
Hydra here: plain dicts give the same experiments, hence the same ids."""

from __future__ import annotations

import functools
import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import nhstab
from nhstab.controllers.base import Controller
from nhstab.models import FIDELITIES
from nhstab.plants import Plant
from nhstab.simulate import ADAPTIVE_METHODS
from nhstab.store import EXPERIMENT_KEYS, OPTIONAL_KEYS, run_ids
from nhstab.uncertainty import PHYSICAL, input_channels, perturb, plant_params, unit_vector

from . import sections
from ._memo import Memo
from .schema import ConfigError, MetricsConfig, check_component, check_section

__all__ = [
    "EXPERIMENT_KEYS", "Experiment", "normalize_experiment", "normalize_many", "experiment_id",
    "experiment_ids", "Prepared", "prepare", "prepare_many",
    "ConfigError", "Rejected", "Realized", "realize", "run_kwargs",
]


@dataclass(frozen=True, eq=False)
class Experiment(Mapping):
    """A parsed experiment (:func:`normalize_experiment`): the classes its targets name, the
    fidelity and the checked sections, never mutated; as a mapping, its plain form
    (:attr:`config`). A section several experiments share is one object (docs/architecture.md,
    "The experiment")."""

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
        return {k: getattr(self, k) for k in (*EXPERIMENT_KEYS, *OPTIONAL_KEYS)
                if getattr(self, k) is not None}  # only the optional ones can be None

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


# Parsing: a plain dict -> Experiment
def _shared_lists(source: dict, out: dict, memo: Memo) -> dict:
    """``out`` (the parsed ``source`` section) with each list equal to the one parsed before
    from the same source list object replaced by that object: a sweep's swept section (its
    ``ic``, a new dict per job) shares its unswept lists (``low``, ``high``), so
    :func:`nhstab.store.run_ids` writes their JSON once."""
    for key, value in out.items():
        if type(value) is list and type(source.get(key)) is list:
            shared = memo.once("list", (source[key],), lambda v=value: v)
            out[key] = shared if shared == value else value
    return out


def _normalized(experiment: Any, memo: Memo) -> Experiment:
    """:func:`normalize_experiment`; a section object seen before by ``memo`` gives the same
    parsed section object (the jobs of a sweep share every section but the swept ones)."""
    if type(experiment) is Experiment:
        return experiment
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
    fidelity = experiment["fidelity"]
    if fidelity not in FIDELITIES:
        raise ConfigError(f"fidelity = {fidelity!r}: expected one of {', '.join(FIDELITIES)}")

    def section(key: str, check, *depends):
        obj = experiment[key]
        return memo.once(("parsed", key, *depends), (obj,), lambda: check(obj))

    plant_cls, plant = section("plant", lambda v: check_component("plant", v, Plant))
    ctrl_cls, controller = section("controller",
                                   lambda v: check_component("controller", v, Controller))
    sim = section("sim", lambda v: sections.check_sim(v, fidelity, plant_cls), fidelity, plant_cls)
    disturbance = section("disturbance", sections.check_disturbance)
    ic = section("ic", lambda v: _shared_lists(v, sections.check_ic(v, fidelity), memo), fidelity)
    metrics = section("metrics", lambda v: check_section("metrics", v, MetricsConfig))
    belief = sections.check_belief(experiment.get("belief"), plant, plant_cls, fidelity)
    uncertainty = sections.check_uncertainty(experiment.get("uncertainty"), fidelity)
    return Experiment(plant_cls, ctrl_cls, fidelity, plant, controller, disturbance, ic, sim,
                      metrics, belief, uncertainty)


def normalize_experiment(experiment: Any) -> Experiment:
    """Parse a plain dict with the keys :data:`EXPERIMENT_KEYS` (sections may omit keys with
    defaults; ``plant`` and ``controller`` need ``_target_``) into its :class:`Experiment`
    (an :class:`Experiment` is returned as it is): every key present, numbers coerced to the
    declared types, ``_target_`` canonical, ``ic.mapping`` resolved, the per-channel ``sim``
    keys broadcast to lists (``input_gain``/``input_bias`` null: 1 and 0, so an explicit
    nominal value is the same run). Raises :class:`ConfigError` naming a bad key and value."""
    return _normalized(experiment, Memo())


def _each(fn, items: Sequence[Any], errors: type[BaseException]) -> list[Any]:
    """``fn(item)`` of each item, or the exception of type ``errors`` it raised."""
    out: list[Any] = []
    for item in items:
        try:
            out.append(fn(item))
        except errors as exc:
            out.append(exc)
    return out


def normalize_many(experiments: Sequence[Any]) -> list[Any]:
    """:func:`normalize_experiment` of each experiment (or the :class:`ConfigError` it
    raises), a section object several share parsed once into one shared section, so that
    :func:`nhstab.store.run_ids` and :func:`prepare_many` write, build and hash it once too.
    Anything that is not a dict is returned as given (its failed record says why)."""
    memo = Memo()
    return _each(lambda e: _normalized(e, memo) if isinstance(e, dict) else e, experiments,
                 ConfigError)


def experiment_id(experiment: Any) -> str:
    """The run id of an experiment (parsed first): :func:`nhstab.store.run_id`."""
    return experiment_ids([experiment])[0]


def experiment_ids(experiments: Sequence[Any]) -> list[str]:
    """:func:`experiment_id` of each experiment, a section several share checked and written
    as canonical JSON once; raises as :func:`normalize_experiment`, for the first bad one."""
    norm = Memo()
    return run_ids([_normalized(exp, norm).config for exp in experiments])


# Realizing: the true and believed plants
def _build(where: str, fn, *args, **kwargs):
    """``fn(*args, **kwargs)``; its ValueError or TypeError a ConfigError naming ``where``."""
    try:
        return fn(*args, **kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class Realized:
    """What an experiment's belief and uncertainty make of its plant (issue 13): ``plant`` the
    true plant's section (the config's, or the random draw's values); ``belief`` the one the
    controller believes (the ``belief`` key, else the config's plant: a draw lies around it);
    ``input_gain`` the drawn input-channel gains, or None; ``reason`` why the drawn plant is
    invalid (None: valid)."""

    plant: dict
    belief: dict
    input_gain: tuple[float, ...] | None = None
    reason: str | None = None


class Rejected(ConfigError):
    """A random draw whose plant is invalid (docs/robustness.md): recorded as a run of status
    ``rejected`` with the reason, never simulated and never scored as the law's failure."""

    def __init__(self, exp: Experiment, why: str, realized: Realized):
        unc = exp.uncertainty
        super().__init__(f"uncertainty: the draw of uncertainty.seed = {unc['seed']} at "
                         f"uncertainty.delta = {unc['delta']!r} {why}")
        self.realized = realized


def _make(cls: type, section: dict, what: str = "plant"):
    """The plant (or belief) object of a complete plant section."""
    return _build(f"{what} ({section['_target_']})", cls,
                  **{k: v for k, v in section.items() if k != "_target_"})


def realize(exp: Experiment, nominal=None) -> Realized:
    """The true and believed plant sections (and drawn input gains) of an experiment: each
    perturbed physical parameter is its nominal value times ``1 + delta * u_i``, ``u =
    nhstab.uncertainty.unit_vector(seed, k, "plant")`` (docs/robustness.md). ``nominal``: a
    function returning the nominal plant object (a batch's draws share it), else it is built
    here. Raises :class:`ConfigError` if that plant cannot be built or has no declared
    physical parameters."""
    plant, unc, cls = exp.plant, exp.uncertainty, exp.plant_cls
    belief = exp.belief or plant
    perturbed = unc["perturb"] if unc else ()  # uncertainty=none: nothing
    gains = None
    if "input_gain" in perturbed:  # every channel the loop applies, 1 + delta * u_i
        unit = unit_vector(unc["seed"], len(exp.channels), "input_gain")
        gains = tuple((1.0 + unc["delta"] * unit).tolist())
    if "plant" not in perturbed:
        return Realized(plant, belief, gains)
    base = nominal() if nominal is not None else _make(cls, plant)
    names = PHYSICAL.get(cls.name)
    if names is None:
        raise ConfigError(f"uncertainty.perturb = {unc['perturb']!r}: the plant {cls.name} "
                          f"declares no physical parameters to perturb (known: "
                          f"{', '.join(PHYSICAL)})")
    unit = unit_vector(unc["seed"], len(names), "plant")
    draws = _build("uncertainty (random)", perturb, base, unit[None, :], unc["delta"])
    drawn = plant_params(cls.name, dict(zip(draws.names, draws.params[0], strict=True)))
    return Realized({**plant, **drawn}, belief, gains, draws.reasons[0])


# Preparing: the nhstab objects, the packed parameters and the arrays of a run
@dataclass(frozen=True, eq=False)
class Prepared:
    """An experiment ready to simulate: its id, the nhstab objects and the ``simulate``
    keywords; ``batch_key`` is equal for experiments :func:`nhstab.simulate` can run as one
    batch (same fidelity, plant class, law and parameter layout, batch-wide settings)."""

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
    #: one per input channel: sim.input_gain times the drawn gains (:func:`realize`), and
    #: sim.input_bias; per run like noise_seed, so runs differing only in them share a batch
    input_gain: tuple[float, ...] = ()
    input_bias: tuple[float, ...] = ()


def run_kwargs(batch: list[Prepared]) -> dict:
    """The per-run keywords of :func:`nhstab.simulate` for a batch of prepared experiments
    (the batch-wide ones are ``batch[0].sim_kwargs``)."""
    return dict(noise_seed=[p.noise_seed for p in batch],
                input_gain=[list(p.input_gain) for p in batch],
                input_bias=[list(p.input_bias) for p in batch])


#: the sim keys that are not batch-wide ``simulate`` keywords: per run (:func:`run_kwargs`),
#: or part of the batch key on their own
_NOT_BATCH_WIDE = ("noise_seed", *sections.INPUT_KEYS, "trajectory_dtype")


def _sim_kwargs(sim: dict, metrics: dict) -> tuple[dict, str]:
    """The ``simulate`` keywords of a run and their JSON (part of its batch key), after the
    range checks (:func:`runner.sections.check_sim_values`)."""
    sections.check_sim_values(sim, metrics)
    kwargs = {k: v for k, v in sim.items() if k not in _NOT_BATCH_WIDE}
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


def _prepare(experiment: Any, rid: str | None, memo: Memo, ids: dict) -> Prepared:
    """:func:`prepare` of an experiment (``rid``: its run id, or None); ``memo`` remembers what
    was parsed and built from each section object, ``ids`` is :func:`run_ids`' memo."""
    exp = experiment if type(experiment) is Experiment else _normalized(experiment, memo)
    if rid is None:
        rid = run_ids([exp.config], ids)[0]
    ps, cs, ds, fid = exp.plant, exp.controller, exp.disturbance, exp.fidelity
    ctrl_cls, c_where = exp.controller_cls, f"controller ({cs['_target_']})"

    def configured():  # the configured plant, shared by the runs that name it
        return memo.once("plant", (ps,), lambda: _make(exp.plant_cls, ps))

    real = realize(exp, configured)  # a draw lies around the configured plant
    if real.reason is not None:
        raise Rejected(exp, f"is not a valid plant: {real.reason}", real)
    # a random draw's plant is its own; the belief (a draw's: the configured plant) shared
    plant = configured() if real.plant is ps else _make(exp.plant_cls, real.plant)
    bs = real.belief
    belief = None if bs == real.plant else configured() if bs is ps else memo.once(
        "belief", (bs,), lambda: _make(exp.plant_cls, bs, "belief"))
    controller = memo.once("controller", (cs,), lambda: _build(
        c_where, ctrl_cls.from_config, {k: v for k, v in cs.items() if k != "_target_"}))
    disturbance = memo.once("disturbance", (ds,), lambda: _build(
        "disturbance (terms)", nhstab.Disturbance.from_config, ds))
    model = memo.once(("model", fid), (plant, belief), lambda: _build(
        f"belief ({ps['_target_']})", nhstab.Model, plant, fid, belief=belief))
    sim, metrics = exp.sim, exp.metrics
    kwargs, text = memo.once("sim_kwargs", (sim, metrics), lambda: _sim_kwargs(sim, metrics))
    if sim["method"] in ADAPTIVE_METHODS and (controller.discrete or any(sim["noise_std"])):
        raise ConfigError(
            f"sim.method = {sim['method']!r} (adaptive) needs a law without discrete state"
            f" and no measurement noise; controller {ctrl_cls.name} / sim.noise_std ="
            f" {sim['noise_std']!r} do not qualify")
    ic = memo.once("ic", (exp.ic,), lambda: sections.ic_values(exp.ic))
    try:
        x0 = memo.once("x0", (exp.ic, model), lambda: _build(
            f"ic ({exp.ic['kind']})", model.initial_state, ic, exp.ic["mapping"]))
    except ConfigError as exc:
        if real.plant == ps:
            raise
        # the drawn plant's chart cannot take the case's IC: the draw's fault, not the law's
        raise Rejected(exp, f"cannot start from the IC: {exc}", real) from None
    packed = memo.once("pack", (controller, disturbance),
                       lambda: _build(c_where, _pack, controller, disturbance))
    key = (fid, exp.plant_cls, ctrl_cls, controller.n_state, len(packed),
           controller.n_work, text, exp.trajectory_dtype)
    drawn = real.input_gain  # the loop applies sim.input_gain times the drawn gains
    gains = sim["input_gain"] if drawn is None else [
        c * d for c, d in zip(sim["input_gain"], drawn, strict=True)]
    return Prepared(experiment=exp, run_id=rid, model=model, controller=controller,
                    disturbance=disturbance, ic=ic.copy(), x0=np.array(x0, copy=True),
                    sim_kwargs=dict(kwargs), noise_seed=sim["noise_seed"], batch_key=key,
                    realized=real, input_gain=tuple(gains), input_bias=tuple(sim["input_bias"]))


def prepare(experiment: Any) -> Prepared:
    """Parse an experiment and build what :func:`nhstab.simulate` needs; raises
    :class:`ConfigError` for bad structure (:func:`normalize_experiment`) or a bad value (a
    non-positive mass, step or horizon, singular PPR parameters, an IC outside the chart
    domain, ...), naming the key and the value."""
    return _prepare(experiment, None, Memo(), {})


def prepare_many(experiments: Sequence[Any], ids: Sequence[str] | None = None
                 ) -> list[Prepared | Exception]:
    """:func:`prepare` of each experiment (or the exception it raises, its traceback kept), a
    section object several share checked, built and hashed once (~1 ms a job was most of a
    10,000-run sweep); the built nhstab objects are frozen and shared, the arrays copied, a
    drawn plant built per run. ``ids``: the experiments' run ids, if computed already."""
    if ids is not None and len(ids) != len(experiments):
        raise ValueError(f"ids: {len(ids)} run ids for {len(experiments)} experiments")
    memo, ids_memo = Memo(), {}
    pairs = zip(experiments, [None] * len(experiments) if ids is None else ids, strict=True)
    # any exception: the caller records it as the run's failure
    return _each(lambda pair: _prepare(*pair, memo, ids_memo), list(pairs), Exception)
