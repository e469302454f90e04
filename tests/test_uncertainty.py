"""Random physical-parameter draws of robustness studies (nhstab/uncertainty.py,
docs/robustness.md)."""

import numpy as np
import pytest

from nhstab.plants import PPR, FreeLink
from nhstab.uncertainty import PHYSICAL, perturb, physical_of, plant_from_physical, unit_draws


def test_the_ppr_split_is_the_notes_example_and_goes_back_exactly():
    """Technical notes §3: m = (1.0, 0.8, 0.5), d3 = 0.2, I3 = 0.01 give the default a1..a4."""
    phys = physical_of(PPR())
    assert phys == pytest.approx({"m1": 1.0, "m2": 0.8, "m3": 0.5, "d3": 0.2, "I3": 0.01,
                                  "l3": 0.5}, rel=1e-12)
    back = plant_from_physical("ppr", phys)
    for k in ("a1", "a2", "a3", "a4", "l3"):
        assert getattr(back, k) == pytest.approx(getattr(PPR(), k), rel=1e-14), k


def test_common_random_numbers_are_the_same_draws_at_every_level():
    u = unit_draws(7, 200, len(PHYSICAL["ppr"]))
    assert np.array_equal(u, unit_draws(7, 200, 6)) and not np.array_equal(u, unit_draws(8, 200, 6))
    assert u.min() >= -1 and u.max() <= 1 and abs(u.mean()) < 0.1
    nominal = np.array(list(physical_of(PPR()).values()))
    for delta in (0.05, 0.2, 0.5):
        d = perturb(PPR(), u, delta)
        # the relative perturbation of every parameter is delta times the same unit draw
        np.testing.assert_allclose((d.params / nominal - 1.0) / delta, u, rtol=0, atol=1e-12)


def test_level_zero_is_the_belief_itself():
    belief = FreeLink(m=1.2, I=0.2, d=0.4)
    d = perturb(belief, unit_draws(1, 5, 3), 0.0)
    assert all(p is belief for p in d.plants) and d.n_rejected == 0


@pytest.mark.parametrize("plant", [FreeLink(), PPR()], ids=["free_link", "ppr"])
def test_every_valid_draw_has_a_positive_definite_mass_matrix(plant):
    d = perturb(plant, unit_draws(3, 300, len(PHYSICAL[plant.name])), 0.5)
    assert d.n_rejected == 0
    q3 = np.linspace(-1.5, 1.5, 31)
    for p in d.plants:
        q = np.stack([np.zeros_like(q3), np.zeros_like(q3), q3], axis=-1)
        assert (np.linalg.eigvalsh(p.mass_matrix(q)) > 0).all()


def test_an_invalid_draw_is_rejected_with_its_reason_not_raised():
    u = np.array([[0.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.5, -0.9]])
    d = perturb(FreeLink(), u, 1.0)  # draw 1 has m = 0
    assert list(d.valid) == [True, False, True] and d.n_rejected == 1
    assert "m must be" in d.reasons[1] and d.reasons[0] is None


def test_bad_input_names_the_value():
    with pytest.raises(ValueError, match="delta must be a finite number >= 0, got -0.1"):
        perturb(PPR(), unit_draws(0, 2, 6), -0.1)
    with pytest.raises(ValueError, match=r"need shape \(n, 3\)"):
        perturb(FreeLink(), unit_draws(0, 2, 6), 0.1)
    with pytest.raises(ValueError, match="m2 = .* <= 0"):
        physical_of(PPR(), d3=0.05)  # m3 = 2 > a2 = 1.3
