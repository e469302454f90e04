"""Models: fidelity levels and IC mappings (technical notes §1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cases import case, make_plant
from numpy.testing import assert_allclose

from nhstab import FIDELITIES, PPR, FreeLink, Model


def test_fidelities():
    assert FIDELITIES == ("thesis", "chained", "physical")
    with pytest.raises(ValueError, match="fidelity must be one of.*'exact'"):
        Model(FreeLink(), "exact")
    with pytest.raises(ValueError, match="model plant must be a Plant"):
        Model("ppr", "thesis")


def test_positional_mapping():
    """positional: (x, y, theta) -> (x1, x3, x5), rates -> (x2, x4, x6) (notes §1)."""
    m = Model(FreeLink(), "thesis")
    assert_allclose(m.initial_state([1, 2, 3, 4, 5, 6]), [1, 4, 2, 5, 3, 6])
    assert m.default_mapping() == "positional"
    assert Model(PPR(), "chained").default_mapping() == "positional"
    assert Model(PPR(), "physical").default_mapping() == "chart"


def test_mappings_differ_as_the_notes_say():
    """bs_ppr_1: (x3, x5) = (1.8, -1.2) positional, (-1.34, 1.8) chart (notes §1)."""
    c = case("bs_ppr_1")
    m = Model(make_plant(c.plant), "chained")
    pos = m.initial_state(c.ic, "positional")
    chart = m.initial_state(c.ic, "chart")
    assert_allclose(pos[[2, 4]], [1.8, -1.2])
    assert_allclose(chart[[2, 4]], [-1.34, 1.8], atol=0.02)
    q, dq = m.plant.physical_ic(c.ic)
    assert_allclose(chart, m.plant.to_chained(q, dq), rtol=1e-15)


def test_physical_state_is_joint_coordinates():
    c = case("bs_ppr_1")
    m = Model(PPR(), "physical")
    y0 = m.initial_state(c.ic)
    assert_allclose(y0, [1.8, math.pi, -1.2, 0.5, 1.0, -0.5])
    assert m.state_names == ("q1", "q2", "q3", "dq1", "dq2", "dq3")
    assert_allclose(m.chained(y0), Model(PPR(), "chained").initial_state(c.ic, "chart"))
    with pytest.raises(ValueError, match="ic.mapping must be 'chart' at physical.*'positional'"):
        m.initial_state(c.ic, "positional")


def test_initial_state_is_batched():
    m = Model(FreeLink(), "chained")
    ics = np.array([case(n).ic for n in ("asmc_fl_1", "asmc_fl_2", "asmc_fl_3")], dtype=float)
    for mapping in ("positional", "chart"):
        batch = m.initial_state(ics, mapping)
        assert batch.shape == (3, 6)
        for i in range(3):
            assert_allclose(batch[i], m.initial_state(ics[i], mapping), rtol=0, atol=0)


def test_bad_initial_conditions():
    m = Model(FreeLink(), "chained")
    with pytest.raises(ValueError, match="ic.mapping must be one of.*'joint'"):
        m.initial_state(np.zeros(6), "joint")
    with pytest.raises(ValueError, match=r"ic must have 6 entries.*\(5,\)"):
        m.initial_state(np.zeros(5))
    with pytest.raises(ValueError, match="ic must be finite"):
        m.initial_state([0, 0, float("nan"), 0, 0, 0])
    with pytest.raises(ValueError, match=r"ic theta = 1\.6 rad .*outside the chart domain"):
        m.initial_state([0, 0, 1.6, 0, 0, 0], "chart")
    # positional does not go through the chart, so any theta is accepted
    assert m.initial_state([0, 0, 1.6, 0, 0, 0], "positional")[4] == 1.6
