"""Issue 13: what input-channel errors cost the kernel (gains per run against the nominal loop).

    python benchmarks/bench_input_channels.py [--runs 256] [--repeat 5] [--json PATH]

The runs of a robustness study's input-gain family differ from the nominal runs only by their
per-run gains (``nhstab.simulate(input_gain=...)``, docs/simulator.md "Input channels"), so the
family's share of the study's target (issue 13: the tables in <= 1.5x the in-process simulate
time of the same runs) depends on what the gains add per step. Measured side by side in one
process, alternating, best of ``--repeat`` each:

* ``thesis``: target 1's problem (asmc_bf on the free link, thesis disturbances, random ICs of
  ``ic=random_box``, 10 s, RK4 at 1 ms, metrics only), nominal against every run with its own
  gains on (v1, v2, w) drawn uniformly in [0.8, 1.2];
* ``physical``: the same ICs with asmc (asmc_fl_1's gains) at physical fidelity, nominal
  against per-run gains on the two forces;
* ``delay``: the thesis problem under sampled control (T_s = 10 ms), no delay against a delay of
  2 periods with the gains on.

The ratio is (with errors) / (nominal) of the best times; absolute figures beside it. Not a
test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args()

    import nhstab

    _common.header("issue 13: input-channel errors against the nominal loop")
    n = args.runs
    model, ctrl, x0, dist = _common.problem(n)
    phys = nhstab.Model(nhstab.FreeLink(), "physical")
    asmc = nhstab.ASMC(k1=1.3, k2=2, k3=1, k4=1.6, k5=1.5)
    q0 = phys.initial_state(_common.random_ics(n), "chart")
    rng = np.random.default_rng(13)
    g3, g2 = rng.uniform(0.8, 1.2, (n, 3)), rng.uniform(0.8, 1.2, (n, 2))
    base = dict(horizon=10.0, dt=1e-3, store_trajectory=False)
    sampled = dict(base, control="sampled", sample_period=0.01)
    pairs = {
        "thesis": (lambda **kw: nhstab.simulate(model, ctrl, x0, disturbance=dist, **base, **kw),
                   dict(input_gain=g3)),
        "physical": (lambda **kw: nhstab.simulate(phys, asmc, q0, **base, **kw),
                     dict(input_gain=g2)),
        "delay": (lambda **kw: nhstab.simulate(model, ctrl, x0, disturbance=dist, **sampled,
                                               **kw),
                  dict(input_gain=g3, input_delay=2)),
    }
    rows, raw = [], {}
    for name, (run, errors) in pairs.items():
        run(), run(**errors)  # warm-up: compile or load the kernel
        times = {"nominal": [], "errors": []}
        loads = []
        for _ in range(args.repeat):
            for key, kw in (("nominal", {}), ("errors", errors)):
                with _common.LoadMonitor() as mon:
                    run(**kw)
                times[key].append(mon.result["wall_s"])
                loads.append(mon.result)
        best = {k: min(v) for k, v in times.items()}
        others = max((x.get("others", 0.0) for x in loads), default=0.0)
        rows.append({"case": name, "runs": n, "nominal_s": best["nominal"],
                     "errors_s": best["errors"], "ratio": best["errors"] / best["nominal"],
                     "ms_per_run": 1000 * best["errors"] / n, "others_max": f"{others:.0%}"})
        raw[name] = {"times": times, "loads": loads}
    _common.table(rows, ["case", "runs", "nominal_s", "errors_s", "ratio", "ms_per_run",
                         "others_max"])
    _common.write_json(args.json, {"runs": n, "repeat": args.repeat, "rows": rows, "raw": raw})


if __name__ == "__main__":
    main()
