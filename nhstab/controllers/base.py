"""The controller interface the simulator calls (technical notes §4–5).

A controller is two pieces that belong together:

* a frozen dataclass (this module's :class:`Controller`) holding validated, named gains. It
  declares its controller-state size, initial state, names of its internals, and packs its gains
  into the float vector the kernel reads (:meth:`Controller.pack`);
* a numba-compiled law ``law(t, tf, x, z, p, u, dz, aux, work)`` that, for one run, reads the
  measured chained state ``x`` (6), its own state ``z`` and parameters ``p``, and writes the
  inputs ``u = (v1, v2, w)`` (``w`` is NaN for a law without the virtual input), the derivative
  ``dz`` of its state, and its internals ``aux`` (:attr:`Controller.surfaces` names which
  are sliding surfaces). ``tf`` holds the
  time factors ``tf[2j] = sin(w_j t)``, ``tf[2j + 1] = cos(w_j t)`` of the frequencies w_j the
  law lists in :meth:`Controller.time_frequencies`, in that order: the kernel computes them
  once per stage time and shares them with the disturbance (whose own frequencies follow the
  law's). ``work`` is a per-run scratch array of ``n_work`` floats (NaN at the start) the law
  may use to cache other quantities that depend on time only. A law with discrete state
  (``discrete = True``) also has ``update(t, x, z, p, first)``, called at every evaluation
  instant before the law, which may overwrite entries of ``z`` whose derivative is 0.

The batched simulator integrates ``z`` together with the plant, so adaptive estimates are the
controller's own state. A batch is homogeneous in the controller class; gains may differ per run.
Each law gets a kernel of its own (:mod:`nhstab.kernels`); nhstab's laws and registered plug-ins
are listed by :mod:`nhstab.registry`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, ClassVar

import numpy as np

from ..disturbances import Disturbance
from ..layout import pack

__all__ = ["Controller", "positive", "nonnegative", "finite", "gain", "ADAPTATIONS"]

ADAPTATIONS = ("leakage", "oracle")


def positive(owner: str, key: str, value) -> float:
    """Validate a gain that must be a finite number > 0; the error names ``owner.key``."""
    v = _finite(owner, key, value)
    if v <= 0.0:
        raise ValueError(f"{owner}.{key} must be > 0, got {value!r}")
    return v


def nonnegative(owner: str, key: str, value) -> float:
    v = _finite(owner, key, value)
    if v < 0.0:
        raise ValueError(f"{owner}.{key} must be >= 0, got {value!r}")
    return v


def finite(owner: str, key: str, value) -> float:
    """Validate a gain that must be a finite number."""
    return _finite(owner, key, value)


def gain(check: Callable[[str, str, Any], Any] = positive, default: Any = MISSING,
         doc: str = "") -> Any:
    """Declare a gain: a number (``kind``) in a dataclass field whose value
    ``check(law, key, value)`` validates.

    The declaration is the single source of the gain's validation (run by
    :meth:`Controller.__post_init__`) and of the config schema (``runner/schema.py`` reads the
    law's fields: a declared number is coerced as one, its check runs when the law is built).
    """
    return field(default=default, metadata={"check": check, "kind": "number", "doc": doc})


def _finite(owner: str, key: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ValueError(f"{owner}.{key} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{owner}.{key} must be finite, got {value!r}")
    return v


@dataclass(frozen=True)
class Controller:
    """Base of every control law; see the module docstring for the contract."""

    name: ClassVar[str] = "controller"
    #: names of the law's internals, in ``aux`` order
    internals: ClassVar[tuple[str, ...]] = ()
    #: which internals are sliding surfaces (at most 3; their settling and sign changes are
    #: metrics); ``n_surfaces`` is their number
    surfaces: ClassVar[tuple[str, ...]] = ()
    n_surfaces: ClassVar[int] = 0

    def __init_subclass__(cls, **kw) -> None:
        super().__init_subclass__(**kw)
        cls.n_surfaces = len(cls.surfaces)
    #: whether the law computes the thesis's virtual third input w
    has_w: ClassVar[bool] = True
    #: whether the law has discrete state updated at evaluation instants
    discrete: ClassVar[bool] = False
    #: size of the law's scratch array
    n_work: ClassVar[int] = 1
    #: layout of the packed parameter vector the compiled law reads (``nhstab.layout``);
    #: :meth:`param_values` gives a value for every slot
    params: ClassVar[Any] = None
    #: the thesis equations (or technical-notes sections) the law implements
    equations: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self) -> None:
        """Run every declared gain's check (:func:`gain`), storing the normalized value."""
        for f in fields(self):
            check = f.metadata.get("check")
            if check is not None:
                object.__setattr__(self, f.name, check(self.name, f.name,
                                                       getattr(self, f.name)))
    #: whether the law needs the true disturbance (the non-causal ``oracle`` adaptation)
    @property
    def non_causal(self) -> bool:
        return getattr(self, "adaptation", "leakage") == "oracle"

    @classmethod
    def from_config(cls, cfg: Mapping) -> Controller:
        """Build from a plain mapping of named gains; unknown keys are an error naming them."""
        cfg = dict(cfg)
        cfg.pop("name", None)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise ValueError(
                f"unknown key(s) for controller {cls.name}: {', '.join(unknown)}"
                f" (known: {', '.join(sorted(known))})"
            )
        try:
            return cls(**cfg)
        except TypeError as exc:
            missing = [f.name for f in fields(cls) if f.name not in cfg]
            raise ValueError(
                f"controller {cls.name}: missing gain(s) {', '.join(missing)} ({exc})"
            ) from None

    def _check_adaptation(self) -> None:
        a = getattr(self, "adaptation", "leakage")
        if a not in ADAPTATIONS:
            raise ValueError(
                f"{self.name}.adaptation must be one of {', '.join(ADAPTATIONS)}, got {a!r}"
            )

    # -- what the simulator asks -------------------------------------------------------------
    def state_names(self) -> tuple[str, ...]:
        return ()

    @property
    def n_state(self) -> int:
        return len(self.state_names())

    def initial_state(self) -> np.ndarray:
        return np.zeros(self.n_state)

    def time_frequencies(self) -> tuple[float, ...]:
        """Angular frequencies (rad/s) whose sin and cos of w t the law reads from ``tf``."""
        return ()

    def reference(self, t: float, x, z=None, disturbance: Disturbance | None = None):
        """The law evaluated in plain Python/numpy: ``(u, dz, aux)`` at time t.

        ``u = (v1, v2, w)``, ``dz`` the derivative of the state ``z`` (default: the initial
        state), ``aux`` the internals in :attr:`internals` order; the same source as the
        compiled law (its ``py_func``), like python-control's ``updfcn(t, x, u, params)``, for
        tests and for checking one's own law. A law with discrete state is evaluated with the
        given ``z`` as it stands (its ``update`` is not called).
        """
        import sys

        law = sys.modules[type(self).__module__].law
        p = self.pack(disturbance if disturbance is not None else Disturbance())
        omegas = np.asarray(self.time_frequencies(), dtype=float)
        tf = np.zeros(2 * max(1, len(omegas)))
        tf[0:2 * len(omegas):2] = np.sin(omegas * t)
        tf[1:2 * len(omegas):2] = np.cos(omegas * t)
        z = self.initial_state() if z is None else np.array(z, dtype=float)
        u = np.zeros(3)
        dz = np.zeros(len(z))
        aux = np.zeros(max(1, len(self.internals)))
        law.py_func(float(t), tf, np.asarray(x, dtype=float), z, p, u, dz, aux,
                    np.full(self.n_work, np.nan))
        return u, dz, aux[:len(self.internals)]

    def param_values(self, disturbance: Disturbance) -> dict[str, float]:
        """A value for every slot of :attr:`params` (``disturbance`` feeds the oracle only)."""
        return {slot: self.param_value(slot, disturbance) for slot in self.params._fields}

    def kernel_constants(self) -> tuple:
        """Module globals of the law's module that its kernel binds as constants, as (name,
        value) pairs (:func:`nhstab._numba_pipeline.with_constants`; part of the kernel's
        file name, so a batch is run per distinct value): ``SWITCH_KIND`` (the index into
        ``SWITCH_KINDS``) for a law with a ``switch``. A law reads such a global in place of
        its run-time parameter when it is set (``p[P.switch_kind] if SWITCH_KIND < 0.0 else
        SWITCH_KIND``), so that LLVM drops the other kinds' code and the loop over a chunk's
        runs vectorizes (docs/simulator.md, "Where run_chunk's time goes")."""
        switch = getattr(self, "switch", None)
        if switch is None or not hasattr(switch, "pack"):
            return ()
        return (("SWITCH_KIND", switch.pack()[0]),)

    def param_value(self, slot: str, disturbance: Disturbance) -> float:
        """The value of one parameter slot: the attribute of that name by default, and
        ``switch_kind``, ``switch_width``, ``oracle`` and ``bias`` from the switch, the
        adaptation and the disturbance."""
        if slot == "switch_kind":
            return self.switch.pack()[0]
        if slot == "switch_width":
            return self.switch.width
        if slot == "oracle":
            return 1.0 if self.non_causal else 0.0
        if slot == "bias":
            return disturbance.bias
        return getattr(self, slot)

    def param_tail(self, disturbance: Disturbance) -> list[float]:
        """Variable-length parameters after the declared slots (none by default)."""
        return []

    def pack(self, disturbance: Disturbance) -> np.ndarray:
        """Parameter vector of the kernel law: :attr:`params` then :meth:`param_tail`."""
        return pack(self.params, self.param_values(disturbance), self.param_tail(disturbance))
