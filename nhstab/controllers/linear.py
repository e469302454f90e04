"""A plain linear state feedback ``(v1, v2, w) = -K x``: a reference law for tests and checks.

Not from the thesis. ``K`` is a 3x6 gain matrix (rows v1, v2, w); with ``use_w = False`` the law
has no virtual input (w is NaN and 0 is applied at ``thesis`` fidelity).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numba import njit

from .base import Controller


@dataclass(frozen=True)
class LinearFeedback(Controller):
    """``u = -K x`` with a 3x6 gain matrix ``K`` (rows v1, v2, w)."""

    K: tuple = ((0.0,) * 6,) * 3
    use_w: bool = True

    name: ClassVar[str] = "linear"
    code: ClassVar[int] = 0

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 6) or not np.all(np.isfinite(K)):
            raise ValueError(f"linear.K must be a finite 3x6 matrix, got shape {K.shape}")
        object.__setattr__(self, "K", tuple(map(tuple, K.tolist())))

    @property
    def has_w(self) -> bool:  # type: ignore[override]
        return bool(self.use_w)

    def pack(self, disturbance) -> np.ndarray:
        return np.concatenate([np.asarray(self.K, float).ravel(), [1.0 if self.use_w else 0.0]])


@njit(cache=True, inline="always")
def law(t, tf, x, z, p, u, dz, aux, work):
    for r in range(3):
        acc = 0.0
        for c in range(6):
            acc -= p[6 * r + c] * x[c]
        u[r] = acc
    if p[18] == 0.0:
        u[2] = np.nan
