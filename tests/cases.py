"""The thesis cases of technical notes §4, in one place for every test that needs them.

Each case: plant, law, named gains, initial condition in thesis notation
[x, y, theta, x', y', theta'], the thesis's claim (not judged here) and whether the IC is the
origin (``trivial_ic``: the claim then holds trivially, notes §4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from nhstab import ASMC, ASMCBF, PPR, Backstepping, Controller, FreeLink
from nhstab.plants import Plant

__all__ = ["Case", "CASES", "case", "make_plant", "make_controller", "BOX_LOW", "BOX_HIGH"]

PI = math.pi


@dataclass(frozen=True)
class Case:
    """One row of the thesis-case table (technical notes §4)."""

    name: str
    plant: str
    law: str
    gains: dict = field(default_factory=dict)
    ic: tuple = (0.0,) * 6
    claim: str = ""
    trivial_ic: bool = False
    disturbance: str | None = None


CASES: tuple[Case, ...] = (
    Case("bs_ppr_1", "ppr", "backstepping",
         dict(k1=1, k2=2.1, k3=2, k4=2.7, k5=1.2, k6=1, k7=1.2),
         (PI, 1.8, -1.2, 1, 0.5, -0.5), "settles < 8 s"),
    Case("bs_ppr_2", "ppr", "backstepping",
         dict(k1=1.3, k2=2.2, k3=1, k4=3, k5=1, k6=1.8, k7=1.7),
         (0, 0, 0, 0.3, 0, 0), "< 7 s"),
    Case("bs_ppr_3", "ppr", "backstepping",
         dict(k1=1.4, k2=1.2, k3=2, k4=1.5, k5=1.2, k6=2.8, k7=2),
         (0, 1, -0.6, -1, 0.1, 0), "< 6 s"),
    Case("asmc_fl_1", "free_link", "asmc",
         dict(k1=1.3, k2=2, k3=1, k4=1.6, k5=1.5),
         (-PI, -0.8, 0.2, -0.8, -6, 2.5), "< 7 s; s -> 0 in ~5 s"),
    Case("asmc_fl_2", "free_link", "asmc",
         dict(k1=1, k2=2.2, k3=1.7, k4=1, k5=1.1),
         (0, 0, 0, 0, 0, 0), "< 8 s; s ~ 5 s", trivial_ic=True),
    Case("asmc_fl_3", "free_link", "asmc",
         dict(k1=1, k2=1.2, k3=2.7, k4=1.4, k5=1),
         (0, 0.01, 0.6, 0, 1.2, -0.25), "< 6 s; s ~ 3 s"),
    Case("asmcbf_fl_1", "free_link", "asmc_bf",
         dict(c=1, k=1.5, M=2),
         (0, 0, 0, 0, 0, 0), "< 5 s; s ~ 5 s", trivial_ic=True, disturbance="thesis"),
)

_BY_NAME = {c.name: c for c in CASES}

_LAWS: dict[str, type[Controller]] = {
    "backstepping": Backstepping, "asmc": ASMC, "asmc_bf": ASMCBF,
}

#: the random-IC box of the sigma_process acceptance test (notes §5), thesis notation
BOX_HIGH = (1.0, 1.0, 0.5, 0.5, 0.5, 0.5)
BOX_LOW = tuple(-v for v in BOX_HIGH)


def case(name: str) -> Case:
    """The case called ``name`` (KeyError names it if absent)."""
    return _BY_NAME[name]


def make_plant(name: str) -> Plant:
    """The illustrative default plant of that name."""
    return {"ppr": PPR, "free_link": FreeLink}[name]()


def make_controller(c: Case, **overrides) -> Controller:
    """The case's law with its gains (plus any overrides such as ``adaptation``)."""
    return _LAWS[c.law].from_config({**c.gains, **overrides})
