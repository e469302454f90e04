"""Disturbances on the chained channels (technical notes §4).

A disturbance is a sum of terms ``coef * state**power * f(omega*t + phase)`` with ``f`` one of
``sin``, ``cos`` or ``const`` (= 1), each acting on one chained channel: ``d1`` on x2, ``d2`` on
x4, ``d3`` on x6. A constant ``bias`` b enters the x6 channel as ``x6' = ... - b`` at ``thesis``
fidelity only (notes §4). Configs are data: nothing here evaluates strings.

At ``physical`` fidelity the kernel turns (d1, d2, d3) into the generalized force that produces
the same chained accelerations, ``M(q) J(q)^-1 d`` (notes §4).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from .models import CHAINED_NAMES

__all__ = ["Term", "Disturbance", "THESIS", "CHANNELS", "STATES", "KINDS"]

CHANNELS = ("d1", "d2", "d3")
#: the chained states a term may multiply (x1..x6, named once in nhstab.models)
STATES = CHAINED_NAMES
KINDS = ("sin", "cos", "const")

#: columns of the packed term table handed to the kernel
TERM_COLUMNS = ("channel", "coef", "state", "power", "kind", "omega", "phase")


def _number(what: str, value) -> float:
    """A finite float; configs are data, so strings (formulas) are rejected, never evaluated."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{what} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite, got {v!r}")
    return v


@dataclass(frozen=True)
class Term:
    """One term ``coef * state**power * kind(omega*t + phase)`` on ``channel``."""

    channel: str
    coef: float
    kind: str = "const"
    omega: float = 0.0
    phase: float = 0.0
    state: str | None = None
    power: int = 0

    def __post_init__(self) -> None:
        if self.channel not in CHANNELS:
            raise ValueError(
                f"disturbance term channel must be one of {', '.join(CHANNELS)}, "
                f"got {self.channel!r}"
            )
        if self.kind not in KINDS:
            raise ValueError(
                f"disturbance term kind must be one of {', '.join(KINDS)}, got {self.kind!r}"
            )
        if self.state is not None and self.state not in STATES:
            raise ValueError(
                f"disturbance term state must be one of {', '.join(STATES)} or null, "
                f"got {self.state!r}"
            )
        for key in ("coef", "omega", "phase"):
            object.__setattr__(self, key, _number(f"disturbance term {key}", getattr(self, key)))
        p = self.power
        if (isinstance(p, bool) or not isinstance(p, int | float | np.integer | np.floating)
                or not math.isfinite(p) or int(p) != p or p < 0):
            raise ValueError(f"disturbance term power must be an integer >= 0, got {p!r}")
        object.__setattr__(self, "power", int(p))
        if self.state is None and self.power != 0:
            raise ValueError(
                f"disturbance term power is {self.power} but no state is named (state: null)"
            )

    @property
    def state_dependent(self) -> bool:
        return self.state is not None and self.power > 0

    def pack(self) -> list[float]:
        return [
            float(CHANNELS.index(self.channel)),
            self.coef,
            float(STATES.index(self.state)) if self.state is not None else -1.0,
            float(self.power),
            float(KINDS.index(self.kind)),
            self.omega,
            self.phase,
        ]


@dataclass(frozen=True)
class Disturbance:
    """A set of terms plus a constant x6-channel bias (the bias acts at ``thesis`` fidelity)."""

    terms: tuple[Term, ...] = field(default_factory=tuple)
    bias: float = 0.0

    def __post_init__(self) -> None:
        terms = tuple(t if isinstance(t, Term) else Term(**dict(t)) for t in self.terms)
        object.__setattr__(self, "terms", terms)
        object.__setattr__(self, "bias", _number("disturbance bias", self.bias))

    @classmethod
    def from_config(cls, cfg: Mapping | None) -> Disturbance:
        """Build from plain data: ``{"terms": [{channel, coef, kind, omega, ...}], "bias": b,
        "scale": alpha}`` (``scale``, default 1: :meth:`scaled`)."""
        if cfg is None:
            return cls()
        if not isinstance(cfg, Mapping):
            raise ValueError(f"disturbance config must be a mapping, got {cfg!r}")
        unknown = set(cfg) - {"terms", "bias", "name", "scale"}
        if unknown:
            raise ValueError(f"unknown disturbance key(s): {', '.join(sorted(unknown))}")
        terms = []
        for i, t in enumerate(cfg.get("terms") or ()):
            if not isinstance(t, Mapping):
                raise ValueError(
                    f"disturbance.terms[{i}] must be a mapping of term fields, got {t!r}"
                )
            t = dict(t)
            bad = set(t) - {f for f in Term.__dataclass_fields__}
            if bad:
                raise ValueError(
                    f"disturbance.terms[{i}]: unknown key(s) {', '.join(sorted(bad))}"
                )
            try:
                terms.append(Term(**t))
            except TypeError as exc:  # missing channel / coef
                raise ValueError(f"disturbance.terms[{i}]: {exc}") from None
            except ValueError as exc:
                raise ValueError(f"disturbance.terms[{i}]: {exc}") from None
        return cls(terms=tuple(terms), bias=cfg.get("bias", 0.0)).scaled(cfg.get("scale", 1.0))

    def scaled(self, alpha: float) -> Disturbance:
        """The disturbance times ``alpha``: every term's coefficient and the bias (the
        robustness study's disturbance family scales the thesis's d1..d3 of thesis eq. 5.16,
        notes §4, by alpha in {0, 0.5, 1, 2, 4}; docs/robustness.md). ``alpha`` = 1 is this
        disturbance itself."""
        alpha = _number("disturbance scale", alpha)
        if alpha < 0:
            raise ValueError(f"disturbance scale must be >= 0, got {alpha!r}")
        if alpha == 1.0:
            return self
        return Disturbance(tuple(dataclasses.replace(t, coef=t.coef * alpha) for t in self.terms),
                           self.bias * alpha)

    @property
    def active(self) -> bool:
        return bool(self.terms) or self.bias != 0.0

    def pack(self) -> np.ndarray:
        """Term table of shape (n_terms, 7), columns :data:`TERM_COLUMNS`."""
        if not self.terms:
            return np.zeros((0, len(TERM_COLUMNS)))
        return np.array([t.pack() for t in self.terms], dtype=float)

    def evaluate(self, t, x) -> np.ndarray:
        """(d1, d2, d3) at times ``t`` (shape (...)) and chained states ``x`` (shape (..., 6))."""
        t = np.asarray(t, dtype=float)
        x = np.asarray(x, dtype=float)
        out = np.zeros(np.broadcast_shapes(t.shape, x.shape[:-1]) + (3,))
        for term in self.terms:
            arg = term.omega * t + term.phase
            f = {"sin": np.sin, "cos": np.cos}.get(term.kind, np.ones_like)(arg)
            val = term.coef * f
            if term.state is not None:
                val = val * x[..., STATES.index(term.state)] ** term.power
            out[..., CHANNELS.index(term.channel)] += val
        return out

    def basis_coefficients(self, channel: int, omega: float) -> tuple[float, float]:
        """True (sin, cos) weights of the state-independent part at frequency ``omega``.

        ``coef sin(w t + p) = coef cos p sin(w t) + coef sin p cos(w t)`` and
        ``coef cos(w t + p) = -coef sin p sin(w t) + coef cos p cos(w t)``. This is what the
        non-causal ``oracle`` adaptation of asmc_bf needs (notes §4).
        """
        a = b = 0.0
        for term in self.terms:
            if CHANNELS.index(term.channel) != channel or term.state_dependent:
                continue
            if term.kind == "const" or not math.isclose(term.omega, omega):
                continue
            cp, sp = math.cos(term.phase), math.sin(term.phase)
            if term.kind == "sin":
                a += term.coef * cp
                b += term.coef * sp
            else:
                a -= term.coef * sp
                b += term.coef * cp
        return a, b


def _thesis_terms() -> Iterable[Term]:
    # notes §4 (thesis §5.1.3): d1 = 0.61 sin 10t + 0.1 x1^2,
    # d2 = 0.6 sin 20t + x2^2 sin 50t, d3 = 0.5 sin 30t - 0.3 x1^2 cos 2t
    yield Term("d1", 0.61, "sin", 10.0)
    yield Term("d1", 0.1, "const", state="x1", power=2)
    yield Term("d2", 0.6, "sin", 20.0)
    yield Term("d2", 1.0, "sin", 50.0, state="x2", power=2)
    yield Term("d3", 0.5, "sin", 30.0)
    yield Term("d3", -0.3, "cos", 2.0, state="x1", power=2)


#: the thesis's disturbance set d1..d3 (notes §4)
THESIS = Disturbance(terms=tuple(_thesis_terms()))
