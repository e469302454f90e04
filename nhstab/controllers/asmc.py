"""B2: adaptive sliding mode control, Algorithm 1 (thesis §5.1.1; technical notes §4 "B2").

As implemented (notes §4), surface coefficients c1 = c2 = 3 from (d/dt + 1)^3::

    v1 = x3
    s1 = x1 + c1 x2 + c2 x3 + x4,  v2 = -x2 - c1 x3 - c2 x4 - k1 s1 - k2 sgn(s1)
    s2 = x5 + x6,                   w  = -x6 - x3^2 + w_hat - k3 s2 - k4 sgn(s2)

with the adaptive estimate ``w_hat' = -s2 - k5 w_hat`` (``leakage``, default) or the thesis's
literal error dynamics with the true bias b, ``w_hat' = -s2 + k5 (b - w_hat)`` (``oracle``,
non-causal). Without w (``chained`` / ``physical`` fidelity) x6' = x3^2 >= 0, so x5 cannot
return once pushed up (notes §4).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numba import njit

from .base import Controller, positive
from .switching import Switch, _sgn, as_switch


@dataclass(frozen=True)
class ASMC(Controller):
    """Adaptive sliding mode control, gains k1..k5 (> 0), surface coefficients c1, c2."""

    k1: float
    k2: float
    k3: float
    k4: float
    k5: float
    c1: float = 3.0
    c2: float = 3.0
    switch: Switch | str | dict = "sign"
    adaptation: str = "leakage"

    name: ClassVar[str] = "asmc"
    code: ClassVar[int] = 2
    internals: ClassVar[tuple[str, ...]] = ("s1", "s2", "w_hat")
    n_surfaces: ClassVar[int] = 2

    def __post_init__(self) -> None:
        for key in ("k1", "k2", "k3", "k4", "k5", "c1", "c2"):
            object.__setattr__(self, key, positive(self.name, key, getattr(self, key)))
        object.__setattr__(self, "switch", as_switch(self.switch))
        self._check_adaptation()

    def state_names(self):
        return ("w_hat",)

    def pack(self, disturbance) -> np.ndarray:
        return np.array([
            self.k1, self.k2, self.k3, self.k4, self.k5, self.c1, self.c2,
            *self.switch.pack(), 1.0 if self.adaptation == "oracle" else 0.0, disturbance.bias,
        ])


@njit(cache=True, inline="always")
def law(t, tf, x, z, p, u, dz, aux, work):
    k1, k2, k3, k4, k5, c1, c2 = p[0], p[1], p[2], p[3], p[4], p[5], p[6]
    sk, sw = p[7], p[8]
    s1 = x[0] + c1 * x[1] + c2 * x[2] + x[3]
    s2 = x[4] + x[5]
    w_hat = z[0]
    u[0] = x[2]
    u[1] = -x[1] - c1 * x[2] - c2 * x[3] - k1 * s1 - k2 * _sgn(s1, sk, sw)
    u[2] = -x[5] - x[2] * x[2] + w_hat - k3 * s2 - k4 * _sgn(s2, sk, sw)
    if p[9] != 0.0:
        dz[0] = -s2 + k5 * (p[10] - w_hat)
    else:
        dz[0] = -s2 - k5 * w_hat
    aux[0] = s1
    aux[1] = s2
    aux[2] = w_hat
