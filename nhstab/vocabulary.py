"""The names of nhstab's concepts, each declared once: fidelities, IC mappings and entries, run
statuses (the chained state's names are a layout, :data:`nhstab.layout.CHAINED_NAMES`). No
numerics here: the store, the CLI and the reports read them without loading numba.

Fidelities and IC mappings (technical notes §1): a law runs at ``thesis`` (chained form with the
virtual input w applied), ``chained`` (w computed, not applied) or ``physical`` (the plant's
own dynamics through the chart and input map); an IC maps to the chained state ``positional``ly
or through the ``chart``.

Statuses: a simulation ends in one of :data:`OUTCOMES` (the kernel's status code ``s`` is the
index into :data:`SIMULATION_STATUSES`, ``nhstab.kernel.STATUS_NAMES``); a run record carries one
of those, ``failed`` (the experiment could not be built or simulated) or ``rejected`` (a random
draw whose plant is invalid, issue 13, docs/robustness.md: recorded with its reason, never
simulated, never scored as the law's failure). A finished status (:data:`FINAL_STATUSES`) is a
result: a sweep skips such a stored run, and retries a ``failed`` one (a rejected draw would be
rejected again).
"""

from __future__ import annotations

__all__ = ["FIDELITIES", "MAPPINGS", "IC_NAMES", "OUTCOMES", "SIMULATION_STATUSES", "FAILED",
           "REJECTED", "STATUSES", "FINAL_STATUSES", "ROWLESS_STATUSES"]

FIDELITIES = ("thesis", "chained", "physical")
MAPPINGS = ("positional", "chart")
#: the six entries of an initial condition, thesis notation [x, y, θ, x', y', θ'] (notes §1);
#: a run record's columns ic_<name>
IC_NAMES = ("x", "y", "theta", "dx", "dy", "dtheta")

#: what a simulation ends in, in the kernel's code order, and what each means
OUTCOMES = {
    "ok": "completed the horizon",
    "diverged": "state became non-finite or exceeded the divergence bound",
    "left_domain": "the passive angle reached the chart's edge (|angle| >= pi/2 - margin)",
}
#: the kernel's status codes 0, 1, 2 by name
SIMULATION_STATUSES = tuple(OUTCOMES)
#: the status of a run that could not be built or simulated
FAILED = "failed"
#: the status of a random draw whose plant is invalid (recorded with its reason, not simulated)
REJECTED = "rejected"
#: every status a run record may carry
STATUSES = (*SIMULATION_STATUSES, FAILED, REJECTED)
#: statuses a re-run skips; ``failed`` is retried
FINAL_STATUSES = frozenset((*SIMULATION_STATUSES, REJECTED))
#: statuses of runs that were never simulated to the end, so have no trajectory rows
ROWLESS_STATUSES = frozenset((FAILED, REJECTED))
