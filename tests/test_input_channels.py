"""Input-channel uncertainty in the loop (issue 13; docs/simulator.md, "Input channels").

The inputs the loop applies (:func:`nhstab.uncertainty.input_channels`) are delivered as
``gain * command + bias`` per channel, then saturated, and under sampled control an actuator
delay of whole control periods holds them back. Checked here against independent references:
the law's plain-numpy ``reference`` with the gains applied, integrated by an RK4 written below
(a sign() law) and by ``scipy.integrate.solve_ivp`` (a smooth law, thesis and physical).
"""

from __future__ import annotations

import numpy as np
import pytest
from cases import case, make_controller, make_plant
from numpy.testing import assert_allclose, assert_array_equal
from scipy.integrate import solve_ivp

from nhstab import PPR, FreeLink, LinearFeedback, Model, SigmaProcess, simulate
from nhstab.uncertainty import input_channels

# --------------------------------------------------------------------------------------------
# independent references (technical notes §1-3), plain numpy
# --------------------------------------------------------------------------------------------


def delivered(u, gain, bias, n):
    """gain * u + bias on the first n channels; a law without w commands 0 on it (notes §1)."""
    u = np.array(u, dtype=float)
    if n == 3 and np.isnan(u[2]):
        u[2] = 0.0
    u[:n] = np.asarray(gain, float) * u[:n] + np.asarray(bias, float)
    return u


def thesis_loop(ctrl, gain, bias):
    """d(x, z)/dt of the thesis chained form (w applied, no disturbance; notes §1) under the
    law's reference evaluation with the input errors applied."""
    nz = ctrl.n_state

    def rhs(t, ya):
        x, z = ya[:6], ya[6:]
        u, dz, _ = ctrl.reference(t, x, z if nz else None)
        v1, v2, w = delivered(u, gain, bias, 3)
        return np.concatenate([[x[1], v1, x[3], v2, x[5], x[2] * v1 + w], dz])

    return rhs


def physical_loop(plant, ctrl, gain, bias):
    """d(q, q', z)/dt of the physical model (notes §2-3): the law at the chart of (q, q'), the
    input map to forces, the forces delivered with the input errors, the plant's dynamics."""
    nz = ctrl.n_state

    def rhs(t, ya):
        q, dq, z = ya[:3], ya[3:6], ya[6:]
        u, dz, _ = ctrl.reference(t, plant.to_chained(q, dq), z if nz else None)
        f = np.asarray(gain) * plant.forces(q, dq, u[:2]) + np.asarray(bias)
        return np.concatenate([dq, plant.accelerations(q, dq, f), dz])

    return rhs


def rk4(rhs, ya0, h, n):
    """Classic RK4 (each stage from the state plus h * c_s * the previous stage), states at
    every step."""
    ya = np.array(ya0, dtype=float)
    out = [ya.copy()]
    for k in range(n):
        t = k * h
        k1 = rhs(t, ya)
        k2 = rhs(t + 0.5 * h, ya + h * 0.5 * k1)
        k3 = rhs(t + 0.5 * h, ya + h * 0.5 * k2)
        k4 = rhs(t + h, ya + h * 1.0 * k3)
        ya = ya + h * (k1 / 6.0 + k2 / 3.0 + k3 / 3.0 + k4 / 6.0)
        out.append(ya.copy())
    return np.array(out)


def case_run(name, fidelity, **kw):
    c = case(name)
    m = Model(make_plant(c.plant), fidelity)
    x0 = m.initial_state(np.array(c.ic), "chart" if fidelity == "physical" else "positional")
    return m, make_controller(c), x0


# --------------------------------------------------------------------------------------------
# the channels
# --------------------------------------------------------------------------------------------
def test_the_input_channels_of_each_fidelity():
    assert input_channels("thesis") == ("v1", "v2", "w")
    assert input_channels("chained") == ("v1", "v2")
    assert input_channels("physical", FreeLink()) == FreeLink.force_names == ("f_x", "f_y")
    assert input_channels("physical", PPR) == PPR.force_names == ("F_x", "F_y")
    with pytest.raises(ValueError, match="fidelity must be one of"):
        input_channels("virtual")


# --------------------------------------------------------------------------------------------
# nominal values are the nominal run; an error changes it
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fidelity", ["thesis", "chained", "physical"])
@pytest.mark.parametrize("control", ["continuous", "sampled"])
def test_nominal_gain_and_bias_are_the_nominal_run_bitwise(fidelity, control):
    m, ctrl, x0 = case_run("asmc_fl_3", fidelity)
    kw = dict(horizon=1.0, dt=1e-3, output_dt=0.01, control=control,
              sample_period=0.01 if control == "sampled" else None)
    nominal = simulate(m, ctrl, x0, **kw)
    n = len(input_channels(fidelity, m.plant))
    explicit = simulate(m, ctrl, x0, input_gain=[1.0] * n, input_bias=0.0, input_delay=0, **kw)
    assert explicit.data.tobytes() == nominal.data.tobytes()
    for name, v in nominal.metrics.items():
        assert explicit.metrics[name].tobytes() == v.tobytes(), name
    for key, value in (("input_gain", [1.0] * (n - 1) + [1.05]), ("input_bias", 0.01)):
        off = simulate(m, ctrl, x0, **{key: value}, **kw)
        assert not np.array_equal(off.data, nominal.data, equal_nan=True), key


def test_gains_per_run_in_one_batch_equal_the_runs_one_by_one():
    m, ctrl, x0 = case_run("asmc_fl_1", "physical")
    gains = np.array([[1.0, 1.0], [0.8, 1.2], [1.1, 0.9]])
    kw = dict(horizon=1.0, dt=1e-3, output_dt=0.01)
    batch = simulate([m] * 3, ctrl, np.stack([x0] * 3), input_gain=gains, input_bias=[0.0, 0.1],
                     **kw)
    for b in range(3):
        one = simulate(m, ctrl, x0, input_gain=gains[b], input_bias=[0.0, 0.1], **kw)
        assert_array_equal(batch.data[b], one.data[0])


# --------------------------------------------------------------------------------------------
# against independent integrations
# --------------------------------------------------------------------------------------------
def test_a_sign_law_with_gain_errors_equals_the_reference_law_under_rk4():
    """ASMC (sign() in its reaching law) at thesis fidelity, every channel off: the kernel's
    RK4 equals the reference law with the gains applied under the RK4 above. Same tableau and
    the same arithmetic in the same order, so the two agree to round-off: atol 1e-12 on states
    of order 1 over 1 s (1000 steps; a sign() flip caused by a last-bit difference would show as
    an O(h) jump and fail this)."""
    m, ctrl, x0 = case_run("asmc_fl_1", "thesis")
    gain, bias = [0.85, 1.2, 0.9], [0.05, -0.03, 0.02]
    h, n = 1e-3, 1000
    res = simulate(m, ctrl, x0, horizon=n * h, dt=h, input_gain=gain, input_bias=bias)
    ref = rk4(thesis_loop(ctrl, gain, bias), np.concatenate([x0, ctrl.initial_state()]), h, n)
    assert_allclose(res.data[0, :, :6], ref[:, :6], rtol=0, atol=1e-12)
    nominal = simulate(m, ctrl, x0, horizon=n * h, dt=h)
    assert np.abs(nominal.data[0, -1, :6] - ref[-1, :6]).max() > 1e-3  # the errors matter
    # the recorded inputs are the delivered ones
    ch = list(res.channels)
    u_ref = [delivered(ctrl.reference(k * h, ref[k, :6], ref[k, 6:])[0], gain, bias, 3)
             for k in (0, 500, 1000)]
    assert_allclose(res.data[0, [0, 500, 1000]][:, [ch.index(c) for c in ("v1", "v2", "w")]],
                    u_ref, rtol=1e-12, atol=1e-12)


def _dop853(rhs, ya0, t):
    sol = solve_ivp(rhs, (t[0], t[-1]), ya0, method="DOP853", rtol=1e-10, atol=1e-12, t_eval=t)
    assert sol.success
    return sol.y.T


def test_a_smooth_law_with_gain_errors_equals_solve_ivp_at_thesis_fidelity():
    """Backstepping (bs_ppr_3) at thesis fidelity against DOP853 (rtol 1e-10) of the reference
    law with the gains applied: the kernel's RK4 at h = 1 ms has a global error of order
    h^4 ~ 1e-12 times the loop's fourth derivatives; 1e-7 leaves room for those and is far
    below the effect of the errors (> 1e-2)."""
    m, ctrl, x0 = case_run("bs_ppr_3", "thesis")
    gain, bias = [1.15, 0.9, 0.8], [-0.02, 0.04, 0.01]
    res = simulate(m, ctrl, x0, horizon=2.0, dt=1e-3, output_dt=0.01, input_gain=gain,
                   input_bias=bias)
    ref = _dop853(thesis_loop(ctrl, gain, bias), np.concatenate([x0, ctrl.initial_state()]),
                  res.t)
    assert_allclose(res.data[0, :, :6], ref[:, :6], rtol=0, atol=1e-7)
    nominal = simulate(m, ctrl, x0, horizon=2.0, dt=1e-3, output_dt=0.01)
    assert np.abs(nominal.data[0, :, :6] - ref[:, :6]).max() > 1e-2
    # the adaptive path applies the same errors
    adaptive = simulate(m, ctrl, x0, horizon=2.0, dt=1e-3, output_dt=0.01, method="dop853",
                        rtol=1e-10, atol=1e-12, input_gain=gain, input_bias=bias)
    assert_allclose(adaptive.data[0, :, :6], ref[:, :6], rtol=0, atol=1e-8)


@pytest.mark.parametrize("plant", [FreeLink(), PPR()], ids=["free_link", "ppr"])
def test_force_errors_at_physical_fidelity_equal_solve_ivp(plant):
    """Backstepping (bs_ppr_3's gains) at physical fidelity, the two forces off: the kernel's
    RK4 and its DOP853 path against DOP853 of the plant's public dynamics (to_chained, forces,
    accelerations) with the forces delivered as gain * f + bias. Tolerances as in the
    thesis-fidelity test."""
    ctrl = make_controller(case("bs_ppr_3"))
    m = Model(plant, "physical")
    x0 = m.initial_state([0.3, -0.2, 0.4, 0.1, 0.0, -0.2], "chart")
    gain, bias = [0.8, 1.25], [0.01, -0.02]
    kw = dict(horizon=2.0, dt=1e-3, output_dt=0.01, input_gain=gain, input_bias=bias)
    res = simulate(m, ctrl, x0, **kw)
    ref = _dop853(physical_loop(plant, ctrl, gain, bias),
                  np.concatenate([x0, ctrl.initial_state()]), res.t)
    ch = list(res.channels)
    q_cols = [ch.index(c) for c in plant.coord_names]
    assert_allclose(res.data[0, :, q_cols], ref[:, :6].T, rtol=0, atol=1e-7)
    adaptive = simulate(m, ctrl, x0, method="dop853", rtol=1e-10, atol=1e-12, **kw)
    assert_allclose(adaptive.data[0, :, q_cols], ref[:, :6].T, rtol=0, atol=1e-8)
    nominal = simulate(m, ctrl, x0, horizon=2.0, dt=1e-3, output_dt=0.01)
    assert np.abs(nominal.data[0, :, q_cols] - ref[:, :6].T).max() > 1e-3
    # the recorded forces are the delivered ones: gain * (input map of the recorded v) + bias
    q, dq = res.data[0, :, q_cols[:3]].T, res.data[0, :, q_cols[3:]].T
    v = res.data[0, :, [ch.index("v1"), ch.index("v2")]].T
    f = res.data[0, :, [ch.index(c) for c in plant.force_names]].T
    assert_allclose(f, np.asarray(gain) * plant.forces(q, dq, v) + bias, rtol=1e-12,
                    atol=1e-10)


# --------------------------------------------------------------------------------------------
# saturation, noise and delay compose with the errors
# --------------------------------------------------------------------------------------------
K = ((2.0, 1.5, 0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 2.0, 1.5, 0.0, 0.0),
     (0.0, 0.0, 0.0, 0.0, 1.0, 1.0))


def _inputs(res, names):
    ch = list(res.channels)
    return res.data[0, :, [ch.index(c) for c in names]].T


def test_saturation_limits_what_the_actuator_delivers_after_the_gain():
    """v_limit (thesis) and force_limit (physical) clip the delivered input: gain * command
    + bias, then the limit."""
    law = LinearFeedback(K=K)
    m = Model(FreeLink(), "thesis")
    x0 = m.initial_state([0.8, -0.6, 0.3, 0.2, 0.1, -0.4], "positional")
    gain, bias, lim = [2.0, 0.5, 1.5], [0.1, 0.0, -0.05], 0.6
    res = simulate(m, law, x0, horizon=1.0, dt=1e-3, output_dt=0.01, input_gain=gain,
                   input_bias=bias, v_limit=lim)
    u = _inputs(res, ("v1", "v2", "w"))
    cmd = np.array([law.reference(0.0, x)[0] for x in res.data[0, :, :6]])
    assert_allclose(u, np.clip(np.asarray(gain) * cmd + bias, -lim, lim), rtol=1e-13,
                    atol=1e-13)
    assert np.isclose(np.abs(u[:, 0]).max(), lim)  # the limit is reached

    plant = FreeLink()
    m = Model(plant, "physical")
    x0 = m.initial_state([0.3, -0.2, 0.4, 0.1, 0.0, -0.2], "chart")
    gain, bias, flim = [2.0, 0.7], [0.05, -0.05], 0.4
    res = simulate(m, SigmaProcess(), x0, horizon=1.0, dt=1e-3, output_dt=0.01,
                   input_gain=gain, input_bias=bias, force_limit=flim)
    ch = list(res.channels)
    q = res.data[0, :, [ch.index(c) for c in plant.coord_names[:3]]].T
    dq = res.data[0, :, [ch.index(c) for c in plant.coord_names[3:]]].T
    f = _inputs(res, plant.force_names)
    want = np.clip(np.asarray(gain) * plant.forces(q, dq, _inputs(res, ("v1", "v2"))) + bias,
                   -flim, flim)
    assert_allclose(f, want, rtol=1e-12, atol=1e-12)
    assert np.isclose(np.abs(f).max(), flim)


def test_measurement_noise_composes_with_the_errors():
    m, ctrl, x0 = case_run("asmc_fl_3", "thesis")
    kw = dict(horizon=1.0, dt=1e-3, output_dt=0.01, noise_std=0.01, noise_seed=7)
    noisy = simulate(m, ctrl, x0, **kw)
    assert_array_equal(simulate(m, ctrl, x0, input_gain=1.0, **kw).data, noisy.data)
    both = simulate(m, ctrl, x0, input_gain=1.1, **kw)
    gain_only = simulate(m, ctrl, x0, input_gain=1.1, horizon=1.0, dt=1e-3, output_dt=0.01)
    assert not np.array_equal(both.data, noisy.data)
    assert not np.array_equal(both.data, gain_only.data)


@pytest.mark.parametrize("fidelity", ["thesis", "physical"])
def test_a_delay_of_k_periods_delivers_the_command_held_k_periods_earlier(fidelity):
    """A stateless law (u = -K x) under sampled control (period 10 ms = one stored row): the
    input delivered during period n is the (gain-applied) command of sampling instant n - k,
    computed here from the state recorded at that instant; before the first command arrives
    the actuators deliver a zero command (their bias)."""
    law, k, gain = LinearFeedback(K=K), 3, [1.2, 0.9, 1.1]
    plant = FreeLink()
    m = Model(plant, fidelity)
    x0 = m.initial_state([0.8, -0.6, 0.3, 0.2, 0.1, -0.4],
                         "chart" if fidelity == "physical" else "positional")
    n = len(input_channels(fidelity, plant))
    gain, bias = gain[:n], [0.02] * n
    kw = dict(horizon=0.5, dt=1e-3, output_dt=0.01, control="sampled", sample_period=0.01,
              input_gain=gain, input_bias=bias)
    def delivered_and_wanted(res):
        """What the run delivered, and gain * (command at each recorded state) + bias."""
        if fidelity == "thesis":
            cmd = np.array([law.reference(0.0, xi)[0] for xi in res.data[0, :, :6]])
            return _inputs(res, ("v1", "v2", "w")), np.asarray(gain) * cmd + bias
        q = _inputs(res, plant.coord_names[:3])
        dq = _inputs(res, plant.coord_names[3:])
        # the controller's (v1, v2) are recorded as computed; the forces as delivered
        return (_inputs(res, plant.force_names),
                np.asarray(gain) * plant.forces(q, dq, _inputs(res, ("v1", "v2"))) + bias)

    res = simulate(m, law, x0, input_delay=k, **kw)
    assert res.settings["input_delay"] == k
    got, want = delivered_and_wanted(res)
    assert_allclose(got[k:], want[:-k], rtol=1e-13, atol=1e-13)
    assert_allclose(got[:k], np.broadcast_to(bias, (k, n)), rtol=0, atol=0)
    assert not np.allclose(got[k:], want[k:])  # it is a delay, not the current command
    got, want = delivered_and_wanted(simulate(m, law, x0, **kw))
    assert_allclose(got, want, rtol=1e-13, atol=1e-13)


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kw,match", [
    (dict(input_gain=[1.0, 1.0]), r"input_gain must be one number, 3 \(v1, v2, w at thesis"),
    (dict(input_bias=[[0.0] * 3] * 2), "one row of 3 per run of a batch of 1"),
    (dict(input_gain=float("nan")), "input_gain must be finite"),
    (dict(input_delay=-1), "input_delay must be a whole number of control periods >= 0"),
    (dict(input_delay=1.5), "input_delay must be a whole number"),
    (dict(input_delay=True), "input_delay must be a whole number"),
    (dict(input_delay=2), "input_delay = 2 needs control = 'sampled'"),
])
def test_bad_input_channel_arguments_are_refused(kw, match):
    m, ctrl, x0 = case_run("asmc_fl_3", "thesis")
    with pytest.raises(ValueError, match=match):
        simulate(m, ctrl, x0, horizon=0.01, dt=1e-3, **kw)
