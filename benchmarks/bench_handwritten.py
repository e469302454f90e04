"""Issue 6, target 4: the practical limit, a hand-written numba loop of the target-1 closed loop.

    python benchmarks/bench_handwritten.py [--runs 10000] [--threads 2] [--repeat 3]
                                           [--exact-trig] [--only-all] [--json PATH]

The same closed loop as target 1 (asmc_bf with c = 1, k = 1.5, M = 2, leakage estimator, sign
switching, thesis disturbances, ``thesis`` fidelity, RK4 at h = 1 ms over 10 s, random ICs of
``ic=random_box`` seeds 0 .. runs-1), written as one numba function with no framework: the
13 states (x1..x6, w_hat, a1, b1, a2, b2, a3, b3) live in tuples (registers), the law and the
disturbances are spelled out, the metrics are the settling time and the final norm only (the
framework accumulates all 36 metrics of ``nhstab.METRIC_NAMES``). The time factors sin/cos of
omega t use the kernel's scheme (angle addition, exact every 64 steps); ``--exact-trig`` calls
sin/cos at every stage time instead, which shows what that scheme saves.

Issue 10's target 1 has two ratios, both measured here in the same alternation:
``nhstab.simulate`` computing the same two metrics as the hand-written loop
(``metrics=("settling_s", "final_norm")``, its own kernel variant) and computing all 36
(the default); ``--only-all`` times the second only.

Checked before timing: final states, settling times and final norms agree with
``nhstab.simulate`` (settling times equal; states to 1e-9 absolute: both follow the same
arithmetic up to rounding order). Then hand-written and framework are timed alternately in one
process; the framework's overhead is reported as the ratio of their best times.
Not a test: nothing is asserted about speed.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit, prange

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

RESYNC = 64  # as nhstab.kernel._RESYNC
#: the two metrics the hand-written loop computes
TWO = ("settling_s", "final_norm")


@njit(cache=True, inline="always")
def _sgn(s):
    return 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)


@njit(cache=True, inline="always")
def _f(y, tf, c, k, M):
    """d/dt of the 13 states; tf = sin/cos of (10, 20, 30, 50, 2) rad/s times t."""
    x1, x2, x3, x4, x5, x6, wh, a1, b1, a2, b2, a3, b3 = y
    s10, c10, s20, c20, s30, c30, s50, c50, s2, c2 = tf
    s1 = x1 + c * x2
    s2_ = x3 + c * x4
    s3 = x5 + c * x6
    v1 = -(x2 + k * s1 + k * _sgn(s1)) / c - (a1 * s10 + b1 * c10)
    v2 = -(x4 + k * s2_ + k * _sgn(s2_)) / c - (a2 * s20 + b2 * c20)
    w = -(x6 + k * s3 + k * _sgn(s3)) / c - x3 * v1 - (a3 * s30 + b3 * c30) + wh
    # thesis disturbances: d1 = 0.61 sin 10t + 0.1 x1^2, d2 = 0.6 sin 20t + x2^2 sin 50t,
    # d3 = 0.5 sin 30t - 0.3 x1^2 cos 2t
    d1 = 0.61 * s10 + 0.1 * x1 * x1
    d2 = 0.6 * s20 + s50 * x2 * x2
    d3 = 0.5 * s30 + (-0.3 * c2) * x1 * x1
    return (x2, v1 + d1, x4, v2 + d2, x6, x3 * v1 + w + d3, -s3 - k * wh,
            c * s1 * s10 - M * a1, c * s1 * c10 - M * b1,
            c * s2_ * s20 - M * a2, c * s2_ * c20 - M * b2,
            c * s3 * s30 - M * a3, c * s3 * c30 - M * b3)


@njit(cache=True, inline="always")
def _axpy(y, a, q):
    return (y[0] + a * q[0], y[1] + a * q[1], y[2] + a * q[2], y[3] + a * q[3],
            y[4] + a * q[4], y[5] + a * q[5], y[6] + a * q[6], y[7] + a * q[7],
            y[8] + a * q[8], y[9] + a * q[9], y[10] + a * q[10], y[11] + a * q[11],
            y[12] + a * q[12])


@njit(cache=True, inline="always")
def _rk4_sum(a, b, c, d, w0, w1):
    return (w0 * a[0] + w1 * b[0] + w1 * c[0] + w0 * d[0],
            w0 * a[1] + w1 * b[1] + w1 * c[1] + w0 * d[1],
            w0 * a[2] + w1 * b[2] + w1 * c[2] + w0 * d[2],
            w0 * a[3] + w1 * b[3] + w1 * c[3] + w0 * d[3],
            w0 * a[4] + w1 * b[4] + w1 * c[4] + w0 * d[4],
            w0 * a[5] + w1 * b[5] + w1 * c[5] + w0 * d[5],
            w0 * a[6] + w1 * b[6] + w1 * c[6] + w0 * d[6],
            w0 * a[7] + w1 * b[7] + w1 * c[7] + w0 * d[7],
            w0 * a[8] + w1 * b[8] + w1 * c[8] + w0 * d[8],
            w0 * a[9] + w1 * b[9] + w1 * c[9] + w0 * d[9],
            w0 * a[10] + w1 * b[10] + w1 * c[10] + w0 * d[10],
            w0 * a[11] + w1 * b[11] + w1 * c[11] + w0 * d[11],
            w0 * a[12] + w1 * b[12] + w1 * c[12] + w0 * d[12])


@njit(cache=True, inline="always")
def _exact(om, t):
    return (math.sin(om[0] * t), math.cos(om[0] * t), math.sin(om[1] * t), math.cos(om[1] * t),
            math.sin(om[2] * t), math.cos(om[2] * t), math.sin(om[3] * t), math.cos(om[3] * t),
            math.sin(om[4] * t), math.cos(om[4] * t))


@njit(cache=True, inline="always")
def _rot(tf, rc, rs):
    """Advance every (sin, cos) pair of tf by the angles whose (cos, sin) are (rc[j], rs[j])."""
    return (tf[0] * rc[0] + tf[1] * rs[0], tf[1] * rc[0] - tf[0] * rs[0],
            tf[2] * rc[1] + tf[3] * rs[1], tf[3] * rc[1] - tf[2] * rs[1],
            tf[4] * rc[2] + tf[5] * rs[2], tf[5] * rc[2] - tf[4] * rs[2],
            tf[6] * rc[3] + tf[7] * rs[3], tf[7] * rc[3] - tf[6] * rs[3],
            tf[8] * rc[4] + tf[9] * rs[4], tf[9] * rc[4] - tf[8] * rs[4])


@njit(parallel=True, cache=True, error_model="numpy")  # as nhstab.kernel.run_batch
def handwritten(x0, c, k, M, h, n_steps, exact, final, settling, final_norm):
    om = (10.0, 20.0, 30.0, 50.0, 2.0)
    hc = (math.cos(om[0] * (0.5 * h)), math.cos(om[1] * (0.5 * h)), math.cos(om[2] * (0.5 * h)),
          math.cos(om[3] * (0.5 * h)), math.cos(om[4] * (0.5 * h)))
    hs = (math.sin(om[0] * (0.5 * h)), math.sin(om[1] * (0.5 * h)), math.sin(om[2] * (0.5 * h)),
          math.sin(om[3] * (0.5 * h)), math.sin(om[4] * (0.5 * h)))
    fc = (math.cos(om[0] * h), math.cos(om[1] * h), math.cos(om[2] * h), math.cos(om[3] * h),
          math.cos(om[4] * h))
    fs = (math.sin(om[0] * h), math.sin(om[1] * h), math.sin(om[2] * h), math.sin(om[3] * h),
          math.sin(om[4] * h))
    for b in prange(x0.shape[0]):
        y = (x0[b, 0], x0[b, 1], x0[b, 2], x0[b, 3], x0[b, 4], x0[b, 5],
             0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        nrm0 = 0.0
        for i in range(6):
            nrm0 = max(nrm0, abs(x0[b, i]))
        band = max(0.02 * nrm0, 0.01)
        last_out = -1
        nrm = 0.0
        tf = _exact(om, 0.0)
        for n in range(n_steps + 1):
            t = n * h
            nrm = max(abs(y[0]), abs(y[1]), abs(y[2]), abs(y[3]), abs(y[4]), abs(y[5]))
            if nrm > band:
                last_out = n
            if n == n_steps:
                break
            if exact:
                tf = _exact(om, t)
                th = _exact(om, (n + 0.5) * h)
                t1 = _exact(om, (n + 1.0) * h)
            else:
                if n % RESYNC == 0:
                    tf = _exact(om, t)
                th = _rot(tf, hc, hs)
                t1 = _rot(tf, fc, fs)
            q1 = _f(y, tf, c, k, M)
            q2 = _f(_axpy(y, 0.5 * h, q1), th, c, k, M)
            q3 = _f(_axpy(y, 0.5 * h, q2), th, c, k, M)
            q4 = _f(_axpy(y, h, q3), t1, c, k, M)
            y = _axpy(y, h, _rk4_sum(q1, q2, q3, q4, 1.0 / 6.0, 1.0 / 3.0))
            tf = t1
        for i in range(13):
            final[b, i] = y[i]
        settling[b] = np.inf if last_out >= n_steps else (last_out + 1.0) * h
        final_norm[b] = nrm


def run_hand(x0, horizon, dt, exact):
    nb = x0.shape[0]
    final = np.empty((nb, 13))
    settling = np.empty(nb)
    fnorm = np.empty(nb)
    g = _common.GAINS
    t0 = time.perf_counter()
    handwritten(x0, g["c"], g["k"], g["M"], dt, round(horizon / dt), exact, final, settling,
                fnorm)
    return final, settling, fnorm, time.perf_counter() - t0


def check(n: int, horizon: float, dt: float, exact: bool) -> dict:
    """Final states, settling times and final norms of both paths on n runs."""
    _, _, x0, _ = _common.problem(n)
    final, settling, fnorm, _ = run_hand(x0, horizon, dt, exact)
    return _common.agreement(final, settling, fnorm, horizon, dt)


def main() -> None:
    ap = _common.peer_arguments(__doc__.splitlines()[0])
    ap.add_argument("--exact-trig", action="store_true",
                    help="sin/cos at every stage time instead of angle addition")
    ap.add_argument("--only-all", action="store_true",
                    help="time nhstab with all 36 metrics only (not the two-metric variant)")
    args = ap.parse_args()

    import nhstab  # noqa: F401  (configures the numba cache)

    _common.header("bench_handwritten: issue 6 target 4 (hand-written loop vs nhstab.simulate)")
    dt = 1e-3
    t0 = time.perf_counter()
    run_hand(np.zeros((1, 6)), dt, dt, args.exact_trig)
    t_hand_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    _common.simulate_target1(1, horizon=dt)
    t_fw_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    if not args.only_all:
        _common.simulate_target1(1, horizon=dt, metrics=TWO)
    t_two_first = time.perf_counter() - t0
    print(f"# first calls (compile or cache load): hand-written {t_hand_first:.2f} s,"
          f" nhstab {t_fw_first:.2f} s, nhstab with two metrics {t_two_first:.2f} s")
    chk = check(args.check_runs, args.horizon, dt, args.exact_trig)
    print(_common.agreement_line(chk, "hand"))
    _, _, x0, _ = _common.problem(args.runs)
    framework = {"36 metrics": _common.target1(args.runs, horizon=args.horizon)}
    if not args.only_all:
        framework = {"2 metrics": _common.target1(args.runs, horizon=args.horizon, metrics=TWO),
                     **framework}
    rows, raw = _common.side_by_side(
        ("hand", "hand-written"), lambda: run_hand(x0, args.horizon, dt, args.exact_trig),
        framework, [int(s) for s in args.threads.split(",")], args.repeat, args.runs)
    print()
    _common.table(rows, _common.SIDE_BY_SIDE_COLUMNS)
    print("# others = share of the CPUs used by other processes during the measurement")
    _common.write_json(args.json, {"benchmark": "bench_handwritten", "args": vars(args),
                                   "first_call_s": {"hand": t_hand_first, "nhstab": t_fw_first,
                                                    "nhstab_two_metrics": t_two_first},
                                   "check": chk, "timings": raw})


if __name__ == "__main__":
    main()
