"""The memory budget of a batch's trajectories (``hydra.sweeper.memory_budget_mb``) and the
most one run may take: what :func:`runner.execute.run_experiments` splits batches by."""

from __future__ import annotations

import math

from nhstab.store.query import physical_memory

from .schema import ConfigError

__all__ = ["DEFAULT_MEMORY_BUDGET_MB", "memory_budget", "run_memory_limit"]


#: default memory budget of one batch's trajectories (MiB; at most 1/8 of the machine's RAM)
DEFAULT_MEMORY_BUDGET_MB = 512.0


def memory_budget(mb: float | None = None) -> int:
    """The memory budget in bytes: ``mb`` MiB, or the default (:data:`DEFAULT_MEMORY_BUDGET_MB`,
    at most an eighth of the physical memory)."""
    if mb is not None:
        if not (isinstance(mb, int | float) and math.isfinite(mb) and mb > 0):
            raise ConfigError(f"hydra.sweeper.memory_budget_mb = {mb!r}: expected a number of "
                              "MiB > 0 (or null for the default)")
        return int(mb * 2**20)
    budget = int(DEFAULT_MEMORY_BUDGET_MB * 2**20)
    ram = physical_memory()
    return budget if ram is None else min(budget, ram // 8)


def run_memory_limit(budget: int) -> int:
    """The most bytes one run's trajectory may take: the batch budget, or a quarter of the
    physical memory if that is more (a batch splits down to one run; a run is not split)."""
    ram = physical_memory()
    return budget if ram is None else max(budget, ram // 4)
