"""nhstab: stabilization of second-order nonholonomic manipulators (numerics and results store).

The library layer: plants, charts, controllers, disturbances, the batched simulator, metrics
and the results store. No Hydra here (docs/architecture.md).

The public names below are imported on first use (PEP 562), so ``import nhstab.store`` (the
``nhstab query`` and ``nhstab runs`` commands) does not load numba and the compiled laws.
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING

from ._provenance import __version__, configure_numba_cache, git_revision, source_hash

configure_numba_cache()

#: public name -> (module, attribute)
_LAZY = {
    "ASMC": ("controllers", "ASMC"), "ASMCBF": ("controllers", "ASMCBF"),
    "Backstepping": ("controllers", "Backstepping"), "Controller": ("controllers", "Controller"),
    "LinearFeedback": ("controllers", "LinearFeedback"),
    "SigmaProcess": ("controllers", "SigmaProcess"), "Switch": ("controllers", "Switch"),
    "THESIS_DISTURBANCE": ("disturbances", "THESIS"),
    "Disturbance": ("disturbances", "Disturbance"), "Term": ("disturbances", "Term"),
    "METRIC_NAMES": ("metrics", "METRIC_NAMES"),
    "FIDELITIES": ("models", "FIDELITIES"), "Model": ("models", "Model"),
    "PPR": ("plants", "PPR"), "FreeLink": ("plants", "FreeLink"),
    "Plant": ("plants", "Plant"), "PlantFunctions": ("plants", "PlantFunctions"),
    "SimulationResult": ("simulate", "SimulationResult"),
}

__all__ = [
    "__version__", "source_hash", "git_revision",
    "simulate", "SimulationResult", "Model", "FIDELITIES",
    "FreeLink", "PPR", "Plant", "PlantFunctions", "Controller", "Backstepping", "ASMC",
    "ASMCBF", "SigmaProcess", "LinearFeedback", "Switch", "Disturbance", "Term",
    "THESIS_DISTURBANCE", "METRIC_NAMES",
]


def __getattr__(name: str):
    try:
        module, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'nhstab' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(f".{module}", __name__), attr)
    globals()[name] = value  # later lookups are plain module attributes
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY) | {"simulate"})


class _Package(types.ModuleType):
    """``nhstab.simulate`` is the function, also once the submodule ``nhstab.simulate`` is
    imported (the import system then sets the package attribute to the submodule; an eager
    ``from .simulate import simulate`` used to rebind it)."""

    @property
    def simulate(self):
        return importlib.import_module(".simulate", __name__).simulate

    @simulate.setter
    def simulate(self, value) -> None:
        if not isinstance(value, types.ModuleType):  # the import system's submodule binding
            raise AttributeError("nhstab.simulate is read-only")


sys.modules[__name__].__class__ = _Package


if TYPE_CHECKING:
    from .controllers import (
        ASMC,
        ASMCBF,
        Backstepping,
        Controller,
        LinearFeedback,
        SigmaProcess,
        Switch,
    )
    from .disturbances import THESIS as THESIS_DISTURBANCE
    from .disturbances import Disturbance, Term
    from .metrics import METRIC_NAMES
    from .models import FIDELITIES, Model
    from .plants import PPR, FreeLink, Plant, PlantFunctions
    from .simulate import SimulationResult, simulate
