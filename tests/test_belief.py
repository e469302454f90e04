"""The controller's belief of the plant (issue 13, ``nhstab.Model.belief``, nhstab/kernel_loop.py
"pc"/"pd"): the controller measures through its own chart and converts (v1, v2) to forces with
its own input map; the plant integrates its true parameters."""

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from nhstab import PPR, FreeLink, Model, SigmaProcess, simulate

IC = [0.3, -0.2, 0.4, 0.1, 0.0, -0.2]  # thesis notation [x, y, theta, x', y', theta']
LAW = SigmaProcess()


def run(plant, belief=None, **kw):
    m = Model(plant, "physical", belief=belief)
    return simulate(m, LAW, m.initial_state(IC, "chart"), horizon=3.0, dt=1e-3,
                    output_dt=0.01, **kw)


@pytest.mark.parametrize("plant", [FreeLink(), PPR()], ids=["free_link", "ppr"])
def test_a_belief_equal_to_the_plant_is_the_nominal_run_bitwise(plant):
    nominal = run(plant)
    same = run(plant, belief=type(plant)())
    assert_array_equal(same.data, nominal.data)
    for name, v in nominal.metrics.items():
        assert_array_equal(same.metrics[name], v, err_msg=name)


@pytest.mark.parametrize("plant,belief", [(FreeLink(), FreeLink(m=1.2, I=0.08, d=0.55)),
                                          (PPR(), PPR(a1=2.6, a2=1.2, a3=0.035, a4=0.11))],
                         ids=["free_link", "ppr"])
def test_the_controller_acts_through_its_belief_and_the_plant_through_its_truth(plant, belief):
    nominal, wrong = run(plant), run(plant, belief=belief)
    assert not np.array_equal(wrong.data, nominal.data)
    ch = list(wrong.channels)
    n = int(wrong.n_rows[0])
    rows = wrong.data[0, :n]
    q = rows[:, [ch.index(c) for c in plant.coord_names[:3]]]
    dq = rows[:, [ch.index(c) for c in plant.coord_names[3:]]]
    v = rows[:, [ch.index("v1"), ch.index("v2")]]
    f = rows[:, [ch.index(c) for c in plant.force_names]]
    # the recorded chained state (and so the metrics) is the true plant's chart of (q, q')
    assert_allclose(rows[:, :6], plant.to_chained(q, dq), rtol=0, atol=1e-12)
    # the forces are the believed input map of the commanded (v1, v2), not the true one
    assert_allclose(f, belief.forces(q, dq, v), rtol=1e-12, atol=1e-9)
    assert np.abs(f - plant.forces(q, dq, v)).max() > 1e-3
    # at t = 0 the law saw the belief's chart of the IC: its inputs are those of the nominal
    # law started from that chained state
    x0_belief = belief.to_chained(q[0], dq[0])
    ref = simulate(Model(plant, "chained"), LAW, x0_belief, horizon=1e-3, dt=1e-3)
    assert_allclose(v[0], ref.data[0, 0, [ch.index("v1"), ch.index("v2")]], rtol=1e-12,
                    atol=1e-12)


def test_a_belief_is_refused_where_it_has_no_meaning():
    with pytest.raises(ValueError, match="belief: has no meaning at thesis fidelity"):
        Model(FreeLink(), "thesis", belief=FreeLink(m=2.0))
    with pytest.raises(ValueError, match="belief must be a FreeLink like the plant"):
        Model(FreeLink(), "physical", belief=PPR())
    Model(FreeLink(), "chained", belief=FreeLink())  # the plant itself: nothing to refuse
