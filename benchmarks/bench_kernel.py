"""Issue 6, target 1: 10,000 runs of asmc_bf through nhstab.simulate (warm and cold numba cache).

    python benchmarks/bench_kernel.py [--runs 10000] [--threads 1,2] [--repeat 3]
                                      [--no-fresh] [--no-cold] [--json PATH]
    python benchmarks/bench_kernel.py --plugin-vs-builtin [--runs 2000] [--repeat 5]

The problem: asmc_bf (c = 1, k = 1.5, M = 2) at ``thesis`` fidelity with the thesis
disturbances (``nhstab.THESIS_DISTURBANCE``), random ICs (the runner's ``ic=random_box`` with
seeds 0 .. runs-1), 10 s horizon, fixed-step RK4 at h = 1 ms, metrics computed, no trajectory
stored (``store_trajectory=False``). Target: <= 20 s with a warm numba cache on the 2-core
machine of the issue.

Measured:

* ``in-process``: after a warm-up call, ``simulate`` on all runs with ``numba.set_num_threads(t)``
  for each t of ``--threads`` (best and median of ``--repeat``); ms/run x threads is the cost of
  one run on one core.
* ``fresh process, warm cache``: a new interpreter that imports nhstab (numba loads the kernel
  from its cache) and simulates all runs once: import, first call (cache load), simulate, total.
* ``fresh process, cold cache``: the same with an empty ``NUMBA_CACHE_DIR``, so the first call
  compiles the kernel: the cold-start figure, reported beside the warm one.

``--plugin-vs-builtin`` (issue 10: a plug-in law costs what a built-in one does): the built-in
``asmc`` registered as a plug-in (a subclass in a package of its own, written into a temporary
directory with its entry point, exactly as tests/test_plugins.py does) against ``nhstab.ASMC``
itself, both at ``thesis`` fidelity on the free-link arm from the same random ICs, 10 s, RK4,
timed alternately in one process; the ratio is plug-in / built-in of the best times.

Not a test: nothing is asserted. The ICs are drawn before the clock starts.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402


def child(runs: int, threads: int) -> None:
    """Fresh-process measurement; prints one JSON line."""
    t0 = time.perf_counter()
    import numba

    import nhstab

    t_import = time.perf_counter() - t0
    numba.set_num_threads(threads)
    model, ctrl, x0, dist = _common.problem(1)
    t1 = time.perf_counter()
    nhstab.simulate(model, ctrl, x0, horizon=1e-3, dt=1e-3, disturbance=dist,
                    store_trajectory=False)  # one step: compile or cache load
    t_first = time.perf_counter() - t1
    res, t_run = _common.simulate_target1(runs)
    print(json.dumps({"import_s": t_import, "first_call_s": t_first, "simulate_s": t_run,
                      "runs": runs, "threads": threads,
                      "ok": int(sum(s == "ok" for s in res.status)),
                      "cache_dir": os.environ.get("NUMBA_CACHE_DIR")}))


def fresh(runs: int, threads: int, cache_dir: str | None) -> dict:
    env = dict(os.environ)
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    with _common.LoadMonitor() as mon:
        out = subprocess.run([sys.executable, __file__, "--child", "--runs", str(runs),
                              "--threads", str(threads)], env=env, capture_output=True,
                             text=True, check=True)
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    rec["process_total_s"] = mon.result["wall_s"]
    rec["load"] = mon.result
    rec["load_note"] = mon.note()
    return rec


PLUGIN_PKG = "nhstab_benchplug"
PLUGIN_SRC = '''
"""The built-in asmc registered as a plug-in (its own class, hence its own kernel)."""
from dataclasses import dataclass
from typing import ClassVar

from nhstab import ASMC
from nhstab.controllers.asmc import law  # noqa: F401 - the compiled law the kernel binds


@dataclass(frozen=True)
class AsmcPlugin(ASMC):
    name: ClassVar[str] = "asmc_plugin"
'''


def plugin_vs_builtin(runs: int, repeat: int, threads: int, json_path: str | None) -> None:
    import numba

    import nhstab
    from nhstab import registry

    _common.header("bench_kernel --plugin-vs-builtin: asmc as a plug-in vs nhstab.ASMC")
    numba.set_num_threads(threads)
    with tempfile.TemporaryDirectory(prefix="nhstab-benchplug-") as tmp:
        root = Path(tmp)
        (root / PLUGIN_PKG).mkdir()
        (root / PLUGIN_PKG / "__init__.py").write_text(PLUGIN_SRC)
        info = root / f"{PLUGIN_PKG}-0.1.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(
            f"Metadata-Version: 2.1\nName: {PLUGIN_PKG}\nVersion: 0.1\n")
        (info / "entry_points.txt").write_text(
            f"[nhstab.controllers]\nasmc_plugin = {PLUGIN_PKG}:AsmcPlugin\n")
        sys.path.insert(0, str(root))
        registry.plugins.cache_clear()
        plug_cls = registry.resolve("controller", "asmc_plugin")
        gains = dict(k1=1.3, k2=2.0, k3=1.0, k4=1.6, k5=1.5)
        model = nhstab.Model(nhstab.FreeLink(), "thesis")
        x0 = model.initial_state(_common.random_ics(runs))
        laws = {"built-in asmc": nhstab.ASMC(**gains), "asmc as a plug-in": plug_cls(**gains)}

        def runner(ctrl, n=runs, horizon=10.0):
            return lambda: nhstab.simulate(model, ctrl, x0[:n], horizon=horizon, dt=1e-3,
                                           store_trajectory=False)

        first = {}
        for name, ctrl in laws.items():  # compile or load both kernels before timing
            t0 = time.perf_counter()
            runner(ctrl, 1, 1e-3)()
            first[name] = time.perf_counter() - t0
        same = all(
            np_equal(a, b) for a, b in zip(
                runner(laws["built-in asmc"], 20, 1.0)().metrics.values(),
                runner(laws["asmc as a plug-in"], 20, 1.0)().metrics.values(), strict=True))
        times = {name: [] for name in laws}
        loads = {name: [] for name in laws}
        for _ in range(repeat):  # alternate, so both see the same machine
            for name, ctrl in laws.items():
                with _common.LoadMonitor() as mon:
                    runner(ctrl)()
                times[name].append(mon.result["wall_s"])
                loads[name].append(mon.result)
        sys.path.remove(str(root))
    stats = {name: _common.stats(times[name], loads[name]) for name in laws}
    ratio = stats["asmc as a plug-in"]["min_s"] / stats["built-in asmc"]["min_s"]
    print(f"# first calls (compile or cache load): {first}; metrics identical on 20 runs:"
          f" {same}")
    rows = [{"law": name, "threads": threads, "runs": runs, "best s": st["min_s"],
             "median s": st["median_s"],
             "others (max)": f"{st.get('others_max', float('nan')):.0%}"}
            for name, st in stats.items()]
    rows.append({"law": "ratio plug-in / built-in", "best s": ratio})
    _common.table(rows, ["law", "threads", "runs", "best s", "median s", "others (max)"])
    print("# others = share of the CPUs used by other processes during the measurement")
    _common.write_json(json_path, {"benchmark": "bench_kernel --plugin-vs-builtin",
                                   "runs": runs, "repeat": repeat, "threads": threads,
                                   "first_call_s": first, "identical_metrics": same,
                                   "timings": stats, "ratio": ratio})


def np_equal(a, b) -> bool:
    import numpy as np

    return bool(np.array_equal(a, b, equal_nan=True))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10000)
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-fresh", action="store_true", help="skip the fresh-process figures")
    ap.add_argument("--no-cold", action="store_true", help="skip the cold-cache figure")
    ap.add_argument("--json", default=None, help="write the raw figures here")
    ap.add_argument("--plugin-vs-builtin", action="store_true",
                    help="time asmc registered as a plug-in against the built-in asmc")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    threads = [int(t) for t in args.threads.split(",")]
    if args.plugin_vs_builtin:
        plugin_vs_builtin(args.runs, args.repeat, max(threads), args.json)
        return
    if args.child:
        child(args.runs, threads[0])
        return

    import numba

    import nhstab

    _common.header("bench_kernel: issue 6 target 1 (asmc_bf, thesis, 10 s, RK4 h = 1 ms)")
    n = args.runs
    t0 = time.perf_counter()
    _common.simulate_target1(1, horizon=1e-3)
    warmup = time.perf_counter() - t0
    print(f"# warm-up call (cache load or compile): {warmup:.2f} s;"
          f" cache {os.environ.get('NUMBA_CACHE_DIR')}")
    run = _common.target1(n)
    rows, raw = [], {"warmup_s": warmup, "in_process": [], "fresh": []}
    for t in threads:
        numba.set_num_threads(t)
        st, res = _common.timed(run, args.repeat)
        ok = sum(s == "ok" for s in res.status)
        settled = float(res.metrics["settled"].mean())
        rec = {"threads": t, "runs": n, **st, "ok": ok, "settled_fraction": settled,
               "ms_per_run_core": st["min_s"] / n * 1e3 * t}
        raw["in_process"].append(rec)
        rows.append({"measurement": "in-process (warm)", "threads": t, "runs": n,
                     "best s": st["min_s"], "median s": st["median_s"],
                     "ms/run x threads": rec["ms_per_run_core"],
                     "note": f"{ok}/{n} ok, {settled:.1%} settled; other processes used up to"
                             f" {st.get('others_max', float('nan')):.0%} of the CPUs"})
    if not args.no_fresh:
        tmax = max(threads)
        kinds = [("fresh process, warm cache", None)]
        if not args.no_cold:
            kinds.append(("fresh process, cold cache", "cold"))
        for label, kind in kinds:
            with tempfile.TemporaryDirectory(prefix="nhstab-cold-cache-") as tmp:
                rec = fresh(n, tmax, tmp if kind == "cold" else None)
            rec["label"] = label
            raw["fresh"].append(rec)
            rows.append({"measurement": label, "threads": tmax, "runs": n,
                         "best s": rec["simulate_s"], "median s": None,
                         "ms/run x threads": rec["simulate_s"] / n * 1e3 * tmax,
                         "note": f"import {rec['import_s']:.2f} s + first call"
                                 f" {rec['first_call_s']:.2f} s + simulate"
                                 f" {rec['simulate_s']:.2f} s; process"
                                 f" {rec['process_total_s']:.2f} s; {rec['load_note']}"})
    print()
    _common.table(rows, ["measurement", "threads", "runs", "best s", "median s",
                         "ms/run x threads", "note"])
    print(f"# load average at the end: {[round(x, 2) for x in os.getloadavg()]}")
    print(f"# nhstab {nhstab.__version__}, numba threading layer {numba.threading_layer()}")
    _common.write_json(args.json, {"benchmark": "bench_kernel", "args": vars(args), **raw})


if __name__ == "__main__":
    main()
