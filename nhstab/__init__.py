"""nhstab: stabilization of second-order nonholonomic manipulators (numerics and results store).

The library layer: plants, charts, controllers, disturbances, the batched simulator, metrics
and the results store. No Hydra here (docs/architecture.md).
"""

from ._provenance import __version__, configure_numba_cache, source_hash

configure_numba_cache()

from .controllers import (  # noqa: E402
    ASMC,
    ASMCBF,
    Backstepping,
    Controller,
    LinearFeedback,
    SigmaProcess,
    Switch,
)
from .disturbances import THESIS as THESIS_DISTURBANCE  # noqa: E402
from .disturbances import Disturbance, Term  # noqa: E402
from .metrics import METRIC_NAMES  # noqa: E402
from .models import FIDELITIES, Model  # noqa: E402
from .plants import PPR, FreeLink, Plant, PlantFunctions  # noqa: E402
from .simulate import SimulationResult, simulate  # noqa: E402

__all__ = [
    "__version__", "source_hash", "simulate", "SimulationResult", "Model", "FIDELITIES",
    "FreeLink", "PPR", "Plant", "PlantFunctions", "Controller", "Backstepping", "ASMC",
    "ASMCBF", "SigmaProcess", "LinearFeedback", "Switch", "Disturbance", "Term",
    "THESIS_DISTURBANCE", "METRIC_NAMES",
]
