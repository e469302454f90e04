"""What integrity on read costs a query (docs/store.md, "Integrity on read"): each read with
the checks and without them, side by side, alternating, in one script run.

    python benchmarks/bench_integrity.py [--runs 20000] [--traj-runs 200] [--repeat 7]
                                         [--root DIR] [--json PATH]

"Without" is the same code with the checks replaced by no-ops (``integrity.Checks``,
``check_file``, ``read_metadata`` without the footer digest, and ``parquet_file`` without page
checksum verification, ``unchecked_bytes`` 0 so that no query plans which columns it reads):
the read path as it was before the checks existed. Rows:

* ``Store.query`` of a ``GROUP BY`` over ``runs``, a new ``Store`` each time, with the
  process's cache of checked files kept (a long-lived process: reports, sweeps, notebooks)
  and cleared before each query (what every new process pays once per file);
* a ``trajectories`` query of one run, cache cleared (the columns it reads are hashed);
* ``load_trajectory`` of one run, a new ``Store`` each time (page checksums, footer digest);
* ``nhstab query`` as a new process, the whole command (imports included).

The records are shaped like the runner's (``bench_store.record``); trajectories are 10 s at
100 Hz with 24 channels. Not a test: nothing is asserted; ratios are the comparable figures,
absolute times depend on the machine's load (printed with them).
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import header, write_json
from bench_store import record, trajectories

from nhstab.store import Store, integrity

#: the integrity checks as no-ops: ``Checks``, ``check_file``, ``read_metadata`` and
#: ``parquet_file`` of nhstab.store.integrity (executed here and in the command-line process)
_NO_CHECKS = """
class _NoChecks:
    def __init__(self, items, columns=None): pass
    def failure(self): return None
    def wait(self): pass
NO_CHECKS = (_NoChecks, lambda *a, **k: None,
             lambda path, expected: integrity.pq.read_metadata(path),
             lambda path, metadata=None: integrity.pq.ParquetFile(path, metadata=metadata),
             lambda items: 0)
PATCHED = ("Checks", "check_file", "read_metadata", "parquet_file", "unchecked_bytes")
"""
#: the command-line query, run as a new process with the checks on or off
_CLI = """
import sys
from nhstab.store import integrity
if sys.argv[1] == "off":
    """ + _NO_CHECKS.replace("\n", "\n    ") + """
    for name, fn in zip(PATCHED, NO_CHECKS):
        setattr(integrity, name, fn)
from runner import cli
sys.exit(cli.run(["query", "--store", sys.argv[2], "--format", "csv", sys.argv[3]]))
"""
GROUP_BY = "SELECT controller, count(*), avg(settling_s) FROM runs GROUP BY 1"


@contextlib.contextmanager
def checks(on: bool):
    """The integrity checks as they are (``on``) or replaced by no-ops."""
    if on:
        yield
        return
    scope = {"integrity": integrity}
    exec(_NO_CHECKS, scope)
    saved = [getattr(integrity, name) for name in scope["PATCHED"]]
    for name, fn in zip(scope["PATCHED"], scope["NO_CHECKS"], strict=True):
        setattr(integrity, name, fn)
    try:
        yield
    finally:
        for name, fn in zip(scope["PATCHED"], saved, strict=True):
            setattr(integrity, name, fn)


def build(root: Path, runs: int, traj_runs: int) -> list[str]:
    store = Store(root, auto_compact=None, durable=False)
    per = 1000
    for lo in range(traj_runs, runs, per):
        store.write_segment([record(i) for i in range(lo, min(runs, lo + per))])
    ids = [f"{i:016x}" for i in range(traj_runs)]
    store.write_segment([record(i) for i in range(traj_runs)], trajectories(ids))
    store.compact()
    return ids


def measure(label: str, fn, repeat: int, clear: bool) -> dict:
    """Best and median of ``fn`` with the checks on and off, alternating."""
    times = {True: [], False: []}
    for _ in range(repeat):
        for on in (True, False):
            if clear:
                integrity.verified_files().clear()
            with checks(on):
                t0 = time.perf_counter()
                fn()
                times[on].append(time.perf_counter() - t0)
    return report(label, times)


def report(label: str, times: dict[bool, list[float]]) -> dict:
    """Print and return one row: best and median with and without the checks, and ratios."""
    row = {"read": label}
    for on, name in ((True, "with"), (False, "without")):
        row[f"{name}_best_ms"] = min(times[on]) * 1e3
        row[f"{name}_median_ms"] = statistics.median(times[on]) * 1e3
    row["ratio_best"] = row["with_best_ms"] / row["without_best_ms"]
    row["ratio_median"] = row["with_median_ms"] / row["without_median_ms"]
    print(f"{label:<58} {row['with_best_ms']:9.1f} {row['without_best_ms']:9.1f} "
          f"{row['ratio_best']:6.3f} {row['with_median_ms']:9.1f} {row['without_median_ms']:9.1f}"
          f" {row['ratio_median']:6.3f}", flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=20_000)
    ap.add_argument("--traj-runs", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--root", help="build the store here (default: a temporary directory)")
    ap.add_argument("--json", help="write the figures as JSON to this file")
    args = ap.parse_args()
    header("integrity on read: each read with and without the checks (ms)")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.root or tmp) / "store"
        t0 = time.perf_counter()
        ids = build(root, args.runs, args.traj_runs)
        size = sum(p.stat().st_size for p in root.rglob("*.parquet"))
        print(f"# store: {args.runs} runs ({args.traj_runs} with trajectories), "
              f"{size / 2**20:.1f} MiB of Parquet, built in {time.perf_counter() - t0:.1f} s")
        print(f"{'read':<58} {'with':>9} {'without':>9} {'ratio':>6} {'with':>9} "
              f"{'without':>9} {'ratio':>6}")
        print(f"{'':<58} {'best':>9} {'best':>9} {'':>6} {'median':>9} {'median':>9}")
        one = ids[len(ids) // 2]
        rows = [
            measure("Store.query GROUP BY runs, new Store, cache kept",
                    lambda: Store(root).query(GROUP_BY), args.repeat, clear=False),
            measure("Store.query GROUP BY runs, new Store, cache cleared",
                    lambda: Store(root).query(GROUP_BY), args.repeat, clear=True),
            measure("Store.query trajectories of one run, cache cleared",
                    lambda: Store(root).query(f"SELECT avg(c0) FROM trajectories WHERE "
                                              f"run_id = '{one}'"), args.repeat, clear=True),
            measure("Store.load_trajectory, new Store",
                    lambda: Store(root).load_trajectory(one), args.repeat, clear=True),
        ]
        cmd = {on: [sys.executable, "-c", _CLI, "on" if on else "off", str(root), GROUP_BY]
               for on in (True, False)}
        times = {True: [], False: []}
        for _ in range(args.repeat):
            for on in (True, False):
                t0 = time.perf_counter()
                subprocess.run(cmd[on], check=True, capture_output=True)
                times[on].append(time.perf_counter() - t0)
        row = report("nhstab query GROUP BY runs (new process)", times)
        rows.append(row)
    write_json(args.json, {"runs": args.runs, "traj_runs": args.traj_runs,
                           "repeat": args.repeat, "rows": rows})


if __name__ == "__main__":
    main()
