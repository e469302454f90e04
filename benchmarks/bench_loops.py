"""Issue 21: the kernel's two loops side by side, batch-major ``run_chunk`` against run-by-run
``run_batch``, through ``nhstab.simulate`` in one process, interleaved in rounds.

    python benchmarks/bench_loops.py [--case t1|bs|phys] [--runs 1000] [--horizon 2]
                                     [--rounds 3] [--chunks 128] [--json PATH]

Cases: ``t1`` target 1's problem (asmc_bf, thesis fidelity, thesis disturbances, random ICs of
``ic=random_box``); ``bs`` backstepping (tests/cases.py ``bs_ppr_1``) on the free link at thesis
fidelity, uniform ICs in [-0.5, 0.5], no disturbance; ``phys`` asmc_fl_3's law and gains at
``physical`` fidelity, random ICs, no disturbance. RK4, h = 1 ms, metrics only. ``--chunks``
lists the chunk sizes ``run_chunk`` is timed at (``nhstab.simulate.CHUNK``, at most
``nhstab.kernel.CHUNK``).

Per call: the wall time and the process CPU time (``time.process_time``, every thread), which
varies less than the wall time on a loaded machine; the ratios are of the best round, the first
call of each loop (compile or cache load) not counted. Both loops must give the same metrics
bit for bit (checked on the first call). Not a test: nothing is asserted about speed.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

CASES = ("t1", "bs", "phys")


def problem(case: str, n: int):
    """(model, controller, x0, simulate keywords) of a case."""
    import nhstab

    if case == "t1":
        model, ctrl, x0, dist = _common.problem(n)
        return model, ctrl, x0, {"disturbance": dist}
    sys.path.insert(0, str(_common.ROOT / "tests"))
    from cases import case as named
    from cases import make_controller

    if case == "bs":
        model = nhstab.Model(nhstab.FreeLink(), "thesis")
        x0 = model.initial_state(np.random.default_rng(0).uniform(-0.5, 0.5, size=(n, 6)))
        return model, make_controller(named("bs_ppr_1")), x0, {}
    model = nhstab.Model(nhstab.FreeLink(), "physical")
    return model, make_controller(named("asmc_fl_3")), model.initial_state(
        _common.random_ics(n)), {}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", choices=CASES, default="t1")
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--horizon", type=float, default=2.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--chunks", default="128", help="comma-separated chunk sizes")
    ap.add_argument("--json")
    args = ap.parse_args()

    import nhstab
    from nhstab import kernels

    sim = importlib.import_module("nhstab.simulate")
    _common.header(f"bench_loops: run_chunk vs run_batch, case {args.case}")
    model, ctrl, x0, kw = problem(args.case, args.runs)
    loops = [("run_batch", sim.CHUNK)] + [("run_chunk", int(c)) for c in args.chunks.split(",")]
    wall: dict = {lp: [] for lp in loops}
    cpu: dict = {lp: [] for lp in loops}

    def call(loop, chunk):
        kernels.LOOP, sim.CHUNK = loop, chunk
        t0, c0 = time.perf_counter(), time.process_time()
        res = nhstab.simulate(model, ctrl, x0, horizon=args.horizon, dt=1e-3,
                              store_trajectory=False, **kw)
        return time.perf_counter() - t0, time.process_time() - c0, res

    first = {}
    ref = None
    for lp in loops:
        w, _, res = call(*lp)
        got = np.column_stack([res.metrics[k] for k in sorted(res.metrics)])
        ref = got if ref is None else ref
        first[lp] = w
        same = np.array_equal(got, ref, equal_nan=True)
        print(f"# first call {lp[0]} (chunk {lp[1]}): {w:.2f} s, metrics"
              f" {'equal to run_batch bit for bit' if same else 'DIFFER from run_batch'}",
              flush=True)
    for _ in range(args.rounds):
        for lp in loops:
            w, c, _ = call(*lp)
            wall[lp].append(w)
            cpu[lp].append(c)
    wb, cb = min(wall[loops[0]]), min(cpu[loops[0]])
    print("| loop | chunk | wall best (s) | / run_batch | CPU best (s) | / run_batch |")
    print("| --- | --- | --- | --- | --- | --- |")
    for lp in loops:
        print(f"| {lp[0]} | {lp[1]} | {min(wall[lp]):.3f} | {min(wall[lp]) / wb:.2f} |"
              f" {min(cpu[lp]):.3f} | {min(cpu[lp]) / cb:.2f} |")
    _common.write_json(args.json, {
        "benchmark": "bench_loops", "args": vars(args),
        "first_call_s": {f"{a}:{b}": v for (a, b), v in first.items()},
        "wall_s": {f"{a}:{b}": v for (a, b), v in wall.items()},
        "cpu_s": {f"{a}:{b}": v for (a, b), v in cpu.items()}})


if __name__ == "__main__":
    main()
