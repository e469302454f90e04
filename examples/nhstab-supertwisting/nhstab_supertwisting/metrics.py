"""A plug-in metric: the integral of the squared Euclidean norm of the chained state,
ISE₂ = ∫ ‖x‖₂² dt = ∫ (x1² + ... + x6²) dt, by the trapezoidal rule over every step like the
built-in integrals (technical notes §6; nhstab's own ``ise`` is of ‖x‖∞).

Registered in pyproject.toml under ``nhstab.metrics``; every run then reports ``ise_x``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from nhstab.layout import layout
from nhstab.metrics import Metric

#: the metric's accumulator: the running integral and the previous sample's integrand
ACC = layout("IseXAccumulator", ("integral", "prev"))


@njit(cache=True, inline="always")
def ise_x_init(acc, x0):
    acc[ACC.integral] = 0.0
    acc[ACC.prev] = 0.0


@njit(cache=True, inline="always")
def ise_x_sample(acc, k, t, h, x, u, aux):
    g = x[0] * x[0] + x[1] * x[1] + x[2] * x[2] + x[3] * x[3] + x[4] * x[4] + x[5] * x[5]
    # trapezoid 0.5 h (g_{k-1} + g_k), from the second sample on (a select, not a branch)
    acc[ACC.integral] += 0.5 * h * (acc[ACC.prev] + g) if k > 0 else 0.0
    acc[ACC.prev] = g


@njit(cache=True)
def ise_x_final(acc, h, completed):
    return acc[ACC.integral]


def ise_x_reference(t, X, U, AUX) -> float:
    """The same integral in numpy from the samples (times t, states X as rows)."""
    g = np.sum(np.asarray(X, dtype=float) ** 2, axis=1)
    return float(np.sum(0.5 * np.diff(t) * (g[1:] + g[:-1])))


ISE_X = Metric("ise_x", "ISE ‖x‖₂²", summary=True, group=("median",), n_acc=len(ACC),
               init=ise_x_init, sample=ise_x_sample, final=ise_x_final,
               reference=ise_x_reference)
