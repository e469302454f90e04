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

from .layout import CHAINED_NAMES
from .plants import FreeLink, Plant
from .vocabulary import FIDELITIES, MAPPINGS

__all__ = ["Model", "FIDELITIES", "MAPPINGS", "CHAINED_NAMES"]



@dataclass(frozen=True)
class Model:
    """A plant simulated at one fidelity level (notes §1).

    ``belief`` is the plant the controller believes (issue 13, docs/robustness.md): at
    ``physical`` fidelity the controller maps the measured joint state through the belief's
    chart and converts (v1, v2) to forces with its input map, while ``plant`` is integrated.
    None (the default) means the controller knows the plant. A belief must be of the plant's
    class, and is refused at ``thesis`` and ``chained`` fidelity, whose loop has no plant
    parameters (a belief error has no meaning there).
    """

    plant: Plant = field(default_factory=FreeLink)
    fidelity: str = "thesis"
    belief: Plant | None = None

    def __post_init__(self) -> None:
        if self.fidelity not in FIDELITIES:
            raise ValueError(
                f"fidelity must be one of {', '.join(FIDELITIES)}, got {self.fidelity!r}"
            )
        if not isinstance(self.plant, Plant):
            raise ValueError(f"model plant must be a Plant, got {self.plant!r}")
        if self.belief is not None:
            if type(self.belief) is not type(self.plant):
                raise ValueError(f"model belief must be a {type(self.plant).__name__} like the "
                                 f"plant, got {self.belief!r}")
            if not self.physical and self.belief != self.plant:
                raise ValueError(
                    f"model belief: has no meaning at {self.fidelity} fidelity (its loop has no"
                    " plant parameters; a belief acts through the chart and the input map at"
                    f" physical fidelity), got {self.belief!r}")

    @property
    def controller_plant(self) -> Plant:
        """The plant the controller believes: ``belief``, or the plant itself."""
        return self.plant if self.belief is None else self.belief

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
