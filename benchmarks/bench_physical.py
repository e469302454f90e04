"""Issue 21: ``physical`` fidelity, N asmc_fl_3 runs through ``nhstab.simulate``, this
checkout against a reference checkout, interleaved in rounds.

    python benchmarks/bench_physical.py --baseline DIR [--runs 10000] [--rounds 3] [--json PATH]

The runs are asmc_fl_3's law and gains at ``fidelity=physical`` with ``ic=random_box``,
``ic.seed`` 0 .. N-1 (:data:`OVERRIDES`), composed and prepared by the runner in each code's own
process
(bench_sweep.py's in-process reference: batches of 2,000, only the simulate calls timed, the
kernel loaded from the cache before). Each round runs this checkout, then the reference (its
packages first on ``PYTHONPATH``). The figure is current / reference of the best round.
Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sweep import _SIMULATE_REF, _run  # noqa: E402

#: asmc_fl_3's law and gains (thesis §5.1.1, simulation 3) on the free link at physical fidelity,
#: no disturbance, the default 10 s horizon, random ICs (the case's own IC is one fixed point)
OVERRIDES = ["plant=free_link", "controller=asmc", "gains=asmc_fl_3_asmc", "fidelity=physical",
             "disturbance=none", "ic=random_box"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", type=Path, required=True, metavar="DIR")
    ap.add_argument("--runs", type=int, default=10000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    codes = {"current": None, "reference": args.baseline}
    got: dict = {label: [] for label in codes}
    cmd = [sys.executable, "-c", _SIMULATE_REF, str(args.runs), "0", *OVERRIDES]
    with tempfile.TemporaryDirectory(prefix="nhstab-physical-") as d:
        for _ in range(args.rounds):
            for label, code in codes.items():
                got[label].append(json.loads(_run(cmd, Path(d), code)["last"]))
                print(f"{label}: {json.dumps(got[label][-1])}", flush=True)
    out = {"runs": args.runs, "overrides": OVERRIDES, "rounds": got,
           "utc_end": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())}
    for label in codes:
        out[f"{label}_s"] = min(r["simulate_s"] for r in got[label])
    out["ratio"] = out["current_s"] / out["reference_s"]
    print(f"{args.runs} asmc_fl_3 runs at physical fidelity: current {out['current_s']:.2f} s,"
          f" reference {out['reference_s']:.2f} s: {out['ratio']:.2f}x")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
