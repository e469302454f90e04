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

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import nhstab
from nhstab.controllers.base import Controller
from nhstab.models import FIDELITIES, MAPPINGS
from nhstab.plants import Plant
from nhstab.simulate import ADAPTIVE_METHODS, CONTROL_MODES, FIXED_METHODS
from nhstab.store import EXPERIMENT_KEYS, experiment_hash, run_id, run_ids

from .schema import (
    IC_KINDS,
    ConfigError,
    DisturbanceConfig,
    MetricsConfig,
    SimConfig,
    check_component,
    check_section,
)

__all__ = [
    "EXPERIMENT_KEYS", "normalize_experiment", "experiment_id", "experiment_ids", "Prepared",
    "prepare", "prepare_many",
    "ic_values", "config_columns", "ConfigError",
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
        broadcast to lists. ``normalize_experiment(normalize_experiment(e)) ==
        normalize_experiment(e)``.

    Raises
    ------
    ConfigError
        An unknown, missing or mistyped key, naming it and its value.
    """
    _check_keys(experiment)
    return _normalized(experiment, None)


def _check_keys(experiment: Any) -> None:
    if not isinstance(experiment, dict):
        raise ConfigError(f"experiment = {experiment!r}: expected a dict")
    unknown = sorted(set(experiment) - set(EXPERIMENT_KEYS))
    missing = [k for k in EXPERIMENT_KEYS if k not in experiment]
    if unknown:
        raise ConfigError(
            f"experiment: unknown key(s) {', '.join(unknown)} (an experiment has exactly "
            f"{', '.join(EXPERIMENT_KEYS)}; metadata such as case or store goes beside it)"
        )
    if missing:
        raise ConfigError(f"experiment: missing key(s) {', '.join(missing)}")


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

    plant = section("plant", lambda v: check_component("plant", v, Plant)[1])
    controller = section("controller", lambda v: check_component("controller", v, Controller)[1])
    sim = section("sim", _check_sim_section)
    return {
        "plant": plant,
        "controller": controller,
        "fidelity": fidelity,
        "disturbance": section("disturbance",
                               lambda v: check_section("disturbance", v, DisturbanceConfig)),
        "ic": section("ic", lambda v: _check_ic(v, fidelity), fidelity),
        "sim": sim,
        "metrics": section("metrics", lambda v: check_section("metrics", v, MetricsConfig)),
    }


def _check_sim_section(value: Any) -> dict:
    sim = check_section("sim", value, SimConfig)
    sim["v_limit"] = _vector("sim.v_limit", sim["v_limit"], 3, allow_none=True)
    sim["force_limit"] = _vector("sim.force_limit", sim["force_limit"], 2, allow_none=True)
    sim["noise_std"] = _vector("sim.noise_std", sim["noise_std"], 6, allow_none=False)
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
        _check_keys(exp)
        normalized.append(_normalized(exp, memo))
    return run_ids(normalized)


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
    for key in ("eps_rel", "eps_abs"):
        _finite_positive(f"metrics.{key}", metrics[key])


def _build(section: str, target: str, fn):
    try:
        return fn()
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{section} ({target}): {exc}") from None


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


def prepare_many(experiments: Sequence[dict]) -> list[Prepared | Exception]:
    """:func:`prepare` of each experiment — the :class:`Prepared` or the exception ``prepare``
    raises for it (its traceback kept) — but a section object several experiments share (a
    sweep's jobs share all but the swept ones) is checked, built and hashed once: preparing
    ~1 ms per job was, beside the simulation, most of a 10,000-run sweep. The nhstab objects
    built once are immutable (frozen dataclasses) and shared; the arrays are copied."""
    preparer = _Preparer(share=True)
    out: list[Prepared | Exception] = []
    for exp in experiments:
        try:
            out.append(preparer.prepare(exp))
        except Exception as exc:  # noqa: BLE001 - the caller records it as the run's failure
            out.append(exc)
    return out


class _Preparer:
    """:func:`prepare`, remembering (with ``share``) what it built from each section object."""

    def __init__(self, share: bool) -> None:
        self.share = share
        self.memo: dict = {}   # built objects
        self.norm: dict = {}   # normalized sections (_normalized)
        self.ids: dict = {}    # run_ids' memo

    def _once(self, key: tuple, keep: tuple, build):
        """``build()``, or what it returned for the same ``key`` before (``keep``: the objects
        whose ids are in ``key``, held so that the ids are not reused)."""
        if not self.share:
            return build()
        hit = self.memo.get(key)
        if hit is None or any(a is not b for a, b in zip(hit[0], keep, strict=True)):
            hit = self.memo[key] = (keep, build())
        return hit[1]

    def prepare(self, experiment: dict) -> Prepared:
        _check_keys(experiment)
        exp = _normalized(experiment, self.norm if self.share else None)
        rid = run_ids([exp], self.ids)[0]
        plant_cls, _ = check_component("plant", exp["plant"], Plant)
        ctrl_cls, _ = check_component("controller", exp["controller"], Controller)
        p_target, c_target = exp["plant"]["_target_"], exp["controller"]["_target_"]
        ps, cs, ds = exp["plant"], exp["controller"], exp["disturbance"]
        plant = self._once(("plant", id(ps)), (ps,), lambda: _build(
            "plant", p_target, lambda: plant_cls(**{k: v for k, v in ps.items()
                                                    if k != "_target_"})))
        controller = self._once(("controller", id(cs)), (cs,), lambda: _build(
            "controller", c_target, lambda: ctrl_cls.from_config(
                {k: v for k, v in cs.items() if k != "_target_"})))
        disturbance = self._once(("disturbance", id(ds)), (ds,), lambda: _build(
            "disturbance", "terms", lambda: nhstab.Disturbance.from_config(ds)))
        model = self._once(("model", id(plant), exp["fidelity"]), (plant,),
                           lambda: nhstab.Model(plant, exp["fidelity"]))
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
        ic, x0 = self._once(("ic", id(ics), id(model)), (ics, model), lambda: _initial(
            ics, model))
        packed = self._once(("pack", id(controller), id(disturbance)), (controller, disturbance),
                            lambda: _build("controller", c_target,
                                           lambda: controller.pack(disturbance)))
        kwargs, text = self._once(("sim_kwargs", id(sim), id(metrics)), (sim, metrics),
                                  lambda: _sim_kwargs(sim, metrics))
        key = (exp["fidelity"], plant_cls, ctrl_cls, controller.n_state, len(packed),
               controller.n_work, text)
        return Prepared(experiment=exp, run_id=rid, model=model, controller=controller,
                        disturbance=disturbance, ic=ic.copy(), x0=np.array(x0, copy=True),
                        sim_kwargs=dict(kwargs), noise_seed=sim["noise_seed"], batch_key=key)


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
    )
    return kwargs, json.dumps(kwargs, sort_keys=True)


def _column_value(value: Any) -> Any:
    if isinstance(value, list | dict):
        return json.dumps(value)
    return value


def config_columns(experiment: dict, ic: np.ndarray | None = None) -> dict:
    """The flattened config columns of a run record (docs/cli.md, "The runs columns").

    ``plant``/``controller`` are the class's short names (``ppr``, ``asmc_bf``); gains keep
    their names (``k1``, ``c``, ``M``, ``lam``; ``switch`` becomes ``switch_kind`` and
    ``switch_width``; list-valued gains are JSON text); plant parameters are ``plant_<name>``,
    sim settings ``sim_<name>``, band parameters ``metrics_<name>``; the IC is ``ic_kind``,
    ``ic_mapping``, ``seed`` (random_box) and the drawn or given values ``ic_x`` ...
    ``ic_dtheta``.
    """
    exp = experiment
    cols: dict[str, Any] = {"experiment_hash": experiment_hash(exp)}
    try:
        plant_cls, _ = check_component("plant", exp["plant"], Plant)
        cols["plant"] = plant_cls.name
    except (ConfigError, KeyError, TypeError):
        cols["plant"] = None
    try:
        ctrl_cls, _ = check_component("controller", exp["controller"], Controller)
        cols["controller"] = ctrl_cls.name
    except (ConfigError, KeyError, TypeError):
        cols["controller"] = None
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
    for k, v in (exp.get("plant") or {}).items():
        if k != "_target_":
            cols[f"plant_{k}"] = _column_value(v)
    icd = exp.get("ic") or {}
    cols["ic_kind"] = icd.get("kind")
    cols["ic_mapping"] = icd.get("mapping")
    cols["seed"] = icd.get("seed")
    if ic is not None:
        for name, v in zip(IC_NAMES, np.asarray(ic, float).tolist(), strict=True):
            cols[f"ic_{name}"] = v
    dist = exp.get("disturbance") or {}
    cols["disturbance_terms"] = len(dist.get("terms") or ())
    cols["disturbance_bias"] = dist.get("bias")
    for k, v in (exp.get("sim") or {}).items():
        cols[f"sim_{k}"] = _column_value(v)
    for k, v in (exp.get("metrics") or {}).items():
        cols[f"metrics_{k}"] = v
    return cols
