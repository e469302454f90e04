"""reports: stored runs -> tables, SVG figures and self-contained HTML (issue 5). Imports
:mod:`nhstab` only (never the runner, never Hydra) and never re-simulates: every number and
curve comes from the results store.

Public API (the ``nhstab report`` and ``nhstab reproduce`` commands call these):
:func:`select_runs`, :func:`build_report`, :func:`build_compare_report` (two selections side by
side), :func:`build_reproduction_report`; :mod:`reports.comparison` (groups of a sweep and
their comparison rows), :func:`reports.stats.clopper_pearson` (the interval of a success
rate), :mod:`reports.reproduction` (verdicts, the reproduction table),
:func:`reports.reproduction_files.write_table`; :mod:`reports.figures` (trajectories) and
:mod:`reports.sweep_figures` (runs tables): SVG figures; :mod:`reports.page`: what every
report's page is built with (template environment, figures, sections, provenance).
"""

from . import comparison, figures, reproduction, stats, sweep_figures
from .reproduction_report import build_reproduction_report
from .sweep_report import ReportOptions, build_compare_report, build_report, select_runs

__all__ = ["build_report", "build_compare_report", "build_reproduction_report", "select_runs",
           "ReportOptions", "figures", "sweep_figures", "reproduction", "comparison", "stats"]
