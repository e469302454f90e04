"""Issue 6, target 5 (simulator part): wall time vs number of runs and vs horizon, as SVG.

    python benchmarks/bench_scaling.py [--runs 1,10,100,1000,10000] [--horizons 1,2,5,10,20]
                                       [--horizon-runs 1000] [--repeat 3] [--threads N]
                                       [--img-dir docs/img] [--json docs/img/scaling.json]
                                       [--note TEXT]

Target 1's problem (asmc_bf, thesis fidelity, thesis disturbances, random ICs, RK4 at
h = 1 ms, metrics only) through ``nhstab.simulate`` with a warm kernel, in one process:
(a) 10 s horizon, number of runs swept; (b) ``--horizon-runs`` runs, horizon swept. Each point
is the best of ``--repeat`` calls (the median is in the JSON). Writes
``scaling_runs.svg`` and ``scaling_horizon.svg`` (deterministic SVG: fixed hash salt, no date)
with a line through the largest point proportional to the swept quantity, so a departure from
linear cost shows. Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402


def measure(n: int, horizon: float, repeat: int) -> dict:
    st, _ = _common.timed(_common.target1(n, horizon=horizon), repeat)
    return {"runs": n, "horizon_s": horizon, **st}


def plot(points: list[dict], x_key: str, xlabel: str, title: str, path: Path, log: bool) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams["svg.hashsalt"] = "fixed"
    xs = [p[x_key] for p in points]
    ys = [p["min_s"] for p in points]
    fig, ax = plt.subplots(figsize=(6.0, 4.0), layout="constrained")
    ax.plot(xs, ys, "o-", label="measured (best of repeats)")
    ref = ys[-1] / xs[-1]
    ax.plot(xs, [ref * x for x in xs], "--", color="0.5", label="proportional to the largest point")
    if log:
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("wall time of simulate() [s]")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="svg", metadata={"Date": None})
    plt.close(fig)
    print(f"# wrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="1,10,100,1000,10000")
    ap.add_argument("--horizons", default="1,2,5,10,20")
    ap.add_argument("--horizon-runs", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="numba threads (default: all)")
    ap.add_argument("--img-dir", default=str(_common.ROOT / "docs" / "img"))
    ap.add_argument("--json", default=str(_common.ROOT / "docs" / "img" / "scaling.json"),
                    help="raw figures (default beside the SVGs; '' to skip)")
    ap.add_argument("--note", default="", help="appended to the figure titles")
    args = ap.parse_args()
    import numba

    import nhstab  # noqa: F401

    if args.threads:
        numba.set_num_threads(args.threads)
    threads = numba.get_num_threads()
    _common.header(f"bench_scaling: wall time vs runs and vs horizon ({threads} threads)")
    t0 = time.perf_counter()
    _common.simulate_target1(1, horizon=1e-3)
    print(f"# warm-up call (compile or cache load): {time.perf_counter() - t0:.2f} s")
    by_runs = [measure(int(n), 10.0, args.repeat) for n in args.runs.split(",")]
    by_h = [measure(args.horizon_runs, float(h), args.repeat) for h in args.horizons.split(",")]
    rows = [{"sweep": sweep, "runs": p["runs"], "horizon s": p["horizon_s"],
             "best s": p["min_s"], "median s": p["median_s"],
             "ms per run-second": p["min_s"] / p["runs"] / p["horizon_s"] * 1e3,
             "others (max)": f"{p.get('others_max', float('nan')):.0%}"}
            for sweep, pts in (("runs", by_runs), ("horizon", by_h)) for p in pts]
    print()
    _common.table(rows, ["sweep", "runs", "horizon s", "best s", "median s",
                         "ms per run-second", "others (max)"])
    print("# others = share of the CPUs used by other processes during the measurement")
    note = f" {args.note}" if args.note else ""
    img = Path(args.img_dir)
    plot(by_runs, "runs", "number of runs (10 s horizon each)",
         f"asmc_bf, thesis, RK4 h = 1 ms, {threads} threads{note}", img / "scaling_runs.svg",
         log=True)
    plot(by_h, "horizon_s", f"horizon [s] ({args.horizon_runs} runs)",
         f"asmc_bf, thesis, RK4 h = 1 ms, {threads} threads{note}", img / "scaling_horizon.svg",
         log=False)
    _common.write_json(args.json, {"benchmark": "bench_scaling", "args": vars(args),
                                   "threads": threads, "by_runs": by_runs, "by_horizon": by_h})


if __name__ == "__main__":
    main()
