"""Store soak benchmark (issue 11): a large store written in many small segments, and the
memory of a per-job sweep's processes as the sweep grows (docs/store.md, "Soak").

    python benchmarks/bench_soak.py [--runs 100000] [--per-segment 10] [--jobs 500,1000,2000]
                                    [--json PATH]

Part 1 writes ``--runs`` metrics-only records through ``Store.write_segment`` in segments of
``--per-segment`` runs (auto-compaction on, as a sweep leaves it), and, side by side in the same
script run, a reference store of the same runs written in batches of 10,000. For each it reports
the write time, the number of segment directories, the latency of a ``GROUP BY`` over ``runs``
in process (fresh ``Store`` object, best of 5) and the time of ``verify()``; the ratio small /
batched is the figure that the machine's drifting speed does not move.

Part 2 plays a per-job sweep of N jobs the way the basic launcher drives the store: one process
claims and writes each job's run as its own segment (what ``run_and_store`` does per job), while
a second process polls the sweep's count through ``Store.query`` like the progress bar does. It
reports both processes' peak RSS (``ru_maxrss``) per N: linear growth means the per-N
increment stays flat. Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine  # noqa: E402
from bench_store import record  # noqa: E402

from nhstab.store import Store  # noqa: E402

GROUP_BY = "SELECT controller, settled, count(*), avg(final_norm) FROM runs GROUP BY 1, 2"


def build(root: Path, runs: int, per_segment: int) -> float:
    store = Store(root, durable=False)
    t0 = time.perf_counter()
    for lo in range(0, runs, per_segment):
        store.write_segment([record(i) for i in range(lo, min(runs, lo + per_segment))])
    store.compact()
    return time.perf_counter() - t0


def measure(root: Path) -> dict:
    n_segments = sum(1 for e in os.scandir(root / "segments") if not e.name.startswith("."))
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        Store(root).query(GROUP_BY)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    problems = Store(root).verify()
    verify_s = time.perf_counter() - t0
    return {"segments": n_segments, "group_by_s": min(times), "verify_s": verify_s,
            "problems": len(problems)}


WRITER = """
    import resource, sys
    sys.path.insert(0, sys.argv[3])
    from bench_store import record
    from nhstab.store import Store
    root, n = sys.argv[1], int(sys.argv[2])
    for i in range(n):  # one job: a fresh Store, a claim, one segment, as run_and_store does
        store = Store(root, durable=False)
        rec = dict(record(i), sweep_id="soak")
        with store.claim([rec["run_id"]]) as mine:
            store.write_segment([rec], sweep_id="soak")
            mine.release()
    store.compact()
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""

POLLER = """
    import os, resource, sys, time
    from nhstab.store import Store
    root, stop = sys.argv[1], sys.argv[2]
    store = Store(root)
    polls = 0
    while not os.path.exists(stop):
        try:
            store.query("SELECT count(DISTINCT run_id) AS n FROM runs WHERE sweep_id = 'soak'")
            polls += 1
        except Exception:
            pass
        time.sleep(0.2)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, polls)
"""


def sweep_memory(tmp: Path, n: int) -> dict:
    root = tmp / f"sweep{n}"
    Store(root, durable=False)._ensure_layout()
    stop = tmp / f"stop{n}"
    env = dict(os.environ)
    here = str(Path(__file__).resolve().parent)
    poller = subprocess.Popen([sys.executable, "-c", textwrap.dedent(POLLER), str(root),
                               str(stop)], stdout=subprocess.PIPE, text=True, env=env)
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(WRITER), str(root), str(n),
                          here], capture_output=True, text=True, env=env, check=True)
    wall = time.perf_counter() - t0
    stop.touch()
    p_out, _ = poller.communicate(timeout=120)
    p_rss, polls = p_out.split()
    return {"jobs": n, "wall_s": wall, "writer_peak_mib": int(out.stdout) / 1024,
            "poller_peak_mib": int(p_rss) / 1024, "polls": int(polls)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100_000)
    ap.add_argument("--per-segment", type=int, default=10)
    ap.add_argument("--jobs", default="500,1000,2000")
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--skip-soak", action="store_true")
    args = ap.parse_args()
    info = {"machine": machine(), "command": " ".join(sys.argv)}
    print(json.dumps(info["machine"]))
    tmp = Path(tempfile.mkdtemp(prefix="nhstab_soak_"))
    try:
        if not args.skip_soak:
            small, batched = tmp / "small", tmp / "batched"
            info["small"] = {"write_s": build(small, args.runs, args.per_segment),
                             **measure(small)}
            print("small segments:", info["small"], flush=True)
            info["batched"] = {"write_s": build(batched, args.runs, 10_000), **measure(batched)}
            print("batched:       ", info["batched"], flush=True)
            info["ratio_group_by"] = info["small"]["group_by_s"] / info["batched"]["group_by_s"]
            print(f"GROUP BY small/batched: {info['ratio_group_by']:.2f}", flush=True)
        info["sweeps"] = []
        for n in [int(x) for x in args.jobs.split(",") if x]:
            row = sweep_memory(tmp, n)
            info["sweeps"].append(row)
            print("per-job sweep:", row, flush=True)
        info["machine_after"] = machine()["loadavg"]
        info["self_peak_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        Path(args.json).write_text(json.dumps(info, indent=1))


if __name__ == "__main__":
    main()
