"""The two underactuated manipulators of the thesis, their charts and input maps.

Every formula is written once, as a scalar function of plain floats compiled with numba
(``_fl_*`` and ``_ppr_*``). The simulation kernel calls the compiled versions; the public,
batch-vectorized methods of :class:`FreeLink` and :class:`PPR` call the very same Python source
(``.py_func``) on numpy arrays, so the arrays broadcast elementwise over any leading batch axes.

What the kernel needs from a plant is declared once per plant class (:class:`PlantFunctions`,
``Plant.functions``, and the parameter layout ``Plant.params``): five compiled functions with
uniform signatures that read the plant's parameter vector by slot name. The kernel generator
(:mod:`nhstab.kernels`) binds them into the plant's part of the loop (:mod:`nhstab.plant_part`),
compiled once per plant class, so a plant plug-in (entry-point group ``nhstab.plants``) is
compiled the same way as nhstab's two plants and nothing in the loop branches on which plant
it is.

Sources: technical notes §2 (plant A, thesis §3.4) and §3 (plant B, thesis §3.5), with the
thesis typos corrected as listed there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np
from numba import njit

from .layout import layout, pack

__all__ = ["FreeLink", "PPR", "Plant", "PlantFunctions", "FL", "PP", "parameter",
           "check_positive"]

#: the kernel's parameter vector of each plant (gamma, a5, a6 derived, notes §2–3)
FL = layout("FreeLinkParams", ("m", "I", "d", "gamma"))
PP = layout("PPRParams", ("a1", "a2", "a3", "a4", "l3", "a5", "a6"))

_HALF_PI = 0.5 * math.pi


# --------------------------------------------------------------------------------------------
# Shared helper: solve a symmetric 3x3 system by Cramer's rule (works on floats and arrays).
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _solve3(m00, m01, m02, m11, m12, m22, b0, b1, b2):
    """Solve the symmetric system M a = b, M = [[m00,m01,m02],[m01,m11,m12],[m02,m12,m22]]."""
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    det = m00 * c00 + m01 * c01 + m02 * c02
    a0 = (c00 * b0 + c01 * b1 + c02 * b2) / det
    a1 = (c01 * b0 + c11 * b1 + c12 * b2) / det
    a2 = (c02 * b0 + c12 * b1 + c22 * b2) / det
    return a0, a1, a2


# --------------------------------------------------------------------------------------------
# Plant A: 3-DOF manipulator with a free joint, q = (x, y, theta)  (technical notes §2)
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _fl_chart(g, x, y, th, dx, dy, dth):
    """Chart (notes §2): offset version of thesis eq. 3.6, home pose -> chained origin."""
    s = np.sin(th)
    c = np.cos(th)
    x1 = x + g * (c - 1.0)
    x2 = dx - g * dth * s
    x3 = np.tan(th)
    x4 = dth / (c * c)
    x5 = y + g * s
    x6 = dy + g * dth * c
    return x1, x2, x3, x4, x5, x6


@njit(cache=True)
def _fl_chart_inv(g, x1, x2, x3, x4, x5, x6):
    """Inverse chart (notes §2)."""
    th = np.arctan(x3)
    c = np.cos(th)
    s = np.sin(th)
    dth = x4 * c * c
    x = x1 - g * (c - 1.0)
    dx = x2 + g * dth * s
    y = x5 - g * s
    dy = x6 - g * dth * c
    return x, y, th, dx, dy, dth


@njit(cache=True)
def _fl_forces(m, d, g, th, dth, v1, v2):
    """Input map (notes §2): chained inputs (v1, v2) -> forces (f_x, f_y)."""
    s = np.sin(th)
    c = np.cos(th)
    ddth = c * c * v2 - 2.0 * np.tan(th) * dth * dth
    ddx = v1 + g * (ddth * s + dth * dth * c)
    ddy = (ddx * s - g * ddth) / c
    fx = m * ddx - m * d * ddth * s - m * d * dth * dth * c
    fy = m * ddy + m * d * ddth * c - m * d * dth * dth * s
    return fx, fy


@njit(cache=True)
def _fl_accel(m, inertia, d, th, dth, fx, fy):
    """Forward dynamics (thesis eq. 3.4, notes §2): M(q) q'' = (f_x, f_y, 0) - h(q, q')."""
    s = np.sin(th)
    c = np.cos(th)
    md = m * d
    return _solve3(
        m, 0.0 * s, -md * s, m, md * c, inertia + m * d * d + 0.0 * s,
        fx + md * dth * dth * c, fy + md * dth * dth * s, 0.0 * s,
    )


@njit(cache=True)
def _fl_jinv(g, th, d1, d2, d3):
    """J(q)^-1 (d1, d2, d3), J = d(x1, x3, x5)/dq (notes §4, disturbance at physical fidelity)."""
    c = np.cos(th)
    ath = d2 * c * c
    ax = d1 + g * np.sin(th) * ath
    ay = d3 - g * c * ath
    return ax, ay, ath


# --------------------------------------------------------------------------------------------
# Plant B: planar PPR manipulator, q = (q1, q2, q3)  (technical notes §3)
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _ppr_chart(a5, a6, q1, q2, q3, dq1, dq2, dq3):
    """Chart (notes §3; thesis eq. 3.20 with a6/a5 and the home-pose offset)."""
    s = np.sin(q3)
    c = np.cos(q3)
    r = a6 / a5
    x1 = q2 - r * (c - 1.0)
    x2 = dq2 + r * dq3 * s
    x3 = a5 * np.tan(q3)
    x4 = a5 * dq3 / (c * c)
    x5 = q1 - a6 * s
    x6 = dq1 - a6 * dq3 * c
    return x1, x2, x3, x4, x5, x6


@njit(cache=True)
def _ppr_chart_inv(a5, a6, x1, x2, x3, x4, x5, x6):
    """Inverse chart (notes §3)."""
    q3 = np.arctan(x3 / a5)
    c = np.cos(q3)
    s = np.sin(q3)
    r = a6 / a5
    dq3 = x4 * c * c / a5
    q2 = x1 + r * (c - 1.0)
    dq2 = x2 - r * dq3 * s
    q1 = x5 + a6 * s
    dq1 = x6 + a6 * dq3 * c
    return q1, q2, q3, dq1, dq2, dq3


@njit(cache=True)
def _ppr_forces(a1, a2, a4, a5, a6, q3, dq3, v1, v2):
    """Input map (notes §3): chained inputs (v1, v2) -> end-effector forces (F_x, F_y)."""
    s = np.sin(q3)
    c = np.cos(q3)
    ddq3 = c * c * v2 / a5 - 2.0 * np.tan(q3) * dq3 * dq3
    ddq2 = v1 - (a6 / a5) * (ddq3 * s + dq3 * dq3 * c)
    ddq1 = a5 * np.tan(q3) * ddq2 + a6 * ddq3 / c
    fy = a1 * ddq1 + a4 * c * ddq3 - a4 * dq3 * dq3 * s
    fx = a2 * ddq2 - a4 * s * ddq3 - a4 * dq3 * dq3 * c
    return fx, fy


@njit(cache=True)
def _ppr_accel(a1, a2, a3, a4, l3, q3, dq3, fx, fy):
    """Forward dynamics (thesis eq. 3.12 corrected, notes §3) under end-effector forces."""
    s = np.sin(q3)
    c = np.cos(q3)
    tau1 = fy + a4 * dq3 * dq3 * s
    tau2 = fx + a4 * dq3 * dq3 * c
    tau3 = l3 * (-s * fx + c * fy)
    return _solve3(a1 + 0.0 * s, 0.0 * s, a4 * c, a2 + 0.0 * s, -a4 * s, a3 + 0.0 * s,
                   tau1, tau2, tau3)


@njit(cache=True)
def _ppr_jinv(a5, a6, q3, d1, d2, d3):
    """J(q)^-1 (d1, d2, d3), J = d(x1, x3, x5)/dq (notes §4, disturbance at physical fidelity)."""
    c = np.cos(q3)
    a3_ = d2 * c * c / a5
    a2_ = d1 - (a6 / a5) * np.sin(q3) * a3_
    a1_ = d3 + a6 * c * a3_
    return a1_, a2_, a3_


# --------------------------------------------------------------------------------------------
# What the kernel binds per plant: uniform signatures, parameters read by slot name
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlantFunctions:
    """The compiled functions a plant declares for the kernel (``@njit``, numba dispatchers).

    ``p`` is the plant's parameter vector (layout ``Plant.params``), ``y`` its state
    ``(q1, q2, q3, dq1, dq2, dq3)`` and ``x`` a chained state, each indexable by 0..5 (an array
    or a tuple); every function returns a tuple of floats:

    * ``chart(p, y) -> x``, ``chart_inv(p, x) -> y``: the chart and its inverse (notes §1);
    * ``input_map(p, y, v1, v2) -> (f1, f2)``: the forces that realize the chained inputs
      (v1, v2) at state y (a controller-side map: it is given the state the controller
      measures);
    * ``dynamics(p, y, f1, f2, d1, d2, d3) -> (ddq1, ddq2, ddq3)``: the forward dynamics under
      the forces, with the chained-form disturbance (d1, d2, d3) mapped to the joints;
    * ``angle(p, x3) -> theta``: the passive angle from the chained x3 alone, monotone in x3
      (for both thesis plants x3 is a multiple of tan theta); the kernel tracks max |x3| and
      calls it once per run for the ``max_abs_theta_deg`` metric at ``thesis``/``chained``.

    The controller-side functions (``chart``, ``chart_inv``, ``input_map``, ``angle``) and the
    plant-side one (``dynamics``) receive separate parameter vectors in the kernel (today the
    same values), so a controller's belief of the plant can later differ from the plant.
    """

    chart: object
    chart_inv: object
    input_map: object
    dynamics: object
    angle: object

    ROLES = ("chart", "chart_inv", "input_map", "dynamics", "angle")


@njit(cache=True, inline="always")
def fl_chart(p, y):
    return _fl_chart(p[FL.gamma], y[0], y[1], y[2], y[3], y[4], y[5])


@njit(cache=True, inline="always")
def fl_chart_inv(p, x):
    return _fl_chart_inv(p[FL.gamma], x[0], x[1], x[2], x[3], x[4], x[5])


@njit(cache=True, inline="always")
def fl_input_map(p, y, v1, v2):
    return _fl_forces(p[FL.m], p[FL.d], p[FL.gamma], y[2], y[5], v1, v2)


@njit(cache=True, inline="always")
def fl_dynamics(p, y, f1, f2, d1, d2, d3):
    a0, a1, a2 = _fl_accel(p[FL.m], p[FL.I], p[FL.d], y[2], y[5], f1, f2)
    b0, b1, b2 = _fl_jinv(p[FL.gamma], y[2], d1, d2, d3)
    return a0 + b0, a1 + b1, a2 + b2


@njit(cache=True, inline="always")
def fl_angle(p, x3):
    """theta = arctan x3 (notes §2: x3 = tan theta)."""
    return math.atan(x3)


@njit(cache=True, inline="always")
def ppr_chart(p, y):
    return _ppr_chart(p[PP.a5], p[PP.a6], y[0], y[1], y[2], y[3], y[4], y[5])


@njit(cache=True, inline="always")
def ppr_chart_inv(p, x):
    return _ppr_chart_inv(p[PP.a5], p[PP.a6], x[0], x[1], x[2], x[3], x[4], x[5])


@njit(cache=True, inline="always")
def ppr_input_map(p, y, v1, v2):
    return _ppr_forces(p[PP.a1], p[PP.a2], p[PP.a4], p[PP.a5], p[PP.a6], y[2], y[5], v1, v2)


@njit(cache=True, inline="always")
def ppr_dynamics(p, y, f1, f2, d1, d2, d3):
    a0, a1, a2 = _ppr_accel(p[PP.a1], p[PP.a2], p[PP.a3], p[PP.a4], p[PP.l3], y[2], y[5],
                            f1, f2)
    b0, b1, b2 = _ppr_jinv(p[PP.a5], p[PP.a6], y[2], d1, d2, d3)
    return a0 + b0, a1 + b1, a2 + b2


@njit(cache=True, inline="always")
def ppr_angle(p, x3):
    """q3 = arctan(x3 / a5) (notes §3: x3 = a5 tan q3)."""
    return math.atan(x3 / p[PP.a5])


# --------------------------------------------------------------------------------------------
# Public classes
# --------------------------------------------------------------------------------------------
def check_positive(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"plant parameter {name} must be a finite number > 0, got {value!r}")
    return value


def _check_margin(name: str, value: float) -> float:
    m = float(value)
    if not math.isfinite(m) or not 0.0 <= m < _HALF_PI:
        raise ValueError(f"plant parameter {name} must be in [0, pi/2), got {m!r}")
    return m


def parameter(default: float, check: Any = check_positive, doc: str = "", **kw) -> Any:
    """Declare a plant parameter: a number (``kind``) whose value ``check(key, value)``
    validates and normalizes. The declaration is the single source of the parameter's check
    (run by :meth:`Plant.__post_init__`) and of its config schema (``runner/schema.py`` reads
    the plant's fields), like a law's :func:`~nhstab.controllers.base.gain`."""
    return field(default=default, metadata={"check": check, "kind": "number", "doc": doc}, **kw)


def _split(arr, n: int, what: str):
    a = np.asarray(arr, dtype=float)
    if a.shape[-1:] != (n,):
        raise ValueError(f"{what} must have shape (..., {n}), got {a.shape}")
    return tuple(a[..., i] for i in range(n))


@dataclass(frozen=True)
class Plant:
    """Common interface of the two manipulators (technical notes §2–3).

    Coordinates: ``q`` has shape ``(..., 3)``, ``dq`` ``(..., 3)``, the chained state ``x``
    ``(..., 6)``, chained inputs ``v`` ``(..., 2)``, forces ``(..., 2)`` (x component first).
    ``domain_margin`` (rad) is how far from the chart edge |angle| = pi/2 the arm must stay.
    """

    domain_margin: float = parameter(math.radians(1.0), _check_margin, kw_only=True)

    name: ClassVar[str] = "plant"
    #: names of (q1, q2, q3) in the trajectory table, then their rates, then the forces
    coord_names: ClassVar[tuple[str, ...]] = ()
    force_names: ClassVar[tuple[str, ...]] = ()
    #: index (into q) of the passive angle; the chart ends at |q[angle_index]| = pi/2 (runs
    #: stop there, status ``left_domain``). None: no joint is that angle (no chart edge; max
    #: |theta| comes from ``functions.angle`` of x3 at every fidelity)
    angle_index: ClassVar[int | None] = 2
    #: the layout of the parameter vector the compiled functions read (``nhstab.layout``);
    #: each slot's value is the attribute (or property) of that name
    params: ClassVar[Any] = None
    #: the compiled functions the kernel binds (:class:`PlantFunctions`)
    functions: ClassVar[PlantFunctions | None] = None

    def __post_init__(self) -> None:
        """Run every declared parameter's check (:func:`parameter`), storing the normalized
        value; a subclass adds the checks that relate several parameters."""
        for f in fields(self):
            check = f.metadata.get("check")
            if check is not None:
                object.__setattr__(self, f.name, check(f.name, getattr(self, f.name)))

    def kernel_params(self) -> np.ndarray:
        """The parameter vector of :attr:`params` (each slot: the attribute of that name)."""
        return pack(self.params, {s: getattr(self, s) for s in self.params._fields})

    def in_domain(self, q) -> np.ndarray:
        """True where |angle| < pi/2 - domain_margin (the chart's domain, notes §2–3)."""
        q = np.asarray(q, dtype=float)
        if self.angle_index is None:
            return np.ones(q.shape[:-1], dtype=bool)
        return np.abs(q[..., self.angle_index]) < _HALF_PI - self.domain_margin

    # The defaults below evaluate the declared compiled functions sample by sample (for ICs
    # and checks, not for simulation); nhstab's plants override them with vectorized numpy.
    def _rows(self, fn, rows, *extra) -> np.ndarray:
        a = np.asarray(rows, dtype=float)
        p = self.kernel_params()
        flat = a.reshape(-1, a.shape[-1])
        out = np.array([fn(p, tuple(float(v) for v in r), *extra) for r in flat], dtype=float)
        return out.reshape(a.shape[:-1] + out.shape[1:])

    def physical_ic(self, ic) -> tuple[np.ndarray, np.ndarray]:
        """Thesis-notation IC [x, y, theta, x', y', theta'] -> (q, dq) of this plant
        (default: q = (x, y, theta), dq their rates)."""
        ic = np.asarray(ic, dtype=float)
        return ic[..., 0:3], ic[..., 3:6]

    def thesis_coords(self, q, dq) -> np.ndarray:
        """(q, dq) -> thesis notation [x, y, theta, x', y', theta'] (inverse of physical_ic)."""
        return np.concatenate([np.asarray(q, float), np.asarray(dq, float)], axis=-1)

    def to_chained(self, q, dq) -> np.ndarray:
        """The chart (notes §1): joint state -> chained state, shape (..., 6)."""
        y = np.concatenate([np.asarray(q, float), np.asarray(dq, float)], axis=-1)
        return self._rows(self.functions.chart, y)

    def from_chained(self, x) -> tuple[np.ndarray, np.ndarray]:
        """The inverse chart: chained state -> (q, dq)."""
        y = self._rows(self.functions.chart_inv, x)
        return y[..., :3], y[..., 3:]

    def theta_of_chained(self, x) -> np.ndarray:
        """The passive angle recovered from the chained state (``functions.angle`` of x3)."""
        x3 = np.asarray(x, dtype=float)[..., 2:3]
        p = self.kernel_params()
        return np.vectorize(lambda v: self.functions.angle(p, float(v)))(x3[..., 0])


@dataclass(frozen=True)
class FreeLink(Plant):
    """Plant A: 3-DOF manipulator with a free (passive revolute) joint (thesis §3.4, notes §2).

    Parameters are *illustrative* (no source gives values): mass ``m`` of the third link, its
    inertia ``I`` about its centre of mass, and ``d`` the joint-to-centre-of-mass distance.
    """

    m: float = parameter(1.0)
    I: float = parameter(0.1)  # noqa: E741 - the thesis's symbol
    d: float = parameter(0.5)

    name = "free_link"
    coord_names = ("x", "y", "theta", "dx", "dy", "dtheta")
    force_names = ("f_x", "f_y")
    params = FL
    functions = PlantFunctions(fl_chart, fl_chart_inv, fl_input_map, fl_dynamics, fl_angle)

    @property
    def gamma(self) -> float:
        """gamma = d + I / (m d) (notes §2)."""
        return self.d + self.I / (self.m * self.d)

    def to_chained(self, q, dq) -> np.ndarray:
        x, y, th = _split(q, 3, "q")
        dx, dy, dth = _split(dq, 3, "dq")
        return np.stack(_fl_chart.py_func(self.gamma, x, y, th, dx, dy, dth), axis=-1)

    def from_chained(self, x) -> tuple[np.ndarray, np.ndarray]:
        out = np.stack(_fl_chart_inv.py_func(self.gamma, *_split(x, 6, "x")), axis=-1)
        return out[..., :3], out[..., 3:]

    def forces(self, q, dq, v) -> np.ndarray:
        _, _, th = _split(q, 3, "q")
        _, _, dth = _split(dq, 3, "dq")
        v1, v2 = _split(v, 2, "v")
        return np.stack(_fl_forces.py_func(self.m, self.d, self.gamma, th, dth, v1, v2), axis=-1)

    def accelerations(self, q, dq, f) -> np.ndarray:
        _, _, th = _split(q, 3, "q")
        _, _, dth = _split(dq, 3, "dq")
        fx, fy = _split(f, 2, "f")
        return np.stack(_fl_accel.py_func(self.m, self.I, self.d, th, dth, fx, fy), axis=-1)

    def mass_matrix(self, q) -> np.ndarray:
        """M(q) of thesis eq. 3.4 (notes §2), shape (..., 3, 3)."""
        th = np.asarray(q, dtype=float)[..., 2]
        s, c = np.sin(th), np.cos(th)
        m, d, one = self.m, self.d, np.ones_like(th)
        return np.stack([
            np.stack([m * one, 0 * one, -m * d * s], -1),
            np.stack([0 * one, m * one, m * d * c], -1),
            np.stack([-m * d * s, m * d * c, (self.I + m * d * d) * one], -1),
        ], -2)

    def physical_ic(self, ic):
        ic = np.asarray(ic, dtype=float)
        return ic[..., 0:3], ic[..., 3:6]

    def thesis_coords(self, q, dq):
        return np.concatenate([np.asarray(q, float), np.asarray(dq, float)], axis=-1)

    def theta_of_chained(self, x):
        return np.arctan(np.asarray(x, dtype=float)[..., 2])


@dataclass(frozen=True)
class PPR(Plant):
    """Plant B: planar PPR manipulator driven at the end effector (thesis §3.5, notes §3).

    q1 is the prismatic joint along y, q2 along x, q3 the passive revolute joint; forces
    (F_x, F_y) act at distance ``l3`` along the third link. Defaults are *illustrative*.
    """

    a1: float = parameter(2.3)
    a2: float = parameter(1.3)
    a3: float = parameter(0.03)
    a4: float = parameter(0.1)
    l3: float = parameter(0.5)

    name = "ppr"
    coord_names = ("q1", "q2", "q3", "dq1", "dq2", "dq3")
    force_names = ("F_x", "F_y")
    params = PP
    functions = PlantFunctions(ppr_chart, ppr_chart_inv, ppr_input_map, ppr_dynamics,
                               ppr_angle)

    def __post_init__(self) -> None:
        super().__post_init__()
        den = self.a4 - self.l3 * self.a1
        if abs(den) < 1e-12 * max(1.0, abs(self.a4)):
            raise ValueError(
                f"plant parameters make a4 = l3*a1 (a4={self.a4!r}, l3*a1={self.l3 * self.a1!r}):"
                " the PPR constraint is singular (technical notes §3)"
            )
        if abs(self.a4 - self.l3 * self.a2) < 1e-12 * max(1.0, abs(self.a4)):
            raise ValueError(
                f"plant parameters give a5 = (a4 - l3*a2)/(a4 - l3*a1) = 0 (a4={self.a4!r},"
                f" l3*a2={self.l3 * self.a2!r}): the PPR chart is singular (technical notes §3)"
            )
        # M(q) of thesis eq. 3.12 has det = a1 a2 a3 - a4^2 (a2 cos^2 q3 + a1 sin^2 q3); it is
        # positive definite for every q3 iff a3 > a4^2 / min(a1, a2). Physical parameters
        # (a3 = I3 + m3 d3^2, a4 = m3 d3, a2 = m2 + m3) always satisfy it.
        if not self.a3 > self.a4**2 / min(self.a1, self.a2):
            raise ValueError(
                f"plant parameters a3={self.a3!r}, a4={self.a4!r} make the PPR mass matrix"
                f" singular or indefinite: need a3 > a4^2/min(a1, a2) ="
                f" {self.a4**2 / min(self.a1, self.a2)!r} (thesis eq. 3.12)"
            )

    @property
    def a5(self) -> float:
        """a5 = (a4 − l3 a2)/(a4 − l3 a1) (notes §3)."""
        return (self.a4 - self.l3 * self.a2) / (self.a4 - self.l3 * self.a1)

    @property
    def a6(self) -> float:
        """a6 = (l3 a4 − a3)/(a4 − l3 a1) (notes §3; the thesis prints a1 for a3)."""
        return (self.l3 * self.a4 - self.a3) / (self.a4 - self.l3 * self.a1)

    def to_chained(self, q, dq) -> np.ndarray:
        q1, q2, q3 = _split(q, 3, "q")
        dq1, dq2, dq3 = _split(dq, 3, "dq")
        return np.stack(_ppr_chart.py_func(self.a5, self.a6, q1, q2, q3, dq1, dq2, dq3), -1)

    def from_chained(self, x):
        out = np.stack(_ppr_chart_inv.py_func(self.a5, self.a6, *_split(x, 6, "x")), axis=-1)
        return out[..., :3], out[..., 3:]

    def forces(self, q, dq, v) -> np.ndarray:
        _, _, q3 = _split(q, 3, "q")
        _, _, dq3 = _split(dq, 3, "dq")
        v1, v2 = _split(v, 2, "v")
        return np.stack(
            _ppr_forces.py_func(self.a1, self.a2, self.a4, self.a5, self.a6, q3, dq3, v1, v2), -1
        )

    def accelerations(self, q, dq, f) -> np.ndarray:
        _, _, q3 = _split(q, 3, "q")
        _, _, dq3 = _split(dq, 3, "dq")
        fx, fy = _split(f, 2, "f")
        return np.stack(
            _ppr_accel.py_func(self.a1, self.a2, self.a3, self.a4, self.l3, q3, dq3, fx, fy), -1
        )

    def mass_matrix(self, q) -> np.ndarray:
        """M(q) of thesis eq. 3.12 (notes §3), shape (..., 3, 3)."""
        q3 = np.asarray(q, dtype=float)[..., 2]
        s, c, one = np.sin(q3), np.cos(q3), np.ones_like(q3)
        return np.stack([
            np.stack([self.a1 * one, 0 * one, self.a4 * c], -1),
            np.stack([0 * one, self.a2 * one, -self.a4 * s], -1),
            np.stack([self.a4 * c, -self.a4 * s, self.a3 * one], -1),
        ], -2)

    def physical_ic(self, ic):
        # thesis notation [x, y, theta, ...] with x <-> q2, y <-> q1, theta <-> q3 (notes §3)
        ic = np.asarray(ic, dtype=float)
        q = np.stack([ic[..., 1], ic[..., 0], ic[..., 2]], -1)
        dq = np.stack([ic[..., 4], ic[..., 3], ic[..., 5]], -1)
        return q, dq

    def thesis_coords(self, q, dq):
        q = np.asarray(q, float)
        dq = np.asarray(dq, float)
        return np.stack([q[..., 1], q[..., 0], q[..., 2], dq[..., 1], dq[..., 0], dq[..., 2]], -1)

    def theta_of_chained(self, x):
        return np.arctan(np.asarray(x, dtype=float)[..., 2] / self.a5)
