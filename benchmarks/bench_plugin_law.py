"""Issue 21: the first use of a new plug-in law, CPU seconds of compiling it, this checkout and
a reference side by side.

    python benchmarks/bench_plugin_law.py [--baseline-python PY] [--rounds 1] [--json PATH]

For each code (this interpreter's nhstab, then ``--baseline-python``'s), in an empty
``NUMBA_CACHE_DIR``:

1. a process runs the built-in ``asmc`` law on the free link at thesis fidelity (4 runs, 10 ms):
   every part a new law shares with the built-ins (plant, integrator, metrics) is compiled and
   cached;
2. a fresh process runs the example plug-in's ``super_twisting`` law
   (examples/nhstab-supertwisting) on the same plant: its first use;
3. the same again, everything cached.

The figure is the CPU time (user + system, GNU time) of (2) minus that of (3): what the first
use of the new law costs beyond loading it. Target: ≤ 5 s. Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sweep import _run  # noqa: E402

#: one short batch of a law on the free link at thesis fidelity (public API only)
_RUN_LAW = """
import sys
import numpy as np
import nhstab
if sys.argv[1] == "super_twisting":
    from nhstab_supertwisting import SuperTwisting
    law = SuperTwisting()
else:
    law = nhstab.ASMC(k1=1.3, k2=2.0, k3=1.0, k4=1.6, k5=1.5)
model = nhstab.Model(nhstab.FreeLink(), "thesis")
ics = np.random.default_rng(0).uniform([-1, -1, -0.5, -0.5, -0.5, -0.5],
                                       [1, 1, 0.5, 0.5, 0.5, 0.5], size=(4, 6))
nhstab.simulate(model, law, model.initial_state(ics), horizon=0.01, dt=1e-3)
print("ok")
"""


def one(python: str, tmp: Path) -> dict:
    """Steps 1-3 in a fresh cache for one interpreter."""
    with tempfile.TemporaryDirectory(dir=tmp) as cache:
        old = os.environ.get("NUMBA_CACHE_DIR")
        os.environ["NUMBA_CACHE_DIR"] = cache
        try:
            builtin = _run([python, "-c", _RUN_LAW, "asmc"], tmp)
            first = _run([python, "-c", _RUN_LAW, "super_twisting"], tmp)
            again = _run([python, "-c", _RUN_LAW, "super_twisting"], tmp)
        finally:
            if old is None:
                os.environ.pop("NUMBA_CACHE_DIR")
            else:
                os.environ["NUMBA_CACHE_DIR"] = old
    return {"python": python, "builtin_cpu_s": builtin["cpu_s"], "first_cpu_s": first["cpu_s"],
            "first_wall_s": first["wall_s"], "cached_cpu_s": again["cpu_s"],
            "compile_cpu_s": first["cpu_s"] - again["cpu_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline-python", default=None,
                    help="the reference's interpreter (its nhstab and example plug-in)")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    pythons = {"current": sys.executable}
    if args.baseline_python:
        pythons["reference"] = args.baseline_python
    got: dict = {label: [] for label in pythons}
    with tempfile.TemporaryDirectory(prefix="nhstab-plugin-") as d:
        for _ in range(args.rounds):
            for label, py in pythons.items():
                got[label].append(one(py, Path(d)))
                print(f"{label}: {json.dumps(got[label][-1])}", flush=True)
    out = {"rounds": got, "utc_end": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())}
    for label in pythons:
        out[f"{label}_compile_cpu_s"] = min(r["compile_cpu_s"] for r in got[label])
    print(f"first use of a new plug-in law: {out['current_compile_cpu_s']:.1f} s CPU"
          + (f" (reference {out['reference_compile_cpu_s']:.1f} s)" if "reference" in got
             else ""))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
