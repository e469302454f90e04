"""Plants: charts, input maps and forward dynamics (technical notes §2–3).

The SymPy proofs run the *implemented* scalar functions (their Python source, with numpy's
trigonometric functions swapped for SymPy's) rather than a transcription of the notes, so a
typo in ``nhstab/plants.py`` makes them fail.
"""

from __future__ import annotations

import math
import types

import numpy as np
import pytest
import sympy as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from numpy.testing import assert_allclose

import nhstab.plants as P
from nhstab import PPR, FreeLink

# --------------------------------------------------------------------------------------------
# SymPy helpers
# --------------------------------------------------------------------------------------------


class _SymNumpy:
    """Stands in for ``np`` inside the plant functions: SymPy's trigonometric functions."""

    sin = staticmethod(sp.sin)
    cos = staticmethod(sp.cos)
    tan = staticmethod(sp.tan)
    arctan = staticmethod(sp.atan)


def _symbolic(dispatcher):
    """The Python source of a compiled plant function, evaluated with SymPy."""
    g = dict(dispatcher.py_func.__globals__)
    g["np"] = _SymNumpy
    g["_solve3"] = types.FunctionType(P._solve3.py_func.__code__, g)
    return types.FunctionType(dispatcher.py_func.__code__, g)


_S, _C = sp.symbols("S C")


def _is_identically_zero(expr, angle) -> bool:
    """expr == 0 for all values: S = sin, C = cos, numerator reduced modulo S² + C² − 1.

    The technical notes' §7 tip: ``simplify`` may stall, the Gröbner reduction does not.
    """
    e = sp.expand_trig(expr)
    e = e.subs({sp.tan(angle): _S / _C}).subs({sp.sin(angle): _S, sp.cos(angle): _C})
    num, _ = sp.fraction(sp.together(e))
    num = sp.expand(num)
    if num == 0:
        return True
    _, rem = sp.reduced(num, [_S**2 + _C**2 - 1], _S, _C)
    return sp.expand(rem) == 0


def _ddt(expr, q, dq, ddq):
    """Total time derivative of expr(q, dq) along (dq, ddq)."""
    return sum(sp.diff(expr, a) * b for a, b in zip(q, dq, strict=True)) + sum(
        sp.diff(expr, a) * b for a, b in zip(dq, ddq, strict=True)
    )


def _free_link_symbols():
    m, inertia, d = sp.symbols("m I d", positive=True)
    g = d + inertia / (m * d)  # gamma, notes §2
    q = sp.symbols("x y theta")
    dq = sp.symbols("dx dy dtheta")
    chart = _symbolic(P._fl_chart)(g, *q, *dq)
    fx, fy, v1, v2 = sp.symbols("f_x f_y v1 v2")
    accel = _symbolic(P._fl_accel)(m, inertia, d, q[2], dq[2], fx, fy)
    forces = _symbolic(P._fl_forces)(m, d, g, q[2], dq[2], v1, v2)
    accel_v = _symbolic(P._fl_accel)(m, inertia, d, q[2], dq[2], *forces)
    return dict(q=q, dq=dq, chart=chart, accel=accel, accel_v=accel_v, v=(v1, v2),
                jinv=lambda d_: _symbolic(P._fl_jinv)(g, q[2], *d_))


def _ppr_symbols():
    a1, a2, a3, a4, l3 = sp.symbols("a1 a2 a3 a4 l3", positive=True)
    a5 = (a4 - l3 * a2) / (a4 - l3 * a1)  # notes §3
    a6 = (l3 * a4 - a3) / (a4 - l3 * a1)
    q = sp.symbols("q1 q2 q3")
    dq = sp.symbols("dq1 dq2 dq3")
    chart = _symbolic(P._ppr_chart)(a5, a6, *q, *dq)
    fx, fy, v1, v2 = sp.symbols("F_x F_y v1 v2")
    accel = _symbolic(P._ppr_accel)(a1, a2, a3, a4, l3, q[2], dq[2], fx, fy)
    forces = _symbolic(P._ppr_forces)(a1, a2, a4, a5, a6, q[2], dq[2], v1, v2)
    accel_v = _symbolic(P._ppr_accel)(a1, a2, a3, a4, l3, q[2], dq[2], *forces)
    return dict(q=q, dq=dq, chart=chart, accel=accel, accel_v=accel_v, v=(v1, v2),
                jinv=lambda d_: _symbolic(P._ppr_jinv)(a5, a6, q[2], *d_))


_SYMBOLIC = {"free_link": _free_link_symbols, "ppr": _ppr_symbols}


@pytest.fixture(scope="module", params=["free_link", "ppr"])
def sym(request):
    return _SYMBOLIC[request.param]()


def test_sympy_chart_rates_are_derivatives(sym):
    """x1' = x2, x3' = x4, x5' = x6 identically for any joint accelerations (notes §2–3)."""
    q, dq, X = sym["q"], sym["dq"], sym["chart"]
    ddq = sp.symbols("a_q1 a_q2 a_q3")
    for i in (0, 2, 4):
        assert _is_identically_zero(_ddt(X[i], q, dq, ddq) - X[i + 1], q[2]), f"x{i + 1}'"


def test_sympy_dynamics_give_chained_constraint(sym):
    """Chart + physical dynamics under any forces: x5'' = x3·x1'' identically (thesis 3.10/3.22)."""
    q, dq, X, acc = sym["q"], sym["dq"], sym["chart"], sym["accel"]
    x1dd = _ddt(X[1], q, dq, acc)
    x5dd = _ddt(X[5], q, dq, acc)
    assert _is_identically_zero(x5dd - X[2] * x1dd, q[2])
    # the same machinery rejects the thesis's misprinted eq. 3.22 (x5'' = x2·u1)
    assert not _is_identically_zero(x5dd - X[1] * x1dd, q[2])


def test_sympy_input_map_realizes_chained_inputs(sym):
    """Forces from the input map make the chained accelerations equal (v1, v2) (notes §2–3)."""
    q, dq, X, acc = sym["q"], sym["dq"], sym["chart"], sym["accel_v"]
    v1, v2 = sym["v"]
    assert _is_identically_zero(_ddt(X[1], q, dq, acc) - v1, q[2])
    assert _is_identically_zero(_ddt(X[3], q, dq, acc) - v2, q[2])
    assert _is_identically_zero(_ddt(X[5], q, dq, acc) - X[2] * v1, q[2])


def test_sympy_disturbance_jacobian_inverse(sym):
    """J(q)·J(q)⁻¹d = d with J = ∂(x1, x3, x5)/∂q (notes §4, disturbance at physical)."""
    q, X = sym["q"], sym["chart"]
    d = sp.symbols("d1 d2 d3")
    a = sym["jinv"](d)
    for row, di in zip((X[0], X[2], X[4]), d, strict=True):
        jd = sum(sp.diff(row, qi) * ai for qi, ai in zip(q, a, strict=True))
        assert _is_identically_zero(jd - di, q[2])


# --------------------------------------------------------------------------------------------
# Numeric properties (Hypothesis)
# --------------------------------------------------------------------------------------------
PLANTS = [FreeLink(), PPR(), FreeLink(m=2.5, I=0.03, d=0.2),
          PPR(a1=3.0, a2=1.1, a3=0.12, a4=0.3, l3=0.4)]
plant_st = st.sampled_from(PLANTS)
_finite = dict(allow_nan=False, allow_infinity=False)
angle_st = st.floats(-1.5, 1.5, **_finite)  # inside |angle| < pi/2 - 1 deg = 1.5533
coord_st = st.floats(-5, 5, **_finite)
rate_st = st.floats(-3, 3, **_finite)
input_st = st.floats(-20, 20, **_finite)


def _qdq(data):
    q = np.array([data.draw(coord_st), data.draw(coord_st), data.draw(angle_st)])
    dq = np.array([data.draw(rate_st) for _ in range(3)])
    return q, dq


def _chained_rates(plant, q, dq, ddq, h=1e-30):
    """d/dt of the chart along (dq, ddq), by a complex-step derivative of the chart's source."""
    if isinstance(plant, FreeLink):
        chart = lambda q_, dq_: P._fl_chart.py_func(plant.gamma, *q_, *dq_)  # noqa: E731
    else:
        chart = lambda q_, dq_: P._ppr_chart.py_func(plant.a5, plant.a6, *q_, *dq_)  # noqa: E731
    out = chart(q + 1j * h * dq, dq + 1j * h * ddq)
    return np.array([np.imag(v) / h for v in out])


@settings(max_examples=200, deadline=None)
@given(plant=plant_st, data=st.data())
def test_chart_round_trip(plant, data):
    """from_chained(to_chained(q, dq)) == (q, dq) inside the domain (notes §2–3)."""
    q, dq = _qdq(data)
    x = plant.to_chained(q, dq)
    q2, dq2 = plant.from_chained(x)
    assert_allclose(q2, q, rtol=1e-12, atol=1e-12)
    assert_allclose(dq2, dq, rtol=1e-12, atol=1e-11)
    assert_allclose(plant.to_chained(q2, dq2), x, rtol=1e-12, atol=1e-11)


def test_chart_maps_home_pose_to_origin():
    """The offset in x1 maps the joint origin (home pose) to the chained origin (notes §2–3)."""
    for plant in PLANTS:
        assert_allclose(plant.to_chained(np.zeros(3), np.zeros(3)), np.zeros(6), atol=0)


@settings(max_examples=150, deadline=None)
@given(plant=plant_st, data=st.data())
def test_input_map_then_dynamics_gives_chained_inputs(plant, data):
    """v -> forces -> accelerations -> chart rates = (x2, v1, x4, v2, x6, x3 v1)."""
    q, dq = _qdq(data)
    v = np.array([data.draw(input_st), data.draw(input_st)])
    f = plant.forces(q, dq, v)
    ddq = plant.accelerations(q, dq, f)
    x = plant.to_chained(q, dq)
    rates = _chained_rates(plant, q, dq, ddq)
    expect = np.array([x[1], v[0], x[3], v[1], x[5], x[2] * v[0]])
    scale = 1.0 + np.abs(expect).max()
    assert_allclose(rates, expect, rtol=0, atol=1e-9 * scale)


@settings(max_examples=150, deadline=None)
@given(plant=plant_st, data=st.data())
def test_forces_accelerations_round_trip(plant, data):
    """Any forces f -> ddq -> chained accelerations (v1, v2) -> forces(v) == f."""
    q, dq = _qdq(data)
    f = np.array([data.draw(input_st), data.draw(input_st)])
    ddq = plant.accelerations(q, dq, f)
    x = plant.to_chained(q, dq)
    rates = _chained_rates(plant, q, dq, ddq)
    v = np.array([rates[1], rates[3]])
    # the passive joint's constraint holds under any forces: x5'' = x3 x1''
    assert_allclose(rates[5], x[2] * rates[1], rtol=0, atol=1e-9 * (1 + abs(rates).max()))
    assert_allclose(plant.forces(q, dq, v), f, rtol=1e-6, atol=1e-6 * (1 + np.abs(f).max()))


@settings(max_examples=50, deadline=None)
@given(plant=plant_st, data=st.data())
def test_mass_matrix_is_the_dynamics(plant, data):
    """accelerations() solves M(q) q'' = tau - h with the M of mass_matrix() (thesis 3.4/3.12)."""
    q, dq = _qdq(data)
    f = np.array([data.draw(input_st), data.draw(input_st)])
    M = plant.mass_matrix(q)
    assert_allclose(M, M.T, atol=0)
    assert np.all(np.linalg.eigvalsh(M) > 0)
    # M ddq is affine in f: the difference for f and 0 is the generalized force of f alone
    lhs = M @ (plant.accelerations(q, dq, f) - plant.accelerations(q, dq, np.zeros(2)))
    if isinstance(plant, FreeLink):
        tau = np.array([f[0], f[1], 0.0])
    else:
        s, c = math.sin(q[2]), math.cos(q[2])
        tau = np.array([f[1], f[0], plant.l3 * (-s * f[0] + c * f[1])])
    assert_allclose(lhs, tau, rtol=1e-9, atol=1e-9 * (1 + np.abs(f).max()))


@settings(max_examples=30, deadline=None)
@given(
    plant=plant_st,
    shape=st.sampled_from([(1,), (4,), (2, 3), (3, 1, 2)]),
    seed=st.integers(0, 2**32 - 1),
)
def test_batch_shapes_equal_per_element(plant, shape, seed):
    """Every public method on (..., k) arrays equals the method applied element by element."""
    rng = np.random.default_rng(seed)
    q = rng.uniform([-2, -2, -1.4], [2, 2, 1.4], shape + (3,))
    dq = rng.uniform(-1, 1, shape + (3,))
    v = rng.uniform(-5, 5, shape + (2,))
    x = plant.to_chained(q, dq)
    f = plant.forces(q, dq, v)
    a = plant.accelerations(q, dq, f)
    qb, dqb = plant.from_chained(x)
    dom = plant.in_domain(q)
    M = plant.mass_matrix(q)
    assert x.shape == shape + (6,) and f.shape == shape + (2,) and a.shape == shape + (3,)
    assert qb.shape == shape + (3,) and dom.shape == shape and M.shape == shape + (3, 3)
    for idx in np.ndindex(*shape):
        assert_allclose(x[idx], plant.to_chained(q[idx], dq[idx]), rtol=1e-15, atol=0)
        assert_allclose(f[idx], plant.forces(q[idx], dq[idx], v[idx]), rtol=1e-15, atol=0)
        assert_allclose(a[idx], plant.accelerations(q[idx], dq[idx], f[idx]), rtol=1e-15,
                        atol=1e-15)
        q1, dq1 = plant.from_chained(x[idx])
        assert_allclose(qb[idx], q1, rtol=1e-15, atol=0)
        assert_allclose(dqb[idx], dq1, rtol=1e-15, atol=0)
        assert dom[idx] == plant.in_domain(q[idx])
        assert_allclose(M[idx], plant.mass_matrix(q[idx]), rtol=0, atol=0)


@settings(max_examples=50, deadline=None)
@given(plant=plant_st, ic=arrays(float, 6, elements=st.floats(-1.4, 1.4, **_finite)))
def test_physical_ic_round_trip(plant, ic):
    """thesis_coords(physical_ic(ic)) == ic; theta_of_chained recovers the passive angle."""
    q, dq = plant.physical_ic(ic)
    assert_allclose(plant.thesis_coords(q, dq), ic, atol=0)
    assert_allclose(plant.theta_of_chained(plant.to_chained(q, dq)), ic[2], atol=1e-12)


def test_ppr_thesis_notation():
    """PPR: thesis x <-> q2, y <-> q1, theta <-> q3 (notes §3)."""
    q, dq = PPR().physical_ic([1.0, 2.0, 0.3, 4.0, 5.0, 0.6])
    assert_allclose(q, [2.0, 1.0, 0.3])
    assert_allclose(dq, [5.0, 4.0, 0.6])


def test_derived_parameters():
    """gamma = d + I/(m d); a5, a6 of notes §3 at the illustrative defaults."""
    assert FreeLink().gamma == pytest.approx(0.7, rel=1e-15)
    p = PPR()
    assert p.a5 == pytest.approx((0.1 - 0.5 * 1.3) / (0.1 - 0.5 * 2.3), rel=1e-15)
    assert p.a6 == pytest.approx((0.5 * 0.1 - 0.03) / (0.1 - 0.5 * 2.3), rel=1e-15)


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("key", ["m", "I", "d"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), float("inf")])
def test_free_link_rejects_bad_parameters(key, value):
    with pytest.raises(ValueError, match=rf"\b{key}\b.*{value!r}"):
        FreeLink(**{key: value})


@pytest.mark.parametrize("key", ["a1", "a2", "a3", "a4", "l3"])
@pytest.mark.parametrize("value", [0.0, -0.5, float("nan")])
def test_ppr_rejects_bad_parameters(key, value):
    with pytest.raises(ValueError, match=rf"\b{key}\b.*{value!r}"):
        PPR(**{key: value})


def test_ppr_rejects_singular_constraint():
    """a4 = l3·a1 makes the PPR constraint singular (notes §3)."""
    with pytest.raises(ValueError, match=r"a4 = l3\*a1.*a4=1\.15"):
        PPR(a1=2.3, a4=1.15, l3=0.5)


def test_ppr_rejects_a5_zero():
    """a4 = l3·a2 gives a5 = 0: the chart x3 = a5 tan q3 degenerates (notes §3)."""
    with pytest.raises(ValueError, match=r"a5 .*= 0.*a4=0\.65"):
        PPR(a2=1.3, a4=0.65, l3=0.5)


@pytest.mark.parametrize("a3", [0.09 / 1.1, 0.05, 0.005])
def test_ppr_rejects_indefinite_mass_matrix(a3):
    """M(q) (thesis eq. 3.12) must be positive definite for every q3: a3 > a4²/min(a1, a2)."""
    with pytest.raises(ValueError, match=rf"a3={a3!r}, a4=0\.3 .*mass matrix"):
        PPR(a1=3.0, a2=1.1, a3=a3, a4=0.3, l3=0.4)


@pytest.mark.parametrize("plant_cls", [FreeLink, PPR])
@pytest.mark.parametrize("margin", [-0.1, math.pi / 2, float("nan")])
def test_rejects_bad_domain_margin(plant_cls, margin):
    with pytest.raises(ValueError, match="domain_margin"):
        plant_cls(domain_margin=margin)


@pytest.mark.parametrize("plant", [FreeLink(), PPR()])
def test_method_inputs_need_the_right_last_axis(plant):
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 3\)"):
        plant.to_chained(np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 6\)"):
        plant.from_chained(np.zeros(5))
    with pytest.raises(ValueError, match=r"v must have shape \(\.\.\., 2\)"):
        plant.forces(np.zeros(3), np.zeros(3), np.zeros(3))


# --------------------------------------------------------------------------------------------
# Domain
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("plant_cls", [FreeLink, PPR])
@pytest.mark.parametrize("margin_deg", [1.0, 5.0, 0.0])
def test_in_domain_margin(plant_cls, margin_deg):
    """in_domain: |angle| < pi/2 - margin, strictly; default margin 1 degree."""
    plant = plant_cls(domain_margin=math.radians(margin_deg))
    edge = math.pi / 2 - math.radians(margin_deg)
    angles = np.array([0.0, edge - 1e-9, -(edge - 1e-9), edge, -edge, edge + 1e-9, 3.0])
    q = np.zeros((len(angles), 3))
    q[:, 2] = angles
    assert plant.in_domain(q).tolist() == [True, True, True, False, False, False, False]


def test_default_domain_margin_is_one_degree():
    assert FreeLink().domain_margin == pytest.approx(math.radians(1.0))
    assert PPR().domain_margin == pytest.approx(math.radians(1.0))
    q = np.array([[0, 0, math.radians(88.9)], [0, 0, math.radians(89.1)]])
    assert FreeLink().in_domain(q).tolist() == [True, False]


# --------------------------------------------------------------------------------------------
# Velocity terms h against an independent derivation from the Lagrangian (notes §2–3)
# --------------------------------------------------------------------------------------------
def _euler_lagrange(kinetic, q, dq, point, force):
    """M(q), h(q, q') and the generalized force Q(q, F) of a planar system with kinetic energy
    ``kinetic`` (no potential: the arms move in the horizontal plane) and a force ``force``
    applied at ``point`` (Q = J_pointᵀ F, virtual work), from d/dt ∂T/∂q' − ∂T/∂q = Q."""
    ddq = sp.symbols("ddq1:4")
    lhs = [_ddt(sp.diff(kinetic, b), q, dq, ddq) - sp.diff(kinetic, a)
           for a, b in zip(q, dq, strict=True)]
    mass = sp.Matrix([[sp.expand(e).coeff(a) for a in ddq] for e in lhs])
    h = sp.Matrix([sp.expand(e).subs(dict.fromkeys(ddq, 0)) for e in lhs])
    jac = sp.Matrix(point).jacobian(sp.Matrix(q))
    return mass, h, jac.T * sp.Matrix(force)


def _free_link_lagrangian(m, inertia, d):
    """Link 3 (mass m, inertia I about its centre of mass at distance d from the joint) on two
    prismatic joints x, y; the forces f_x, f_y act on the joints (thesis §3.4, notes §2)."""
    x, y, th = q = sp.symbols("x y theta")
    dq = sp.symbols("dx dy dtheta")
    cx, cy = x + d * sp.cos(th), y + d * sp.sin(th)
    vx, vy = _ddt(cx, q, dq, (0, 0, 0)), _ddt(cy, q, dq, (0, 0, 0))
    kinetic = m * (vx**2 + vy**2) / 2 + inertia * dq[2] ** 2 / 2
    f = sp.symbols("f_x f_y")
    # the joint forces do work along x and y only: as a force at the point (x, y)
    return q, dq, f, _euler_lagrange(kinetic, q, dq, (x, y), f)


def _ppr_lagrangian(m1, m2, m3, d3, i3, l3):
    """q1 prismatic along y carries links 1-3, q2 along x carries links 2-3, q3 the revolute
    link 3 (mass m3, centre of mass at d3, inertia I3); (F_x, F_y) act at distance l3 along
    link 3 (thesis §3.5, notes §3: a1 = m1+m2+m3, a2 = m2+m3, a3 = I3 + m3 d3², a4 = m3 d3)."""
    q1, q2, q3 = q = sp.symbols("q1 q2 q3")
    dq = sp.symbols("dq1 dq2 dq3")
    rate = lambda e: _ddt(e, q, dq, (0, 0, 0))  # noqa: E731
    cx, cy = q2 + d3 * sp.cos(q3), q1 + d3 * sp.sin(q3)
    kinetic = (m1 * dq[0] ** 2 + m2 * (dq[0] ** 2 + dq[1] ** 2)
               + m3 * (rate(cx) ** 2 + rate(cy) ** 2) + i3 * dq[2] ** 2) / 2
    f = sp.symbols("F_x F_y")
    point = (q2 + l3 * sp.cos(q3), q1 + l3 * sp.sin(q3))
    return q, dq, f, _euler_lagrange(kinetic, q, dq, point, f)


# physical parameters and the plant they make (the PPR ones are notes §3's example)
_LAGRANGE_CASES = {
    "free_link": (lambda: _free_link_lagrangian(1.0, 0.1, 0.5), FreeLink()),
    "free_link_other": (lambda: _free_link_lagrangian(2.5, 0.03, 0.2),
                        FreeLink(m=2.5, I=0.03, d=0.2)),
    "ppr": (lambda: _ppr_lagrangian(1.0, 0.8, 0.5, 0.2, 0.01, 0.5), PPR()),
    "ppr_other": (lambda: _ppr_lagrangian(1.2, 0.5, 0.6, 0.5, 0.02, 0.4),
                  PPR(a1=2.3, a2=1.1, a3=0.17, a4=0.3, l3=0.4)),
}


@pytest.mark.parametrize("name", list(_LAGRANGE_CASES))
def test_velocity_terms_h_match_the_lagrangian(name):
    """M(q) (``mass_matrix``) and the forward dynamics (``accelerations``) of each plant equal
    those of its Lagrangian derived here with SymPy: h(q, q') = −M q'' at zero force, and
    q'' = M⁻¹(Q(q, F) − h) for any force. Independent of the plant's own formulas."""
    build, plant = _LAGRANGE_CASES[name]
    q, dq, f, (mass, h, gen_force) = build()
    num_m = sp.lambdify([q], mass, "numpy")
    num_h = sp.lambdify([q, dq], h, "numpy")
    num_q = sp.lambdify([q, f], gen_force, "numpy")
    rng = np.random.default_rng(3)
    worst_h = 0.0
    for _ in range(50):
        qq = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-1.5, 1.5)])
        dd = rng.uniform(-3, 3, 3)
        ff = rng.uniform(-20, 20, 2)
        m_ref = np.array(num_m(qq), dtype=float)
        h_ref = np.array(num_h(qq, dd), dtype=float).ravel()
        assert_allclose(plant.mass_matrix(qq), m_ref, rtol=1e-13, atol=1e-15)
        h_code = -plant.mass_matrix(qq) @ plant.accelerations(qq, dd, np.zeros(2))
        worst_h = max(worst_h, np.abs(h_code - h_ref).max() / max(1.0, np.abs(h_ref).max()))
        acc_ref = np.linalg.solve(m_ref, np.array(num_q(qq, ff), dtype=float).ravel() - h_ref)
        assert_allclose(plant.accelerations(qq, dd, ff), acc_ref, rtol=5e-14, atol=5e-14)
    # measured 2026-12-16 07:31: worst h error 7.1e-16 (relative to max(1, |h|)), worst
    # acceleration error 4.6e-15 (relative to |q''| + 1); the bounds are about 10x those
    assert worst_h < 1e-14, worst_h
