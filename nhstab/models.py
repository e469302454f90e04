"""A model is a plant at a fidelity level (technical notes §1).

``thesis``: the chained form with the virtual third input w applied (as the thesis assumes);
``chained``: the true two-input chained form (w computed and recorded, not applied);
``physical``: the manipulator's own dynamics under forces, the controller acting through the
chart and the input map. Every model carries its plant: the chart inverse gives the passive
angle at every fidelity (max |theta| is reported everywhere).

Initial conditions are given in thesis notation [x, y, theta, x', y', theta'] and mapped to
the model's state by ``mapping`` (notes §1): ``positional`` takes (x, y, theta) -> (x1, x3, x5)
and the rates -> (x2, x4, x6) (the thesis's evident reading; default at ``thesis``/``chained``);
``chart`` goes through the plant's chart (the only meaning at ``physical``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .plants import FreeLink, Plant

__all__ = ["Model", "FIDELITIES", "MAPPINGS", "CHAINED_NAMES"]

FIDELITIES = ("thesis", "chained", "physical")
MAPPINGS = ("positional", "chart")
CHAINED_NAMES = ("x1", "x2", "x3", "x4", "x5", "x6")


@dataclass(frozen=True)
class Model:
    """A plant simulated at one fidelity level (notes §1)."""

    plant: Plant = field(default_factory=FreeLink)
    fidelity: str = "thesis"

    def __post_init__(self) -> None:
        if self.fidelity not in FIDELITIES:
            raise ValueError(
                f"fidelity must be one of {', '.join(FIDELITIES)}, got {self.fidelity!r}"
            )
        if not isinstance(self.plant, Plant):
            raise ValueError(f"model plant must be a Plant, got {self.plant!r}")

    @property
    def physical(self) -> bool:
        return self.fidelity == "physical"

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.plant.coord_names if self.physical else CHAINED_NAMES

    def default_mapping(self) -> str:
        return "chart" if self.physical else "positional"

    def initial_state(self, ic, mapping: str | None = None) -> np.ndarray:
        """Map thesis-notation ICs (shape (..., 6)) to this model's state (notes §1)."""
        mapping = self.default_mapping() if mapping is None else mapping
        if mapping not in MAPPINGS:
            raise ValueError(f"ic.mapping must be one of {', '.join(MAPPINGS)}, got {mapping!r}")
        ic = np.asarray(ic, dtype=float)
        if ic.shape[-1:] != (6,):
            raise ValueError(
                f"ic must have 6 entries [x, y, theta, x', y', theta'], got shape {ic.shape}"
            )
        if not np.all(np.isfinite(ic)):
            raise ValueError(f"ic must be finite, got {ic.tolist()}")
        if self.physical and mapping != "chart":
            raise ValueError(
                "ic.mapping must be 'chart' at physical fidelity (positional has no meaning"
                f" for the arm's joints), got {mapping!r}"
            )
        if mapping == "positional":
            return np.stack([ic[..., 0], ic[..., 3], ic[..., 1], ic[..., 4], ic[..., 2],
                             ic[..., 5]], axis=-1)
        q, dq = self.plant.physical_ic(ic)
        inside = self.plant.in_domain(q)
        if not np.all(inside):
            theta = float(np.atleast_1d(ic[..., 2])[~np.atleast_1d(inside)][0])
            limit = math.degrees(math.pi / 2 - self.plant.domain_margin)
            raise ValueError(
                f"ic theta = {theta!r} rad ({math.degrees(theta):.2f} deg) is outside the chart"
                f" domain |theta| < {limit:.2f} deg (plant.domain_margin ="
                f" {self.plant.domain_margin!r} rad)"
            )
        if self.physical:
            return np.concatenate([q, dq], axis=-1)
        return self.plant.to_chained(q, dq)

    def chained(self, state) -> np.ndarray:
        """The chained state of model states (shape (..., 6))."""
        state = np.asarray(state, dtype=float)
        if self.physical:
            return self.plant.to_chained(state[..., :3], state[..., 3:])
        return state
