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
kernels are compiled (or loaded from the cache) by a warm-up study before (1) is timed. With
``--base DIR`` (a plain checkout of the code before, e.g. ``git archive 2c24316``, imported
through PYTHONPATH) the same study also runs on that code, in its own fresh store, right
after (1) and before (2): both ratios use the one reference (the runs' ids, and so the runs,
are the same while ``nhstab/`` is).

Usage::

    python benchmarks/bench_robustness.py                  # N = 200 (the default study)
    python benchmarks/bench_robustness.py --draws 20 --json out.json
    python benchmarks/bench_robustness.py --draws 200 --base /tmp/study-base --json out.json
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine  # noqa: E402

NHSTAB = [sys.executable, "-c", "from runner.cli import main; main()"]


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def study(draws: int, tmp: Path, extra=(), code: Path | None = None) -> tuple[float, str]:
    """``nhstab robustness --draws N`` in ``tmp`` (a fresh store), wall time from start to
    exit; ``code``: run that checkout's code instead (PYTHONPATH). The process's CPU time
    (user + system, every thread) is appended to the output as ``cpu_s=...``: on a machine
    others load, it moves less than the wall time."""
    cmd = [*NHSTAB, "robustness", "--store", "results", "--out", "out", "--draws", str(draws),
           *extra]
    env = dict(os.environ)
    if code is not None:
        env["PYTHONPATH"] = str(code) + os.pathsep + env.get("PYTHONPATH", "")
    t0, c0 = time.perf_counter(), _children_cpu()
    res = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    res.stdout += f"\ncpu_s={_children_cpu() - c0:.2f}\n"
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
    t = cpu = 0.0
    for batch in batches.values():
        t0, c0 = time.perf_counter(), time.process_time()
        _simulate(batch)  # the runner's own call of nhstab.simulate on a batch
        t += time.perf_counter() - t0
        cpu += time.process_time() - c0
    return {"runs": len(prepared), "batches": len(batches), "simulate_s": t, "simulate_cpu_s": cpu,
            "nhstab_version": nhstab.__version__}


def _cpu_of(text: str) -> float:
    return float(text.rsplit("cpu_s=", 1)[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--draws", type=int, default=200)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--base", type=Path, default=None, metavar="DIR",
                    help="also run the study on this checkout (the code before), beside")
    args = ap.parse_args()
    facts = machine()
    codes = [None] + ([args.base] if args.base else [])
    for code in codes:  # compile or load every kernel first (and each code's imports)
        with tempfile.TemporaryDirectory() as warm:
            study(1, Path(warm), ["--deltas", "0,0.1", "--alphas", "0,1", "--horizon", "0.1"],
                  code)
    out: dict = {"draws": args.draws, "machine": facts}
    with tempfile.TemporaryDirectory() as d, tempfile.TemporaryDirectory() as b:
        tmp = Path(d)
        t0 = time.time()
        wall, text = study(args.draws, tmp)
        line = next((ln for ln in text.splitlines() if " rows, " in ln), "")
        out.update(study_s=wall, study_cpu_s=_cpu_of(text), summary=line, utc_start=time.strftime(
            "%H:%M:%S", time.gmtime(t0)))
        if args.base:
            bwall, btext = study(args.draws, Path(b), code=args.base)
            out.update(base=str(args.base), base_study_s=bwall, base_cpu_s=_cpu_of(btext),
                       base_summary=next(
                (ln for ln in btext.splitlines() if " rows, " in ln), ""))
        out.update(reference(tmp))
        out["utc_end"] = time.strftime("%H:%M:%S", time.gmtime())
    out["ratio"] = wall / out["simulate_s"]
    out["loadavg_end"] = os.getloadavg()
    out["cpu_ratio"] = out["study_cpu_s"] / out["simulate_cpu_s"]
    print(f"nhstab robustness --draws {args.draws}: {wall:.1f} s end to end, "
          f"{out['study_cpu_s']:.1f} s CPU ({line})")
    if args.base:
        out["base_ratio"] = out["base_study_s"] / out["simulate_s"]
        out["base_cpu_ratio"] = out["base_cpu_s"] / out["simulate_cpu_s"]
        print(f"  the same on {args.base}: {out['base_study_s']:.1f} s, "
              f"{out['base_cpu_s']:.1f} s CPU ({out['base_summary']})")
    print(f"nhstab.simulate of the same {out['runs']} runs in {out['batches']} batches: "
          f"{out['simulate_s']:.1f} s, {out['simulate_cpu_s']:.1f} s CPU")
    print(f"ratio {out['ratio']:.2f} (target <= 1.5), CPU {out['cpu_ratio']:.2f}"
          + (f"; base {out['base_ratio']:.2f}, CPU {out['base_cpu_ratio']:.2f}"
             if args.base else "")
          + f"; load average {facts.get('loadavg')} at the start, {out['loadavg_end']} at the end")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2, default=str))


if __name__ == "__main__":
    main()
