"""A law that stabilizes the true two-input chained form (technical notes §5; beyond the thesis).

sigma-process / nonregular feedback, after Sun, Ge, Huo & Lee (Systems & Control Letters 2001)
and Laiou & Astolfi (1999). Gains lam > 0, k > lam, four distinct negative poles for the xi loop.

Phase 1 (x1 != 0): ``v1 = -(k + lam) x2 - k lam x1``, so ``s = x2 + lam x1`` obeys s' = -k s.
With ``zeta = x5/x1`` and ``zeta' = (x6 - zeta x2)/x1``, on s = 0 the state
``xi = (zeta, zeta', x3, x4)`` obeys xi' = A xi + B v2 with
``A = [[0,1,0,0],[-lam^2, 2 lam, lam^2, 0],[0,0,0,1],[0,0,0,0]]``, ``B = (0,0,0,1)^T``;
``v2 = -K xi`` with K placed once at construction (``scipy.signal.place_poles``).

Phase 0 (x1 would cross 0): ``v1 = -kp (x1 - x1*) - kd x2``, ``v2 = -kp x3 - kd x4`` with
``x1* = c sgn(x1(0))`` (sgn(0) = +1). Phase 1 starts when |x1 - x1*| < 0.05 c, |x2| < 0.05 c,
|x1| > eps and x1 (x1 + s/(k - lam)) > eps^2; at t = 0 the same test without the first two
conditions chooses the starting phase. If ||x(0)||_inf <= eps_abs the state is already home
and the law outputs 0 (phase -1). Defaults c = 1, kp = kd = 4, eps = 0.2 c (notes §5).

The law has no virtual input: w is NaN (0 is applied at ``thesis`` fidelity). Its phase is
recorded in the trajectory (``phase``). It swings the passive angle close to the chart edge and
|v2| grows like 1/|x1|: report max |theta| and peak forces.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numba import njit

from ..layout import layout
from .base import Controller, gain, positive

#: the packed parameters (K: the xi loop's gains on zeta, zeta', x3, x4), the discrete state
#: and the exported internals, by name
P = layout("SigmaProcessParams", ("lam", "k", "K_zeta", "K_zeta_dot", "K_x3", "K_x4", "c",
                                  "kp", "kd", "eps", "eps_abs"))
Z = layout("SigmaProcessState", ("phase", "x1_star"))
A = layout("SigmaProcessInternals", ("phase", "zeta", "zeta_dot", "s"))


@dataclass(frozen=True)
class SigmaProcess(Controller):
    """Two-phase sigma-process stabilizer (notes §5)."""

    lam: float = gain(default=1.0)
    k: float = gain(default=3.0)
    poles: tuple = (-2.0, -2.5, -3.0, -3.5)
    c: float = gain(default=1.0)
    kp: float = gain(default=4.0)
    kd: float = gain(default=4.0)
    eps: float | None = None
    eps_abs: float = gain(default=0.01)

    name: ClassVar[str] = "sigma_process"
    internals: ClassVar[tuple[str, ...]] = A._fields
    has_w: ClassVar[bool] = False
    discrete: ClassVar[bool] = True
    params: ClassVar = P
    equations: ClassVar[tuple[str, ...]] = ("notes §5 (Sun, Ge, Huo & Lee 2001)",)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.k <= self.lam:
            raise ValueError(
                f"sigma_process.k must be > sigma_process.lam, got k={self.k!r}, lam={self.lam!r}"
            )
        eps = 0.2 * self.c if self.eps is None else positive(self.name, "eps", self.eps)
        object.__setattr__(self, "eps", eps)
        poles = tuple(float(pl) for pl in self.poles)
        if len(poles) != 4:
            raise ValueError(f"sigma_process.poles must list 4 poles, got {len(poles)}")
        if any(not np.isfinite(pl) or pl >= 0 for pl in poles):
            raise ValueError(f"sigma_process.poles must all be negative, got {list(poles)}")
        if len(set(poles)) != 4:
            raise ValueError(f"sigma_process.poles must be distinct, got {list(poles)}")
        object.__setattr__(self, "poles", poles)

    @property
    def gain_matrix(self) -> np.ndarray:
        """K of the xi loop by pole placement (notes §5)."""
        lam = self.lam
        A = np.array([[0, 1, 0, 0], [-lam**2, 2 * lam, lam**2, 0], [0, 0, 0, 1], [0, 0, 0, 0]],
                     dtype=float)
        B = np.array([[0], [0], [0], [1.0]])
        from scipy.signal import place_poles  # ~1 s to import: only when the law is built

        return place_poles(A, B, np.array(self.poles)).gain_matrix[0]

    def state_names(self):
        return Z._fields

    def param_values(self, disturbance) -> dict[str, float]:
        K = self.gain_matrix
        out = {s: getattr(self, s) for s in P._fields if not s.startswith("K_")}
        out.update(K_zeta=K[0], K_zeta_dot=K[1], K_x3=K[2], K_x4=K[3])
        return out


@njit(cache=True)
def update(t, x, z, p, first):
    """Phase logic (notes §5); z = (phase, x1_star), phase -1 home, 0 approach, 1 sigma."""
    lam, k, c, eps, eps_abs = p[P.lam], p[P.k], p[P.c], p[P.eps], p[P.eps_abs]
    s = x[1] + lam * x[0]
    crossing_ok = abs(x[0]) > eps and x[0] * (x[0] + s / (k - lam)) > eps * eps
    if first:
        nrm = 0.0
        for i in range(6):
            nrm = max(nrm, abs(x[i]))
        z[Z.x1_star] = c if x[0] >= 0.0 else -c
        if nrm <= eps_abs:
            z[Z.phase] = -1.0
        elif crossing_ok:
            z[Z.phase] = 1.0
        else:
            z[Z.phase] = 0.0
    elif z[Z.phase] == 0.0:
        if abs(x[0] - z[Z.x1_star]) < 0.05 * c and abs(x[1]) < 0.05 * c and crossing_ok:
            z[Z.phase] = 1.0


@njit(cache=True, inline="always")
def law(t, tf, x, z, p, u, dz, aux, work):
    lam, k, kp, kd = p[P.lam], p[P.k], p[P.kp], p[P.kd]
    phase = z[Z.phase]
    zeta = np.nan
    zeta_dot = np.nan
    s = x[1] + lam * x[0]
    if phase == 1.0:
        zeta = x[4] / x[0]
        zeta_dot = (x[5] - zeta * x[1]) / x[0]
        u[0] = -(k + lam) * x[1] - k * lam * x[0]
        u[1] = -(p[P.K_zeta] * zeta + p[P.K_zeta_dot] * zeta_dot + p[P.K_x3] * x[2]
                 + p[P.K_x4] * x[3])
    elif phase == 0.0:
        u[0] = -kp * (x[0] - z[Z.x1_star]) - kd * x[1]
        u[1] = -kp * x[2] - kd * x[3]
    else:
        u[0] = 0.0
        u[1] = 0.0
    u[2] = np.nan
    dz[Z.phase] = 0.0
    dz[Z.x1_star] = 0.0
    aux[A.phase] = phase
    aux[A.zeta] = zeta
    aux[A.zeta_dot] = zeta_dot
    aux[A.s] = s
