"""A plain linear state feedback ``(v1, v2, w) = -K x``: a reference law for tests and checks.

Not from the thesis. ``K`` is a 3x6 gain matrix (rows v1, v2, w); with ``use_w = False`` the law
has no virtual input (w is NaN and 0 is applied at ``thesis`` fidelity).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numba import njit

from ..layout import CHAINED_NAMES, layout
from .base import Controller

_ROWS = ("v1", "v2", "w")
_COLS = CHAINED_NAMES
#: the packed parameters: K row by row (K_<input>_<state>), then use_w
P = layout("LinearParams", [f"K_{r}_{c}" for r in _ROWS for c in _COLS] + ["use_w"])
#: the slot of K[r][c] at position 6 r + c
_K = tuple(getattr(P, f"K_{r}_{c}") for r in _ROWS for c in _COLS)


@dataclass(frozen=True)
class LinearFeedback(Controller):
    """``u = -K x`` with a 3x6 gain matrix ``K`` (rows v1, v2, w)."""

    K: tuple = ((0.0,) * 6,) * 3
    use_w: bool = True

    name: ClassVar[str] = "linear"
    params: ClassVar = P
    equations: ClassVar[tuple[str, ...]] = ("u = -K x (a reference law, not from the thesis)",)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 6) or not np.all(np.isfinite(K)):
            raise ValueError(f"linear.K must be a finite 3x6 matrix, got shape {K.shape}")
        object.__setattr__(self, "K", tuple(map(tuple, K.tolist())))

    @property
    def has_w(self) -> bool:  # type: ignore[override]
        return bool(self.use_w)

    def param_value(self, slot: str, disturbance) -> float:
        if slot == "use_w":
            return 1.0 if self.use_w else 0.0
        _, r, c = slot.split("_")
        return self.K[_ROWS.index(r)][_COLS.index(c)]


@njit(cache=True, inline="always")
def law(t, tf, x, z, p, u, dz, aux, work):
    for r in range(3):
        acc = 0.0
        for c in range(6):
            acc -= p[_K[6 * r + c]] * x[c]
        u[r] = acc
    if p[P.use_w] == 0.0:
        u[2] = np.nan
