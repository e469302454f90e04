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

from numba import njit

from ..layout import layout
from .base import Controller, gain
from .switching import Switch, as_switch, sgn

#: the packed parameters, the state and the exported internals, by name
P = layout("ASMCParams", ("k1", "k2", "k3", "k4", "k5", "c1", "c2", "switch_kind",
                          "switch_width", "oracle", "bias"))
Z = layout("ASMCState", ("w_hat",))
A = layout("ASMCInternals", ("s1", "s2", "w_hat"))


@dataclass(frozen=True)
class ASMC(Controller):
    """Adaptive sliding mode control, gains k1..k5 (> 0), surface coefficients c1, c2."""

    k1: float = gain()
    k2: float = gain()
    k3: float = gain()
    k4: float = gain()
    k5: float = gain()
    c1: float = gain(default=3.0)
    c2: float = gain(default=3.0)
    switch: Switch | str | dict = "sign"
    adaptation: str = "leakage"

    name: ClassVar[str] = "asmc"
    internals: ClassVar[tuple[str, ...]] = A._fields
    surfaces: ClassVar[tuple[str, ...]] = ("s1", "s2")
    params: ClassVar = P
    equations: ClassVar[tuple[str, ...]] = ("thesis Algorithm 1 (§5.1.1)", "notes §4 B2")

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "switch", as_switch(self.switch))
        self._check_adaptation()

    def state_names(self):
        return Z._fields


#: the switch kind when a kernel binds it (Controller.kernel_constants), else -1: from ``p``
SWITCH_KIND = -1.0


@njit(cache=True, inline="always")
def law(t, tf, x, z, p, u, dz, aux, work):
    k1, k2, k3, k4, k5 = p[P.k1], p[P.k2], p[P.k3], p[P.k4], p[P.k5]
    c1, c2 = p[P.c1], p[P.c2]
    sk = p[P.switch_kind] if SWITCH_KIND < 0.0 else SWITCH_KIND
    sw = p[P.switch_width]
    s1 = x[0] + c1 * x[1] + c2 * x[2] + x[3]
    s2 = x[4] + x[5]
    w_hat = z[Z.w_hat]
    u[0] = x[2]
    u[1] = -x[1] - c1 * x[2] - c2 * x[3] - k1 * s1 - k2 * sgn(s1, sk, sw)
    u[2] = -x[5] - x[2] * x[2] + w_hat - k3 * s2 - k4 * sgn(s2, sk, sw)
    # a select, not a branch (x - y is x + (-y) exactly): a loop over runs stays branch-free
    dz[Z.w_hat] = -s2 + (k5 * (p[P.bias] - w_hat) if p[P.oracle] != 0.0 else -(k5 * w_hat))
    aux[A.s1] = s1
    aux[A.s2] = s2
    aux[A.w_hat] = w_hat
