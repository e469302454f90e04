"""What LLVM's optimization level does to a kernel's compile and to its run: the asmc_bf ×
free-link kernel (target 1's law, thesis fidelity and disturbances) compiled on an empty cache
under ``NUMBA_OPT`` = 3 (numba's default), 2 and 1, each in a process of its own, then 500 runs
× 2 s timed (best CPU time of 3) and their metrics compared with level 3's.

    python benchmarks/bench_opt_level.py [--levels 3,2,1] [--runs 500]

CPU time (``time.process_time``, every thread), so that a loaded machine stretches it less
than wall time. Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_ONE = """
import json, sys, time
import numpy as np
import nhstab
from nhstab import kernels
runs, out = int(sys.argv[1]), sys.argv[2]
c0 = time.process_time()
ctrl = nhstab.ASMCBF(c=1.0, k=1.5, M=2.0)
kernels.compile_one(nhstab.ASMCBF, nhstab.FreeLink, features=kernels.features_for(controller=ctrl))
compile_cpu = time.process_time() - c0
model = nhstab.Model(nhstab.FreeLink(), "thesis")
x0 = model.initial_state(np.random.default_rng(0).uniform(-0.5, 0.5, (runs, 6)))
kw = dict(horizon=2.0, dt=1e-3, store_trajectory=False, disturbance=nhstab.THESIS_DISTURBANCE)
nhstab.simulate(model, ctrl, x0[:2], **kw)
best = float("inf")
for _ in range(3):
    c1 = time.process_time()
    r = nhstab.simulate(model, ctrl, x0, **kw)
    best = min(best, time.process_time() - c1)
np.save(out, np.array([np.asarray(r.metrics[k], dtype=float) for k in sorted(r.metrics)]))
print(json.dumps({"compile_cpu_s": round(compile_cpu, 1), "run_cpu_s": round(best, 3)}))
"""


def main() -> None:
    import numpy as np

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--levels", default="3,2,1")
    ap.add_argument("--runs", type=int, default=500)
    ap.add_argument("--json", help="write the rows and the machine facts here")
    args = ap.parse_args()
    _common.header("bench_opt_level: LLVM's optimization level, a kernel's compile and run")
    rows = []
    with tempfile.TemporaryDirectory() as d:
        ref = None
        for level in args.levels.split(","):
            out = Path(d) / f"m{level}.npy"
            env = dict(os.environ, NUMBA_OPT=level, NUMBA_CACHE_DIR=str(Path(d) / f"c{level}"))
            res = subprocess.run([sys.executable, "-c", _ONE, str(args.runs), str(out)], env=env,
                                 capture_output=True, text=True, check=True)
            row = json.loads(res.stdout.strip().splitlines()[-1])
            metrics = np.load(out)
            ref = metrics if ref is None else ref
            row.update(NUMBA_OPT=int(level),
                       metrics_equal_to_first=bool(np.array_equal(metrics, ref, equal_nan=True)))
            rows.append(row)
    _common.table(rows, ["NUMBA_OPT", "compile_cpu_s", "run_cpu_s", "metrics_equal_to_first"])
    _common.write_json(args.json, {"benchmark": "bench_opt_level", "args": vars(args),
                                   "rows": rows})


if __name__ == "__main__":
    main()
