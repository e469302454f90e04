"""Random perturbations of a plant's physical parameters, with common random numbers.

A robustness study (docs/robustness.md) asks how far the true plant may be from the one the
controller believes before a law stops stabilizing. Its draws are made here, in plain numpy:

* Each plant declares its **physical** parameters once (:data:`PHYSICAL`): the free link's
  m, I, d (technical notes §2); the PPR's three masses, d3, I3 and l3, from which a1..a4 follow
  (notes §3: a1 = m1 + m2 + m3, a2 = m2 + m3, a3 = I3 + m3 d3², a4 = m3 d3), so that every
  draw with positive masses has a positive definite mass matrix.
* :func:`unit_draws` gives the N unit perturbations ``u`` (uniform on [-1, 1]) of one seed. A
  level δ scales them: parameter_i = belief_i · (1 + δ · u_i) (:func:`perturb`). The unit draws
  do not depend on δ, so every level of a study sees the same N perturbations (common random
  numbers): success rates at two levels differ only because the level does.
* :func:`input_channels` names the inputs the loop applies at each fidelity, the channels of
  the input-channel gains and biases of :func:`nhstab.simulate` (``input_gain``,
  ``input_bias``) and of the ``sim.input_gain`` / ``sim.input_bias`` config keys.
* A draw whose plant is still invalid (a non-positive parameter, a singular PPR constraint or
  chart, notes §3) is returned as invalid with its reason; the study counts it and never scores
  it as the law's failure.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .kernel import BASE_CHANNELS, CH
from .models import FIDELITIES
from .plants import PPR, FreeLink, Plant, check_positive

__all__ = ["PHYSICAL", "Draws", "unit_draws", "physical_of", "plant_from_physical", "perturb",
           "PPR_D3", "TARGETS", "unit_vector", "plant_params", "input_channels"]

#: the physical parameters each plant's draws perturb, in the order of a draw's columns
PHYSICAL: dict[str, tuple[str, ...]] = {
    "free_link": ("m", "I", "d"),
    "ppr": ("m1", "m2", "m3", "d3", "I3", "l3"),
}

#: the PPR's centre-of-mass distance d3 used to split a1..a4 into masses when only a1..a4 are
#: given (notes §3's example: m = (1.0, 0.8, 0.5), d3 = 0.2, I3 = 0.01 give the defaults)
PPR_D3 = 0.2


#: the chained inputs the loop applies (technical notes §1): v1, v2 and, at ``thesis`` only, w
_V1_V2_W = BASE_CHANNELS[CH.v1:CH.w + 1]


def input_channels(fidelity: str, plant: Plant | type[Plant] | None = None) -> tuple[str, ...]:
    """The input channels the loop applies at ``fidelity`` (issue 13, docs/robustness.md):
    ``thesis`` (v1, v2, w), ``chained`` (v1, v2; w is computed, not applied, notes §1),
    ``physical`` the plant's two forces (its ``force_names``; the free link's ``f_x, f_y``
    when no plant is given). Per-channel input gains and biases follow this order."""
    if fidelity not in FIDELITIES:
        raise ValueError(f"fidelity must be one of {', '.join(FIDELITIES)}, got {fidelity!r}")
    if fidelity == "thesis":
        return _V1_V2_W
    if fidelity == "chained":
        return _V1_V2_W[:2]
    return tuple((plant or FreeLink).force_names)


def _name(plant: Plant | str) -> str:
    name = plant if isinstance(plant, str) else plant.name
    if name not in PHYSICAL:
        raise ValueError(f"uncertainty: no physical parameters declared for plant {name!r} "
                         f"(known: {', '.join(PHYSICAL)})")
    return name


def physical_of(plant: Plant, d3: float = PPR_D3) -> dict[str, float]:
    """The physical parameters of ``plant`` (its own for the free link; for the PPR, a1..a4
    split into masses and inertia with the centre-of-mass distance ``d3``, notes §3).

    Raises ``ValueError`` naming the parameter when the split gives a non-positive mass or
    inertia (``d3`` must lie in (a4/a2, a3/a4)).
    """
    name = _name(plant)
    if name == "free_link":
        return {"m": plant.m, "I": plant.I, "d": plant.d}
    d3 = float(d3)
    m3 = plant.a4 / d3
    out = {"m1": plant.a1 - plant.a2, "m2": plant.a2 - m3, "m3": m3, "d3": d3,
           "I3": plant.a3 - plant.a4 * d3, "l3": plant.l3}
    for key, value in out.items():
        if not value > 0:
            raise ValueError(
                f"uncertainty: the PPR's a1..a4 = {plant.a1!r}, {plant.a2!r}, {plant.a3!r}, "
                f"{plant.a4!r} split with d3 = {d3!r} give {key} = {value!r} <= 0 (notes §3: "
                f"a1 = m1+m2+m3, a2 = m2+m3, a3 = I3+m3 d3^2, a4 = m3 d3)")
    return out


def plant_params(name: str, params: Mapping[str, float]) -> dict[str, float]:
    """The constructor parameters of the plant of physical parameters ``params``, unchecked:
    the free link's own; the PPR's a1 = m1+m2+m3, a2 = m2+m3, a3 = I3+m3 d3², a4 = m3 d3 and l3
    (notes §3). What a run record stores as the true ``plant_*`` values of a draw, valid or
    not."""
    name = _name(name)
    if name == "free_link":
        return {"m": float(params["m"]), "I": float(params["I"]), "d": float(params["d"])}
    m1, m2, m3, d3, i3 = (float(params[k]) for k in ("m1", "m2", "m3", "d3", "I3"))
    return {"a1": m1 + m2 + m3, "a2": m2 + m3, "a3": i3 + m3 * d3 * d3, "a4": m3 * d3,
            "l3": float(params["l3"])}


def plant_from_physical(name: str, params: Mapping[str, float], **kw) -> Plant:
    """The plant of physical parameters ``params`` (notes §2–3, :func:`plant_params`); raises
    ``ValueError`` when it is invalid. ``kw`` (e.g. ``domain_margin``) go to the plant's
    constructor."""
    name = _name(name)
    if name == "free_link":
        return FreeLink(**plant_params(name, params), **kw)
    # the masses and inertia must be positive themselves, not only the a1..a4 they sum to
    for k in ("m1", "m2", "m3", "d3", "I3"):
        check_positive(k, params[k])
    return PPR(**plant_params(name, params), **kw)


def unit_draws(seed: int, n: int, k: int) -> np.ndarray:
    """``n`` unit perturbations of ``k`` parameters, uniform on [-1, 1], from ``seed`` alone
    (numpy's PCG64): the same array for every level δ of a study."""
    if n < 0 or k < 0:
        raise ValueError(f"uncertainty: need n >= 0 and k >= 0, got n={n}, k={k}")
    return np.random.Generator(np.random.PCG64(int(seed))).uniform(-1.0, 1.0, size=(n, k))


#: what a random uncertainty of one run may perturb (conf/uncertainty/random.yaml), each drawn
#: from its own stream of the run's seed
TARGETS = ("plant", "input_gain")


def unit_vector(seed: int, k: int, target: str) -> np.ndarray:
    """The unit perturbation of one run: ``k`` numbers uniform on [-1, 1] from ``seed`` and
    ``target`` (:data:`TARGETS`) alone (PCG64 seeded by ``SeedSequence([seed, index of
    target])``). It does not depend on δ (common random numbers, docs/robustness.md), and the
    plant's draw does not depend on whether the input gains are drawn too."""
    if target not in TARGETS:
        raise ValueError(f"uncertainty: target must be one of {', '.join(TARGETS)}, "
                         f"got {target!r}")
    if int(seed) < 0 or k < 0:
        raise ValueError(f"uncertainty: need seed >= 0 and k >= 0, got seed={seed}, k={k}")
    seq = np.random.SeedSequence([int(seed), TARGETS.index(target)])
    return np.random.Generator(np.random.PCG64(seq)).uniform(-1.0, 1.0, size=k)


@dataclass(frozen=True)
class Draws:
    """The perturbed plants of one level δ: ``plants[i]`` is None where draw i is invalid, and
    ``reasons[i]`` then says why; ``params[i]`` are the drawn physical parameters."""

    delta: float
    names: tuple[str, ...]
    params: np.ndarray
    plants: tuple[Plant | None, ...]
    reasons: tuple[str | None, ...]

    @property
    def valid(self) -> np.ndarray:
        return np.array([p is not None for p in self.plants], dtype=bool)

    @property
    def n_rejected(self) -> int:
        return int((~self.valid).sum())


def perturb(belief: Plant, unit: np.ndarray, delta: float, d3: float = PPR_D3) -> Draws:
    """The true plants of the draws ``unit`` (:func:`unit_draws`) at level ``delta``: each
    physical parameter of ``belief`` times ``1 + delta * u`` (docs/robustness.md). At
    ``delta = 0`` every draw is ``belief`` itself (its physical split and back)."""
    name = _name(belief)
    names = PHYSICAL[name]
    delta = float(delta)
    if not np.isfinite(delta) or delta < 0:
        raise ValueError(f"uncertainty: delta must be a finite number >= 0, got {delta!r}")
    unit = np.asarray(unit, dtype=float)
    if unit.ndim != 2 or unit.shape[1] != len(names):
        raise ValueError(f"uncertainty: unit draws for {name} need shape (n, {len(names)}), "
                         f"got {unit.shape}")
    base = physical_of(belief, d3)
    nominal = np.array([base[k] for k in names])
    params = nominal * (1.0 + delta * unit)
    plants: list[Plant | None] = []
    reasons: list[str | None] = []
    for row in params:
        if delta == 0:
            plants.append(belief)
            reasons.append(None)
            continue
        try:
            plants.append(plant_from_physical(name, dict(zip(names, row, strict=True)),
                                              domain_margin=belief.domain_margin))
            reasons.append(None)
        except ValueError as exc:
            plants.append(None)
            reasons.append(str(exc))
    return Draws(delta, names, params, tuple(plants), tuple(reasons))
