"""Issue 24's query cost: ``nhstab query`` and ``Store.query`` of this checkout against a
reference checkout, on the same store, interleaved in rounds.

    python benchmarks/bench_query.py --baseline DIR [--runs 10000] [--rounds 3]
                                     [--writer current|reference] [--json PATH]

1. One store is filled once by a metrics-and-trajectories CLI sweep of ``--runs`` runs (asmc_bf,
   thesis fidelity and disturbances, random ICs, 10 s, RK4 h = 1 ms, trajectories at 100 Hz)
   written by ``--writer``'s code (default: this checkout, so whatever it writes for integrity
   — page checksums, manifests — is in the store the reference reads too).
2. Each round, for each code (this checkout, then the reference; both through this
   interpreter, the reference's packages first on ``PYTHONPATH``): every query of
   :data:`QUERIES` through the ``nhstab query`` command (a fresh process: start-up, opening the
   store, the checks a first read makes, the query) and through ``Store.query`` in one process
   (the store opened once, each query timed after one untimed warm-up call).

The figure is current / reference of the summed best-of-rounds times, for each path; beside it
the same of CPU time (user + system of the command; ``time.process_time`` of the calls in
process: every thread's), which a loaded machine stretches less than wall time. Integrity
checks on the read path should add their cost here: any query they make slower belongs in
:data:`QUERIES`. Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sweep import RUN, SWEEP10K, _run  # noqa: E402

#: the queries timed, by name: the runs view (metadata and metrics), a group-by over it, and
#: trajectory reads (the largest files of the store): one column of every run, and one run
#: (through ``nhstab query`` the costly case of the checks: a new process reads little of
#: the files it checks)
QUERIES = {
    "runs_count": "SELECT count(*) AS n, avg(settling_s) AS s FROM runs",
    "runs_group": "SELECT controller, settled, count(*), max(peak_v2) FROM runs GROUP BY 1, 2",
    "trajectory_max": "SELECT max(abs(x4)) AS m FROM trajectories",
    "trajectory_one": "SELECT max(abs(x4)) AS m FROM trajectories WHERE run_id = "
                      "(SELECT min(run_id) FROM runs)",
}

_CLI = [sys.executable, "-c", "from runner.cli import main; main()", "query"]

#: Store.query in one process: open once, each query warmed then timed ``repeat`` times
_IN_PROCESS = """
import json, sys, time
from nhstab.store import Store
root, queries, repeat = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3])
t0 = time.perf_counter()
store = Store(root)
opened = time.perf_counter() - t0
out = {"open_s": opened}
for name, sql in queries.items():
    store.query(sql)
    ts, cs = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        store.query(sql)
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    out[name], out[name + "_cpu"] = min(ts), min(cs)
print(json.dumps(out))
"""


def fill(root: Path, n: int, tmp: Path, code: Path | None) -> dict:
    """The store every query reads: one batched CLI sweep of n runs with trajectories."""
    cmd = [*RUN, "-m", "hydra/sweeper=batched", *SWEEP10K, f"ic.seed=range({n})",
           "sim.store_trajectory=true", f"store.root={root}", f"hydra.sweep.dir={root}-m"]
    return _run(cmd, tmp, code)


def measure(root: Path, tmp: Path, baseline: Path, rounds: int, repeat: int = 3) -> dict:
    """Each round: every query through the CLI, then Store.query in process; current first."""
    codes = {"current": None, "reference": baseline}
    got: dict = {label: {"cli": [], "cli_cpu": [], "store": []} for label in codes}
    for code in codes.values():  # untimed: bytecode, the OS file cache, DuckDB's extensions
        _run([*_CLI, QUERIES["runs_count"], "--store", str(root)], tmp, code)
    for _ in range(rounds):
        for label, code in codes.items():
            cli = {name: _run([*_CLI, sql, "--store", str(root)], tmp, code)
                   for name, sql in QUERIES.items()}
            got[label]["cli"].append({name: r["wall_s"] for name, r in cli.items()})
            got[label]["cli_cpu"].append({name: r["cpu_s"] for name, r in cli.items()})
            r = _run([sys.executable, "-c", _IN_PROCESS, str(root), json.dumps(QUERIES),
                      str(repeat)], tmp, code)
            # the last line, after any progress bar DuckDB drew (the reference code's queries)
            got[label]["store"].append(json.loads(r["last"][r["last"].rindex("{"):]))
    out: dict = {"rounds": got}
    for path in ("cli", "store"):
        best = {label: sum(min(rnd[name] for rnd in got[label][path]) for name in QUERIES)
                for label in codes}
        out[f"{path}_current_s"] = best["current"]
        out[f"{path}_reference_s"] = best["reference"]
        out[f"{path}_ratio"] = best["current"] / best["reference"]
        # the CPU time of the same (all threads; a loaded machine stretches wall time more)
        rounds = {label: got[label]["cli_cpu" if path == "cli" else "store"] for label in codes}
        key = "" if path == "cli" else "_cpu"
        cpu = {label: sum(min(rnd[name + key] for rnd in rounds[label]) for name in QUERIES)
               for label in codes}
        out[f"{path}_cpu_current_s"] = cpu["current"]
        out[f"{path}_cpu_reference_s"] = cpu["reference"]
        out[f"{path}_cpu_ratio"] = cpu["current"] / cpu["reference"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", type=Path, required=True, metavar="DIR",
                    help="a checkout of the reference code (imported through PYTHONPATH)")
    ap.add_argument("--runs", type=int, default=10000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--writer", choices=("current", "reference"), default="current")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="nhstab-query-") as d:
        tmp = Path(d)
        root = tmp / "store"
        filled = fill(root, args.runs, tmp, args.baseline if args.writer == "reference" else None)
        out = {"runs": args.runs, "writer": args.writer, "baseline": str(args.baseline),
               "fill_s": filled["wall_s"], "queries": QUERIES,
               **measure(root, tmp, args.baseline, args.rounds)}
    out["utc_end"] = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())
    for path in ("cli", "store"):
        print(f"{path}: current {out[f'{path}_current_s']:.3f} s, reference "
              f"{out[f'{path}_reference_s']:.3f} s (sum of best of {args.rounds} rounds over "
              f"{len(QUERIES)} queries): {out[f'{path}_ratio']:.2f}x; CPU time "
              f"{out[f'{path}_cpu_current_s']:.3f} s against "
              f"{out[f'{path}_cpu_reference_s']:.3f} s: {out[f'{path}_cpu_ratio']:.2f}x")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
