"""Switching functions for the sliding-mode laws (technical notes §4, "Switching function").

``sign`` (the thesis's sgn, with sign(0) = 0), ``sat`` with boundary layer phi
(sat(s/phi)), and ``tanh`` with width eps (tanh(s/eps)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

SWITCH_KINDS = ("sign", "sat", "tanh")


@dataclass(frozen=True)
class Switch:
    """A switching function: ``kind`` in sign | sat | tanh, ``width`` = phi or eps."""

    kind: str = "sign"
    width: float = 0.05

    def __post_init__(self) -> None:
        if self.kind not in SWITCH_KINDS:
            raise ValueError(
                f"switch.kind must be one of {', '.join(SWITCH_KINDS)}, got {self.kind!r}"
            )
        w = float(self.width)
        if not math.isfinite(w) or w <= 0:
            raise ValueError(f"switch.width must be > 0, got {self.width!r}")
        object.__setattr__(self, "width", w)

    def pack(self) -> list[float]:
        return [float(SWITCH_KINDS.index(self.kind)), self.width]

    def __call__(self, s):
        return sgn.py_func(np.asarray(s, dtype=float), self.pack()[0], self.width)


def as_switch(value) -> Switch:
    if isinstance(value, Switch):
        return value
    if isinstance(value, str):
        return Switch(kind=value)
    if isinstance(value, dict):
        unknown = set(value) - {"kind", "width"}
        if unknown:
            raise ValueError(f"unknown switch key(s): {', '.join(sorted(unknown))}")
        return Switch(**value)
    raise ValueError(f"switch must be sign | sat | tanh or {{kind, width}}, got {value!r}")


@njit(cache=True)
def sgn(s, kind, width):
    """sgn(s): kind 0 = sign (sign(0) = 0), 1 = sat(s/width), 2 = tanh(s/width)."""
    if kind == 0.0:
        return np.sign(s)
    if kind == 1.0:
        return np.minimum(1.0, np.maximum(-1.0, s / width))
    return np.tanh(s / width)
