"""Super-twisting algorithm (Levant 1993) on the ASMC surfaces: a nhstab plug-in law."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from numba import njit

from nhstab import Controller
from nhstab.controllers.base import gain
from nhstab.layout import layout

P = layout("SuperTwistingParams", ("alpha1", "beta1", "alpha2", "beta2", "c1", "c2"))
Z = layout("SuperTwistingState", ("nu1", "nu2"))
A = layout("SuperTwistingInternals", ("s1", "s2", "nu1", "nu2"))


@dataclass(frozen=True)
class SuperTwisting(Controller):
    """Super-twisting on the ASMC surfaces; gains alpha1, beta1, alpha2, beta2, c1, c2 > 0."""

    alpha1: float = gain(default=3.0)
    beta1: float = gain(default=2.0)
    alpha2: float = gain(default=3.0)
    beta2: float = gain(default=2.0)
    c1: float = gain(default=3.0)
    c2: float = gain(default=3.0)

    name: ClassVar[str] = "super_twisting"
    internals: ClassVar[tuple[str, ...]] = A._fields
    surfaces: ClassVar[tuple[str, ...]] = ("s1", "s2")  # their settling is a metric
    params: ClassVar = P
    equations: ClassVar[tuple[str, ...]] = ("Levant 1993 (super-twisting)", "notes §4 B2")

    def state_names(self):
        return Z._fields


@njit(cache=True, inline="always")
def _sgn(s):
    return 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)


@njit(cache=True, inline="always")
def law(t, tf, x, z, p, u, dz, aux, work):
    c1, c2 = p[P.c1], p[P.c2]
    s1 = x[0] + c1 * x[1] + c2 * x[2] + x[3]
    s2 = x[4] + x[5]
    g1 = _sgn(s1)
    g2 = _sgn(s2)
    nu1 = z[Z.nu1]
    nu2 = z[Z.nu2]
    u[0] = x[2]
    u[1] = -x[1] - c1 * x[2] - c2 * x[3] - p[P.alpha1] * math.sqrt(abs(s1)) * g1 + nu1
    u[2] = -x[5] - x[2] * x[2] - p[P.alpha2] * math.sqrt(abs(s2)) * g2 + nu2
    dz[Z.nu1] = -p[P.beta1] * g1
    dz[Z.nu2] = -p[P.beta2] * g2
    aux[A.s1] = s1
    aux[A.s2] = s2
    aux[A.nu1] = nu1
    aux[A.nu2] = nu2
