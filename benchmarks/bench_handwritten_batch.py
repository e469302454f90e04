"""Issue 21, target 1: a batch-major hand-written numba peer of the target-1 closed loop.

    python benchmarks/bench_handwritten_batch.py [--runs 10000] [--threads 2] [--repeat 3]
                                                 [--chunk 256] [--asm] [--json PATH]

The workload is ``bench_handwritten.py``'s (asmc_bf with c = 1, k = 1.5, M = 2, leakage
estimator, sign switching, thesis disturbances, ``thesis`` fidelity, RK4 at h = 1 ms over 10 s,
random ICs of ``ic=random_box`` seeds 0 .. runs-1, time factors by angle addition exact every 64
steps, metrics settling time and final norm; equations technical notes §4 "B3", RK4 and the
time-factor scheme §7), in the other loop order:

* the step loop is outside; inside it one pass over a chunk of ``--chunk`` runs whose 13 states
  live in a ``[channel, run]`` array (the chunk's own, C-contiguous, so a channel's runs are
  adjacent in memory);
* the time factors (sin/cos of 10, 20, 30, 50, 2 rad/s times t, t + h/2, t + h) are computed
  once per step for the whole chunk: every run of a chunk shares t;
* the run loop's body (:func:`_rk4_runs`: the settling bookkeeping, the four RK4 stages of one
  run, straight-line) has no branch — the sign is a select, the settling time's "last step out
  of the band" a select — and is a function of its own, so LLVM vectorizes the run loop;
* chunks run in parallel (``prange`` over chunks, ``--threads`` numba threads).

``--asm`` prints how many packed (``ymm``/``xmm`` ``...pd``) and scalar (``...sd``) double
operations the compiled run loop has (numba's ``inspect_asm``).

Checked before timing: final states and settling times agree with ``bench_handwritten.py``'s
loop on ``--check-runs`` runs (tests/test_bench_handwritten_batch.py runs the same check on a
few); then the batch-major loop and ``nhstab.simulate`` (all 36 metrics) are timed alternately
in one process, with the ratio nhstab / batch-major of the best times. Not a test: nothing is
asserted about speed.
"""

from __future__ import annotations

import math
import re
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit, prange

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402
from bench_handwritten import RESYNC, _exact, _rot  # noqa: E402  (the same time-factor scheme)

#: runs per chunk: 13 states x 256 runs x 8 B = 26 KiB, within a core's L1/L2 with the stages
CHUNK = 256
#: the 13 states of one run: x1..x6, w_hat, then (a, b) of the three channels' estimators
N_STATE = 13


@njit(cache=True, inline="always")
def _sel_sign(s):
    """sign(s) as a select (no branch after if-conversion): 1, -1 or 0."""
    return (s > 0.0) * 1.0 - (s < 0.0) * 1.0


@njit(cache=True, inline="always")
def _f(y0, y1, y2, y3, y4, y5, y6, y7, y8, y9, y10, y11, y12, tf, c, k, M):
    """d/dt of the 13 states, as ``bench_handwritten._f`` (the same operations in the same
    order) with the sign as a select and the states as scalars; tf = sin/cos of (10, 20, 30,
    50, 2) rad/s times t. ``bench_handwritten._f`` itself (a tuple, the sign a ternary) in the
    same run loop compiles to scalar code only."""
    s10, c10, s20, c20, s30, c30, s50, c50, s2, c2 = tf
    s1 = y0 + c * y1
    s2_ = y2 + c * y3
    s3 = y4 + c * y5
    v1 = -(y1 + k * s1 + k * _sel_sign(s1)) / c - (y7 * s10 + y8 * c10)
    v2 = -(y3 + k * s2_ + k * _sel_sign(s2_)) / c - (y9 * s20 + y10 * c20)
    w = -(y5 + k * s3 + k * _sel_sign(s3)) / c - y2 * v1 - (y11 * s30 + y12 * c30) + y6
    d1 = 0.61 * s10 + 0.1 * y0 * y0
    d2 = 0.6 * s20 + s50 * y1 * y1
    d3 = 0.5 * s30 + (-0.3 * c2) * y0 * y0
    return (y1, v1 + d1, y3, v2 + d2, y5, y2 * v1 + w + d3, -s3 - k * y6,
            c * s1 * s10 - M * y7, c * s1 * c10 - M * y8,
            c * s2_ * s20 - M * y9, c * s2_ * c20 - M * y10,
            c * s3 * s30 - M * y11, c * s3 * c30 - M * y12)


@njit(cache=True, inline="always")
def _norm(Y, j):
    return max(abs(Y[0, j]), abs(Y[1, j]), abs(Y[2, j]), abs(Y[3, j]), abs(Y[4, j]),
               abs(Y[5, j]))


@njit(cache=True, error_model="numpy", fastmath=False)
def _rk4_runs(Y, band, last, n, tf, th, t1, c, k, M, h):
    """One RK4 step of every run of a chunk (``Y[channel, run]``), after the settling
    bookkeeping of step ``n`` (``last[j]``: the last step run j was outside its band).
    Straight-line and branch-free, so the loop over runs vectorizes."""
    a = 0.5 * h
    w0 = 1.0 / 6.0
    w1 = 1.0 / 3.0
    for j in range(Y.shape[1]):
        out = _norm(Y, j) > band[j]
        last[j] = n * out + last[j] * (1.0 - out)
        y0, y1, y2, y3, y4 = Y[0, j], Y[1, j], Y[2, j], Y[3, j], Y[4, j]
        y5, y6, y7, y8, y9 = Y[5, j], Y[6, j], Y[7, j], Y[8, j], Y[9, j]
        y10, y11, y12 = Y[10, j], Y[11, j], Y[12, j]
        p = _f(y0, y1, y2, y3, y4, y5, y6, y7, y8, y9, y10, y11, y12, tf, c, k, M)
        q = _f(y0 + a * p[0], y1 + a * p[1], y2 + a * p[2], y3 + a * p[3], y4 + a * p[4],
               y5 + a * p[5], y6 + a * p[6], y7 + a * p[7], y8 + a * p[8], y9 + a * p[9],
               y10 + a * p[10], y11 + a * p[11], y12 + a * p[12], th, c, k, M)
        r = _f(y0 + a * q[0], y1 + a * q[1], y2 + a * q[2], y3 + a * q[3], y4 + a * q[4],
               y5 + a * q[5], y6 + a * q[6], y7 + a * q[7], y8 + a * q[8], y9 + a * q[9],
               y10 + a * q[10], y11 + a * q[11], y12 + a * q[12], th, c, k, M)
        s = _f(y0 + h * r[0], y1 + h * r[1], y2 + h * r[2], y3 + h * r[3], y4 + h * r[4],
               y5 + h * r[5], y6 + h * r[6], y7 + h * r[7], y8 + h * r[8], y9 + h * r[9],
               y10 + h * r[10], y11 + h * r[11], y12 + h * r[12], t1, c, k, M)
        # as bench_handwritten._rk4_sum then _axpy: y + h * (w0 p + w1 q + w1 r + w0 s)
        Y[0, j] = y0 + h * (w0 * p[0] + w1 * q[0] + w1 * r[0] + w0 * s[0])
        Y[1, j] = y1 + h * (w0 * p[1] + w1 * q[1] + w1 * r[1] + w0 * s[1])
        Y[2, j] = y2 + h * (w0 * p[2] + w1 * q[2] + w1 * r[2] + w0 * s[2])
        Y[3, j] = y3 + h * (w0 * p[3] + w1 * q[3] + w1 * r[3] + w0 * s[3])
        Y[4, j] = y4 + h * (w0 * p[4] + w1 * q[4] + w1 * r[4] + w0 * s[4])
        Y[5, j] = y5 + h * (w0 * p[5] + w1 * q[5] + w1 * r[5] + w0 * s[5])
        Y[6, j] = y6 + h * (w0 * p[6] + w1 * q[6] + w1 * r[6] + w0 * s[6])
        Y[7, j] = y7 + h * (w0 * p[7] + w1 * q[7] + w1 * r[7] + w0 * s[7])
        Y[8, j] = y8 + h * (w0 * p[8] + w1 * q[8] + w1 * r[8] + w0 * s[8])
        Y[9, j] = y9 + h * (w0 * p[9] + w1 * q[9] + w1 * r[9] + w0 * s[9])
        Y[10, j] = y10 + h * (w0 * p[10] + w1 * q[10] + w1 * r[10] + w0 * s[10])
        Y[11, j] = y11 + h * (w0 * p[11] + w1 * q[11] + w1 * r[11] + w0 * s[11])
        Y[12, j] = y12 + h * (w0 * p[12] + w1 * q[12] + w1 * r[12] + w0 * s[12])


@njit(cache=True, error_model="numpy")
def _chunk(x0, lo, hi, c, k, M, h, n_steps, hc, hs, fc, fs, final, settling, final_norm):
    """Runs lo..hi-1 of x0 over the whole horizon, batch-major."""
    om = (10.0, 20.0, 30.0, 50.0, 2.0)
    m = hi - lo
    Y = np.zeros((N_STATE, m))
    band = np.empty(m)
    last = np.full(m, -1.0)
    for j in range(m):
        nrm0 = 0.0
        for i in range(6):
            Y[i, j] = x0[lo + j, i]
            nrm0 = max(nrm0, abs(x0[lo + j, i]))
        band[j] = max(0.02 * nrm0, 0.01)
    tf = _exact(om, 0.0)
    for n in range(n_steps):
        if n % RESYNC == 0:
            tf = _exact(om, n * h)
        th = _rot(tf, hc, hs)
        t1 = _rot(tf, fc, fs)
        _rk4_runs(Y, band, last, float(n), tf, th, t1, c, k, M, h)
        tf = t1
    for j in range(m):  # the bookkeeping of the last instant, t = n_steps h
        nrm = _norm(Y, j)
        if nrm > band[j]:
            last[j] = n_steps
        for i in range(N_STATE):
            final[lo + j, i] = Y[i, j]
        settling[lo + j] = np.inf if last[j] >= n_steps else (last[j] + 1.0) * h
        final_norm[lo + j] = nrm


@njit(parallel=True, cache=True, error_model="numpy")
def batch_major(x0, c, k, M, h, n_steps, chunk, final, settling, final_norm):
    om = (10.0, 20.0, 30.0, 50.0, 2.0)
    hc = (math.cos(om[0] * (0.5 * h)), math.cos(om[1] * (0.5 * h)), math.cos(om[2] * (0.5 * h)),
          math.cos(om[3] * (0.5 * h)), math.cos(om[4] * (0.5 * h)))
    hs = (math.sin(om[0] * (0.5 * h)), math.sin(om[1] * (0.5 * h)), math.sin(om[2] * (0.5 * h)),
          math.sin(om[3] * (0.5 * h)), math.sin(om[4] * (0.5 * h)))
    fc = (math.cos(om[0] * h), math.cos(om[1] * h), math.cos(om[2] * h), math.cos(om[3] * h),
          math.cos(om[4] * h))
    fs = (math.sin(om[0] * h), math.sin(om[1] * h), math.sin(om[2] * h), math.sin(om[3] * h),
          math.sin(om[4] * h))
    nb = x0.shape[0]
    n_chunks = (nb + chunk - 1) // chunk
    for ci in prange(n_chunks):
        lo = ci * chunk
        _chunk(x0, lo, min(lo + chunk, nb), c, k, M, h, n_steps, hc, hs, fc, fs, final,
               settling, final_norm)


def run_batch(x0, horizon, dt, chunk=CHUNK):
    """(final states [run, 13], settling, final norm, wall s) of the batch-major loop."""
    nb = x0.shape[0]
    final = np.empty((nb, N_STATE))
    settling = np.empty(nb)
    fnorm = np.empty(nb)
    g = _common.GAINS
    t0 = time.perf_counter()
    batch_major(np.ascontiguousarray(x0, dtype=float), g["c"], g["k"], g["M"], dt,
                round(horizon / dt), chunk, final, settling, fnorm)
    return final, settling, fnorm, time.perf_counter() - t0


def check_against_hand(n: int, horizon: float, dt: float = 1e-3, chunk: int = CHUNK) -> dict:
    """Final states and settling times of the batch-major loop against bench_handwritten's
    per-run loop on the same n runs."""
    from bench_handwritten import run_hand

    _, _, x0, _ = _common.problem(n)
    fb, sb, nb_, _ = run_batch(x0, horizon, dt, chunk)
    fh, sh, nh, _ = run_hand(x0, horizon, dt, False)
    return {"runs": n, "max_abs_diff_state": float(np.max(np.abs(fb - fh))),
            "settling_equal": int(np.sum(sb == sh)),
            "max_rel_diff_final_norm": float(np.max(np.abs(nb_ - nh) / np.maximum(nh, 1e-300)))}


def asm_counts() -> dict:
    """Packed and scalar double-precision operations in the compiled run loop (x86 only)."""
    from numba import njit as _njit

    # a fresh, uncached compile: numba cannot inspect code loaded from its cache
    fresh = _njit(error_model="numpy")(_rk4_runs.py_func)
    g = _common.GAINS
    m = 8
    fresh(np.zeros((N_STATE, m)), np.ones(m), np.zeros(m), 0.0, (0.0,) * 10, (0.0,) * 10,
          (0.0,) * 10, g["c"], g["k"], g["M"], 1e-3)
    asm = next(iter(fresh.inspect_asm().values()))
    ops = re.findall(r"^\s*(v?[a-z0-9]+)\s+([^\n]*)$", asm, flags=re.M)
    packed = sum(1 for op, args in ops if op.endswith("pd") and "%ymm" in args)
    packed_x = sum(1 for op, args in ops if op.endswith("pd") and "%xmm" in args
                   and "%ymm" not in args)
    scalar = sum(1 for op, _ in ops if op.endswith("sd") and not op.startswith("vmovsd")
                 and op not in ("movsd",))
    return {"packed_ymm_pd": packed, "packed_xmm_pd": packed_x, "scalar_sd_arith": scalar}


def main() -> None:
    ap = _common.peer_arguments(__doc__.splitlines()[0])
    ap.add_argument("--chunk", type=int, default=CHUNK, help="runs per chunk")
    ap.add_argument("--asm", action="store_true", help="count packed/scalar ops in the loop")
    args = ap.parse_args()

    import nhstab  # noqa: F401  (configures the numba cache)

    _common.header("bench_handwritten_batch: batch-major hand-written loop vs nhstab.simulate")
    dt = 1e-3
    t0 = time.perf_counter()
    run_batch(np.zeros((1, 6)), dt, dt, args.chunk)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    _common.simulate_target1(1, horizon=dt)
    t_fw_first = time.perf_counter() - t0
    print(f"# first calls (compile or cache load): batch-major {t_first:.2f} s,"
          f" nhstab {t_fw_first:.2f} s")
    asm = asm_counts() if args.asm else None
    if asm:
        print(f"# run loop: {asm['packed_ymm_pd']} packed ymm double ops, "
              f"{asm['packed_xmm_pd']} packed xmm, {asm['scalar_sd_arith']} scalar sd")
    chk = check_against_hand(min(args.check_runs, args.runs), args.horizon, dt, args.chunk)
    print(f"# check against bench_handwritten on {chk['runs']} runs: max |state diff| ="
          f" {chk['max_abs_diff_state']:.3g}, settling equal in"
          f" {chk['settling_equal']}/{chk['runs']}")
    _, _, x0, _ = _common.problem(args.runs)
    rows, raw = _common.side_by_side(
        ("batch", "batch-major hand-written"),
        lambda: run_batch(x0, args.horizon, dt, args.chunk),
        _common.target1(args.runs, horizon=args.horizon),
        [int(s) for s in args.threads.split(",")], args.repeat, args.runs)
    print()
    _common.table(rows, _common.SIDE_BY_SIDE_COLUMNS)
    print("# others = share of the CPUs used by other processes during the measurement")
    _common.write_json(args.json, {"benchmark": "bench_handwritten_batch", "args": vars(args),
                                   "first_call_s": {"batch": t_first, "nhstab": t_fw_first},
                                   "asm": asm, "check": chk, "timings": raw})


if __name__ == "__main__":
    main()
