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

from numba import njit

from ..layout import layout
from .base import Controller, finite, gain, nonnegative

#: the packed parameters, the state and the exported internals, by name
P = layout("BacksteppingParams", ("k1", "k2", "k3", "k4", "k5", "k6", "k7", "x1d", "x3d",
                                  "x5d", "oracle", "bias"))
Z = layout("BacksteppingState", ("w_hat",))
A = layout("BacksteppingInternals", ("w_hat", "e2", "e4", "e6"))


@dataclass(frozen=True)
class Backstepping(Controller):
    """Integral backstepping, gains k1..k6 > 0, k7 >= 0, optional setpoint (x1d, x3d, x5d)."""

    k1: float = gain()
    k2: float = gain()
    k3: float = gain()
    k4: float = gain()
    k5: float = gain()
    k6: float = gain()
    # k7 = 0 is the pure gradient law, which removes the leakage offset (notes §4)
    k7: float = gain(nonnegative)
    x1d: float = gain(finite, 0.0)
    x3d: float = gain(finite, 0.0)
    x5d: float = gain(finite, 0.0)
    adaptation: str = "leakage"

    name: ClassVar[str] = "backstepping"
    internals: ClassVar[tuple[str, ...]] = A._fields
    params: ClassVar = P
    equations: ClassVar[tuple[str, ...]] = ("thesis eqs. 4.5-4.23", "notes §4 B1")

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_adaptation()

    def state_names(self):
        return Z._fields


@njit(cache=True, inline="always")
def law(t, tf, x, z, p, u, dz, aux, work):
    k1, k2, k3, k4, k5 = p[P.k1], p[P.k2], p[P.k3], p[P.k4], p[P.k5]
    k6, k7 = p[P.k6], p[P.k7]
    e1 = -(x[0] - p[P.x1d])
    e2 = x[1] - k1 * e1
    v1 = e1 - (k1 + k2) * e2
    e3 = -(x[2] - p[P.x3d])
    e4 = x[3] - k3 * e3
    v2 = e3 - (k3 + k4) * e4
    e5 = -(x[4] - p[P.x5d])
    e6 = x[5] - k5 * e5
    w_hat = z[Z.w_hat]
    u[0] = v1
    u[1] = v2
    u[2] = e5 - x[2] * v1 + w_hat - (k5 + k6) * e6
    if p[P.oracle] != 0.0:  # oracle: the thesis's error dynamics with the true bias
        dz[Z.w_hat] = -e6 + k7 * (p[P.bias] - w_hat)
    else:
        dz[Z.w_hat] = -e6 - k7 * w_hat
    aux[A.w_hat] = w_hat
    aux[A.e2] = e2
    aux[A.e4] = e4
    aux[A.e6] = e6
