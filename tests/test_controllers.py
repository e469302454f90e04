"""Control laws (technical notes §4–5) and what a real rig adds (saturation, measurement noise).

Measured values quoted in docstrings were measured with this suite's settings (h = 1 ms RK4,
illustrative plant parameters) and are also in docs/laws/.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from cases import BOX_HIGH, BOX_LOW, CASES, case, make_controller, make_plant
from numpy.testing import assert_allclose, assert_array_equal

from nhstab import (
    ASMC,
    ASMCBF,
    PPR,
    THESIS_DISTURBANCE,
    Backstepping,
    FreeLink,
    LinearFeedback,
    Model,
    SigmaProcess,
    Switch,
    simulate,
)
from nhstab.metrics import METRIC_NAMES

H = 1e-3


def _state(r, run=0):
    return np.stack([r.channel(f"x{i}", run) for i in range(1, 7)], -1)


def _first_row(model, ctrl, x0, **kw):
    """The law's outputs at t = 0 (row 0 records the evaluation at the initial state)."""
    return simulate(model, ctrl, x0, horizon=H, dt=H, **kw).to_frame(0).iloc[0]


# --------------------------------------------------------------------------------------------
# The thesis cases (notes §4)
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("c", CASES, ids=lambda c: c.name)
def test_thesis_cases_settle_at_thesis_fidelity(c):
    """Positional IC mapping, 20 s, h = 1 ms: ||x(20)||_inf < 1e-2 and a finite settling time."""
    m = Model(make_plant(c.plant), "thesis")
    dist = THESIS_DISTURBANCE if c.disturbance == "thesis" else None
    r = simulate(m, make_controller(c), m.initial_state(c.ic), horizon=20.0, dt=H,
                 disturbance=dist, store_trajectory=False)
    assert r.status == ("ok",)
    assert r.metrics["final_norm"][0] < 1e-2
    assert r.metrics["settled"][0] == 1.0 and math.isfinite(r.metrics["settling_s"][0])
    if c.trivial_ic:  # starts at the origin: never leaves the settling band
        assert r.metrics["settling_s"][0] == 0.0


def test_backstepping_does_not_settle_on_the_true_chained_form():
    """bs_ppr_1 at chained fidelity: w is not applied and x5 drifts to -129.13 at 20 s
    (notes §1: "x5 ≈ −129"); x1..x4 still converge."""
    c = case("bs_ppr_1")
    m = Model(PPR(), "chained")
    r = simulate(m, make_controller(c), m.initial_state(c.ic), horizon=20.0, dt=H,
                 output_dt=0.1)
    assert r.status == ("ok",)
    assert r.metrics["settled"][0] == 0.0 and math.isinf(r.metrics["settling_s"][0])
    x = r.data[0, -1, :6]
    assert x[4] == pytest.approx(-129.13, abs=0.005)  # measured -129.1285 (2026-12-16)
    assert np.max(np.abs(x[:4])) < 3e-12  # measured 2.8e-13
    assert np.isfinite(r.channel("w")).all() and np.abs(r.channel("w")).max() > 1  # recorded


def test_asmc_does_not_settle_on_the_true_chained_form():
    """asmc_fl_1 at chained fidelity: x6' = x3·v1 = x3² ≥ 0, so x6 never decreases and x5 ends
    at +140.7 (notes §4 "B2")."""
    c = case("asmc_fl_1")
    m = Model(FreeLink(), "chained")
    r = simulate(m, make_controller(c), m.initial_state(c.ic), horizon=20.0, dt=H)
    assert r.metrics["settled"][0] == 0.0 and math.isinf(r.metrics["settling_s"][0])
    x6 = r.channel("x6")
    assert np.all(np.diff(x6) >= -1e-12)
    assert r.channel("x5")[-1] == pytest.approx(140.74, abs=0.005)  # measured 140.7396
    assert math.isinf(r.metrics["surface_settling_s2"][0])
    assert math.isfinite(r.metrics["surface_settling_s1"][0])  # the first subsystem is fine


# --------------------------------------------------------------------------------------------
# asmc_bf with the thesis disturbances: which estimator form fig. 5.13 needs (notes §4)
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def asmcbf_runs():
    c = case("asmcbf_fl_1")
    m = Model(FreeLink(), "thesis")
    out = {}
    for adaptation in ("leakage", "oracle"):
        out[adaptation] = simulate(m, make_controller(c, adaptation=adaptation),
                                   m.initial_state(c.ic), horizon=10.0, dt=H,
                                   disturbance=THESIS_DISTURBANCE)
    return out


def _d1_window(r):
    sel = (r.t >= 5.0) & (r.t <= 10.0)
    return r.channel("d1_hat")[sel], 0.61 * np.sin(10 * r.t[sel])


@pytest.mark.parametrize("adaptation", ["leakage", "oracle"])
def test_asmcbf_rejects_the_thesis_disturbances(asmcbf_runs, adaptation):
    r = asmcbf_runs[adaptation]
    assert r.status == ("ok",)
    assert np.max(np.abs(_state(r))) < 1e-2  # the whole run, from the origin


def test_asmcbf_oracle_estimate_tracks_the_injected_sinusoid(asmcbf_runs):
    """oracle (non-causal): RMS(d1_hat - 0.61 sin 10t) over 5–10 s < 1e-4 of RMS(0.61 sin 10t)
    (measured 9.5e-6 relative, 2026-12-16; the bound was 5 %)."""
    est, ref = _d1_window(asmcbf_runs["oracle"])
    rms_ref = np.sqrt(np.mean(ref**2))
    assert rms_ref == pytest.approx(0.61 / math.sqrt(2), rel=5e-3)  # 7.96 periods
    assert np.sqrt(np.mean((est - ref) ** 2)) < 1e-4 * rms_ref
    assert asmcbf_runs["oracle"].controllers[0].non_causal


def test_asmcbf_leakage_estimate_stays_near_zero(asmcbf_runs):
    """leakage (implementable): RMS(d1_hat) over 5–10 s < 1.5e-3 of RMS(0.61 sin 10t)
    (measured 1.35e-4 relative, 2026-12-16): the sign() term does the rejecting, fig. 5.13
    needs the oracle form."""
    est, ref = _d1_window(asmcbf_runs["leakage"])
    assert np.sqrt(np.mean(est**2)) < 1.5e-3 * np.sqrt(np.mean(ref**2))


def test_chattering_is_reduced_by_sat_and_tanh():
    """asmc_bf, sampled at T_s = 1 ms (h = 1 ms), thesis disturbances, nonzero IC: sat/tanh
    with width 0.01 cut TV(v2) by more than 100x against sign and settle within 1.1x of
    sign's settling time (measured: TV 22172 sign, 78.3 sat, 78.1 tanh; settling 4.286 s,
    4.334 s, 4.335 s: ratio 1.011)."""
    m = Model(FreeLink(), "thesis")
    x0 = m.initial_state([0.5, -0.4, 0.3, 0.0, 0.2, 0.0])
    g = case("asmcbf_fl_1").gains
    res = {}
    for kind in ("sign", "sat", "tanh"):
        sw = Switch(kind=kind, width=0.01)
        res[kind] = simulate(m, ASMCBF(**g, switch=sw), x0, horizon=10.0, dt=H,
                             control="sampled", sample_period=1e-3,
                             disturbance=THESIS_DISTURBANCE, store_trajectory=False).metrics
    ref = res["sign"]
    assert ref["settled"][0] == 1.0
    for kind in ("sat", "tanh"):
        met = res[kind]
        assert met["chattering_tv_v2"][0] < 0.01 * ref["chattering_tv_v2"][0], kind
        assert met["settled"][0] == 1.0, kind
        assert met["settling_s"][0] <= 1.1 * ref["settling_s"][0], kind
        assert met["final_norm"][0] < 1e-2, kind


# --------------------------------------------------------------------------------------------
# sigma_process (notes §5)
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mapping", ["positional", "chart"])
def test_sigma_process_stabilizes_the_chained_form_from_the_thesis_ics(mapping):
    """The seven thesis ICs (each through its own plant's chart or positionally) reach
    ||x||_inf < 4e-9 by 25 s at chained fidelity (measured at most 3.7e-10, 2026-12-16)."""
    for plant_name in ("ppr", "free_link"):
        cs = [c for c in CASES if c.plant == plant_name]
        m = Model(make_plant(plant_name), "chained")
        x0 = m.initial_state(np.array([c.ic for c in cs], float), mapping)
        r = simulate(m, SigmaProcess(), x0, horizon=25.0, dt=H, store_trajectory=False)
        assert r.status == ("ok",) * len(cs)
        assert np.all(r.metrics["final_norm"] < 4e-9), (plant_name, r.metrics["final_norm"])


@pytest.mark.parametrize("ic", [
    [0.0, 0.0, 0.0, 0.3, 0.0, 0.0],  # bs_ppr_2, positional
    [0.0, 1.0, -0.6, -1.0, 0.1, 0.0],  # bs_ppr_3, positional
    [0.0, 0.5, 0.3, 0.0, -0.2, 0.4],
    [0.0, -0.7, 0.0, 0.0, 0.0, -0.3],
])
def test_sigma_process_uses_phase_zero_when_x1_starts_at_zero(ic):
    m = Model(FreeLink(), "chained")
    x0 = m.initial_state(ic)
    assert x0[0] == 0.0
    r = simulate(m, SigmaProcess(), x0, horizon=25.0, dt=H)
    phase = r.channel("phase")
    assert phase[0] == 0.0 and phase[-1] == 1.0
    assert set(np.unique(phase)) == {0.0, 1.0}
    k = int(np.argmax(phase == 1.0))
    assert np.all(phase[k:] == 1.0)  # one switch, never back
    x = _state(r)
    sp = SigmaProcess()
    x1, x2 = x[k, 0], x[k, 1]
    s = x2 + sp.lam * x1
    assert abs(x1 - 1.0) < 0.05 and abs(x2) < 0.05  # x1* = c sgn(x1(0)) = +1 (sgn(0) = +1)
    assert x1 * (x1 + s / (sp.k - sp.lam)) > sp.eps**2
    assert r.metrics["final_norm"][0] < 4e-9  # measured at most 3.7e-10 (2026-12-16)
    assert np.isnan(r.channel("w")).all()


def test_sigma_process_at_home_outputs_zero():
    m = Model(PPR(), "chained")
    r = simulate(m, SigmaProcess(), [0.005, 0, -0.005, 0, 0.002, 0], horizon=2.0, dt=1e-2)
    assert np.all(r.channel("phase") == -1.0)
    assert np.all(r.channel("v1") == 0) and np.all(r.channel("v2") == 0)


def test_sigma_process_without_w_is_the_same_at_thesis_and_chained_fidelity():
    """A law without w applies 0 at thesis fidelity (notes §1): identical trajectories."""
    for c in CASES[:4]:
        kw = dict(horizon=5.0, dt=H)
        a = simulate(Model(make_plant(c.plant), "thesis"), SigmaProcess(),
                     Model(make_plant(c.plant), "thesis").initial_state(c.ic), **kw)
        b = simulate(Model(make_plant(c.plant), "chained"), SigmaProcess(),
                     Model(make_plant(c.plant), "chained").initial_state(c.ic), **kw)
        assert_array_equal(a.data, b.data)


@pytest.mark.slow
@pytest.mark.parametrize("plant", [FreeLink(), PPR()], ids=["free_link", "ppr"])
def test_sigma_process_at_physical_fidelity_from_random_ics(plant):
    """100 seeded random ICs in |x|,|y| <= 1, |theta| <= 0.5, |rates| <= 0.5 (thesis notation,
    through the chart), default 1° margin, 25 s: at least 90 converge (status ok and
    ||x(25)||_inf < 1e-2).

    Measured (seed 20261213): free link 100/100, median max|theta| 80.1°, worst 88.08°, peak
    force median 32.7, max 2519; PPR 98/100 (2 left_domain), median 84.3°, worst 89.00°, peak
    force median 23.4, max 1505. On the chained form from the same ICs all 100 converge
    (docs/laws/sigma_process.md).
    """
    rng = np.random.default_rng(20261213)
    ic = rng.uniform(BOX_LOW, BOX_HIGH, size=(100, 6))
    m = Model(plant, "physical")
    r = simulate(m, SigmaProcess(), m.initial_state(ic), horizon=25.0, dt=H,
                 store_trajectory=False)
    ok = np.array([s == "ok" for s in r.status])
    converged = ok & (r.metrics["final_norm"] < 1e-2)
    theta = r.metrics["max_abs_theta_deg"]
    force = r.metrics["peak_force"]
    counts = {str(k): int(n) for k, n in zip(*np.unique(r.status, return_counts=True),
                                              strict=True)}
    print(f"\n{plant.name}: converged {converged.sum()}/100, statuses {counts}, max|theta| "
          f"median {np.median(theta):.1f} worst {theta.max():.2f} deg, peak force median "
          f"{np.median(force):.1f} max {force.max():.1f}")
    assert converged.sum() >= 90
    assert all(s in ("ok", "left_domain") for s in r.status)
    edge = 90.0 - math.degrees(plant.domain_margin)
    assert np.all(theta < edge)  # a run stops before the chart's edge, never past it
    assert np.all(np.isfinite(force)) and np.all(force > 0)
    # the notes' scratch check on the chained form: median max|theta| 80° (FL) / 84° (PPR)
    expect = 80.0 if isinstance(plant, FreeLink) else 84.0
    assert abs(np.median(theta) - expect) < 3.0


# --------------------------------------------------------------------------------------------
# The laws' equations, at t = 0 (notes §4–5)
# --------------------------------------------------------------------------------------------
RNG = np.random.default_rng(7)
STATES = [RNG.uniform(-1, 1, 6) for _ in range(4)]


@pytest.mark.parametrize("x", STATES)
def test_backstepping_equations(x):
    """B1 with a setpoint: e1 = -(x1 - x1d), e2 = x2 - k1 e1, v1 = e1 - (k1 + k2) e2, ..."""
    g = dict(k1=1.1, k2=0.7, k3=1.9, k4=0.4, k5=1.3, k6=0.6, k7=2.1)
    sp = dict(x1d=0.2, x3d=-0.3, x5d=0.5)
    row = _first_row(Model(PPR(), "thesis"), Backstepping(**g, **sp), x)
    e1 = -(x[0] - sp["x1d"])
    e2 = x[1] - g["k1"] * e1
    v1 = e1 - (g["k1"] + g["k2"]) * e2
    e3 = -(x[2] - sp["x3d"])
    e4 = x[3] - g["k3"] * e3
    v2 = e3 - (g["k3"] + g["k4"]) * e4
    e5 = -(x[4] - sp["x5d"])
    e6 = x[5] - g["k5"] * e5
    w = e5 - x[2] * v1 + 0.0 - (g["k5"] + g["k6"]) * e6
    assert_allclose([row.v1, row.v2, row.w, row.e2, row.e4, row.e6, row.w_hat],
                    [v1, v2, w, e2, e4, e6, 0.0], rtol=1e-14, atol=1e-15)


def test_backstepping_setpoint_is_reached():
    sp = dict(x1d=0.2, x3d=-0.3, x5d=0.5)
    c = case("bs_ppr_1")
    m = Model(PPR(), "thesis")
    r = simulate(m, Backstepping(**c.gains, **sp), m.initial_state(c.ic), horizon=25.0,
                 dt=1e-2, output_dt=25.0)
    assert_allclose(r.data[0, -1, :6], [0.2, 0, -0.3, 0, 0.5, 0], atol=1e-6)


@pytest.mark.parametrize("x", STATES)
def test_asmc_equations(x):
    """B2: v1 = x3, s1 = x1 + c1 x2 + c2 x3 + x4, v2 = -x2 - c1 x3 - c2 x4 - k1 s1 - k2 sgn s1,
    s2 = x5 + x6, w = -x6 - x3² + w_hat - k3 s2 - k4 sgn s2."""
    g = dict(k1=1.3, k2=2.0, k3=1.0, k4=1.6, k5=1.5, c1=2.5, c2=1.5)
    row = _first_row(Model(FreeLink(), "thesis"), ASMC(**g), x)
    s1 = x[0] + g["c1"] * x[1] + g["c2"] * x[2] + x[3]
    s2 = x[4] + x[5]
    v2 = -x[1] - g["c1"] * x[2] - g["c2"] * x[3] - g["k1"] * s1 - g["k2"] * np.sign(s1)
    w = -x[5] - x[2] ** 2 - g["k3"] * s2 - g["k4"] * np.sign(s2)
    assert_allclose([row.v1, row.v2, row.w, row.s1, row.s2], [x[2], v2, w, s1, s2],
                    rtol=1e-14, atol=1e-15)


@pytest.mark.parametrize("x", STATES)
def test_asmc_bf_equations(x):
    """B3 at t = 0 (estimates 0): v1 = -(x2 + k s1 + k sgn s1)/c,
    w = -(x6 + k s3 + k sgn s3)/c - x3 v1."""
    c_, k = 1.7, 1.5
    sw = Switch("sat", 0.3)
    row = _first_row(Model(FreeLink(), "thesis"), ASMCBF(c=c_, k=k, M=2.0, switch=sw), x)
    s1, s2, s3 = x[0] + c_ * x[1], x[2] + c_ * x[3], x[4] + c_ * x[5]
    sat = lambda s: np.clip(s / 0.3, -1, 1)  # noqa: E731
    v1 = -(x[1] + k * s1 + k * sat(s1)) / c_
    v2 = -(x[3] + k * s2 + k * sat(s2)) / c_
    w = -(x[5] + k * s3 + k * sat(s3)) / c_ - x[2] * v1
    assert_allclose([row.v1, row.v2, row.w, row.s1, row.s2, row.s3, row.d1_hat],
                    [v1, v2, w, s1, s2, s3, 0.0], rtol=1e-14, atol=1e-15)


def test_sigma_process_equations():
    """Phase 1: v1 = -(k + lam) x2 - k lam x1, v2 = -K (zeta, zeta', x3, x4); phase 0:
    v1 = -kp (x1 - x1*) - kd x2, v2 = -kp x3 - kd x4 (notes §5)."""
    sp = SigmaProcess(lam=1.2, k=3.5, poles=(-1.5, -2.0, -2.5, -3.0), kp=3.0, kd=5.0)
    K = sp.gain_matrix
    x = np.array([0.8, 0.1, -0.3, 0.2, 0.4, -0.5])
    row = _first_row(Model(FreeLink(), "chained"), sp, x)
    zeta = x[4] / x[0]
    zeta_dot = (x[5] - zeta * x[1]) / x[0]
    assert row.phase == 1.0
    assert_allclose([row.v1, row.v2, row.zeta, row.zeta_dot, row.s],
                    [-(3.5 + 1.2) * x[1] - 3.5 * 1.2 * x[0],
                     -(K @ [zeta, zeta_dot, x[2], x[3]]), zeta, zeta_dot, x[1] + 1.2 * x[0]],
                    rtol=1e-13)
    x = np.array([-0.1, 0.3, -0.3, 0.2, 0.4, -0.5])  # x1 (x1 + s/(k - lam)) < eps^2: phase 0
    row = _first_row(Model(FreeLink(), "chained"), sp, x)
    assert row.phase == 0.0 and np.isnan(row.zeta)
    assert_allclose([row.v1, row.v2], [-3.0 * (x[0] + 1.0) - 5.0 * x[1],
                                       -3.0 * x[2] - 5.0 * x[3]], rtol=1e-14)


def test_sigma_process_pole_placement():
    sp = SigmaProcess(lam=0.8, k=2.0, poles=(-1.0, -2.0, -3.0, -4.5))
    lam = 0.8
    A = np.array([[0, 1, 0, 0], [-lam**2, 2 * lam, lam**2, 0], [0, 0, 0, 1], [0, 0, 0, 0]])
    B = np.array([[0], [0], [0], [1.0]])
    eig = np.sort(np.linalg.eigvals(A - B @ sp.gain_matrix[None, :]).real)
    assert_allclose(eig, [-4.5, -3.0, -2.0, -1.0], rtol=1e-8)


def test_switching_functions():
    s = np.array([-1.0, -0.01, 0.0, 0.005, 0.3])
    assert_array_equal(Switch("sign")(s), [-1, -1, 0, 1, 1])  # sign(0) = 0
    assert_allclose(Switch("sat", 0.01)(s), [-1, -1, 0, 0.5, 1])
    assert_allclose(Switch("tanh", 0.1)(s), np.tanh(s / 0.1))


# --------------------------------------------------------------------------------------------
# w is computed at every fidelity, applied only at thesis
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fidelity,applied", [("thesis", True), ("chained", False),
                                              ("physical", False)])
def test_w_is_applied_only_at_thesis_fidelity(fidelity, applied):
    K = np.zeros((3, 6))
    K[0, :2] = (1.0, 2.0)
    K[1, 2:4] = (1.0, 2.0)
    K2 = K.copy()
    K2[2, 4:] = (1.0, 2.0)  # only the w row differs
    m = Model(FreeLink(), fidelity)
    x0 = m.initial_state([0.3, 0.5, 0.2, 0.0, 0.1, 0.0], "chart")
    a = simulate(m, LinearFeedback(K=K), x0, horizon=3.0, dt=1e-2)
    b = simulate(m, LinearFeedback(K=K2), x0, horizon=3.0, dt=1e-2)
    assert not np.allclose(a.channel("w"), b.channel("w"))  # recorded
    same = np.array_equal(_state(a), _state(b))
    assert same != applied


# --------------------------------------------------------------------------------------------
# Batch equals per-run
# --------------------------------------------------------------------------------------------
BATCHES = [
    ("ppr", [Backstepping(**case(n).gains) for n in ("bs_ppr_1", "bs_ppr_2", "bs_ppr_3")]),
    ("free_link", [ASMC(**case(n).gains) for n in ("asmc_fl_1", "asmc_fl_2", "asmc_fl_3")]),
    ("free_link", [ASMCBF(c=1, k=1.5, M=2), ASMCBF(c=0.5, k=2.0, M=1.0, adaptation="oracle"),
                   ASMCBF(c=2.0, k=1.0, M=3.0, switch="tanh")]),
    ("ppr", [SigmaProcess(), SigmaProcess(lam=0.5, k=2.0), SigmaProcess(kp=2.0, kd=3.0)]),
]


@pytest.mark.parametrize("plant_name,ctrls", [pytest.param(*b, id=b[1][0].name) for b in BATCHES])
@pytest.mark.parametrize("fidelity", ["thesis", "physical"])
def test_batch_of_different_gains_equals_per_run(plant_name, ctrls, fidelity):
    m = Model(make_plant(plant_name), fidelity)
    ics = [[0.4, 0.3, -0.2, 0.1, 0.0, 0.2], [0.0, -0.5, 0.3, 0.2, 0.1, 0.0],
           [-0.6, 0.2, 0.4, 0.0, -0.3, 0.1]]
    x0 = m.initial_state(np.array(ics), "chart")
    kw = dict(horizon=3.0, dt=H, output_dt=0.01, disturbance=THESIS_DISTURBANCE)
    batch = simulate(m, ctrls, x0, **kw)
    for b, ctrl in enumerate(ctrls):
        one = simulate(m, ctrl, x0[b], **kw)
        assert batch.status[b] == one.status[0]
        assert_array_equal(batch.data[b], one.data[0])
        for name in METRIC_NAMES:
            assert_array_equal(batch.metrics[name][b], one.metrics[name][0])


def test_asmc_bf_frequency_lists():
    """Several frequencies per channel, separate sine and cosine weights (notes §4 "B3")."""
    ctrl = ASMCBF(c=1, k=1.5, M=2, frequencies=((10.0, 20.0), (20.0,), 30.0))
    assert ctrl.frequencies == ((10.0, 20.0), (20.0,), (30.0,))
    assert ctrl.state_names() == ("w_hat", "a11", "b11", "a12", "b12", "a21", "b21", "a31",
                                  "b31")
    m = Model(FreeLink(), "thesis")
    r = simulate(m, ctrl, np.zeros(6), horizon=1.0, dt=H, disturbance=THESIS_DISTURBANCE)
    assert r.status == ("ok",)
    with pytest.raises(ValueError, match="share one controller class and state size"):
        simulate(m, [ctrl, ASMCBF(c=1, k=1.5, M=2)], np.zeros((2, 6)), horizon=1.0, dt=H)
    # the same number of weights, laid out differently: each run reads its own layout
    other = ASMCBF(c=1, k=1.5, M=2, frequencies=((10.0,), (20.0, 40.0), (30.0,)))
    x0 = m.initial_state([[0.2, 0.1, 0.3, 0, 0, 0]] * 2)
    batch = simulate(m, [ctrl, other], x0, horizon=1.0, dt=H, disturbance=THESIS_DISTURBANCE)
    for b, one_ctrl in enumerate((ctrl, other)):
        one = simulate(m, one_ctrl, x0[b], horizon=1.0, dt=H, disturbance=THESIS_DISTURBANCE)
        assert_array_equal(batch.data[b], one.data[0])
    assert not np.array_equal(batch.data[0], batch.data[1])


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------
BS_GAINS = case("bs_ppr_1").gains


@pytest.mark.parametrize(
    "cls,cfg,pattern",
    [
        (Backstepping, {k: v for k, v in BS_GAINS.items() if k != "k7"}, r"missing gain\(s\) k7"),
        (Backstepping, {**BS_GAINS, "k8": 1.0},
         r"unknown key\(s\) for controller backstepping: k8"),
        (Backstepping, {**BS_GAINS, "k3": -2.0}, r"backstepping\.k3 must be > 0, got -2.0"),
        (Backstepping, {**BS_GAINS, "k1": 0.0}, r"backstepping\.k1 must be > 0, got 0.0"),
        (Backstepping, {**BS_GAINS, "k7": -0.1}, r"backstepping\.k7 must be >= 0, got -0.1"),
        (Backstepping, {**BS_GAINS, "k2": "2.1"}, r"backstepping\.k2 must be a number"),
        (Backstepping, {**BS_GAINS, "x5d": float("nan")}, r"backstepping\.x5d must be finite"),
        (Backstepping, {**BS_GAINS, "adaptation": "gradient"},
         r"backstepping\.adaptation must be one of leakage, oracle, got 'gradient'"),
        (ASMC, dict(k1=1, k2=1, k3=1, k4=1), r"missing gain\(s\) k5"),
        (ASMC, dict(k1=1, k2=1, k3=1, k4=-1, k5=1), r"asmc\.k4 must be > 0, got -1"),
        (ASMC, dict(k1=1, k2=1, k3=1, k4=1, k5=1, c1=0), r"asmc\.c1 must be > 0"),
        (ASMC, dict(k1=1, k2=1, k3=1, k4=1, k5=1, switch="smooth"),
         r"switch\.kind must be one of sign, sat, tanh, got 'smooth'"),
        (ASMC, dict(k1=1, k2=1, k3=1, k4=1, k5=1, switch={"kind": "sat", "width": 0}),
         r"switch\.width must be > 0"),
        (ASMC, dict(k1=1, k2=1, k3=1, k4=1, k5=1, switch={"kind": "sat", "phi": 0.1}),
         r"unknown switch key\(s\): phi"),
        (ASMCBF, dict(c=1, k=1.5), r"missing gain\(s\) M"),
        (ASMCBF, dict(c=1, k=-1.5, M=2), r"asmc_bf\.k must be > 0, got -1.5"),
        (ASMCBF, dict(c=1, k=1.5, M=2, frequencies=((10.0,), (20.0,))),
         r"asmc_bf\.frequencies must list 3 channels"),
        (ASMCBF, dict(c=1, k=1.5, M=2, frequencies=((10.0,), (-20.0,), (30.0,))),
         r"asmc_bf\.frequencies\[1\] must be > 0"),
        (ASMCBF, dict(c=1, k=1.5, M=2, kappa=1), r"unknown key\(s\) for controller asmc_bf: kappa"),
        (SigmaProcess, dict(lam=1.0, k=1.0), r"sigma_process\.k must be > sigma_process\.lam"),
        (SigmaProcess, dict(lam=2.0, k=1.5), r"k=1.5, lam=2.0"),
        (SigmaProcess, dict(lam=-1.0), r"sigma_process\.lam must be > 0, got -1.0"),
        (SigmaProcess, dict(poles=(-1.0, -2.0, -2.0, -3.0)),
         r"sigma_process\.poles must be distinct"),
        (SigmaProcess, dict(poles=(-1.0, -2.0, 0.0, -3.0)),
         r"sigma_process\.poles must all be negative"),
        (SigmaProcess, dict(poles=(-1.0, -2.0, 1.0, -3.0)),
         r"sigma_process\.poles must all be negative"),
        (SigmaProcess, dict(poles=(-1.0, -2.0, -3.0)), r"sigma_process\.poles must list 4 poles"),
        (SigmaProcess, dict(eps=0.0), r"sigma_process\.eps must be > 0"),
        (SigmaProcess, dict(gain=1.0), r"unknown key\(s\) for controller sigma_process: gain"),
        (LinearFeedback, dict(K=np.zeros((2, 6))), r"linear\.K must be a finite 3x6 matrix"),
    ],
)
def test_bad_gains_raise_naming_the_key(cls, cfg, pattern):
    with pytest.raises(ValueError, match=pattern):
        cls.from_config(cfg)


def test_from_config_builds_the_same_law():
    assert Backstepping.from_config({"name": "backstepping", **BS_GAINS}) == Backstepping(
        **BS_GAINS)
    sw = ASMC.from_config(dict(k1=1, k2=1, k3=1, k4=1, k5=1, switch={"kind": "tanh",
                                                                      "width": 0.2}))
    assert sw.switch == Switch("tanh", 0.2)


# --------------------------------------------------------------------------------------------
# What a real rig adds: saturation and measurement noise (off by default)
# --------------------------------------------------------------------------------------------
def test_input_saturation_is_respected():
    c = case("asmc_fl_1")
    m = Model(FreeLink(), "thesis")
    x0 = m.initial_state(c.ic)
    free = simulate(m, make_controller(c), x0, horizon=5.0, dt=H)
    lim = tuple(0.5 * free.metrics[f"peak_{n}"][0] for n in ("v1", "v2", "w"))
    sat = simulate(m, make_controller(c), x0, horizon=5.0, dt=H, v_limit=lim)
    for name, L in zip(("v1", "v2", "w"), lim, strict=True):
        assert np.max(np.abs(sat.channel(name))) <= L  # the limit is respected ...
        assert np.mean(np.abs(sat.channel(name)) == L) > 0.001  # ... and active
        assert sat.metrics[f"peak_{name}"][0] == pytest.approx(L)


@pytest.mark.parametrize("plant", [FreeLink(), PPR()], ids=["free_link", "ppr"])
def test_force_saturation_is_respected(plant):
    c = case("bs_ppr_1")
    m = Model(plant, "physical")
    x0 = m.initial_state([0.5, 0.3, 0.6, 0.0, 1.2, -0.25])
    free = simulate(m, make_controller(c), x0, horizon=5.0, dt=H)
    lim = 0.5 * free.metrics["peak_force"][0]
    sat = simulate(m, make_controller(c), x0, horizon=5.0, dt=H, force_limit=lim)
    for name in plant.force_names:
        assert np.max(np.abs(sat.channel(name))) <= lim
    assert sat.metrics["peak_force"][0] == pytest.approx(lim)
    assert not np.array_equal(free.data, sat.data)


def _noise_run(seed, std=0.01, n=10000, **kw):
    K = np.zeros((3, 6))
    K[0, 0] = 1.0  # v1 = -(x1 + n1): the noise is recoverable as -v1 - x1
    m = Model(FreeLink(), "chained")
    r = simulate(m, LinearFeedback(K=K), [0.5, 0, 0, 0, 0, 0], horizon=n * H, dt=H,
                 noise_std=(std, 0, 0, 0, 0, 0), noise_seed=seed, **kw)
    return r, -r.channel("v1") - r.channel("x1")


def test_measurement_noise_is_reproducible_and_off_by_default():
    r1, n1 = _noise_run(3)
    r2, n2 = _noise_run(3)
    _, n3 = _noise_run(4)
    assert_array_equal(r1.data, r2.data)
    assert not np.allclose(n1, n3)
    # statistics: zero mean, the stated std, white from step to step
    assert abs(np.mean(n1)) < 4 * 0.01 / math.sqrt(len(n1))
    assert np.std(n1) == pytest.approx(0.01, rel=0.03)
    assert abs(np.corrcoef(n1[1:], n1[:-1])[0, 1]) < 0.05
    # off by default: no noise at all, and std 0 with any seed is the same run
    m = Model(FreeLink(), "chained")
    K = np.zeros((3, 6))
    K[0, 0] = 1.0
    base = simulate(m, LinearFeedback(K=K), [0.5, 0, 0, 0, 0, 0], horizon=1.0, dt=H)
    zero = simulate(m, LinearFeedback(K=K), [0.5, 0, 0, 0, 0, 0], horizon=1.0, dt=H,
                    noise_std=0.0, noise_seed=99)
    assert_array_equal(base.data, zero.data)
    assert_array_equal(-base.channel("v1"), base.channel("x1"))


def test_measurement_noise_per_run_and_per_sample():
    """Each run's noise depends on its own seed only (batch = per run); under sampled control
    it is drawn once per sampling instant."""
    K = np.zeros((3, 6))
    K[0, 0] = 1.0
    m = Model(FreeLink(), "chained")
    ctrl = LinearFeedback(K=K)
    x0 = np.array([[0.5, 0, 0, 0, 0, 0]] * 3)
    kw = dict(horizon=1.0, dt=H, noise_std=0.01)
    batch = simulate(m, ctrl, x0, noise_seed=[5, 6, 5], **kw)
    assert_array_equal(batch.data[0], batch.data[2])
    assert not np.array_equal(batch.data[0], batch.data[1])
    assert_array_equal(batch.data[1], simulate(m, ctrl, x0[1], noise_seed=6, **kw).data[0])
    r, n = _noise_run(5, n=1000, control="sampled", sample_period=10 * H)
    held = n[:1000].reshape(100, 10)
    # -v1 - x1 = n1 + (x1(t_k) - x1(t)): within a period only the true state moves
    x1 = r.channel("x1")[:1000].reshape(100, 10)
    assert_allclose(held + x1, np.repeat(held[:, :1] + x1[:, :1], 10, axis=1), atol=1e-15)
    assert np.std(held[:, 0]) == pytest.approx(0.01, rel=0.25)


@pytest.mark.parametrize("plant", [FreeLink(), PPR()], ids=["free_link", "ppr"])
def test_physical_input_map_uses_the_measured_state(plant):
    """With noise on (x3, x4), the forces come from the measured angle and rate (the chart
    inverse of x + n), not from the true joint state the controller cannot see."""
    from nhstab.kernel import gaussian_noise

    std = np.array([0.0, 0.0, 0.05, 0.05, 0.0, 0.0])
    m = Model(plant, "physical")
    x0 = m.initial_state([0.3, 0.2, 0.4, 0.0, 0.1, 0.0])
    K = np.zeros((3, 6))
    K[0, :2] = (1.0, 2.0)
    r = simulate(m, LinearFeedback(K=K), x0, horizon=0.2, dt=H, noise_std=std, noise_seed=11)
    x = _state(r)
    noise = np.zeros((len(r.t), 6))
    for k in range(len(r.t)):
        gaussian_noise(11, k, std, noise[k])
    q_meas, dq_meas = plant.from_chained(x + noise)
    v = np.stack([r.channel("v1"), r.channel("v2")], -1)
    assert_allclose(v[:, 0], -(x[:, 0] + 2.0 * x[:, 1]), rtol=1e-12)  # no noise on x1, x2
    f = np.stack([r.channel(n) for n in plant.force_names], -1)
    assert_allclose(f, plant.forces(q_meas, dq_meas, v), rtol=1e-9, atol=1e-9)
    q = np.stack([r.channel(n) for n in plant.coord_names[:3]], -1)
    dq = np.stack([r.channel(n) for n in plant.coord_names[3:]], -1)
    assert np.max(np.abs(f - plant.forces(q, dq, v))) > 1e-3
