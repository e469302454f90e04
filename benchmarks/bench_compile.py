"""Issue 10: what one kernel's cold compile costs, and the least any kernel of those runs can cost.

    python benchmarks/bench_compile.py [--base CHECKOUT] [--kernels asmc_bf:FreeLink,...]
                                       [--features 2,1,1,1] [--hand] [--per-run 300]
                                       [--json PATH]

Each measurement is a fresh process (this interpreter) with an empty ``NUMBA_CACHE_DIR`` that
compiles one thing and reports its CPU seconds (user + system of the process), wall seconds,
the number of statements of ``run_batch``'s typed IR (what numba types and lowers) and the
per-pass times of numba's pipeline (``pipeline_times``: wall time, so they inflate with the
machine's load). What is compiled:

- ``--kernels``: nhstab's kernel of each ``law:plant`` (class names of ``nhstab``) with the
  run-time paths of a nominal batch (RK4, continuous control, no noise, no belief); with
  ``--features m,s,n,b`` also with those :class:`nhstab.kernels.Features` (method code and three
  flags, e.g. ``2,1,1,1`` for every path), and with ``--base`` the same kernels of another
  checkout side by side (imported first on ``PYTHONPATH``; a checkout without feature
  specialization compiles every path);
- ``--hand``: ``bench_handwritten.py``'s loop (one law, one plant, RK4, two metrics, the state
  in registers) compiled serially (``parallel=False``, as nhstab's loop; the lower bound for
  these runs with numba) and as the benchmark runs it (``parallel=True``).

``--per-run N`` also times N target-1 runs (asmc_bf, thesis fidelity) on one thread after the
compile (best of 3, CPU ms per run) in the ``asmc_bf:FreeLink`` processes. Measurements run one
after the other, alternating checkouts. Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent

CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, {bench!r})
spec = json.loads({spec!r})

def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime

def typed_stmts(disp):
    cres = next(iter(disp.overloads.values()))
    blocks = cres.type_annotation.blocks
    times = {{name: round(t.run, 3) for name, t in
             cres.metadata["pipeline_times"]["nopython"].items() if t.run >= 0.05}}
    return sum(len(b.body) for b in blocks.values()), times

import numpy as np
import nhstab  # noqa: F401  (configures the numba cache)
out = {{}}
c0, t0 = cpu(), time.perf_counter()
if spec["what"] == "hand":
    from numba import njit
    import bench_handwritten as bh
    fn = bh.handwritten if spec["parallel"] else njit(error_model="numpy")(bh.handwritten.py_func)
    z = np.zeros((1, 6)); f = np.empty((1, 13)); s = np.empty(1); n = np.empty(1)
    fn(z, 1.0, 1.5, 2.0, 1e-3, 1, False, f, s, n)
    out["cpu_s"], out["wall_s"] = cpu() - c0, time.perf_counter() - t0
    out["typed_ir_statements"], out["pipeline_times"] = typed_stmts(fn)
else:
    from nhstab import kernels
    law, plant = getattr(nhstab, spec["law"]), getattr(nhstab, spec["plant"])
    kw = {{}} if spec["features"] is None else {{"features": kernels.Features(*spec["features"])}}
    kernels.compile_one(law, plant, **kw)
    out["cpu_s"], out["wall_s"] = cpu() - c0, time.perf_counter() - t0
    mod = kernels.kernel(law, plant, **kw)
    out["typed_ir_statements"], out["pipeline_times"] = typed_stmts(mod.run_batch)
    if spec["per_run"] and spec["law"] == "ASMCBF" and spec["plant"] == "FreeLink":
        import _common
        run = _common.target1(spec["per_run"])
        best = None
        for _ in range(3):
            c1 = cpu()
            run()
            ms = (cpu() - c1) / spec["per_run"] * 1e3
            best = ms if best is None else min(best, ms)
        out["per_run_cpu_ms"] = best
print("RESULT " + json.dumps(out))
"""


def one(checkout: Path, spec: dict) -> dict:
    with tempfile.TemporaryDirectory(prefix="compile-cache-") as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=tmp, PYTHONPATH=str(checkout),
                   NUMBA_NUM_THREADS="1")
        code = CHILD.format(bench=str(HERE / "benchmarks"), spec=json.dumps(spec))
        load0 = os.getloadavg()[0]
        proc = subprocess.run([sys.executable, "-c", code], cwd=tmp, env=env,
                              capture_output=True, text=True)
    row = {"checkout": str(checkout), **spec, "load_avg_1m": [load0, os.getloadavg()[0]],
           "utc": time.strftime("%H:%M:%S", time.gmtime())}
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            row.update(json.loads(line[7:]))
    if proc.returncode:
        row["error"] = proc.stderr[-800:]
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", type=Path, help="a reference checkout, measured side by side")
    ap.add_argument("--kernels", default="ASMCBF:FreeLink",
                    help="comma-separated law:plant class names of nhstab ('' for none)")
    ap.add_argument("--features", help="also these Features: method,sampled,noise,belief")
    ap.add_argument("--hand", action="store_true", help="also bench_handwritten.py's loop")
    ap.add_argument("--per-run", type=int, default=0, help="target-1 runs timed after compile")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    rows = []

    def record(row: dict) -> None:
        short = {k: row[k] for k in ("utc", "what", "law", "plant", "features", "parallel",
                                     "cpu_s", "wall_s", "typed_ir_statements", "per_run_cpu_ms",
                                     "load_avg_1m", "error") if k in row}
        short["checkout"] = "base" if a.base and row["checkout"] == str(a.base) else "this"
        print(json.dumps(short), flush=True)
        rows.append(row)

    if a.hand:
        for parallel in (False, True):
            record(one(HERE, {"what": "hand", "parallel": parallel}))
    feats = [None] + ([[int(v) for v in a.features.split(",")]] if a.features else [])
    for pair in filter(None, a.kernels.split(",")):
        law, plant = pair.split(":")
        for f in feats:
            spec = {"what": "kernel", "law": law, "plant": plant, "features": f,
                    "per_run": a.per_run}
            record(one(HERE, spec))
            if a.base and f is None:
                record(one(a.base.resolve(), spec))
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
