"""The interval of a success rate, in one place for every page and table of the reports (and
anything else that counts successes)."""

from __future__ import annotations

import math

__all__ = ["clopper_pearson"]


def clopper_pearson(successes: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper–Pearson) confidence interval of a binomial proportion.

    With ``k`` successes in ``n`` trials and ``alpha = 1 - level`` the interval is::

        lower = B(alpha/2; k, n - k + 1)        (0 when k = 0)
        upper = B(1 - alpha/2; k + 1, n - k)    (1 when k = n)

    where ``B(q; a, b)`` is the ``q`` quantile of the beta distribution (Clopper & Pearson,
    Biometrika 26, 1934; the interval of ``scipy.stats.binomtest(...).proportion_ci(method=
    "exact")``), computed as ``scipy.special.betaincinv(a, b, q)`` (the inverse of the
    regularized incomplete beta function, which is the beta quantile; ``scipy.stats`` takes
    about a second to import). It never leaves [0, 1] and covers the true rate with
    probability at least ``level`` for every n, which matters for the small groups of a sweep.

    Returns (lower, upper) of the rate; ``n = 0`` gives ``(nan, nan)`` (no information). A
    ``successes`` not in [0, n], a negative ``n`` or a ``level`` not in (0, 1) is a ValueError.
    """
    k, n = int(successes), int(n)
    if n < 0 or not 0 <= k <= max(n, 0):
        raise ValueError(f"clopper_pearson: need 0 <= successes <= n, got {k} of {n}")
    if not 0 < level < 1:
        raise ValueError(f"clopper_pearson: level must be in (0, 1), got {level!r}")
    if n == 0:
        return math.nan, math.nan
    alpha = 1.0 - level
    from scipy import special  # imported on use: `import reports` stays light

    lo = 0.0 if k == 0 else float(special.betaincinv(k, n - k + 1, alpha / 2))
    hi = 1.0 if k == n else float(special.betaincinv(k + 1, n - k, 1 - alpha / 2))
    return lo, hi
