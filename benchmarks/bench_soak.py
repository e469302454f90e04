"""Store soak benchmark (issue 11): a large store written in many small segments, and the
memory of a per-job sweep's processes as the sweep grows (docs/store.md, "Soak").

    python benchmarks/bench_soak.py [--runs 100000] [--per-segment 10] [--jobs 500,1000,2000]
                                    [--json PATH]

Part 1 writes ``--runs`` metrics-only records through ``Store.write_segment`` in segments of
``--per-segment`` runs (auto-compaction on, as a sweep leaves it), and, side by side in the same
script run, a reference store of the same runs written in batches of 10,000. For each it reports
the write time, what compaction rewrote (rows and bytes of compacted files, rows copied by
merging small segments), the number of segment directories, the latency of a ``GROUP BY`` over
``runs`` in process (fresh ``Store`` object, best of 5; split into taking the snapshot, creating
the views, running the query) and the time of ``verify()``; the ratio small / batched is the
figure that the machine's drifting speed does not move. ``--full-rewrite N`` also writes N runs
in small segments with every compaction rewriting all tiers (what compaction did before tiers)
and, side by side, the same N with tiers.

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

from nhstab.store import Store, compaction, maintenance, query  # noqa: E402
from nhstab.store.segments import read_manifest  # noqa: E402

GROUP_BY = "SELECT controller, settled, count(*), avg(final_norm) FROM runs GROUP BY 1, 2"


def build(root: Path, runs: int, per_segment: int, full_rewrite: bool = False) -> dict:
    """Write the store; the write time and what compaction rewrote meanwhile."""
    store = Store(root, durable=False)
    counts = {"compactions": 0, "tier_rows_written": 0, "tier_bytes_written": 0,
              "merge_rows_written": 0}
    real_build, real_merge, ratio = (compaction.build_generation, maintenance._merge,
                                     compaction.TIER_RATIO)

    def counting_build(snap, **kw):
        info = real_build(snap, **kw)
        if info.get("changed"):
            counts["compactions"] += 1
            counts["tier_rows_written"] += info.get("rows_written", 0)
            counts["tier_bytes_written"] += info.get("bytes_written", 0)
        return info

    def counting_merge(st, segs, *a, **kw):
        counts["merge_rows_written"] += sum(
            len(read_manifest(st.root / "segments" / s)["run_ids"]) for s in segs)
        return real_merge(st, segs, *a, **kw)

    compaction.build_generation, maintenance._merge = counting_build, counting_merge
    if full_rewrite:  # every compaction merges every tier: one compacted file, as before tiers
        compaction.TIER_RATIO = float("inf")
    try:
        t0 = time.perf_counter()
        for lo in range(0, runs, per_segment):
            store.write_segment([record(i) for i in range(lo, min(runs, lo + per_segment))])
        store.compact()
        counts["write_s"] = time.perf_counter() - t0
    finally:
        compaction.build_generation, maintenance._merge = real_build, real_merge
        compaction.TIER_RATIO = ratio
    counts["tiers"] = len(store.snapshot().index.files)
    return counts


def interleaved(roots: list[Path], repeat: int = 15) -> list[float]:
    """Best ``GROUP BY`` time of each store (fresh ``Store`` each), the stores taking turns, so
    the machine's drifting load hits them alike (a ratio of separate best-of-5 runs moved by
    2x on this VM)."""
    best = [float("inf")] * len(roots)
    for _ in range(repeat):
        for k, root in enumerate(roots):
            t0 = time.perf_counter()
            Store(root).query(GROUP_BY)
            best[k] = min(best[k], time.perf_counter() - t0)
    return best


def measure(root: Path) -> dict:
    n_segments = sum(1 for e in os.scandir(root / "segments") if not e.name.startswith("."))
    times, parts = [], []
    for _ in range(5):
        t0 = time.perf_counter()
        Store(root).query(GROUP_BY)
        times.append(time.perf_counter() - t0)
    for _ in range(5):  # the same query in its three steps
        t0 = time.perf_counter()
        snap = Store(root).snapshot()
        t1 = time.perf_counter()
        con = query.connect(snap, trajectories=False)
        t2 = time.perf_counter()
        con.execute(GROUP_BY).df()
        t3 = time.perf_counter()
        con.close()
        parts.append((t1 - t0, t2 - t1, t3 - t2))
    snapshot_s, views_s, execute_s = (min(p[k] for p in parts) for k in range(3))
    t0 = time.perf_counter()
    problems = Store(root).verify()
    verify_s = time.perf_counter() - t0
    return {"segments": n_segments, "group_by_s": min(times), "snapshot_s": snapshot_s,
            "views_s": views_s, "execute_s": execute_s,
            "compacted_files": len(snap.index.files), "uncovered": len(snap.uncovered),
            "gone": len(snap.gone), "disjoint": snap.index.disjoint, "verify_s": verify_s,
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
    ap.add_argument("--keep", metavar="DIR",
                    help="build the stores in DIR and keep them; stores already in DIR are not "
                         "rebuilt, only measured (so a build on a busy machine can be measured "
                         "later on a quiet one)")
    ap.add_argument("--full-rewrite", type=int, default=0, metavar="N",
                    help="also compare N runs in small segments, tiers against full rewrites")
    args = ap.parse_args()
    info = {"machine": machine(), "command": " ".join(sys.argv)}
    print(json.dumps(info["machine"]))
    keep = Path(args.keep) if args.keep else None
    tmp = keep or Path(tempfile.mkdtemp(prefix="nhstab_soak_"))
    tmp.mkdir(parents=True, exist_ok=True)

    def built(root: Path, runs: int, per_segment: int) -> dict:
        done = root / "built.json"  # written once the build finished: a kept store's figures
        if done.exists():
            print(f"{root}: built before, measuring only", flush=True)
            return json.loads(done.read_text())
        counts = build(root, runs, per_segment)
        if keep:
            done.write_text(json.dumps(counts))
        return counts

    try:
        if not args.skip_soak:
            small, batched = tmp / "small", tmp / "batched"
            info["small"] = {**built(small, args.runs, args.per_segment), **measure(small)}
            print("small segments:", info["small"], flush=True)
            info["batched"] = {**built(batched, args.runs, 10_000), **measure(batched)}
            print("batched:       ", info["batched"], flush=True)
            info["ratio_group_by"] = info["small"]["group_by_s"] / info["batched"]["group_by_s"]
            print(f"GROUP BY small/batched: {info['ratio_group_by']:.2f}", flush=True)
            a, b = interleaved([small, batched])
            info["interleaved_group_by_s"] = {"small": a, "batched": b, "ratio": a / b}
            print("GROUP BY interleaved:", info["interleaved_group_by_s"], flush=True)
        if args.full_rewrite:
            for name, full in (("tiers", False), ("full_rewrite", True)):
                root = tmp / f"cmp_{name}"
                info[f"compare_{name}"] = {**build(root, args.full_rewrite, args.per_segment,
                                                   full_rewrite=full), **measure(root)}
                print(f"{name}:", info[f"compare_{name}"], flush=True)
            a, b = interleaved([tmp / "cmp_tiers", tmp / "cmp_full_rewrite"])
            info["compare_interleaved_group_by_s"] = {"tiers": a, "full_rewrite": b,
                                                      "ratio": a / b}
            print("GROUP BY interleaved:", info["compare_interleaved_group_by_s"], flush=True)
        info["sweeps"] = []
        for n in [int(x) for x in args.jobs.split(",") if x]:
            row = sweep_memory(tmp, n)
            info["sweeps"].append(row)
            print("per-job sweep:", row, flush=True)
        info["machine_after"] = machine()["loadavg"]
        info["self_peak_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    finally:
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        Path(args.json).write_text(json.dumps(info, indent=1))


if __name__ == "__main__":
    main()
