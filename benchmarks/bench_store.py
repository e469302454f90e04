"""Store benchmark: write, query, lookup and compaction costs at sweep scale (docs/store.md).

    python benchmarks/bench_store.py [--root DIR] [--runs 10000] [--traj-batches 3]

Synthetic records shaped like the runner's (flattened config, every metric of
``nhstab.METRIC_NAMES``, provenance) and trajectories of 10 s at 100 Hz (1,001 rows, ``run_id``,
``t`` and 24 float channels per run). Prints one line per measurement (best of a few repeats
where the operation is repeatable). Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import shutil
import tempfile
import time

import duckdb
import numpy as np
import pandas as pd
import pyarrow as pa

import nhstab
from nhstab.store import Store

RNG = np.random.default_rng(0)


def record(i: int) -> dict:
    r = {"run_id": f"{i:016x}", "status": "ok", "message": "completed the horizon",
         "plant": "ppr", "controller": "asmc_bf", "fidelity": "thesis", "case": "asmcbf_ppr_1",
         "ic_seed": i, "ic_mapping": "chart", "k1": 1.0, "k2": 2.0, "c": 1.0, "M": 2.0,
         "sim_dt": 0.001, "sim_horizon": 10.0, "config": '{"plant": {"name": "ppr"}}',
         "git_sha": "0123456789abcdef", "git_dirty": False, "host": "node-1", "wall_s": 0.01}
    for m in nhstab.METRIC_NAMES:
        r[m] = float(RNG.random())
    r["settled"] = bool(i % 7)
    if not r["settled"]:
        r["settling_s"] = float("inf")
    return r


def trajectories(ids: list[str], rows: int = 1001, channels: int = 24) -> pa.Table:
    t = np.arange(rows) * 0.01
    n = len(ids)
    cols = {"run_id": pa.array(np.repeat(ids, rows)), "t": np.tile(t, n)}
    for c in range(channels):
        a = RNG.normal(size=(n, 1))
        w = RNG.uniform(0.5, 3.0, size=(n, 1))
        cols[f"c{c}"] = (a * np.exp(-0.5 * t[None, :]) * np.cos(w * t[None, :])).ravel()
    return pa.table(cols)


def best(fn, repeat: int = 3) -> tuple[float, object]:
    out, times = None, []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def line(label: str, seconds: float, extra: str = "") -> None:
    print(f"{label:<66} {seconds * 1e3:10.1f} ms {extra}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=None, help="scratch directory (default: a temp dir)")
    ap.add_argument("--runs", type=int, default=10000)
    ap.add_argument("--traj-batches", type=int, default=3, help="1,000-run trajectory batches")
    args = ap.parse_args()
    base = args.root or tempfile.mkdtemp(prefix="nhstab-store-bench-")
    os.makedirs(base, exist_ok=True)
    n = args.runs
    print(f"# {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC, {platform.node()}, "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f}; Python {platform.python_version()}, "
          f"duckdb {duckdb.__version__}, pyarrow {pa.__version__}, pandas {pd.__version__}")
    recs = [record(i) for i in range(n)]
    ids = [r["run_id"] for r in recs]
    print(f"# {n} records x {len(recs[0])} columns; root {base}")

    # one large metrics-only segment
    big = Store(os.path.join(base, "big"))
    dt, _ = best(lambda: big.write_segment(recs, None), 1)
    line(f"write_segment: {n} metrics-only records, one segment", dt)
    dt, _ = best(lambda: big.stored_status(ids))
    line(f"stored_status: {n} ids, one segment", dt)
    auto = Store(os.path.join(base, "auto"), durable=False)
    t0 = time.perf_counter()
    for r in recs[:1000]:
        auto.write_segment([r], None)
    line("write_segment x 1000: one run each, auto_compact=64 (default), per segment",
         (time.perf_counter() - t0) / 1000)
    dt, _ = best(lambda: auto.query("SELECT count(*) FROM runs"))
    line("SELECT count(*) FROM runs: those 1000 runs (auto-compacted)", dt)
    dt, _ = best(lambda: big.query("SELECT count(*) FROM runs"))
    line("SELECT count(*) FROM runs: one segment", dt)

    # one segment per run: the worst case before compaction
    many = Store(os.path.join(base, "many"), durable=False, auto_compact=None)
    t0 = time.perf_counter()
    for r in recs:
        many.write_segment([r], None)
    line(f"write_segment x {n}: one run each (durable=False), per segment",
         (time.perf_counter() - t0) / n)
    durable = Store(os.path.join(base, "durable"), auto_compact=None)
    dt, _ = best(lambda: [durable.write_segment([r], None) for r in recs[:200]], 1)
    line("write_segment x 200: one run each (durable=True), per segment", dt / 200)
    sql = "SELECT count(*) FROM runs"
    dt, out = best(lambda: many.query(sql))
    line(f"{sql}: {n} single-run segments, before compaction", dt,
         f"(count {int(out.iloc[0, 0])})")
    dt, _ = best(lambda: Store(many.root).stored_status(ids), 1)
    line(f"stored_status: {n} ids, {n} segments, before compaction, new Store", dt)
    dt, _ = best(lambda: many.stored_status(ids))
    line(f"stored_status: {n} ids, {n} segments, before compaction, manifests cached", dt)
    dt, summary = best(many.compact, 1)
    line(f"compact(): {n} single-run segments", dt, f"(generation {summary['generation']})")
    dt, out = best(lambda: many.query(sql))
    line(f"{sql}: {n} runs, after compaction", dt, f"(count {int(out.iloc[0, 0])})")
    q2 = "SELECT controller, avg(settling_s) FROM runs WHERE settled GROUP BY 1"
    dt, _ = best(lambda: many.query(q2))
    line("SELECT controller, avg(settling_s) ... GROUP BY: after compaction", dt)
    dt, _ = best(lambda: many.stored_status(ids))
    line(f"stored_status: {n} ids, after compaction", dt)
    dt, _ = best(lambda: many.load_runs())
    line(f"load_runs(): {n} runs, after compaction", dt)

    def claim_all():
        with many.claim(ids, skip_stored=False) as mine:
            return len(mine)
    dt, _ = best(claim_all, 1)
    line(f"claim + release: {n} ids (skip_stored=False)", dt)

    # trajectories: batches of 1,000 runs x 1,001 rows x 26 columns
    tstore = Store(os.path.join(base, "traj"))
    k = min(1000, n)
    total = 0.0
    for b in range(args.traj_batches):
        part = ids[b * k:(b + 1) * k]
        table = trajectories(part)
        t0 = time.perf_counter()
        tstore.write_segment(recs[b * k:(b + 1) * k], table)
        total += time.perf_counter() - t0
    mb = table.nbytes / 1e6
    line(f"write_segment: {k} runs with trajectories ({mb:.0f} MB in memory), per batch",
         total / args.traj_batches)
    seg = next(p for p in (tstore.root / "segments").iterdir() if not p.name.startswith("."))
    size = os.path.getsize(seg / "trajectories.parquet") / 1e6
    print(f"# trajectories.parquet of one batch: {size:.0f} MB on disk")
    dt, _ = best(lambda: Store(tstore.root).load_trajectory(ids[k // 2]))
    line("load_trajectory: new Store object (cold caches)", dt)
    dt, _ = best(lambda: tstore.load_trajectory(ids[k // 2 + 1]), 5)
    line("load_trajectory: same Store object (warm caches)", dt)
    tstore.compact()
    dt, _ = best(lambda: tstore.load_trajectory(ids[k // 2 + 2]), 5)
    line("load_trajectory: after compaction (warm)", dt)
    dt, _ = best(lambda: tstore.query(f"SELECT * FROM trajectories WHERE run_id = '{ids[3]}'"))
    line("SELECT * FROM trajectories WHERE run_id = ...", dt)
    dt, _ = best(lambda: tstore.verify(), 1)
    line(f"verify(): {args.traj_batches} trajectory segments", dt)
    if args.root is None:
        shutil.rmtree(base)


if __name__ == "__main__":
    main()
