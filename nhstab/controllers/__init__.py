"""Control laws (technical notes §4–5). Each law is a Controller subclass; see ``base``."""

from .asmc import ASMC
from .asmc_bf import ASMCBF
from .backstepping import Backstepping
from .base import Controller
from .linear import LinearFeedback
from .sigma_process import SigmaProcess
from .switching import Switch

__all__ = ["ASMC", "ASMCBF", "Backstepping", "Controller", "LinearFeedback", "SigmaProcess",
           "Switch"]
