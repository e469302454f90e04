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
from runner_util import PLAIN_BS
from scipy.integrate import solve_ivp

from nhstab import PPR, FreeLink, LinearFeedback, Model, SigmaProcess, simulate
from nhstab.store import Store
from nhstab.uncertainty import input_channels
from runner.app import run_cli
from runner.execute import run_and_store
from runner.experiment import experiment_id, normalize_experiment, prepare, run_kwargs
from runner.schema import ConfigError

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


def physical_loop(plant, ctrl, gain, bias, belief=None):
    """d(q, q', z)/dt of the physical model (notes §2-3): the law at the chart of (q, q'), the
    input map to forces (both of the ``belief``, default the plant itself), the forces
    delivered with the input errors, the plant's dynamics."""
    nz = ctrl.n_state
    believed = belief if belief is not None else plant

    def rhs(t, ya):
        q, dq, z = ya[:3], ya[3:6], ya[6:]
        u, dz, _ = ctrl.reference(t, believed.to_chained(q, dq), z if nz else None)
        f = np.asarray(gain) * believed.forces(q, dq, u[:2]) + np.asarray(bias)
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


@pytest.mark.parametrize("plant,belief", [(FreeLink(), FreeLink(m=1.2, I=0.08, d=0.55)),
                                          (PPR(), PPR(a1=2.6, a2=1.2, a3=0.035, a4=0.11))],
                         ids=["free_link", "ppr"])
def test_a_belief_works_on_the_adaptive_path_and_composes_with_force_errors(plant, belief):
    """Model.belief with an adaptive method: the DOP853 path and the kernel's RK4 against
    DOP853 of the loop whose controller measures through the belief's chart and commands
    through its input map while the plant integrates its true dynamics."""
    ctrl = make_controller(case("bs_ppr_3"))
    m = Model(plant, "physical", belief=belief)
    x0 = m.initial_state([0.3, -0.2, 0.4, 0.1, 0.0, -0.2], "chart")
    for gain, bias in (([1.0, 1.0], [0.0, 0.0]), ([0.9, 1.1], [0.02, 0.0])):
        kw = dict(horizon=2.0, dt=1e-3, output_dt=0.01, input_gain=gain, input_bias=bias)
        ref = _dop853(physical_loop(plant, ctrl, gain, bias, belief),
                      np.concatenate([x0, ctrl.initial_state()]),
                      simulate(m, ctrl, x0, **kw).t)
        q_cols = None
        for method, tol in (("dop853", 1e-8), ("rk4", 1e-7)):
            res = simulate(m, ctrl, x0, method=method, rtol=1e-10, atol=1e-12, **kw)
            assert res.status == ("ok",)
            q_cols = [list(res.channels).index(c) for c in plant.coord_names]
            assert_allclose(res.data[0, :, q_cols], ref[:, :6].T, rtol=0, atol=tol,
                            err_msg=method)
        truth = _dop853(physical_loop(plant, ctrl, gain, bias),
                        np.concatenate([x0, ctrl.initial_state()]), res.t)
        assert np.abs(res.data[0, :, q_cols] - truth[:, :6].T).max() > 1e-3  # belief matters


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
    # a law without w leaves w NaN ("applies 0", notes §1), also while the line fills
    no_w = LinearFeedback(K=K, use_w=False)
    res = simulate(m, no_w, x0, input_delay=k, **dict(kw, input_gain=None, input_bias=None))
    assert np.isnan(_inputs(res, ("w",))).all()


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


# --------------------------------------------------------------------------------------------
# the config keys sim.input_gain, sim.input_bias, sim.input_delay
# --------------------------------------------------------------------------------------------
def _exp(fidelity="thesis", **sim):
    return dict(PLAIN_BS, fidelity=fidelity, sim=dict(PLAIN_BS["sim"], **sim))


def test_the_input_keys_are_part_of_the_run_identity():
    nominal = experiment_id(_exp())
    # an explicit nominal value is the same experiment, hence the same run
    assert experiment_id(_exp(input_gain=1.0, input_bias=[0, 0, 0])) == nominal
    assert experiment_id(_exp(input_gain=[1, 1, 1], input_bias=None)) == nominal
    ids = {experiment_id(e) for e in (_exp(input_gain=1.1), _exp(input_gain=[1, 1, 0.9]),
                                      _exp(input_bias=0.01),
                                      _exp(control="sampled", sample_period=0.01,
                                           input_delay=1))}
    assert len(ids) == 4 and nominal not in ids
    sim = normalize_experiment(_exp("physical", input_gain=0.9))["sim"]
    assert sim["input_gain"] == [0.9, 0.9] and sim["input_bias"] == [0.0, 0.0]
    assert sim["input_delay"] == 0


@pytest.mark.parametrize("fidelity,sim,match", [
    ("thesis", dict(input_gain=[1.0, 1.1]),
     r"sim\.input_gain = \[1\.0, 1\.1\]: expected null, one number or a list of 3 numbers, one"
     r" per input channel \(v1, v2, w\)"),
    ("chained", dict(input_bias=[0, 0, 0]), r"sim\.input_bias = \[0, 0, 0\]: .* list of 2"
     r" numbers, one per input channel \(v1, v2\)"),
    ("physical", dict(input_gain="high"), r"sim\.input_gain = 'high': .*\(F_x, F_y\)"),
    ("thesis", dict(input_gain=float("inf")), r"sim\.input_gain = \[inf, inf, inf\]: every"
     " entry must be finite"),
    ("thesis", dict(input_delay=-2), r"sim\.input_delay = -2: must be a whole number of"
     " control periods >= 0"),
    ("thesis", dict(input_delay=1), r"sim\.input_delay = 1: needs sim\.control = sampled"),
])
def test_bad_input_keys_name_the_key_and_the_value(fidelity, sim, match):
    with pytest.raises(ConfigError, match=match):
        prepare(_exp(fidelity, **sim))


def test_runs_differing_in_gains_share_a_batch_and_are_selected_by_gain(tmp_path):
    exps = [_exp(input_gain=g) for g in (0.9, [1.1, 1.0, 1.0], None)]
    prepared = [prepare(e) for e in exps]
    assert len({p.batch_key for p in prepared}) == 1
    assert run_kwargs(prepared)["input_gain"] == [[0.9] * 3, [1.1, 1.0, 1.0], [1.0] * 3]
    run_and_store(tmp_path, exps)
    store = Store(tmp_path)
    runs = store.query("SELECT run_id, sim_input_gain, sim_input_gain_v1, sim_input_gain_w,"
                       " sim_input_bias_v2, sim_input_delay, final_norm FROM runs"
                       " ORDER BY sim_input_gain_v1")
    assert list(runs["sim_input_gain_v1"]) == [0.9, 1.0, 1.1]
    assert list(runs["sim_input_gain_w"]) == [0.9, 1.0, 1.0]
    assert list(runs["sim_input_bias_v2"]) == [0.0] * 3 and list(runs["sim_input_delay"]) == [0] * 3
    assert runs["sim_input_gain"].iloc[0] == "[0.9, 0.9, 0.9]"
    picked = store.query("SELECT run_id FROM runs WHERE sim_input_gain_v1 > 1")
    assert list(picked["run_id"]) == [prepared[1].run_id]
    # each stored run is the run simulated on its own with its gains
    for p in prepared:
        one = simulate(p.model, p.controller, p.x0, input_gain=list(p.input_gain),
                       **p.sim_kwargs)
        stored = runs.set_index("run_id").loc[p.run_id, "final_norm"]
        assert stored == pytest.approx(float(one.metrics["final_norm"][0]), rel=0, abs=0)


@pytest.mark.parametrize("override,match", [
    ("sim.input_gain=[1.0,2.0]", "sim.input_gain = [1.0, 2.0]: expected null, one number or a"
     " list of 3 numbers"),
    ("sim.input_delay=3", "sim.input_delay = 3: needs sim.control = sampled"),
])
def test_bad_input_keys_through_nhstab_run_give_one_line_and_exit_2(tmp_path, capsys, override,
                                                                   match):

    args = ["case=asmc_fl_1", "fidelity=thesis", "sim.horizon=0.1", override,
            f"store.root={tmp_path / 'res'}", f"hydra.run.dir={tmp_path / 'out'}"]
    assert run_cli(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "res").exists()


def test_gains_through_nhstab_run_are_stored_with_the_run(tmp_path, capsys):
    args = ["case=asmc_fl_1", "fidelity=physical", "sim.horizon=0.1",
            "sim.input_gain=[0.8,1.2]", "sim.input_bias=0.05", f"store.root={tmp_path / 'res'}",
            f"hydra.run.dir={tmp_path / 'out'}"]
    assert run_cli(args) == 0, capsys.readouterr().err
    runs = Store(tmp_path / "res").load_runs()
    assert list(runs["sim_input_gain_f_x"]) == [0.8] and list(runs["sim_input_gain_f_y"]) == [1.2]
    assert list(runs["sim_input_bias_f_y"]) == [0.05] and list(runs["status"]) == ["ok"]


def test_the_force_channels_of_both_plants_share_one_column(tmp_path):
    """SQL names are case-insensitive: the PPR's F_x and the free link's f_x must be one
    column with one spelling, whichever run is read first."""
    ppr = _exp("physical", input_gain=[0.9, 1.1])
    link = dict(ppr, plant={"_target_": "nhstab.FreeLink"},
                controller={"_target_": "nhstab.ASMC", "k1": 1, "k2": 2, "k3": 1, "k4": 1,
                            "k5": 1})
    for first, second in ((ppr, link), (link, ppr)):
        root = tmp_path / str(len(list(tmp_path.iterdir())))
        run_and_store(root, [first])
        run_and_store(root, [second])
        runs = Store(root).load_runs()
        cols = [c for c in runs.columns if c.startswith("sim_input_gain_")]
        assert cols == ["sim_input_gain_f_x", "sim_input_gain_f_y"]
        assert sorted(runs["plant"]) == ["free_link", "ppr"]
        assert list(runs["sim_input_gain_f_y"]) == [1.1, 1.1]


def test_a_sweep_over_gains_dedupes_the_nominal_spellings(tmp_path, capsys):
    args = ["-m", "case=asmc_fl_1", "fidelity=thesis", "sim.horizon=0.1",
            "sim.input_gain=null,1.0,[1,1,1],0.9", f"store.root={tmp_path / 'res'}",
            f"hydra.sweep.dir={tmp_path / 'mr'}", "--dry-run"]
    assert run_cli(args) == 0
    assert "4 job(s), 2 distinct run(s)" in capsys.readouterr().out


@pytest.mark.slow
def test_the_console_script_refuses_a_bad_gain_in_one_line(tmp_path):
    from runner_util import NHSTAB_RUN, run

    res = run([*NHSTAB_RUN, "case=bs_ppr_1", "fidelity=chained", "sim.input_gain=[1,1,1]",
               f"store.root={tmp_path / 'res'}", f"hydra.run.dir={tmp_path / 'out'}"], tmp_path)
    assert res.returncode == 2
    assert res.stderr.strip() == ("nhstab-run: error: sim.input_gain = [1, 1, 1]: expected"
                                  " null, one number or a list of 2 numbers, one per input"
                                  " channel (v1, v2).")
    assert not (tmp_path / "res").exists()
