"""B1: integral backstepping (thesis ch. 4, eqs. 4.5–4.23; technical notes §4 "B1").

As implemented (notes §4), with setpoint (x1d, x3d, x5d) and zero desired rates::

    e1 = -(x1 - x1d), e2 = x2 - k1 e1,  v1 = e1 - (k1 + k2) e2
    e3 = -(x3 - x3d), e4 = x4 - k3 e3,  v2 = e3 - (k3 + k4) e4
    e5 = -(x5 - x5d), e6 = x6 - k5 e5,  w  = e5 - x3 v1 + w_hat - (k5 + k6) e6

The adaptive bias estimate w_hat (thesis eq. 4.22) has two forms (``adaptation``):

* ``leakage`` (default, implementable): ``w_hat' = -e6 - k7 w_hat``. Identical to the thesis's
  error dynamics when the true bias is 0, as in every thesis simulation; with bias b != 0 it
  leaves the steady offset x5 = -b k7/(k5^2 k7 + k5 k6 k7 + k5 + k7); k7 = 0 (allowed) is
  the pure gradient law ``w_hat' = -e6``, which removes it (notes §4).
* ``oracle`` (the thesis's literal error dynamics ``w~' = e6 - k7 w~`` with w~ = b - w_hat;
  non-causal, simulation only): ``w_hat' = -e6 + k7 (b - w_hat)``.

Interpretation notes: the thesis's Lyapunov algebra drops a k^2 e term in each step (the
closed loop is still linear and Hurwitz for positive gains); eq. 4.14 has x2 for x4 and
eq. 4.23's "2k5" is k5 (notes §3). ``w`` is the virtual third input: applied only at
``thesis`` fidelity (notes §1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numba import njit

from .base import Controller, _finite, nonnegative, positive


@dataclass(frozen=True)
class Backstepping(Controller):
    """Integral backstepping, gains k1..k6 > 0, k7 >= 0, optional setpoint (x1d, x3d, x5d)."""

    k1: float
    k2: float
    k3: float
    k4: float
    k5: float
    k6: float
    k7: float
    x1d: float = 0.0
    x3d: float = 0.0
    x5d: float = 0.0
    adaptation: str = "leakage"

    name: ClassVar[str] = "backstepping"
    code: ClassVar[int] = 1
    internals: ClassVar[tuple[str, ...]] = ("w_hat", "e2", "e4", "e6")

    def __post_init__(self) -> None:
        for i in range(1, 7):
            object.__setattr__(self, f"k{i}", positive(self.name, f"k{i}", getattr(self, f"k{i}")))
        # k7 = 0 is the pure gradient law, which removes the leakage offset (notes §4)
        object.__setattr__(self, "k7", nonnegative(self.name, "k7", self.k7))
        for key in ("x1d", "x3d", "x5d"):
            object.__setattr__(self, key, _finite(self.name, key, getattr(self, key)))
        self._check_adaptation()

    def state_names(self):
        return ("w_hat",)

    def pack(self, disturbance) -> np.ndarray:
        return np.array([
            self.k1, self.k2, self.k3, self.k4, self.k5, self.k6, self.k7,
            self.x1d, self.x3d, self.x5d,
            1.0 if self.adaptation == "oracle" else 0.0, disturbance.bias,
        ])


@njit(cache=True, inline="always")
def law(t, tf, x, z, p, u, dz, aux, work):
    k1, k2, k3, k4, k5, k6, k7 = p[0], p[1], p[2], p[3], p[4], p[5], p[6]
    e1 = -(x[0] - p[7])
    e2 = x[1] - k1 * e1
    v1 = e1 - (k1 + k2) * e2
    e3 = -(x[2] - p[8])
    e4 = x[3] - k3 * e3
    v2 = e3 - (k3 + k4) * e4
    e5 = -(x[4] - p[9])
    e6 = x[5] - k5 * e5
    w_hat = z[0]
    u[0] = v1
    u[1] = v2
    u[2] = e5 - x[2] * v1 + w_hat - (k5 + k6) * e6
    if p[10] != 0.0:  # oracle: the thesis's error dynamics with the true bias p[11]
        dz[0] = -e6 + k7 * (p[11] - w_hat)
    else:
        dz[0] = -e6 - k7 * w_hat
    aux[0] = w_hat
    aux[1] = e2
    aux[2] = e4
    aux[3] = e6
