"""Issue 6, target 3 (solve_ivp part): per-run adaptive RK45 on the target-1 closed loop.

    python benchmarks/bench_solve_ivp.py [--runs 2] [--sim-time 1.0] [--timeout 60]
                                         [--scipy-default-tol] [--json PATH]

Each measurement is one run of target 1's closed loop (asmc_bf c = 1, k = 1.5, M = 2, thesis
disturbances, ``thesis`` fidelity, IC of ``ic=random_box`` seed i) through
``nhstab.simulate(method="rk45")``, i.e. ``scipy.integrate.solve_ivp`` calling the compiled
closed loop (``nhstab.kernel.evaluate_single``) once per right-hand-side evaluation, over
``--sim-time`` simulated seconds (1 s by default), at the library's tolerances (rtol 1e-9,
atol 1e-11) or, with ``--scipy-default-tol``, at SciPy's defaults (rtol 1e-3, atol 1e-6).
Right-hand-side evaluations are counted by wrapping ``evaluate_single`` (the count includes
the evaluations on the 1 ms output grid that the metrics need).

Each measurement is bounded by ``--timeout`` seconds of wall time (checked before each
right-hand-side evaluation): a run that does not finish is reported with the simulated time it
reached and the evaluations done so far. The figures for 10 s and for 10,000 runs are
*extrapolated* linearly from the measured cost per simulated second (a sign() law chatters all
along, so that cost does not fall later), assuming the runs are spread over every core with no
overhead; they are labelled as such. Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402


class _Timeout(Exception):
    pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2, help="number of ICs measured (seeds 0..)")
    ap.add_argument("--sim-time", type=float, default=1.0, help="simulated seconds per run")
    ap.add_argument("--timeout", type=float, default=60.0, help="wall-time bound per run (s)")
    ap.add_argument("--scipy-default-tol", action="store_true",
                    help="rtol 1e-3, atol 1e-6 instead of the library's 1e-9, 1e-11")
    ap.add_argument("--cores", type=int, default=os.cpu_count(),
                    help="cores assumed by the 10,000-run extrapolation")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    import nhstab
    from nhstab import kernel

    _common.header("bench_solve_ivp: per-run solve_ivp RK45 on the target-1 closed loop")
    tol = dict(rtol=1e-3, atol=1e-6) if args.scipy_default_tol else dict(rtol=1e-9, atol=1e-11)
    calls = [0]
    deadline = [float("inf")]
    reached = [0.0]  # the latest simulated time evaluated so far
    inner = kernel.evaluate_single

    def counted(*a):
        # the time bound is checked here, between two compiled calls: an exception raised by
        # a signal handler while numba code runs surfaces as a SystemError instead
        if time.perf_counter() > deadline[0]:
            raise _Timeout
        calls[0] += 1
        reached[0] = max(reached[0], a[-2])  # evaluate_single(..., t, ya)
        return inner(*a)

    kernel.evaluate_single = counted  # simulate's adaptive path looks it up at call time
    model, ctrl, x0, dist = _common.problem(max(args.runs, 1))
    t0 = time.perf_counter()
    nhstab.simulate(model, ctrl, x0[:1], horizon=1e-3, dt=1e-3, method="rk45",
                    disturbance=dist, store_trajectory=False, **tol)
    print(f"# warm-up (compile or cache load of evaluate_single, 1 ms simulated):"
          f" {time.perf_counter() - t0:.2f} s; tolerances {tol}")
    rows, raw = [], []
    for i in range(args.runs):
        calls[0] = 0
        reached[0] = 0.0
        finished = True
        with _common.LoadMonitor() as mon:
            deadline[0] = time.perf_counter() + args.timeout
            try:
                res = nhstab.simulate(model, ctrl, x0[i:i + 1], horizon=args.sim_time,
                                      dt=1e-3, method="rk45", disturbance=dist,
                                      store_trajectory=False, **tol)
                status = res.status[0]
            except _Timeout:
                finished = False
                status = "timed out"
            finally:
                deadline[0] = float("inf")
        wall = mon.result["wall_s"]
        done_s = args.sim_time if finished else reached[0]
        rec = {"seed": i, "finished": finished, "status": status, "wall_s": wall,
               "simulated_s": done_s, "rhs_evaluations": calls[0], "load": mon.result}
        raw.append(rec)
        rows.append({"seed": i, "simulated s": f"{done_s:.4g}" + ("" if finished else
                                                                  " (reached at the timeout)"),
                     "wall s": wall, "RHS evals": calls[0], "status": status,
                     "load": mon.note()})
    print()
    _common.table(rows, ["seed", "simulated s", "wall s", "RHS evals", "status", "load"])
    # cost per simulated second over what was simulated: finished runs, and the part of a
    # timed-out run done before its bound (the sign() law chatters all along, so the rate
    # does not fall later)
    per_sim_s = sum(r["wall_s"] for r in raw) / max(sum(r["simulated_s"] for r in raw), 1e-300)
    partial = not all(r["finished"] for r in raw)
    per_run_10 = per_sim_s * 10.0
    total = per_run_10 * 10000 / max(args.cores, 1)
    print(f"\n# EXTRAPOLATED (linear in simulated time, {args.cores} cores, no overhead):"
          f" one 10 s run {per_run_10:.4g} s ({per_run_10 / 3600:.3g} h); 10,000 runs"
          f" {total:.4g} s ({total / 86400:.3g} days)"
          + (" -- from the part simulated before the timeout" if partial else ""))
    _common.write_json(args.json, {
        "benchmark": "bench_solve_ivp", "args": vars(args), "tolerances": tol, "runs": raw,
        "extrapolated": {"from_partial_run": partial, "per_simulated_second_s": per_sim_s,
                         "one_10s_run_s": per_run_10, "runs_10000_s": total,
                         "cores": args.cores}})


if __name__ == "__main__":
    main()
