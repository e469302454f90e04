"""reports: stored runs -> tables, SVG figures and self-contained HTML (issue 5). Imports
:mod:`nhstab` only (never the runner, never Hydra) and never re-simulates: every number and
curve comes from the results store. The public API, which the ``nhstab report`` and ``nhstab
reproduce`` commands call, is ``__all__`` below and its modules (docs/reports.md, "Python
API"); :mod:`reports.page` is what every report's page is built with.
"""

from . import comparison, figures, reproduction, stats, sweep_figures
from .reproduction_report import build_reproduction_report
from .sweep_report import ReportOptions, build_compare_report, build_report, select_runs

__all__ = ["build_report", "build_compare_report", "build_reproduction_report", "select_runs",
           "ReportOptions", "figures", "sweep_figures", "reproduction", "comparison", "stats"]
