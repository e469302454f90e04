"""Issue 14's target: ``nhstab tune`` end to end against ``nhstab.simulate`` of the same runs.

1. ``nhstab tune asmc_fl_1_surface_fixed`` (asmc_fl_1 from its IC, 20 s horizon, h = 1 ms RK4,
   TPE over k1..k5, journal storage in the store, trajectories stored) with ``tune.trials=N``
   in a fresh store, as a subprocess, timed from start to exit (start-up, composition, every
   ask-batch's ``run_and_store`` call, Optuna's asks and tells, the study table, gains file; no
   report). The command's own ``tune: time:`` line splits it into runs (simulate + store) and
   Optuna's ask + tell.
2. The reference, in the same script run right after: the N stored runs' experiments, prepared
   in this process, simulated with :func:`nhstab.simulate` in batches of the same size (the
   trajectories recorded, as the study's runs did), only the simulate calls timed.

Target: (1) <= 3 x (2). Nothing asserts it; the figures go to stdout and ``--json``.

Usage::

    python benchmarks/bench_tune.py                      # N = 2000, batch 64
    python benchmarks/bench_tune.py --trials 256 --batch 64 --json out.json
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine  # noqa: E402

NHSTAB = [sys.executable, "-c", "from runner.cli import main; main()"]
_TIME = re.compile(r"tune: time: runs \(simulate \+ store\) ([\d.]+) s, Optuna ask \+ tell "
                   r"([\d.]+) s \(([\d.]+) ms per trial\), whole study loop ([\d.]+) s")


def bench_tune(trials: int, batch: int, tmp: Path) -> dict:
    cmd = [*NHSTAB, "tune", "asmc_fl_1_surface_fixed", f"tune.trials={trials}",
           f"tune.batch={batch}", "tune.study=bench", "--store", "results", "--no-report",
           "--out", "out"]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {res.returncode}:\n{res.stderr}")
    m = _TIME.search(res.stdout)
    if m is None:
        raise RuntimeError(f"no timing line in:\n{res.stdout}")
    runs_s, optuna_s, per_trial_ms, loop_s = map(float, m.groups())
    return {"command": " ".join(cmd[3:]), "wall_s": wall, "runs_s": runs_s,
            "optuna_s": optuna_s, "optuna_ms_per_trial": per_trial_ms, "loop_s": loop_s,
            "stdout_tail": res.stdout.strip().splitlines()[-3:]}


def bench_simulate(tmp: Path, batch: int) -> dict:
    import numpy as np

    import nhstab
    from nhstab.store import Store
    from runner.experiment import prepare
    from runner.tune import trial_table

    table = trial_table(tmp / "results", "bench")
    store = Store(tmp / "results")
    runs = store.load_runs().set_index("run_id")
    prepared = [prepare(json.loads(runs.loc[rid, "config"])) for rid in table["run_id"]]
    kw = dict(prepared[0].sim_kwargs)
    total, calls = 0.0, 0
    for lo in range(0, len(prepared), batch):
        part = prepared[lo:lo + batch]
        t0 = time.perf_counter()
        nhstab.simulate([p.model for p in part], [p.controller for p in part],
                        np.stack([p.x0 for p in part]),
                        disturbance=[p.disturbance for p in part],
                        noise_seed=[p.noise_seed for p in part], **kw)
        total += time.perf_counter() - t0
        calls += 1
    return {"runs": len(prepared), "distinct": int(table["run_id"].nunique()),
            "simulate_s": total, "calls": calls, "per_run_ms": 1000 * total / len(prepared)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="nhstab_tune_") as d:
        tmp = Path(d)
        before = machine()
        tune = bench_tune(args.trials, args.batch, tmp)
        ref = bench_simulate(tmp, args.batch)
    ratio = tune["wall_s"] / ref["simulate_s"]
    out = {"trials": args.trials, "batch": args.batch, "tune": tune, "simulate": ref,
           "ratio": ratio, "target": 3.0, "machine_before": before, "machine_after": machine()}
    print(f"nhstab tune, {args.trials} trials (batches of {args.batch}), end to end: "
          f"{tune['wall_s']:.1f} s (runs: simulate + store {tune['runs_s']:.1f} s; Optuna ask + "
          f"tell {tune['optuna_s']:.1f} s = {tune['optuna_ms_per_trial']:.1f} ms per trial)")
    print(f"nhstab.simulate of the same {ref['runs']} runs ({ref['distinct']} distinct), "
          f"{ref['calls']} calls: {ref['simulate_s']:.1f} s ({ref['per_run_ms']:.1f} ms per run)")
    print(f"ratio {ratio:.2f} (target <= 3)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=str) + "\n")


if __name__ == "__main__":
    main()
