"""The checks of an experiment's sections beyond their declarations (:mod:`runner.schema`):
each checks the plain section with its declaration, then what that cannot say (six IC
entries, a belief of the plant's class, ...), and returns it complete and canonical or raises
a :class:`~runner.schema.ConfigError` naming the key and value. :func:`check_sim_values` runs
when a run is prepared, the others when an experiment is parsed."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from nhstab.models import MAPPINGS
from nhstab.plants import Plant
from nhstab.simulate import ADAPTIVE_METHODS, CONTROL_MODES, FIXED_METHODS
from nhstab.trajectories import TRAJECTORY_DTYPES
from nhstab.uncertainty import TARGETS, input_channels
from nhstab.vocabulary import IC_NAMES

from . import schema
from .schema import ConfigError

__all__ = ["IC_NAMES", "INPUT_KEYS", "check_ic", "ic_values", "check_disturbance", "check_sim",
           "check_belief", "check_uncertainty", "check_sim_values"]

#: the per-channel sim keys (issue 13) and their nominal value
INPUT_KEYS = {"input_gain": 1.0, "input_bias": 0.0}


def _finite_positive(path: str, value: float) -> None:
    if not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{path} = {value!r}: must be a finite number > 0")


def _floats(path: str, value: Any, n: int, *, null: bool = True, words: str = "") -> Any:
    """One number broadcast to ``n`` floats or a list of ``n`` numbers; ``None`` as it is
    (``null``) or refused; ``words``: what the error says is expected."""
    if value is None and null:
        return None
    if isinstance(value, int | float) and not isinstance(value, bool):
        return [float(value)] * n
    if isinstance(value, list) and len(value) == n and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        return [float(v) for v in value]
    words = words or (f"expected one number or {n}" if value is None else
                      f"expected one number or a list of {n}"
                      + ("" if isinstance(value, bool) else " numbers"))
    raise ConfigError(f"{path} = {value!r}: {words}")


def _of_kind(key: str, value: Any, kinds: dict, default: str) -> tuple[str, dict]:
    """The ``kind`` of a section (``default`` when absent) and the section checked by that
    kind's schema (``kinds[kind]``)."""
    if not isinstance(value, dict):
        raise ConfigError(f"{key} = {value!r}: expected a mapping with a 'kind' key")
    kind = value.get("kind", default)
    if kind not in kinds:
        raise ConfigError(f"{key}.kind = {kind!r}: expected one of {', '.join(kinds)}")
    return kind, schema.check_section(key, value, kinds[kind])


def _check_seed(key: str, section: dict) -> None:
    if section["seed"] < 0:
        raise ConfigError(f"{key}.seed = {section['seed']!r}: must be an integer >= 0")


def check_ic(ic: Any, fidelity: str) -> dict:
    kind, out = _of_kind("ic", ic, schema.IC_KINDS, "fixed")
    for key in ("values", "low", "high"):
        if key in out and len(out[key]) != 6:
            raise ConfigError(
                f"ic.{key} = {out[key]!r}: expected 6 entries [x, y, theta, x', y', theta']")
    if kind == "random_box":
        _check_seed("ic", out)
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


def ic_values(ic: Mapping) -> np.ndarray:
    """The thesis-notation IC [x, y, theta, x', y', theta'] of a parsed ``ic`` section;
    ``random_box`` draws ``numpy.random.default_rng(seed).uniform(low, high)``, the same on
    every machine and in every process."""
    if ic["kind"] == "random_box":
        rng = np.random.default_rng(ic["seed"])
        return rng.uniform(np.asarray(ic["low"], float), np.asarray(ic["high"], float))
    return np.asarray(ic["values"], dtype=float)


def check_disturbance(value: Any) -> dict:
    dist = schema.check_section("disturbance", value, schema.DisturbanceConfig)
    if not (math.isfinite(dist["scale"]) and dist["scale"] >= 0):
        raise ConfigError(f"disturbance.scale = {dist['scale']!r}: must be a finite number >= 0")
    if dist["scale"] == 1.0:  # as given: not part of the id, so nominal runs hash as before
        del dist["scale"]
    return dist


def check_sim(value: Any, fidelity: str, plant_cls: type) -> dict:
    sim = schema.check_section("sim", value, schema.SimConfig)
    for key, n in (("v_limit", 3), ("force_limit", 2), ("noise_std", 6)):
        sim[key] = _floats(f"sim.{key}", sim[key], n, null=key != "noise_std")
    names = input_channels(fidelity, plant_cls)  # the input channels the loop applies
    for key, nominal in INPUT_KEYS.items():
        sim[key] = _floats(f"sim.{key}", sim[key], len(names), words=(
            f"expected null, one number or a list of {len(names)} numbers, one per input "
            f"channel ({', '.join(names)})")) or [nominal] * len(names)
    if sim["trajectory_dtype"] not in TRAJECTORY_DTYPES:
        raise ConfigError(f"sim.trajectory_dtype = {sim['trajectory_dtype']!r}: one of "
                          + ", ".join(TRAJECTORY_DTYPES))
    if sim["trajectory_dtype"] == "float64":  # the default: not part of the id (ids as before)
        del sim["trajectory_dtype"]
    return sim


def check_belief(belief: Any, plant: dict, plant_cls: type, fidelity: str) -> dict | None:
    """The complete belief section (the plant's keys, the believed values), or None when the
    controller believes the plant (issue 13; docs/robustness.md)."""
    if belief is None or belief == {}:
        return None
    if not isinstance(belief, dict):
        raise ConfigError(f"belief = {belief!r}: expected a mapping of the plant's parameters "
                          "(e.g. belief.m=1.2) or {} (the controller believes the plant)")
    target = belief.get("_target_", plant["_target_"])
    if schema.resolve_target("belief", target, Plant) is not plant_cls:
        raise ConfigError(f"belief._target_ = {target!r}: a belief is of the plant's class "
                          f"(plant._target_ = {plant['_target_']}); set belief to {{}} or to "
                          f"parameters of {plant['_target_']}")
    _, merged = schema.check_component(
        "belief", {**plant, **belief, "_target_": plant["_target_"]}, Plant)
    if merged == plant:
        return None
    if fidelity != "physical":
        key = next(k for k in merged if merged[k] != plant[k])
        raise ConfigError(
            f"belief.{key} = {merged[key]!r}: a belief has no meaning at {fidelity} fidelity "
            f"(its loop has no plant parameters; plant.{key} = {plant[key]!r}); a belief acts "
            "through the chart and the input map at fidelity=physical")
    return merged


def check_uncertainty(unc: Any, fidelity: str) -> dict | None:
    """The checked ``uncertainty`` section, or None when nothing is perturbed (kind ``none``,
    or ``delta = 0``, whose draws are all the nominal run; docs/robustness.md)."""
    if unc is None:
        return None
    kind, out = _of_kind("uncertainty", unc, schema.UNCERTAINTY_KINDS, "none")
    if kind == "none":
        return None
    delta, chosen = out["delta"], out["perturb"]
    if not (math.isfinite(delta) and 0 <= delta < 1):
        raise ConfigError(f"uncertainty.delta = {delta!r}: must be a number in [0, 1) (the "
                          "relative error; 1 would allow a zero parameter or gain)")
    _check_seed("uncertainty", out)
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


def check_sim_values(sim: dict, metrics: dict) -> None:
    """Range checks of ``sim`` and ``metrics`` with config-key names (what simulate would say
    later, said before any job runs)."""
    for key, known in (("method", FIXED_METHODS + ADAPTIVE_METHODS), ("control", CONTROL_MODES)):
        if sim[key] not in known:
            raise ConfigError(f"sim.{key} = {sim[key]!r}: expected one of {', '.join(known)}")
    dt = sim["dt"]
    for key in ("dt", "horizon", "output_dt", "sample_period"):
        value = sim[key]
        if value is None:  # output_dt, sample_period unset (the schema makes dt, horizon floats)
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
