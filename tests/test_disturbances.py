"""Disturbances (technical notes §4): terms, the thesis preset, how each fidelity applies them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cases import case, make_controller
from numpy.testing import assert_allclose

from nhstab import (
    PPR,
    THESIS_DISTURBANCE,
    Backstepping,
    Disturbance,
    FreeLink,
    LinearFeedback,
    Model,
    Term,
    simulate,
)

ZERO = LinearFeedback()  # u = 0


# --------------------------------------------------------------------------------------------
# Terms and configs
# --------------------------------------------------------------------------------------------
def test_thesis_preset_is_the_notes_set():
    """d1 = 0.61 sin 10t + 0.1 x1², d2 = 0.6 sin 20t + x2² sin 50t,
    d3 = 0.5 sin 30t − 0.3 x1² cos 2t (notes §4)."""
    rng = np.random.default_rng(1)
    t = rng.uniform(0, 10, 50)
    x = rng.uniform(-2, 2, (50, 6))
    d = THESIS_DISTURBANCE.evaluate(t, x)
    x1, x2 = x[:, 0], x[:, 1]
    assert_allclose(d[:, 0], 0.61 * np.sin(10 * t) + 0.1 * x1**2, rtol=1e-14)
    assert_allclose(d[:, 1], 0.6 * np.sin(20 * t) + x2**2 * np.sin(50 * t), rtol=1e-14)
    assert_allclose(d[:, 2], 0.5 * np.sin(30 * t) - 0.3 * x1**2 * np.cos(2 * t), rtol=1e-14,
                    atol=1e-15)
    assert THESIS_DISTURBANCE.bias == 0.0


def test_term_kinds_and_phase():
    t = np.linspace(0, 3, 7)
    x = np.zeros((7, 6))
    x[:, 3] = 2.0
    dist = Disturbance(terms=(
        Term("d2", 0.5, "cos", 3.0, phase=0.4),
        Term("d2", -1.5, "const"),
        Term("d3", 0.2, "sin", 1.0, state="x4", power=3),
    ))
    d = dist.evaluate(t, x)
    assert_allclose(d[:, 0], 0.0, atol=0)
    assert_allclose(d[:, 1], 0.5 * np.cos(3 * t + 0.4) - 1.5, rtol=1e-14)
    assert_allclose(d[:, 2], 0.2 * 8.0 * np.sin(t), rtol=1e-14)


def test_basis_coefficients_are_the_true_weights():
    """coef sin(wt + p) = coef cos p sin wt + coef sin p cos wt; cos(wt + p) likewise (oracle)."""
    dist = Disturbance(terms=(
        Term("d1", 0.5, "sin", 10.0, phase=0.3),
        Term("d1", 0.2, "cos", 10.0, phase=-0.7),
        Term("d1", 9.0, "sin", 11.0),  # another frequency
        Term("d1", 9.0, "sin", 10.0, state="x1", power=2),  # state-dependent: not a basis term
        Term("d2", 9.0, "sin", 10.0),  # another channel
    ))
    a, b = dist.basis_coefficients(0, 10.0)
    assert a == pytest.approx(0.5 * math.cos(0.3) - 0.2 * math.sin(-0.7))
    assert b == pytest.approx(0.5 * math.sin(0.3) + 0.2 * math.cos(-0.7))
    t = np.linspace(0, 1, 11)
    assert_allclose(a * np.sin(10 * t) + b * np.cos(10 * t),
                    0.5 * np.sin(10 * t + 0.3) + 0.2 * np.cos(10 * t - 0.7), atol=1e-14)
    assert THESIS_DISTURBANCE.basis_coefficients(0, 10.0) == pytest.approx((0.61, 0.0))
    assert THESIS_DISTURBANCE.basis_coefficients(2, 30.0) == pytest.approx((0.5, 0.0))


@pytest.mark.parametrize(
    "kwargs,pattern",
    [
        (dict(channel="d4", coef=1.0), "channel must be one of d1, d2, d3, got 'd4'"),
        (dict(channel="x2", coef=1.0), "channel must be one of d1, d2, d3, got 'x2'"),
        (dict(channel="d1", coef=1.0, kind="tan"), "kind must be one of sin, cos, const.*'tan'"),
        (dict(channel="d1", coef=1.0, state="x7", power=1), "state must be one of x1.*'x7'"),
        (dict(channel="d1", coef=1.0, state="theta", power=1), "state must be .*'theta'"),
        (dict(channel="d1", coef=float("nan")), "coef must be finite, got nan"),
        (dict(channel="d1", coef=1.0, omega=float("inf")), "omega must be finite, got inf"),
        (dict(channel="d1", coef="0.61*sin(10*t)"), "coef must be a number.*0.61"),
        (dict(channel="d1", coef=1.0, state="x1", power=-1), "power must be an integer >= 0"),
        (dict(channel="d1", coef=1.0, state="x1", power=1.5), "power must be an integer >= 0"),
        (dict(channel="d1", coef=1.0, state="x1", power="2"), "power must be an integer >= 0"),
        (dict(channel="d1", coef=1.0, power=2), "power is 2 but no state is named"),
    ],
)
def test_bad_terms_raise_naming_the_field(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        Term(**kwargs)


@pytest.mark.parametrize(
    "cfg,pattern",
    [
        ({"terms": [], "gain": 1}, "unknown disturbance key.*gain"),
        ({"terms": [{"channel": "d1", "coef": 1, "freq": 2}]},
         r"disturbance.terms\[0\]: unknown key\(s\) freq"),
        ({"terms": [{"channel": "d1", "coef": 1}, {"channel": "d9", "coef": 1}]},
         r"disturbance.terms\[1\]: .*channel must be one of d1, d2, d3, got 'd9'"),
        ({"terms": [{"channel": "d1", "coef": 1, "state": "q3", "power": 1}]},
         r"disturbance.terms\[0\]: .*state must be one of .*'q3'"),
        ({"terms": [{"coef": 1}]}, r"disturbance.terms\[0\]: .*channel"),
        ({"terms": [{"channel": "d1"}]}, r"disturbance.terms\[0\]: .*coef"),
        ({"terms": ["0.61*sin(10*t)"]}, r"disturbance.terms\[0\] must be a mapping"),
        ({"terms": [], "bias": "b"}, "disturbance bias must be a number, got 'b'"),
        ({"terms": [], "bias": float("nan")}, "disturbance bias must be finite"),
        (["d1"], "disturbance config must be a mapping"),
    ],
)
def test_bad_configs_raise_clear_errors(cfg, pattern):
    with pytest.raises(ValueError, match=pattern):
        Disturbance.from_config(cfg)


def test_config_round_trip():
    cfg = {"name": "thesis", "terms": [
        {"channel": "d1", "coef": 0.61, "kind": "sin", "omega": 10.0},
        {"channel": "d1", "coef": 0.1, "state": "x1", "power": 2},
        {"channel": "d2", "coef": 0.6, "kind": "sin", "omega": 20.0},
        {"channel": "d2", "coef": 1.0, "kind": "sin", "omega": 50.0, "state": "x2", "power": 2},
        {"channel": "d3", "coef": 0.5, "kind": "sin", "omega": 30.0},
        {"channel": "d3", "coef": -0.3, "kind": "cos", "omega": 2.0, "state": "x1", "power": 2},
    ]}
    assert Disturbance.from_config(cfg) == THESIS_DISTURBANCE
    assert Disturbance.from_config(None) == Disturbance()
    assert not Disturbance().active and THESIS_DISTURBANCE.active
    assert Disturbance(bias=0.3).active


# --------------------------------------------------------------------------------------------
# How the simulator applies them
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fidelity", ["thesis", "chained"])
def test_constant_terms_act_on_x2_x4_x6(fidelity):
    """Zero control, d = (0.3, -0.2, 0.1): x1 = 0.15 t², x3 = -0.1 t², x5 = 0.05 t² (RK4 exact)."""
    dist = Disturbance(terms=(Term("d1", 0.3), Term("d2", -0.2), Term("d3", 0.1)))
    m = Model(FreeLink(), fidelity)
    r = simulate(m, ZERO, np.zeros(6), horizon=2.0, dt=1e-2, disturbance=dist)
    t = r.t
    assert_allclose(r.channel("x1"), 0.15 * t**2, atol=1e-13)
    assert_allclose(r.channel("x2"), 0.3 * t, atol=1e-13)
    assert_allclose(r.channel("x3"), -0.1 * t**2, atol=1e-13)
    assert_allclose(r.channel("x5"), 0.05 * t**2, atol=1e-13)
    assert_allclose(r.channel("d1"), 0.3, atol=0)


def test_bias_acts_at_thesis_fidelity_only():
    """x6' = x3 v1 + w + d3 − b at thesis; no bias on the true chained form (notes §4)."""
    dist = Disturbance(bias=0.4)
    for fidelity, slope in (("thesis", -0.4), ("chained", 0.0)):
        r = simulate(Model(FreeLink(), fidelity), ZERO, np.zeros(6), horizon=1.0, dt=1e-2,
                     disturbance=dist)
        assert_allclose(r.channel("x6"), slope * r.t, atol=1e-13)


@pytest.mark.parametrize("plant", [FreeLink(), PPR()])
@pytest.mark.parametrize("fidelity", ["thesis", "chained", "physical"])
def test_recorded_disturbance_is_the_injected_one(plant, fidelity):
    """The d1..d3 columns equal the preset evaluated on the recorded (true) chained state."""
    m = Model(plant, fidelity)
    c = case("bs_ppr_1")
    x0 = m.initial_state([0.3, 0.2, 0.4, 0.1, -0.2, 0.1], "chart")
    r = simulate(m, make_controller(c), x0, horizon=2.0, dt=1e-3, output_dt=0.01,
                 disturbance=THESIS_DISTURBANCE)
    x = np.stack([r.channel(f"x{i}") for i in range(1, 7)], -1)
    d = np.stack([r.channel(f"d{i}") for i in range(1, 4)], -1)
    assert_allclose(d, THESIS_DISTURBANCE.evaluate(r.t, x), rtol=1e-12, atol=1e-14)
    assert np.abs(d).max() > 0.3


@pytest.mark.parametrize("plant", [FreeLink(), PPR()])
def test_physical_disturbance_gives_the_chained_accelerations(plant):
    """M(q) J(q)⁻¹ d at physical fidelity = the same d on the chained form (notes §4).

    Same law, same IC through the chart, thesis disturbances: the physical run's chained state
    equals the chained run's to integration accuracy, with and without the disturbance.
    """
    c = case("bs_ppr_1")
    ctrl = make_controller(c)
    ic = [0.3, 0.2, 0.4, 0.1, -0.2, 0.1]
    phys, chai = Model(plant, "physical"), Model(plant, "chained")
    kw = dict(horizon=3.0, dt=1e-3, output_dt=0.01, disturbance=THESIS_DISTURBANCE)
    rp = simulate(phys, ctrl, phys.initial_state(ic), **kw)
    rc = simulate(chai, ctrl, chai.initial_state(ic, "chart"), **kw)
    assert rp.status == rc.status == ("ok",)
    xp = rp.data[0, :, :12]
    xc = rc.data[0, :, :12]  # x1..x6, v1, v2, w, d1..d3
    assert_allclose(xp, xc, rtol=0, atol=1e-8)
    undisturbed = simulate(chai, ctrl, chai.initial_state(ic, "chart"), horizon=3.0, dt=1e-3,
                           output_dt=0.01)
    assert np.max(np.abs(undisturbed.data[0, :, :6] - xc[:, :6])) > 1e-3  # it does act


def test_disturbance_force_acts_on_the_passive_joint():
    """The generalized force M J⁻¹ d has a nonzero passive-joint component (notes §4)."""
    from nhstab.plants import _fl_jinv

    plant = FreeLink()
    q = np.array([0.0, 0.0, 0.4])
    a = np.array(_fl_jinv.py_func(plant.gamma, q[2], 0.61, 0.0, 0.0))
    force = plant.mass_matrix(q) @ a
    assert abs(force[2]) > 0.1


def test_batch_with_different_disturbances_equals_per_run():
    m = Model(PPR(), "thesis")
    ctrl = make_controller(case("bs_ppr_1"))
    dists = [THESIS_DISTURBANCE, Disturbance(), Disturbance(terms=(Term("d3", 0.2, "sin", 3.0),),
                                                            bias=0.1)]
    x0 = np.tile(m.initial_state(case("bs_ppr_1").ic), (3, 1))
    batch = simulate(m, ctrl, x0, horizon=2.0, dt=1e-3, disturbance=dists)
    for b, d in enumerate(dists):
        one = simulate(m, ctrl, x0[b], horizon=2.0, dt=1e-3, disturbance=d)
        np.testing.assert_array_equal(batch.data[b], one.data[0])


# --------------------------------------------------------------------------------------------
# Bias and the two adaptation forms (notes §4)
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bias", [0.5, -0.8])
def test_leakage_leaves_the_predicted_offset_and_oracle_removes_it(bias):
    """Backstepping with bias b: leakage settles at x5 = -b k7/(k5²k7 + k5k6k7 + k5 + k7);
    oracle (non-causal) at 0; leakage gain k7 = 0 (pure gradient) at 0 (notes §4)."""
    c = case("bs_ppr_1")
    g = c.gains
    m = Model(PPR(), "thesis")
    x0 = m.initial_state(c.ic)
    dist = Disturbance(bias=bias)
    kw = dict(horizon=40.0, dt=1e-2, disturbance=dist, output_dt=40.0)
    k5, k6, k7 = g["k5"], g["k6"], g["k7"]
    offset = -bias * k7 / (k5**2 * k7 + k5 * k6 * k7 + k5 + k7)
    leak = simulate(m, Backstepping(**g), x0, **kw)
    oracle = simulate(m, Backstepping(**g, adaptation="oracle"), x0, **kw)
    grad = simulate(m, Backstepping(**{**g, "k7": 0.0}), x0, **kw)
    assert leak.channel("x5")[-1] == pytest.approx(offset, rel=1e-6)
    assert abs(offset) > 0.05
    assert abs(oracle.channel("x5")[-1]) < 1e-6
    assert oracle.channel("w_hat")[-1] == pytest.approx(bias, rel=1e-6)
    assert abs(grad.channel("x5")[-1]) < 1e-4
    assert grad.channel("w_hat")[-1] == pytest.approx(bias, rel=1e-3)
    for r in (leak, oracle, grad):
        assert np.max(np.abs(r.data[0, -1, [0, 1, 2, 3, 5]])) < 1e-6  # only x5 is offset


def test_without_bias_leakage_equals_oracle():
    """With true bias 0 the two forms are the same equations (every thesis simulation)."""
    c = case("bs_ppr_1")
    m = Model(PPR(), "thesis")
    x0 = m.initial_state(c.ic)
    a = simulate(m, make_controller(c), x0, horizon=5.0, dt=1e-3)
    b = simulate(m, make_controller(c, adaptation="oracle"), x0, horizon=5.0, dt=1e-3)
    np.testing.assert_array_equal(a.data, b.data)
    assert make_controller(c, adaptation="oracle").non_causal
    assert not make_controller(c).non_causal


def test_oracle_sees_no_bias_where_none_is_applied():
    """At chained fidelity the bias is not applied, so the oracle's 'true' bias is 0 there."""
    c = case("bs_ppr_1")
    m = Model(PPR(), "chained")
    x0 = m.initial_state(c.ic)
    kw = dict(horizon=3.0, dt=1e-3)
    with_bias = simulate(m, make_controller(c, adaptation="oracle"), x0,
                         disturbance=Disturbance(bias=0.5), **kw)
    without = simulate(m, make_controller(c, adaptation="oracle"), x0, **kw)
    np.testing.assert_array_equal(with_bias.data, without.data)


# --------------------------------------------------------------------------------------------
# The disturbance config group (conf/disturbance/*.yaml) against the thesis's own equations
# --------------------------------------------------------------------------------------------
def _composed_disturbance(name: str) -> Disturbance:
    """``disturbance=<name>`` composed as nhstab-run composes it (schema defaults included)."""
    from omegaconf import OmegaConf

    from runner.compose import compose_job, hydra_context

    with hydra_context():
        cfg = compose_job([f"disturbance={name}"])
    return Disturbance.from_config(OmegaConf.to_container(cfg.disturbance, resolve=True))


def _thesis_d(t, x):
    """The injected disturbances as the thesis prints them (§5.1.4.1, "Simulation Results",
    beside fig. 5.14; channels of eq. 5.16: d1 on x2, d2 on x4, d3 on x6), typed from the
    thesis text, not from nhstab's preset:
    d1 = 0.61 sin(10t) + 0.1 x1², d2 = 0.6 sin(20t) + x2² sin(50t),
    d3 = 0.5 sin(30t) − 0.3 x1² cos(2t)."""
    x1, x2 = x[..., 0], x[..., 1]
    return np.stack([0.61 * np.sin(10 * t) + 0.1 * x1**2,
                     0.6 * np.sin(20 * t) + x2**2 * np.sin(50 * t),
                     0.5 * np.sin(30 * t) - 0.3 * x1**2 * np.cos(2 * t)], axis=-1)


def test_thesis_yaml_is_the_thesis_equations():
    dist = _composed_disturbance("thesis")
    rng = np.random.default_rng(7)
    t = rng.uniform(0, 20, 200)
    x = rng.uniform(-3, 3, (200, 6))
    assert_allclose(dist.evaluate(t, x), _thesis_d(t, x), rtol=1e-13, atol=1e-14)
    assert dist.bias == 0.0
    # B3's basis functions see exactly the sinusoids the thesis injects (notes §4)
    assert dist.basis_coefficients(0, 10.0) == pytest.approx((0.61, 0.0))
    assert dist.basis_coefficients(1, 20.0) == pytest.approx((0.6, 0.0))
    assert dist.basis_coefficients(2, 30.0) == pytest.approx((0.5, 0.0))


def test_thesis_yaml_drives_the_thesis_system_5_16():
    """Zero inputs from the origin at thesis fidelity: the run equals an independent
    integration (SciPy, tight tolerances) of thesis eq. 5.16 with v1 = v2 = w = 0 and the
    disturbances of _thesis_d; RK4 at dt = 1e-3 s."""
    from scipy.integrate import solve_ivp

    def rhs(t, x):
        d1, d2, d3 = _thesis_d(np.float64(t), x)
        return [x[1], d1, x[3], d2, x[5], d3]  # eq. 5.16, x6' = x3 v1 + d3 with v1 = 0

    r = simulate(Model(FreeLink(), "thesis"), ZERO, np.zeros(6), horizon=3.0, dt=1e-3,
                 output_dt=0.01, disturbance=_composed_disturbance("thesis"))
    ref = solve_ivp(rhs, (0, 3.0), np.zeros(6), t_eval=r.t, rtol=1e-11, atol=1e-13,
                    method="DOP853").y
    x = np.stack([r.channel(f"x{i}") for i in range(1, 7)])
    assert np.abs(x).max() > 0.1  # the disturbances moved the state
    assert_allclose(x, ref, rtol=0, atol=1.5e-10)  # measured 2026-12-16 07:29: 1.46e-11


def test_bias_and_none_yaml():
    """bias.yaml: x6' = x3 v1 + w − b with b = 0.5 (notes §4; 0.5 is illustrative), no terms;
    none.yaml: nothing."""
    bias = _composed_disturbance("bias")
    assert bias.terms == () and bias.bias == 0.5
    none = _composed_disturbance("none")
    assert none.terms == () and none.bias == 0.0 and not none.active
