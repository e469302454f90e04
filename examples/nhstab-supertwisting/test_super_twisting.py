import math

import numpy as np
from nhstab_supertwisting import SuperTwisting


def test_on_the_surfaces_the_law_is_the_equivalent_control():
    law = SuperTwisting()
    x = np.array([0.5, -0.2, 0.1, 0.3, -0.4, 0.4])  # s1 = 0.5 - 0.6 + 0.3 + 0.3 = 0.5, s2 = 0
    u, dz, aux = law.reference(0.0, x, z=[0.1, -0.2])
    s1 = 0.5
    assert math.isclose(aux[0], s1) and aux[1] == 0.0
    assert math.isclose(u[1], -x[1] - 3 * x[2] - 3 * x[3] - 3.0 * math.sqrt(s1) + 0.1)
    assert math.isclose(u[2], -x[5] - x[2] ** 2 - 0.2)
    assert list(dz) == [-2.0, 0.0]
