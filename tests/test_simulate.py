"""The simulator (technical notes §7): methods, control modes, decimation, termination, result."""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest
from cases import case, make_controller
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from nhstab import (
    ASMC,
    PPR,
    Backstepping,
    FreeLink,
    LinearFeedback,
    Model,
    SigmaProcess,
    simulate,
)
from nhstab.metrics import METRIC_NAMES

BS = make_controller(case("bs_ppr_1"))
IC = [0.5, 0.3, 0.6, 0.0, 1.2, -0.25]  # thesis notation, inside every chart's domain


def linear(rows: dict[str, dict[int, float]], use_w: bool = True) -> LinearFeedback:
    """u = -K x with K given sparsely: rows {"v1": {state index: gain}, ...}."""
    K = np.zeros((3, 6))
    for r, name in enumerate(("v1", "v2", "w")):
        for i, g in rows.get(name, {}).items():
            K[r, i] = g
    return LinearFeedback(K=K, use_w=use_w)


def _final_errors(model, method, hs, ref, x0, horizon=2.0):
    errs = []
    for h in hs:
        r = simulate(model, BS, x0, horizon=horizon, dt=h, method=method, output_dt=horizon)
        errs.append(np.max(np.abs(r.data[0, -1, :6] - ref)))
    return np.array(errs)


# --------------------------------------------------------------------------------------------
# Integration methods
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("plant,fidelity", [(FreeLink(), "physical"), (PPR(), "chained"),
                                            (FreeLink(), "thesis")])
def test_measured_convergence_orders(plant, fidelity):
    """Slope of log(final error) vs log(h): RK4 4 ± 0.3, Heun 2 ± 0.3, Euler 1 ± 0.3.

    Smooth closed loop: backstepping (bs_ppr_1 gains), 2 s; reference RK4 at h = 0.02/64.
    """
    m = Model(plant, fidelity)
    x0 = m.initial_state(IC, "chart")
    ref = simulate(m, BS, x0, horizon=2.0, dt=0.02 / 64, output_dt=2.0).data[0, -1, :6]
    hs = np.array([0.02, 0.01, 0.005, 0.0025])
    for method, order in (("rk4", 4), ("heun", 2), ("euler", 1)):
        errs = _final_errors(m, method, hs, ref, x0)
        slope = np.polyfit(np.log(hs), np.log(errs), 1)[0]
        assert abs(slope - order) < 0.3, (method, slope, errs)


@pytest.mark.parametrize("plant,fidelity", [(FreeLink(), "physical"), (PPR(), "physical"),
                                            (PPR(), "chained")])
def test_fixed_step_agrees_with_adaptive(plant, fidelity):
    """RK4 at h = 1 ms vs solve_ivp RK45 (rtol 1e-10, atol 1e-12): max |dx| < 1e-8 over 5 s."""
    m = Model(plant, fidelity)
    x0 = m.initial_state(IC, "chart")
    kw = dict(horizon=5.0, output_dt=0.05)
    fixed = simulate(m, BS, x0, dt=1e-3, **kw)
    adapt = simulate(m, BS, x0, dt=1e-3, method="rk45", rtol=1e-10, atol=1e-12, **kw)
    assert fixed.status == adapt.status == ("ok",)
    assert_array_equal(fixed.t, adapt.t)
    assert fixed.channels == adapt.channels
    assert_allclose(adapt.data[0], fixed.data[0], rtol=0, atol=1e-8 * (1 + np.abs(
        fixed.data[0]).max()))


def test_adaptive_metrics_on_a_fine_grid_match_the_kernel():
    """The adaptive path's metrics (on its output grid = every step) match the fixed-step ones."""
    m = Model(FreeLink(), "physical")
    x0 = m.initial_state(IC, "chart")
    fixed = simulate(m, BS, x0, horizon=10.0, dt=1e-3)
    adapt = simulate(m, BS, x0, horizon=10.0, dt=1e-3, method="rk45", rtol=1e-10, atol=1e-12)
    for name in METRIC_NAMES:
        a, b = fixed.metrics[name][0], adapt.metrics[name][0]
        if math.isnan(a):
            assert math.isnan(b), name
        elif math.isinf(a):
            assert b == a, name
        elif name.startswith(("settling", "surface_settling")):
            assert abs(a - b) <= 1e-3 + 1e-12, name  # at most one step apart
        else:
            assert b == pytest.approx(a, rel=1e-6, abs=1e-9), name


# --------------------------------------------------------------------------------------------
# Continuous and sampled control
# --------------------------------------------------------------------------------------------
def test_sampled_at_dt_equals_continuous_for_euler_only():
    """Euler has one stage: holding over dt changes nothing. RK4 holds over its inner stages."""
    m = Model(FreeLink(), "physical")
    x0 = m.initial_state(IC, "chart")
    kw = dict(horizon=3.0, dt=1e-3)
    for method in ("euler", "rk4"):
        cont = simulate(m, BS, x0, method=method, **kw)
        samp = simulate(m, BS, x0, method=method, control="sampled", sample_period=1e-3, **kw)
        if method == "euler":
            assert_array_equal(samp.data, cont.data)
            for name in METRIC_NAMES:
                assert_array_equal(samp.metrics[name], cont.metrics[name])
        else:
            diff = np.max(np.abs(samp.data[0, :, :6] - cont.data[0, :, :6]))
            # the hold is visible (a first-order effect of T_s), but small at T_s = 1 ms
            assert 1e-6 < diff < 1e-2, diff


def test_zero_order_hold_is_visible():
    """With T_s = 10 dt the inputs are constant over each period and the estimate ramps."""
    m = Model(PPR(), "thesis")
    x0 = m.initial_state(case("bs_ppr_1").ic)
    r = simulate(m, BS, x0, horizon=2.0, dt=1e-3, control="sampled", sample_period=1e-2)
    assert r.settings["sample_period"] == pytest.approx(1e-2)
    for name in ("v1", "v2", "w"):
        u = r.channel(name)[:2000].reshape(200, 10)
        assert_array_equal(u, np.repeat(u[:, :1], 10, axis=1))  # held within a period
        assert np.all(np.diff(u[:, 0]) != 0)  # and updated at every sampling instant
    # the controller's own state advances with its derivative held, i.e. a forward-Euler
    # estimator update w_hat[k+1] = w_hat[k] + T_s (-e6[k] - k7 w_hat[k]) (notes §4 "B1");
    # the recorded internals are those of the last sampling instant
    w_hat = r.channel("w_hat")[:2001:10]
    e6 = r.channel("e6")[:2001:10]
    assert_array_equal(r.channel("w_hat")[:2000].reshape(200, 10),
                       np.repeat(w_hat[:200, None], 10, axis=1))
    assert_allclose(np.diff(w_hat), 1e-2 * (-e6[:-1] - BS.k7 * w_hat[:-1]), rtol=1e-12,
                    atol=1e-15)


def test_sampled_needs_a_multiple_of_dt():
    m = Model(PPR(), "thesis")
    with pytest.raises(ValueError, match="control = 'sampled' needs sample_period"):
        simulate(m, BS, np.ones(6), horizon=1, dt=1e-3, control="sampled")
    with pytest.raises(ValueError, match="sample_period = 0.0015 must be a whole multiple"):
        simulate(m, BS, np.ones(6), horizon=1, dt=1e-3, control="sampled", sample_period=1.5e-3)


# --------------------------------------------------------------------------------------------
# Decimation and metrics-only runs
# --------------------------------------------------------------------------------------------
def test_decimation_keeps_every_nth_row_and_the_last():
    m = Model(PPR(), "chained")
    x0 = m.initial_state(IC)
    full = simulate(m, BS, x0, horizon=1.05, dt=1e-2)
    dec = simulate(m, BS, x0, horizon=1.05, dt=1e-2, output_dt=0.1)
    assert len(full.t) == 106
    assert_allclose(dec.t, np.r_[np.arange(11) * 0.1, 1.05], rtol=0, atol=1e-12)
    assert_array_equal(dec.data[0], full.data[0][np.r_[np.arange(0, 101, 10), 105]])
    for name in METRIC_NAMES:
        assert_array_equal(dec.metrics[name], full.metrics[name])


def test_metrics_do_not_depend_on_storage():
    """store_trajectory=False keeps no rows and gives bit-identical metrics (notes §6)."""
    m = Model(FreeLink(), "physical")
    x0 = m.initial_state(IC, "chart")
    a = simulate(m, BS, x0, horizon=5.0, dt=1e-3)
    b = simulate(m, BS, x0, horizon=5.0, dt=1e-3, output_dt=0.5)
    c = simulate(m, BS, x0, horizon=5.0, dt=1e-3, store_trajectory=False)
    assert c.data.shape[1] == 0 and c.n_rows.tolist() == [0] and len(c.t) == 0
    assert c.to_frame(0).empty
    for name in METRIC_NAMES:
        assert_array_equal(b.metrics[name], a.metrics[name])
        assert_array_equal(c.metrics[name], a.metrics[name])


def test_output_grid_is_independent_of_the_step():
    m = Model(PPR(), "physical")
    x0 = m.initial_state(IC, "chart")
    a = simulate(m, BS, x0, horizon=3.0, dt=1e-3, output_dt=0.01)
    b = simulate(m, BS, x0, horizon=3.0, dt=2.5e-4, output_dt=0.01)
    assert len(a.t) == len(b.t) == 301
    assert_allclose(a.t, b.t, rtol=0, atol=1e-12)
    assert_allclose(a.data[0, :, :6], b.data[0, :, :6], rtol=0, atol=1e-9)


# --------------------------------------------------------------------------------------------
# Termination
# --------------------------------------------------------------------------------------------
def _same_prefix(batch, single, b):
    n = batch.n_rows[b]
    assert n == single.n_rows[0]
    assert_array_equal(batch.data[b, :n], single.data[0, :n])
    assert np.all(np.isnan(batch.data[b, n:]))


@pytest.mark.parametrize("gain", [-2.0, -1e200])
def test_diverging_run_stops_and_the_batch_continues(gain):
    """A run over the bound (-2: exponential growth) or non-finite (-1e200) stops as diverged."""
    m = Model(FreeLink(), "thesis")
    ctrls = [linear({"v1": {0: gain, 1: 0.0}}), linear({"v1": {0: 1.0, 1: 2.0}})]
    x0 = np.array([[1.0, 0, 0, 0, 0, 0]] * 2)
    r = simulate(m, ctrls, x0, horizon=20.0, dt=1e-2, divergence_bound=1e6)
    assert r.status == ("diverged", "ok")
    assert "diverged" not in r.message[1] and "at t =" in r.message[0]
    assert r.n_rows[0] < len(r.t) == r.n_rows[1]
    assert r.t_end[0] < 20.0 and r.t_end[1] == pytest.approx(20.0)
    last = r.data[0, r.n_rows[0] - 1, :6]
    assert np.all(np.isfinite(last)) and np.max(np.abs(last)) <= 1e6
    assert r.metrics["settled"][0] == 0.0 and math.isinf(r.metrics["settling_s"][0])
    assert r.metrics["settled"][1] == 1.0
    for b in range(2):
        _same_prefix(r, simulate(m, ctrls[b], x0[b], horizon=20.0, dt=1e-2), b)


@pytest.mark.parametrize("margin_deg", [1.0, 10.0])
def test_leaving_the_domain_stops_the_run(margin_deg):
    """Physical: a run driven to the chart edge stops as left_domain; its neighbour finishes."""
    plant = FreeLink(domain_margin=math.radians(margin_deg))
    m = Model(plant, "physical")
    push = linear({"v2": {2: -4.0, 3: -1.0}})  # x3'' = 4 x3 + x4: x3 grows
    x0 = m.initial_state([[0, 0, 0.1, 0, 0, 0], [0, 0, 0.1, 0, 0, 0]], "chart")
    ctrls = [push, linear({"v1": {0: 1.0, 1: 2.0}, "v2": {2: 1.0, 3: 2.0}})]
    r = simulate(m, ctrls, x0, horizon=10.0, dt=1e-3)
    assert r.status == ("left_domain", "ok")
    theta = r.channel("theta", 0)
    edge = math.pi / 2 - plant.domain_margin
    assert np.max(np.abs(theta)) < edge
    assert np.max(np.abs(theta)) > edge - 0.05  # it really got there
    assert r.metrics["max_abs_theta_deg"][0] < math.degrees(edge)
    assert r.metrics["settled"][0] == 0.0
    for b in range(2):
        _same_prefix(r, simulate(m, ctrls[b], x0[b], horizon=10.0, dt=1e-3), b)


def test_adaptive_path_terminates_too():
    plant = FreeLink()
    m = Model(plant, "physical")
    push = linear({"v2": {2: -4.0, 3: -1.0}})
    x0 = m.initial_state([0, 0, 0.1, 0, 0, 0], "chart")
    r = simulate(m, push, x0, horizon=10.0, dt=1e-3, method="rk45", output_dt=0.01)
    assert r.status == ("left_domain",)
    assert r.t[r.n_rows[0] - 1] < r.t_end[0] < r.t[r.n_rows[0] - 1] + 0.01  # the event time
    fixed = simulate(m, push, x0, horizon=10.0, dt=1e-3)
    assert r.t_end[0] == pytest.approx(fixed.t_end[0], abs=2e-3)
    assert f"at t = {r.t_end[0]:.4g} s" in r.message[0]
    mt = Model(plant, "thesis")
    r = simulate(mt, linear({"v1": {0: -2.0}}), [1.0, 0, 0, 0, 0, 0], horizon=20.0, dt=1e-2,
                 method="rk45")
    assert r.status == ("diverged",)


# --------------------------------------------------------------------------------------------
# Batch equals per-run
# --------------------------------------------------------------------------------------------
gain_st = st.floats(0.3, 3.0, allow_nan=False)
ic_st = st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=6, max_size=6)


@settings(max_examples=8, deadline=None)
@given(gains=st.lists(st.lists(gain_st, min_size=7, max_size=7), min_size=3, max_size=3),
       ics=st.lists(ic_st, min_size=3, max_size=3),
       fidelity=st.sampled_from(["thesis", "chained", "physical"]))
def test_batch_equals_per_run(gains, ics, fidelity):
    """A batch of different gains and ICs gives bit-identical trajectories and metrics."""
    ctrls = [Backstepping(**{f"k{i + 1}": g for i, g in enumerate(gs)}) for gs in gains]
    plants = [FreeLink(), FreeLink(m=2.0), FreeLink(d=0.3)]
    models = [Model(p, fidelity) for p in plants]
    x0 = np.stack([mod.initial_state(np.array(ic) * [1, 1, 0.5, 1, 1, 0.5], "chart")
                   for mod, ic in zip(models, ics, strict=True)])
    batch = simulate(models, ctrls, x0, horizon=2.0, dt=1e-2)
    for b in range(3):
        one = simulate(models[b], ctrls[b], x0[b], horizon=2.0, dt=1e-2)
        assert batch.status[b] == one.status[0]
        _same_prefix(batch, one, b)
        for name in METRIC_NAMES:
            assert_array_equal(batch.metrics[name][b], one.metrics[name][0])


# --------------------------------------------------------------------------------------------
# The result object
# --------------------------------------------------------------------------------------------
BASE = ["t", "x1", "x2", "x3", "x4", "x5", "x6", "v1", "v2", "w", "d1", "d2", "d3"]


@pytest.mark.parametrize(
    "plant,fidelity,ctrl,extra",
    [
        (PPR(), "thesis", BS, ["w_hat", "e2", "e4", "e6"]),
        (FreeLink(), "chained", ASMC(k1=1, k2=1, k3=1, k4=1, k5=1), ["s1", "s2", "w_hat"]),
        (FreeLink(), "physical", ASMC(k1=1, k2=1, k3=1, k4=1, k5=1),
         ["s1", "s2", "w_hat", "x", "y", "theta", "dx", "dy", "dtheta", "f_x", "f_y"]),
        (PPR(), "physical", SigmaProcess(),
         ["phase", "zeta", "zeta_dot", "s", "q1", "q2", "q3", "dq1", "dq2", "dq3", "F_x",
          "F_y"]),
    ],
)
def test_to_frame_schema(plant, fidelity, ctrl, extra):
    m = Model(plant, fidelity)
    x0 = m.initial_state([[0.5, 0.3, 0.4, 0, 0.2, 0]] * 2, "chart")
    r = simulate(m, ctrl, x0, horizon=1.0, dt=1e-2, output_dt=0.1)
    df = r.to_frame(0)
    assert list(df.columns) == BASE + extra
    assert len(df) == 11 and all(str(t) == "float64" for t in df.dtypes)
    assert_allclose(df["t"], np.arange(11) * 0.1, atol=1e-12)
    both = r.to_frame()
    assert list(both.columns) == ["run"] + BASE + extra
    assert both["run"].tolist() == [0] * 11 + [1] * 11
    df.iloc[0, 1] = 123.0  # the frame is the caller's copy
    assert r.data[0, 0, 0] != 123.0
    if fidelity == "physical":
        q = df[list(plant.coord_names[:3])].to_numpy()
        dq = df[list(plant.coord_names[3:])].to_numpy()
        x = df[["x1", "x2", "x3", "x4", "x5", "x6"]].to_numpy()
        assert_allclose(plant.to_chained(q, dq)[1:], x[1:], rtol=1e-12, atol=1e-12)
        f = plant.forces(q, dq, df[["v1", "v2"]].to_numpy())
        assert_allclose(df[list(plant.force_names)].to_numpy(), f, rtol=1e-12, atol=1e-9)
    if not ctrl.has_w:
        assert df["w"].isna().all()
    assert (df[["d1", "d2", "d3"]] == 0).all().all()


def test_result_is_immutable():
    m = Model(PPR(), "thesis")
    r = simulate(m, BS, m.initial_state(case("bs_ppr_1").ic), horizon=1.0, dt=1e-2)
    for arr in (r.t, r.data, r.n_rows, r.t_end, r.metrics["iae"]):
        assert not arr.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            arr[..., 0] = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.status = ("diverged",)
    with pytest.raises(TypeError):
        r.metrics["iae"] = np.zeros(1)
    with pytest.raises(TypeError):
        r.settings["dt"] = 1.0
    assert set(r.metrics) == set(METRIC_NAMES)
    back = pickle.loads(pickle.dumps(r))  # e.g. returned from a launcher's worker process
    assert_array_equal(back.data, r.data) and back.status == r.status
    assert not back.data.flags.writeable and not back.metrics["iae"].flags.writeable
    with pytest.raises(TypeError):
        back.metrics["iae"] = np.zeros(1)
    assert r.metrics_frame()["settled"].dtype == bool
    assert r.channel("x1").shape == (101,)


# --------------------------------------------------------------------------------------------
# Bad arguments
# --------------------------------------------------------------------------------------------
M = Model(PPR(), "thesis")
X0 = np.ones(6)


@pytest.mark.parametrize(
    "kwargs,pattern",
    [
        (dict(horizon=0.0), "horizon must be a finite number > 0, got 0.0"),
        (dict(horizon=float("nan")), "horizon must be a finite number > 0, got nan"),
        (dict(horizon=1.0005), "horizon = 1.0005 must be a whole multiple of dt"),
        (dict(dt=-1e-3), r"dt must be a finite number > 0, got -0.001"),
        (dict(output_dt=1.5e-3), "output_dt = 0.0015 must be a whole multiple of dt"),
        (dict(method="rk5"), "method must be one of .*got 'rk5'"),
        (dict(control="digital"), "control must be one of .*got 'digital'"),
        (dict(eps_rel=0.0), "eps_rel must be a finite number > 0, got 0.0"),
        (dict(eps_abs=-1.0), "eps_abs must be a finite number > 0, got -1.0"),
        (dict(divergence_bound=float("inf")), "divergence_bound must be a finite number > 0"),
        (dict(v_limit=0.0), r"v_limit must be > 0 \(or null for no limit\), got 0.0"),
        (dict(v_limit=[1.0, -1.0, 1.0]), r"v_limit must be > 0"),
        (dict(force_limit=float("nan")), r"force_limit must be > 0"),
        (dict(noise_std=-0.1), r"noise_std must be >= 0, got -0.1"),
        (dict(x0=np.ones(5)), r"x0 must have shape \(batch, 6\), got \(1, 5\)"),
        (dict(x0=[np.nan] * 6), "x0 must be finite"),
        (dict(model="thesis"), "model must be a nhstab.Model, got 'thesis'"),
        (dict(controller="backstepping"), "controller must be a nhstab Controller"),
        (dict(x0=np.ones((2, 6)), controller=[BS] * 3), "controller: got 3 entries for a batch"),
        (dict(x0=np.ones((2, 6)), model=[M, Model(PPR(), "chained")]),
         "a batch must share one fidelity and one plant class"),
        (dict(x0=np.ones((2, 6)), model=[M, Model(FreeLink(), "thesis")]),
         "a batch must share one fidelity and one plant class"),
        (dict(x0=np.ones((2, 6)), controller=[BS, SigmaProcess()]),
         "a batch must share one controller class"),
        (dict(method="rk45", control="sampled", sample_period=1e-3),
         "method 'rk45' \\(adaptive\\) needs continuous control"),
        (dict(method="rk45", controller=SigmaProcess()), "a law without discrete state"),
        (dict(method="rk45", noise_std=0.1), "no measurement noise"),
    ],
)
def test_bad_arguments_raise_naming_the_argument(kwargs, pattern):
    args = dict(model=M, controller=BS, x0=X0, horizon=1.0, dt=1e-3)
    args.update(kwargs)
    model, controller, x0 = args.pop("model"), args.pop("controller"), args.pop("x0")
    with pytest.raises(ValueError, match=pattern):
        simulate(model, controller, x0, **args)


# --------------------------------------------------------------------------------------------
# Physical fidelity under a digital controller
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("plant", [FreeLink(), PPR()], ids=["free_link", "ppr"])
def test_sampled_control_holds_the_forces_at_physical_fidelity(plant):
    """The input map belongs to the controller: under sampled control its forces are the held
    command (constant over each period), computed from the state at the sampling instant."""
    m = Model(plant, "physical")
    x0 = m.initial_state(IC)
    r = simulate(m, BS, x0, horizon=1.0, dt=1e-3, control="sampled", sample_period=1e-2)
    q = np.stack([r.channel(n) for n in plant.coord_names[:3]], -1)
    dq = np.stack([r.channel(n) for n in plant.coord_names[3:]], -1)
    v = np.stack([r.channel("v1"), r.channel("v2")], -1)
    for name in plant.force_names:
        f = r.channel(name)[:1000].reshape(100, 10)
        assert_array_equal(f, np.repeat(f[:, :1], 10, axis=1))
    f = np.stack([r.channel(n) for n in plant.force_names], -1)
    instants = np.arange(0, 1001, 10)
    assert_allclose(f[instants], plant.forces(q[instants], dq[instants], v[instants]),
                    rtol=1e-12, atol=1e-12)
