"""Metrics on signals with known values (technical notes §6).

Reference signal: x0 = (1, -1, 0, 0, 0, 0) with v1 = -x2 gives x2 = -e^{-t}, x1 = e^{-t}, so
||x||_inf = e^{-t} and v1 = e^{-t}. Metrics are trapezoidal sums over every integrator step,
so at h = 1 ms they match the integrals to ~1e-7.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from cases import case, make_controller
from numpy.testing import assert_allclose

from nhstab import ASMC, PPR, FreeLink, LinearFeedback, Model, simulate
from nhstab.metrics import METRIC_NAMES

T = 10.0
H = 1e-3


def decay(use_w: bool = True) -> LinearFeedback:
    K = np.zeros((3, 6))
    K[0, 1] = 1.0  # v1 = -x2
    return LinearFeedback(K=K, use_w=use_w)


@pytest.fixture(scope="module")
def exp_run():
    m = Model(FreeLink(), "thesis")
    return simulate(m, decay(), [1.0, -1.0, 0, 0, 0, 0], horizon=T, dt=H, output_dt=0.1)


def _m(r, name, run=0):
    return float(r.metrics[name][run])


def test_every_metric_is_reported(exp_run):
    assert tuple(exp_run.metrics) == METRIC_NAMES


def test_settling_time_of_a_decaying_exponential(exp_run):
    """Band max(0.02·||x(0)||, 0.01) = 0.02: e^{-T} = 0.02 at T = ln 50 (one step resolution)."""
    r = exp_run
    assert _m(r, "settled") == 1.0
    assert _m(r, "settling_s") == pytest.approx(math.log(50), abs=H)
    assert _m(r, "settling_x1") == pytest.approx(math.log(50), abs=H)
    assert _m(r, "settling_x2") == pytest.approx(math.log(50), abs=H)
    for i in (3, 4, 5, 6):
        assert _m(r, f"settling_x{i}") == 0.0  # never outside the band


def test_integral_metrics_of_a_decaying_exponential(exp_run):
    r = exp_run
    e = math.exp(-T)
    assert _m(r, "iae") == pytest.approx(1 - e, rel=1e-6)
    assert _m(r, "ise") == pytest.approx((1 - e**2) / 2, rel=1e-6)
    assert _m(r, "itae") == pytest.approx(1 - (T + 1) * e, rel=1e-6)
    assert _m(r, "energy") == pytest.approx((1 - e**2) / 2, rel=1e-6)  # v1 = e^{-t}, v2 = 0
    assert _m(r, "fuel") == pytest.approx(1 - e, rel=1e-6)
    assert _m(r, "energy_w") == 0.0 and _m(r, "fuel_w") == 0.0
    assert _m(r, "peak_v1") == pytest.approx(1.0, rel=1e-12)
    assert _m(r, "peak_v2") == 0.0 and _m(r, "peak_w") == 0.0
    assert _m(r, "chattering_tv_v1") == pytest.approx(1 - e, rel=1e-9)  # monotone
    assert _m(r, "chattering_tv_v2") == 0.0
    assert _m(r, "final_norm") == pytest.approx(e, rel=1e-9)
    assert _m(r, "max_abs_theta_deg") == 0.0
    assert _m(r, "t_end") == pytest.approx(T)


def test_settling_band_is_configurable():
    """eps_rel = 0.1: e^{-T} = 0.1 at ln 10; eps_abs = 0.05 > 0.01 relative: ln 20."""
    m = Model(FreeLink(), "thesis")
    x0 = [1.0, -1.0, 0, 0, 0, 0]
    r = simulate(m, decay(), x0, horizon=T, dt=H, eps_rel=0.1, store_trajectory=False)
    assert _m(r, "settling_s") == pytest.approx(math.log(10), abs=H)
    r = simulate(m, decay(), x0, horizon=T, dt=H, eps_rel=0.01, eps_abs=0.05,
                 store_trajectory=False)
    assert _m(r, "settling_s") == pytest.approx(math.log(20), abs=H)


def test_not_settled_is_inf_with_settled_false():
    """Ending outside the band (horizon 2 s < ln 50) is inf, never a number (notes §6)."""
    m = Model(FreeLink(), "thesis")
    r = simulate(m, decay(), [1.0, -1.0, 0, 0, 0, 0], horizon=2.0, dt=H)
    assert math.isinf(_m(r, "settling_s")) and _m(r, "settling_s") > 0
    assert _m(r, "settled") == 0.0
    assert math.isinf(_m(r, "settling_x1")) and _m(r, "settling_x3") == 0.0
    assert r.metrics_frame()["settled"].tolist() == [False]


def test_w_metrics_are_nan_without_a_virtual_input():
    m = Model(FreeLink(), "thesis")
    r = simulate(m, decay(use_w=False), [1.0, -1.0, 0, 0, 0, 0], horizon=1.0, dt=H)
    for name in ("energy_w", "fuel_w", "peak_w", "chattering_tv_w"):
        assert math.isnan(_m(r, name)), name
    assert np.isnan(r.channel("w")).all()


def test_w_metrics_are_recorded_at_every_fidelity():
    """w = -x1 (x1 = e^{-t}): energy_w = (1 - e^{-2T})/2 at chained fidelity too (not applied)."""
    K = np.zeros((3, 6))
    K[0, 1] = 1.0
    K[2, 0] = 1.0
    m = Model(FreeLink(), "chained")
    r = simulate(m, LinearFeedback(K=K), [1.0, -1.0, 0, 0, 0, 0], horizon=T, dt=H)
    e = math.exp(-T)
    assert _m(r, "energy_w") == pytest.approx((1 - e**2) / 2, rel=1e-6)
    assert _m(r, "fuel_w") == pytest.approx(1 - e, rel=1e-6)
    assert _m(r, "peak_w") == pytest.approx(1.0)
    # not applied: x5, x6 stay 0
    assert np.all(r.channel("x5") == 0) and np.all(r.channel("x6") == 0)


# --------------------------------------------------------------------------------------------
# Sliding surfaces
# --------------------------------------------------------------------------------------------
def test_surface_settling_and_sign_changes():
    """ASMC: s1' = -k1 s1 - k2 sgn(s1) exactly (thesis eq. 5.6–5.8), so from s1(0) > 0
    |s1| <= eps_abs first at t = ln((s1(0) + k2/k1)/(eps_abs + k2/k1))/k1. Under sampled
    control (T_s = h) sign() then chatters (many sign changes); a wide sat boundary layer does
    not cross zero at all. (Evaluated at every RK4 stage, sign() averages out: see below.)"""
    k1, k2 = 1.5, 0.5
    x0 = np.array([0.5, 0, 0, 0, 0, 0])  # s1(0) = 0.5, s2(0) = 0
    m = Model(FreeLink(), "thesis")
    gains = dict(k1=k1, k2=k2, k3=1.0, k4=1.0, k5=1.0)
    kw = dict(horizon=T, dt=H, control="sampled", sample_period=H)
    sign = simulate(m, ASMC(**gains), x0, **kw)
    sat = simulate(m, ASMC(**gains, switch={"kind": "sat", "width": 0.5}), x0, **kw)
    expect = math.log((0.5 + k2 / k1) / (0.01 + k2 / k1)) / k1
    assert _m(sign, "surface_settling_s1") == pytest.approx(expect, abs=2 * H)
    assert _m(sign, "sign_changes_s1") > 100
    s1 = sign.channel("s1")
    after = sign.t >= expect + 0.1
    assert np.max(np.abs(s1[after])) < 2 * k2 * H  # sliding: the chatter is O(k2 h)
    assert _m(sat, "sign_changes_s1") == 0
    assert np.all(sat.channel("s1") > 0)
    assert _m(sign, "surface_settling_s") == max(_m(sign, "surface_settling_s1"),
                                                 _m(sign, "surface_settling_s2"))
    assert math.isnan(_m(sign, "surface_settling_s3"))  # ASMC has two surfaces
    assert math.isnan(_m(sign, "sign_changes_s3"))
    # continuous evaluation: RK4's stages straddle s = 0 and their weighted sum realizes the
    # equivalent control, so s1 approaches 0 from above without a single sign change
    cont = simulate(m, ASMC(**gains), x0, horizon=T, dt=H)
    assert _m(cont, "surface_settling_s1") == pytest.approx(expect, abs=2 * H)
    assert _m(cont, "sign_changes_s1") == 0
    assert _m(cont, "chattering_tv_v2") < 0.01 * _m(sign, "chattering_tv_v2")


def test_surface_metrics_are_nan_without_surfaces(exp_run):
    for name in ("surface_settling_s1", "surface_settling_s", "sign_changes_s1"):
        assert math.isnan(_m(exp_run, name)), name


def test_unsettled_surface_is_inf():
    """At chained fidelity ASMC's s2 = x5 + x6 has s2' = x6 + x3² (no w): it does not settle."""
    m = Model(FreeLink(), "chained")
    r = simulate(m, ASMC(k1=1.3, k2=2, k3=1, k4=1.6, k5=1.5), [0.5, 0, 0.5, 0, 0, 0],
                 horizon=5.0, dt=H)
    assert math.isinf(_m(r, "surface_settling_s2"))
    assert math.isinf(_m(r, "surface_settling_s"))


# --------------------------------------------------------------------------------------------
# max |theta| and forces
# --------------------------------------------------------------------------------------------
def _theta_decay_controller():
    K = np.zeros((3, 6))
    K[1, 3] = 1.0  # v2 = -x4: with x4(0) = -x3(0), x3 = x3(0) e^{-t}
    return LinearFeedback(K=K)


@pytest.mark.parametrize("plant", [FreeLink(), PPR()])
@pytest.mark.parametrize("fidelity", ["thesis", "chained", "physical"])
def test_max_abs_theta_through_the_chart_at_every_fidelity(plant, fidelity):
    """x3(0) = 1 decaying: max |theta| = atan(1) = 45° (free link), atan(1/a5) (PPR)."""
    m = Model(plant, fidelity)
    x = np.array([0, 0, 1.0, -1.0, 0, 0])
    if fidelity == "physical":
        q, dq = plant.from_chained(x)
        x0 = np.concatenate([q, dq])
    else:
        x0 = x
    r = simulate(m, _theta_decay_controller(), x0, horizon=3.0, dt=H)
    expect = math.degrees(float(plant.theta_of_chained(x)))
    assert _m(r, "max_abs_theta_deg") == pytest.approx(expect, rel=1e-12)
    theta = plant.theta_of_chained(np.stack([r.channel(f"x{i}") for i in range(1, 7)], -1))
    assert _m(r, "max_abs_theta_deg") == pytest.approx(math.degrees(np.max(np.abs(theta))),
                                                        rel=1e-12)
    if isinstance(plant, FreeLink):
        assert expect == pytest.approx(45.0)


FORCE_METRICS = ("peak_force_x", "peak_force_y", "peak_force", "force_energy", "force_fuel")


@pytest.mark.parametrize("plant", [FreeLink(), PPR()])
def test_force_metrics_only_at_physical(plant):
    K = np.zeros((3, 6))
    K[0, :2] = (1.0, 2.0)
    K[1, 2:4] = (1.0, 2.0)
    ctrl = LinearFeedback(K=K)
    ic = [0.5, 0.2, 0.4, 0.0, 0.1, 0.0]
    for fidelity in ("thesis", "chained"):
        m = Model(plant, fidelity)
        r = simulate(m, ctrl, m.initial_state(ic, "chart"), horizon=2.0, dt=H)
        for name in FORCE_METRICS:
            assert math.isnan(_m(r, name)), (fidelity, name)
    m = Model(plant, "physical")
    r = simulate(m, ctrl, m.initial_state(ic), horizon=5.0, dt=H)
    fx, fy = (r.channel(n) for n in plant.force_names)
    assert _m(r, "peak_force_x") == pytest.approx(np.max(np.abs(fx)), rel=1e-12)
    assert _m(r, "peak_force_y") == pytest.approx(np.max(np.abs(fy)), rel=1e-12)
    assert _m(r, "peak_force") == max(_m(r, "peak_force_x"), _m(r, "peak_force_y"))
    trap = lambda g: float(np.sum(0.5 * H * (g[1:] + g[:-1])))  # noqa: E731
    assert _m(r, "force_energy") == pytest.approx(trap(fx**2 + fy**2), rel=1e-12)
    assert _m(r, "force_fuel") == pytest.approx(trap(np.abs(fx) + np.abs(fy)), rel=1e-12)
    assert _m(r, "force_energy") > 0


def test_integrals_are_trapezoidal_sums_over_every_step():
    """The metrics equal trapezoidal sums of the full-resolution trajectory (notes §6)."""
    m = Model(PPR(), "physical")
    c = case("bs_ppr_1")
    r = simulate(m, make_controller(c), m.initial_state(c.ic), horizon=5.0, dt=H)
    x = np.stack([r.channel(f"x{i}") for i in range(1, 7)], -1)
    nrm = np.max(np.abs(x), axis=1)
    v1, v2, w = r.channel("v1"), r.channel("v2"), r.channel("w")
    trap = lambda g: float(np.sum(0.5 * H * (g[1:] + g[:-1])))  # noqa: E731
    assert _m(r, "iae") == pytest.approx(trap(nrm), rel=1e-12)
    assert _m(r, "ise") == pytest.approx(trap(nrm**2), rel=1e-12)
    assert _m(r, "itae") == pytest.approx(trap(r.t * nrm), rel=1e-12)
    assert _m(r, "energy") == pytest.approx(trap(v1**2 + v2**2), rel=1e-12)
    assert _m(r, "fuel") == pytest.approx(trap(np.abs(v1) + np.abs(v2)), rel=1e-12)
    assert _m(r, "energy_w") == pytest.approx(trap(w**2), rel=1e-12)
    assert _m(r, "chattering_tv_v2") == pytest.approx(np.sum(np.abs(np.diff(v2))), rel=1e-12)
    assert _m(r, "chattering_tv_w") == pytest.approx(np.sum(np.abs(np.diff(w))), rel=1e-12)
    assert _m(r, "peak_v2") == np.max(np.abs(v2))
    assert _m(r, "final_norm") == nrm[-1]
    assert_allclose(_m(r, "max_abs_theta_deg"), math.degrees(np.max(np.abs(r.channel("q3")))))


# --------------------------------------------------------------------------------------------
# Selecting metrics (issue 10): a kernel variant computing only their parts of the accumulator
# --------------------------------------------------------------------------------------------
def test_selected_metrics_equal_the_full_kernels_and_only_they_are_returned():
    """The benchmark's selection (settling time and final norm) through its own kernel variant:
    the same values as the full kernel's, bit for bit, and the same trajectories."""
    from nhstab import ASMCBF, THESIS_DISTURBANCE, kernels
    from nhstab.metrics import metric_parts

    m = Model(FreeLink(), "thesis")
    ctrl = ASMCBF(c=1.0, k=1.5, M=2.0)
    rng = np.random.default_rng(3)
    x0 = rng.uniform([-1, -1, -0.5, -0.5, -0.5, -0.5], [1, 1, 0.5, 0.5, 0.5, 0.5], (6, 6))
    kw = dict(horizon=T, dt=H, disturbance=THESIS_DISTURBANCE, output_dt=0.5)
    full = simulate(m, ctrl, x0, **kw)
    chosen = ("final_norm", "settling_s")
    sel = simulate(m, ctrl, x0, metrics=chosen, **kw)
    assert tuple(sel.metrics) == ("settling_s", "final_norm")  # METRIC_NAMES order
    assert np.isfinite(full.metrics["settling_s"]).sum() >= 3  # settled runs among them
    for name in chosen:
        assert np.array_equal(sel.metrics[name], full.metrics[name]), name
    assert np.array_equal(sel.data, full.data, equal_nan=True)
    assert list(sel.metrics_frame().columns) == ["status", "message", "settling_s",
                                                 "final_norm"]
    parts = metric_parts(chosen)[0]
    feats = kernels.features_for(controller=ctrl)  # the law's constants, as simulate compiles
    assert not all(parts) and kernels.is_compiled(ASMCBF, FreeLink, parts, feats)
    assert (kernels.kernel(ASMCBF, FreeLink, parts, feats)
            is not kernels.kernel(ASMCBF, FreeLink, None, feats))
    src = kernels._source("nhstab.controllers.asmc_bf", False, FreeLink, parts)
    assert f"_WANT = {parts!r}" in src


def test_every_metric_selected_is_the_default_kernel():
    from nhstab import kernels
    from nhstab.metrics import ALL_PARTS, metric_parts, plugin_metrics

    every = (True,) * (len(ALL_PARTS) + len(plugin_metrics()))  # a flag per plug-in metric
    assert metric_parts(None) == (every, METRIC_NAMES)
    assert metric_parts(METRIC_NAMES) == (every, METRIC_NAMES)
    assert kernels._paths(ASMC, FreeLink, ALL_PARTS) == kernels._paths(ASMC, FreeLink)
    parts, names = metric_parts("iae")
    assert names == ("iae",) and sum(parts) == 2  # its part and t_end's


@pytest.mark.parametrize("selection,pattern", [
    (("settling_s", "nope"), r"metrics: unknown metric 'nope' \(known: settling_s, settled,"),
    ((), "metrics: the selection is empty"),
])
def test_a_bad_metric_selection_names_it(selection, pattern):
    with pytest.raises(ValueError, match=pattern):
        simulate(Model(FreeLink(), "thesis"), decay(), [1, -1, 0, 0, 0, 0], horizon=1.0, dt=H,
                 metrics=selection)
