"""Issue 10, target 2: a cold ``nhstab reproduce``, this checkout against a reference commit.

    python benchmarks/bench_cold.py --base /path/to/worktree/of/f04d104 [--base-python PY]
                                    [--rounds 1] [--robustness-draws 0,default] [--json PATH]

Each round runs, one after the other (never at once), ``nhstab reproduce`` from the reference
worktree and from this checkout, each with an empty ``NUMBA_CACHE_DIR`` (the kernel cache
emptied) and an empty store, and measures wall time, the child's CPU time and the machine's
load average beside it. The ratio new/base of each round is the figure (the machine's speed
drifts within an hour; a ratio measured side by side is what is comparable). Both use this
interpreter, the reference's packages found first on ``PYTHONPATH``, unless
``--base-python`` names the reference's own (e.g. its virtual environment's).

This checkout's ``nhstab reproduce`` also judges the thesis's robustness words from a
robustness study it runs (issue 13), which the reference does not: ``--robustness-draws 0``
measures it without the study (the reference's work: like with like), ``default`` with the
default study; a comma-separated list measures each, one after the other, against the same
reference run of the round. Each run's kernel compile lines (stderr) are kept.

Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent


def one(checkout: Path, extra: list[str] = (), python: str = sys.executable) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=f"{tmp}/numba", PYTHONPATH=str(checkout))
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run(
            [python, "-c", "from runner.cli import main; main()", "reproduce",
             "--store", f"{tmp}/res", "--out", f"{tmp}/rep", *extra],
            cwd=checkout, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        return {"checkout": str(checkout), "rc": proc.returncode, "wall_s": round(wall, 2),
                "cpu_s": round((r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), 2),
                "load_avg_1m": os.getloadavg()[0], "args": list(extra),
                "compile_lines": [ln for ln in proc.stderr.splitlines() if "compil" in ln],
                "stderr_tail": proc.stderr[-600:],
                "stdout_head": proc.stdout[:200]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, type=Path)
    ap.add_argument("--base-python", default=sys.executable,
                    help="the reference's interpreter (default this one, the reference's"
                         " packages first on PYTHONPATH)")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--robustness-draws", default="default",
                    help="this checkout's reproduce: comma-separated draws per level, 0 (no"
                         " robustness study, like the reference) and/or default")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    out = []
    variants = [[] if v == "default" else ["--robustness-draws", v]
                for v in a.robustness_draws.split(",")]
    for r in range(a.rounds):
        base = one(a.base.resolve(), python=a.base_python)
        for extra in variants:
            new = one(HERE, extra)
            row = {"round": r, "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                   "new_args": extra, "base": base, "new": new,
                   "ratio_wall": round(new["wall_s"] / base["wall_s"], 3),
                   "ratio_cpu": round(new["cpu_s"] / base["cpu_s"], 3)}
            print(json.dumps({k: row[k] for k in ("round", "utc", "new_args", "ratio_wall",
                                                  "ratio_cpu")}
                             | {f"{w}_{k}": row[w][k] for w in ("base", "new")
                                for k in ("wall_s", "cpu_s", "rc", "load_avg_1m")}
                             | {"new_compile_lines": new["compile_lines"]}), flush=True)
            out.append(row)
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
