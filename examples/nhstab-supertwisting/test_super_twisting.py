import math

import numpy as np
from nhstab_supertwisting import SuperTwisting
from nhstab_supertwisting.metrics import ISE_X

import nhstab


def test_on_the_surfaces_the_law_is_the_equivalent_control():
    law = SuperTwisting()
    x = np.array([0.5, -0.2, 0.1, 0.3, -0.4, 0.4])  # s1 = 0.5 - 0.6 + 0.3 + 0.3 = 0.5, s2 = 0
    u, dz, aux = law.reference(0.0, x, z=[0.1, -0.2])
    s1 = 0.5
    assert math.isclose(aux[0], s1) and aux[1] == 0.0
    assert math.isclose(u[1], -x[1] - 3 * x[2] - 3 * x[3] - 3.0 * math.sqrt(s1) + 0.1)
    assert math.isclose(u[2], -x[5] - x[2] ** 2 - 0.2)
    assert list(dz) == [-2.0, 0.0]


def test_the_compiled_law_is_the_reference_and_it_settles():
    # the thesis IC of asmc_fl_3, [x, y, theta, x', y', theta'], at thesis fidelity
    model = nhstab.Model(nhstab.FreeLink(), "thesis")
    x0 = model.initial_state(np.array([0, 0.01, 0.6, 0, 1.2, -0.25]))
    law = SuperTwisting()
    res = nhstab.simulate(model, law, x0, horizon=10.0, dt=1e-3, output_dt=0.5)
    u, _, aux = law.reference(0.0, x0)
    recorded = [res.channel(c)[0] for c in ("v1", "v2", "w", "s1", "s2")]
    np.testing.assert_allclose(recorded, [*u, *aux[:2]], rtol=1e-12)
    assert res.status[0] == "ok" and res.metrics["settling_s"][0] < 6.0


def test_the_metric_is_its_numpy_reference_over_every_step():
    model = nhstab.Model(nhstab.FreeLink(), "thesis")
    x0 = model.initial_state(np.array([0, 0.01, 0.6, 0, 1.2, -0.25]))
    res = nhstab.simulate(model, SuperTwisting(), x0, horizon=2.0, dt=1e-3, output_dt=1e-3)
    X = np.stack([res.channel(f"x{i}") for i in range(1, 7)], axis=-1)
    want = ISE_X.reference(res.t, X, None, None)
    assert math.isclose(res.metrics["ise_x"][0], want, rel_tol=1e-12) and want > 0
