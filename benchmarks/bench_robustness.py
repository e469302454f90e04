"""Issue 13's target: ``nhstab robustness`` end to end against ``nhstab.simulate`` of the same runs.

1. ``nhstab robustness`` (the seven thesis cases, every law of interest, the three families, the
   default δ grid and α grid, ``--draws N``, 20 s horizon, h = 1 ms RK4, metrics only) in a fresh
   store, as a subprocess, timed from start to exit: start-up, composition, planning, every
   ``run_and_store`` call (prepare, simulate, store), the tables and the HTML report.
2. The reference, in the same script run right after: the study's distinct simulated runs (its
   per-run CSV; rejected draws are never simulated), their stored experiments prepared in this
   process and simulated with :func:`nhstab.simulate`, one call per batch the runner would form
   (same fidelity, plant class, law and settings), only the simulate calls timed.

Target: (1) <= 1.5 x (2). Nothing asserts it; the figures go to stdout and ``--json``. The
kernels are compiled (or loaded from the cache) by a warm-up study before (1) is timed.

Usage::

    python benchmarks/bench_robustness.py                  # N = 200 (the default study)
    python benchmarks/bench_robustness.py --draws 20 --json out.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine  # noqa: E402

NHSTAB = [sys.executable, "-c", "from runner.cli import main; main()"]


def study(draws: int, tmp: Path, extra=()) -> tuple[float, str]:
    cmd = [*NHSTAB, "robustness", "--store", "results", "--out", "out", "--draws", str(draws),
           *extra]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {res.returncode}:\n{res.stderr}")
    return wall, res.stdout


def reference(tmp: Path) -> dict:
    """The study's distinct simulated runs through nhstab.simulate, batched as the runner
    batches them; only the simulate calls are timed."""
    import pandas as pd

    import nhstab
    from nhstab.store import Store
    from runner.execute import _simulate
    from runner.experiment import prepare

    runs = pd.read_csv(tmp / "out" / "robustness_runs.csv")
    ids = list(dict.fromkeys(runs.loc[runs["status"] != "rejected", "run_id"].astype(str)))
    stored = Store(tmp / "results").load_runs(run_ids=ids)
    prepared = [prepare(json.loads(c)) for c in stored["config"]]
    batches: dict[tuple, list] = {}
    for p in prepared:
        batches.setdefault(p.batch_key, []).append(p)
    t = 0.0
    for batch in batches.values():
        t0 = time.perf_counter()
        _simulate(batch)  # the runner's own call of nhstab.simulate on a batch
        t += time.perf_counter() - t0
    return {"runs": len(prepared), "batches": len(batches), "simulate_s": t,
            "nhstab_version": nhstab.__version__}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--draws", type=int, default=200)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    facts = machine()
    with tempfile.TemporaryDirectory() as warm:  # compile or load every kernel first
        study(1, Path(warm), ["--deltas", "0,0.1", "--alphas", "0,1", "--horizon", "0.1"])
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        wall, out = study(args.draws, tmp)
        ref = reference(tmp)
    ratio = wall / ref["simulate_s"]
    line = next((ln for ln in out.splitlines() if " rows, " in ln), "")
    print(f"nhstab robustness --draws {args.draws}: {wall:.1f} s end to end ({line})")
    print(f"nhstab.simulate of the same {ref['runs']} runs in {ref['batches']} batches: "
          f"{ref['simulate_s']:.1f} s")
    print(f"ratio {ratio:.2f} (target <= 1.5); load average {facts.get('loadavg')}")
    if args.json:
        args.json.write_text(json.dumps({"draws": args.draws, "study_s": wall, **ref,
                                         "ratio": ratio, "summary": line, "machine": facts},
                                        indent=2, default=str))


if __name__ == "__main__":
    main()
