"""Sweep-level benchmarks of issue 6 (targets 2, 3 and the single-run part of 5).

Each measurement runs the real console command in a subprocess against a fresh store in a
temporary directory and reports wall time and the peak resident memory of the command (its
process tree's maximum RSS, from ``resource.getrusage(RUSAGE_CHILDREN)``):

* ``cli10k``: ``nhstab-run -m hydra/sweeper=batched ... ic.seed='range(N)'`` — asmc_bf at thesis
  fidelity with the thesis disturbances, random ICs, 10 s horizon, h = 1 ms RK4, trajectories
  stored at 100 Hz — then the same command again (every run already stored);
* ``per_job``: the batched sweeper against Hydra's basic sweeper on the same J-job sweep
  (1 s horizon), reported as cost per job, and beside them one job of that sweep through
  per-run ``solve_ivp`` RK45 (``bench_solve_ivp.py``: 1 s simulated, bounded by a timeout,
  the 10 s figure extrapolated and labelled so);
* ``single``: ``nhstab-run case=bs_ppr_1`` end to end, including start-up (warm numba cache).

Usage::

    python benchmarks/bench_sweep.py                     # everything, N = 10000, J = 200
    python benchmarks/bench_sweep.py --only single --repeat 5
    python benchmarks/bench_sweep.py --runs 2000 --jobs 50 --json out.json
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

RUN = [sys.executable, "-c", "from runner.app import main; main()"]


def _timed(cmd: list[str], cwd: Path) -> dict:
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {res.returncode}:\n{res.stdout}\n"
                           f"{res.stderr}")
    # ru_maxrss is the max over all waited-for children so far: only meaningful when it grew
    return {"wall_s": wall, "peak_rss_mib": peak / 1024 if peak > before else None,
            "stdout_tail": res.stdout.strip().splitlines()[-3:]}


def bench_cli(n: int, tmp: Path) -> dict:
    sweep = ["-m", "hydra/sweeper=batched", "plant=free_link", "controller=asmc_bf",
             "fidelity=thesis", "disturbance=thesis", "ic=random_box", f"ic.seed=range({n})",
             "sim.horizon=10", "sim.dt=0.001", "sim.method=rk4", "sim.output_dt=0.01",
             f"store.root={tmp / 'cli'}", f"hydra.sweep.dir={tmp / 'cli-m'}"]
    first = _timed([*RUN, *sweep], tmp)
    again = _timed([*RUN, *sweep], tmp)
    return {"runs": n, "first": first, "repeat": again}


def bench_per_job(jobs: int, tmp: Path, ivp_timeout: float = 120.0) -> dict:
    common = ["plant=free_link", "controller=asmc_bf", "fidelity=thesis", "disturbance=thesis",
              "ic=random_box", f"ic.seed=range({jobs})", "sim.horizon=1"]
    out = {}
    for name, extra in (("basic", []), ("batched", ["hydra/sweeper=batched"])):
        r = _timed([*RUN, "-m", *extra, *common, f"store.root={tmp / name}",
                    f"hydra.sweep.dir={tmp / (name + '-m')}"], tmp)
        r["per_job_s"] = r["wall_s"] / jobs
        out[name] = r
    out["ratio_basic_over_batched"] = out["basic"]["wall_s"] / out["batched"]["wall_s"]
    out["jobs"] = jobs
    # per-run solve_ivp RK45 on the same closed loop over the same 1 s, side by side in this
    # benchmark run (bench_solve_ivp.py, one IC, bounded by a timeout, extrapolated)
    raw = tmp / "solve_ivp.json"
    _timed([sys.executable, str(Path(__file__).with_name("bench_solve_ivp.py")), "--runs", "1",
            "--sim-time", "1", "--timeout", str(ivp_timeout), "--json", str(raw)], tmp)
    ivp = json.loads(raw.read_text())
    run = ivp["runs"][0]
    out["solve_ivp"] = {"wall_s": run["wall_s"], "finished": run["finished"],
                        "simulated_s": run["simulated_s"],
                        "rhs_evaluations": run["rhs_evaluations"],
                        "extrapolated": ivp["extrapolated"]}
    # one 1 s job through solve_ivp (extrapolated from the part done if it timed out) over
    # the batched sweeper's cost per 1 s job
    out["ratio_solve_ivp_over_batched_per_job"] = (
        ivp["extrapolated"]["per_simulated_second_s"] / out["batched"]["per_job_s"])
    return out


def bench_single(repeat: int, tmp: Path) -> dict:
    cmd = [*RUN, "case=bs_ppr_1", f"store.root={tmp / 'single'}", "store.rerun=true",
           f"hydra.run.dir={tmp / 'single-out'}"]
    _timed(cmd, tmp)  # warm the numba cache and the OS file cache
    walls = [_timed(cmd, tmp)["wall_s"] for _ in range(repeat)]
    return {"walls_s": walls, "median_s": sorted(walls)[len(walls) // 2]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=10000)
    ap.add_argument("--jobs", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--only", choices=("cli10k", "per_job", "single"), action="append")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    todo = args.only or ["single", "per_job", "cli10k"]
    results: dict = {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "nproc": os.cpu_count(),
                     "loadavg_before": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="nhstab-bench-") as d:
        tmp = Path(d)
        if "single" in todo:
            results["single"] = bench_single(args.repeat, tmp)
            print(f"single run end to end: median {results['single']['median_s']:.2f} s "
                  f"({', '.join(f'{w:.2f}' for w in results['single']['walls_s'])})")
        if "per_job" in todo:
            r = results["per_job"] = bench_per_job(args.jobs, tmp)
            print(f"{args.jobs} jobs: basic {r['basic']['wall_s']:.1f} s "
                  f"({r['basic']['per_job_s'] * 1e3:.0f} ms/job), batched "
                  f"{r['batched']['wall_s']:.1f} s ({r['batched']['per_job_s'] * 1e3:.0f} "
                  f"ms/job): ratio {r['ratio_basic_over_batched']:.1f}x")
            ivp = r["solve_ivp"]
            print(f"solve_ivp RK45, one job of the same sweep: {ivp['wall_s']:.1f} s for "
                  f"{ivp['simulated_s']:.4g} s simulated"
                  f"{'' if ivp['finished'] else ' (stopped at the timeout)'}, "
                  f"{ivp['rhs_evaluations']} RHS evaluations; "
                  f"{'EXTRAPOLATED ' if not ivp['finished'] else ''}per 1 s job "
                  f"{ivp['extrapolated']['per_simulated_second_s']:.4g} s = "
                  f"{r['ratio_solve_ivp_over_batched_per_job']:.0f}x the batched cost per job; "
                  f"EXTRAPOLATED one 10 s run {ivp['extrapolated']['one_10s_run_s']:.4g} s")
        if "cli10k" in todo:
            r = results["cli10k"] = bench_cli(args.runs, tmp)
            print(f"CLI sweep of {args.runs} runs: {r['first']['wall_s']:.1f} s, peak RSS "
                  f"{r['first']['peak_rss_mib']} MiB; repeat (all stored) "
                  f"{r['repeat']['wall_s']:.1f} s")
    results["loadavg_after"] = os.getloadavg()
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
