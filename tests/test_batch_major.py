"""The batch-major loop (``run_chunk``) against the run-by-run loop (``run_batch``).

Both integrate the same closed loop with the same operations in the same order per run
(nhstab/kernel_loop.py), so every trajectory, metric, status and row count must be equal bit
for bit: on every built-in law x plant x fidelity (RK4) and every fixed-step method, and on a
batch whose runs stop at different steps (divergence, leaving the chart's domain) and mix
nominal and perturbed input channels across several chunks.
"""

from __future__ import annotations

import importlib

import numpy as np
import pytest
from cases import case, make_controller

import nhstab
from nhstab import kernels

sim = importlib.import_module("nhstab.simulate")  # the module (nhstab.simulate is the function)

_GAINS = dict(c=1.0, k=1.5, M=2.0)
_LAWS = {
    "asmc_bf": lambda: nhstab.ASMCBF(**_GAINS),
    "asmc": lambda: make_controller(case("asmc_fl_1")),
    "backstepping": lambda: make_controller(case("bs_ppr_1")),
    "linear": lambda: nhstab.LinearFeedback(K=((1.0, 2.0, 0, 0, 0, 0), (0, 0, 1.0, 2.0, 0, 0),
                                               (0, 0, 0, 0, 1.0, 2.0))),
    "sigma_process": lambda: nhstab.SigmaProcess(),
}
_PLANTS = {"free_link": nhstab.FreeLink, "ppr": nhstab.PPR}


def _both(monkeypatch, *args, **kw):
    out = {}
    for loop in ("run_chunk", "run_batch"):
        monkeypatch.setattr(kernels, "LOOP", loop)
        out[loop] = nhstab.simulate(*args, **kw)
    return out["run_chunk"], out["run_batch"]


def _assert_same(a, b):
    assert a.status == b.status
    assert np.array_equal(a.n_rows, b.n_rows)
    assert np.array_equal(a.t_end, b.t_end)
    assert np.array_equal(np.asarray(a.data), np.asarray(b.data), equal_nan=True)
    assert a.metrics.keys() == b.metrics.keys()
    for name in a.metrics:
        assert np.array_equal(a.metrics[name], b.metrics[name], equal_nan=True), name


def _ics(model, n, seed=0):
    rng = np.random.default_rng(seed)
    ic = rng.uniform(-0.5, 0.5, size=(n, 6))
    return model.initial_state(ic)


def test_runs_that_stop_and_mixed_input_channels_across_chunks(monkeypatch):
    """Chunks of 3 runs; runs diverge at different steps (a low divergence bound) and the
    input-channel errors switch on and off between runs (chunks are cut there)."""
    monkeypatch.setattr(sim, "CHUNK", 3)
    model = nhstab.Model(nhstab.FreeLink(), "thesis")
    x0 = _ics(model, 11)
    x0[4] *= 8.0
    x0[0] = 0.0  # at the origin: settles at once
    gain = np.ones((11, 3))
    gain[[2, 3, 7]] = (1.1, 0.9, 1.0)
    a, b = _both(monkeypatch, model, nhstab.ASMCBF(**_GAINS), x0, horizon=0.3, dt=1e-3,
                 disturbance=nhstab.THESIS_DISTURBANCE, divergence_bound=2.5, input_gain=gain,
                 output_dt=0.01)
    assert "diverged" in a.status and "ok" in a.status
    _assert_same(a, b)
    assert sim._chunks(gain, np.zeros((11, 3)), 3) == [(0, 2), (2, 4), (4, 7), (7, 8),
                                                        (8, 11)]


def test_runs_with_different_disturbances_in_one_chunk(monkeypatch):
    """A chunk whose runs have different disturbance terms (their number, channel, state,
    power, frequency): the terms the runs share take the uniform loops of
    ``disturbance_chunk``, the others its general ones; both equal ``run_batch`` bit for bit."""
    from nhstab.disturbances import Disturbance, Term

    monkeypatch.setattr(sim, "CHUNK", 5)
    model = nhstab.Model(nhstab.FreeLink(), "thesis")
    x0 = _ics(model, 7, seed=2)
    other = Disturbance(terms=(Term("d2", 0.3, "cos", 20.0, 0.4, "x1", 1),
                               Term("d1", 0.2, "sin", 7.0, 0.0, "x3", 2),
                               Term("d3", -0.1)))
    dists = [nhstab.THESIS_DISTURBANCE, other, Disturbance(), nhstab.THESIS_DISTURBANCE,
             other, nhstab.THESIS_DISTURBANCE, nhstab.THESIS_DISTURBANCE]
    a, b = _both(monkeypatch, model, nhstab.ASMCBF(**_GAINS), x0, horizon=0.2, dt=1e-3,
                 disturbance=dists, output_dt=0.01)
    _assert_same(a, b)


def _matrix():
    """Every law x plant x fidelity with RK4 (the fidelity is chosen inside a kernel), and
    every fixed-step method on one pair: a method is a kernel of its own (both loops compiled
    for each), so the full product would cost CI tens of minutes of compiling."""
    for law in _LAWS:
        for plant in _PLANTS:
            for fid in ("thesis", "chained", "physical"):
                yield pytest.param(law, plant, fid, "rk4", id=f"{law}-{plant}-{fid}-rk4",
                                   marks=pytest.mark.slow)
    for method in sim.FIXED_METHODS:
        if method != "rk4":
            yield pytest.param("asmc", "free_link", "physical", method,
                               id=f"asmc-free_link-physical-{method}", marks=pytest.mark.slow)


@pytest.mark.parametrize("law, plant, fid, method", list(_matrix()))
def test_every_law_plant_fidelity_and_method_runs_batch_major(monkeypatch, law, plant, fid,
                                                              method):
    monkeypatch.setattr(sim, "CHUNK", 4)
    model = nhstab.Model(_PLANTS[plant](), fid)
    x0 = _ics(model, 6, seed=1)
    a, b = _both(monkeypatch, model, _LAWS[law](), x0, horizon=0.2, dt=1e-3, method=method,
                 disturbance=nhstab.THESIS_DISTURBANCE, output_dt=0.01)
    _assert_same(a, b)


def test_a_law_s_constants_bound_in_its_kernels_change_no_number(monkeypatch):
    """A batch mixing switch kinds runs one kernel per kind (the kind and the basis pairs
    bound as constants: Controller.kernel_constants), cut into chunks where the kind changes;
    every number equals the kernel that reads them from the packed parameters at run time."""
    import dataclasses

    from nhstab.controllers.asmc_bf import ASMCBF
    from nhstab.controllers.base import Controller

    monkeypatch.setattr(sim, "CHUNK", 3)
    model = nhstab.Model(nhstab.FreeLink(), "thesis")
    x0 = _ics(model, 7, seed=3)
    base = nhstab.ASMCBF(**_GAINS)
    kinds = ("sign", "sign", "tanh", "tanh", "tanh", "sign", "sign")
    ctrls = [dataclasses.replace(base, switch=k) for k in kinds]
    assert ctrls[0].kernel_constants() == (("SWITCH_KIND", 0.0), ("PAIRS", (1, 1, 1)))
    kw = dict(horizon=0.2, dt=1e-3, disturbance=nhstab.THESIS_DISTURBANCE, output_dt=0.01)
    bound = nhstab.simulate(model, ctrls, x0, **kw)
    monkeypatch.setattr(Controller, "kernel_constants", lambda self: ())
    monkeypatch.setattr(ASMCBF, "kernel_constants", lambda self: ())
    _assert_same(bound, nhstab.simulate(model, ctrls, x0, **kw))
    group = np.array([0, 0, 1, 1, 1, 0, 0])
    assert sim._chunks(np.ones((7, 3)), np.zeros((7, 3)), 3, group) == [
        (0, 2), (2, 5), (5, 7)]
