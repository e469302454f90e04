"""Shared pieces of the simulator benchmarks: the target-1 problem, machine facts, output.

Not a test module: nothing here asserts a speed. Every script prints a table and can write the
raw figures as JSON (``--json PATH``), including :func:`machine` (date, CPU, load average,
package versions), so a figure always travels with the conditions it was measured under.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

#: the runner's ``ic=random_box`` default box (thesis notation [x, y, theta, x', y', theta'])
BOX_LOW = (-1.0, -1.0, -0.5, -0.5, -0.5, -0.5)
BOX_HIGH = (1.0, 1.0, 0.5, 0.5, 0.5, 0.5)

#: issue 6, target 1: asmc_bf (c = 1, k = 1.5, M = 2), thesis fidelity, thesis disturbances
GAINS = {"c": 1.0, "k": 1.5, "M": 2.0}

PACKAGES = ("nhstab", "numpy", "numba", "llvmlite", "scipy", "matplotlib")


def random_ics(n: int, seed0: int = 0) -> np.ndarray:
    """Thesis-notation ICs of runs ``seed0 .. seed0 + n - 1``, exactly as ``ic=random_box
    ic.seed=i`` draws them: ``numpy.random.default_rng(i).uniform(low, high)``."""
    lo, hi = np.asarray(BOX_LOW), np.asarray(BOX_HIGH)
    return np.stack([np.random.default_rng(seed0 + i).uniform(lo, hi) for i in range(n)])


def problem(n: int, seed0: int = 0):
    """(model, controller, x0, disturbance) of target 1 for ``n`` random ICs."""
    import nhstab

    model = nhstab.Model(nhstab.FreeLink(), "thesis")
    ctrl = nhstab.ASMCBF(**GAINS)
    x0 = model.initial_state(random_ics(n, seed0))  # positional mapping at thesis fidelity
    return model, ctrl, x0, nhstab.THESIS_DISTURBANCE


def target1(n: int, horizon: float = 10.0, dt: float = 1e-3, seed0: int = 0,
            store_trajectory: bool = False, **kw):
    """A zero-argument callable running target 1 on ``n`` runs through :func:`nhstab.simulate`.

    The ICs are drawn when the callable is made, so timing the call times the simulator only.
    """
    import nhstab

    model, ctrl, x0, dist = problem(n, seed0)

    def run():
        return nhstab.simulate(model, ctrl, x0, horizon=horizon, dt=dt, method="rk4",
                               disturbance=dist, store_trajectory=store_trajectory, **kw)

    return run


def simulate_target1(n: int, horizon: float = 10.0, dt: float = 1e-3, seed0: int = 0,
                     store_trajectory: bool = False, **kw):
    """Run target 1 once; returns (result, wall seconds of the simulate call)."""
    run = target1(n, horizon, dt, seed0, store_trajectory, **kw)
    t0 = time.perf_counter()
    res = run()
    return res, time.perf_counter() - t0


def agreement(final, settling, final_norm, horizon: float, dt: float) -> dict:
    """How a peer of target 1 agrees with ``nhstab.simulate`` on the first ``len(final)`` runs.

    ``final``: the peer's final states (x1..x6, w_hat first), ``settling``, ``final_norm``: its
    two metrics. Agreement: states and w_hat to 1e-9 absolute (the same arithmetic up to
    rounding order), settling times equal.
    """
    import nhstab

    n = len(final)
    model, ctrl, x0, dist = problem(n)
    res = nhstab.simulate(model, ctrl, x0, horizon=horizon, dt=dt, disturbance=dist,
                          output_dt=horizon)
    fw_x = res.data[:, -1, :6]
    fw_what = res.data[:, -1, res.channels.index("w_hat")]
    dx = float(np.max(np.abs(final[:, :6] - fw_x)))
    dw = float(np.max(np.abs(final[:, 6] - fw_what)))
    same_settle = int(np.sum(settling == res.metrics["settling_s"]))
    dn = float(np.max(np.abs(final_norm - res.metrics["final_norm"])
                      / np.maximum(res.metrics["final_norm"], 1e-300)))
    return {"runs": n, "max_abs_diff_x": dx, "max_abs_diff_w_hat": dw,
            "settling_equal": same_settle, "max_rel_diff_final_norm": dn,
            "agree": bool(dx <= 1e-9 and dw <= 1e-9 and same_settle == n)}


def peer_arguments(description: str):
    """The command line every peer of target 1 shares (an ``argparse.ArgumentParser``)."""
    import argparse

    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--runs", type=int, default=10000)
    ap.add_argument("--threads", default="2", help="nhstab's numba threads (comma-separated)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--horizon", type=float, default=10.0)
    ap.add_argument("--check-runs", type=int, default=200)
    ap.add_argument("--json", default=None)
    return ap


def agreement_line(chk: dict, peer: str) -> str:
    """The printed line of an :func:`agreement` result."""
    return (f"# check on {chk['runs']} runs: max |x_{peer} - x_nhstab| ="
            f" {chk['max_abs_diff_x']:.3g}, max |w_hat diff| = {chk['max_abs_diff_w_hat']:.3g},"
            f" settling equal in {chk['settling_equal']}/{chk['runs']}, final norm max rel diff"
            f" {chk['max_rel_diff_final_norm']:.3g} -> {'agree' if chk['agree'] else 'DIFFER'}")


#: the columns of :func:`side_by_side`'s rows, for :func:`table`
SIDE_BY_SIDE_COLUMNS = ["path", "threads", "runs", "best s", "median s", "ms/run x threads",
                        "cpu s (best)", "others (max)"]


def side_by_side(peer: tuple[str, str], run_peer, run_nhstab, threads: list[int], repeat: int,
                 runs: int) -> tuple[list[dict], list[dict]]:
    """Time a peer of target 1 and ``nhstab.simulate`` alternately (so both see the same
    machine load), ``repeat`` times at each numba thread count; the ratio nhstab / peer of the
    best times. ``peer`` = (key in the raw figures, label in the table). ``run_nhstab`` is one
    callable, or a mapping label -> callable of several nhstab variants (e.g. two metrics and
    all 36), each timed in the same alternation and given its own ratio.

    Returns (table rows, raw figures).
    """
    import numba

    key, label = peer
    variants = dict(run_nhstab) if isinstance(run_nhstab, dict) else {"": run_nhstab}
    rows, raw = [], []
    for t in threads:
        numba.set_num_threads(t)
        tp, lp = [], []
        tw = {v: [] for v in variants}
        lw = {v: [] for v in variants}
        for _ in range(repeat):
            with LoadMonitor() as mon:
                run_peer()
            tp.append(mon.result["wall_s"])
            lp.append(mon.result)
            for v, fn in variants.items():
                with LoadMonitor() as mon:
                    fn()
                tw[v].append(mon.result["wall_s"])
                lw[v].append(mon.result)
        sp = stats(tp, lp)
        sw = {v: stats(tw[v], lw[v]) for v in variants}
        ratios = {v: sw[v]["min_s"] / sp["min_s"] for v in variants}
        if "" in variants:
            raw.append({"threads": t, "runs": runs, key: sp, "nhstab": sw[""],
                        "ratio": ratios[""]})
        else:
            raw.append({"threads": t, "runs": runs, key: sp, "nhstab": sw, "ratio": ratios})
        table_rows = [(label, sp, lp)] + [
            (f"nhstab.simulate{f' ({v})' if v else ''}", sw[v], lw[v]) for v in variants]
        for name, s, loads in table_rows:
            rows.append({"path": name, "threads": t, "runs": runs, "best s": s["min_s"],
                         "median s": s["median_s"],
                         "ms/run x threads": s["min_s"] / runs * 1e3 * t,
                         "cpu s (best)": min(x["own_cpu_s"] for x in loads),
                         "others (max)": f"{s.get('others_max', float('nan')):.0%}"})
        for v in variants:
            rows.append({"path": f"ratio nhstab{f' ({v})' if v else ''} / {key}", "threads": t,
                         "best s": ratios[v]})
    return rows, raw


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _mem_total_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def _git_sha() -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--", "nhstab"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return out.stdout.strip() + ("-dirty(nhstab)" if dirty else "") if out.returncode == 0 \
            else None
    except (OSError, subprocess.SubprocessError):
        return None


def machine() -> dict:
    """Facts that qualify a timing: when, where, with what, and how busy the machine was."""
    versions = {}
    for pkg in PACKAGES:
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    info = {
        "date_utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M"),
        "host": platform.node(),
        "cpu": _cpu_model(),
        "nproc": os.cpu_count(),
        "mem_gib": _mem_total_gib(),
        "python": platform.python_version(),
        "packages": versions,
        "git": _git_sha(),
        "loadavg": [round(x, 2) for x in os.getloadavg()],
        "NUMBA_NUM_THREADS": os.environ.get("NUMBA_NUM_THREADS"),
    }
    if "numba" in sys.modules or "nhstab" in sys.modules:
        import numba

        info["numba_threads"] = numba.config.NUMBA_NUM_THREADS
        info["NUMBA_CACHE_DIR"] = os.environ.get("NUMBA_CACHE_DIR")
    return info


def header(title: str) -> None:
    m = machine()
    print(f"# {title}")
    print(f"# {m['date_utc']} UTC, {m['host']}, {m['cpu']}, {m['nproc']} CPUs, {m['mem_gib']} GiB,"
          f" Python {m['python']}, "
          + ", ".join(f"{k} {v}" for k, v in m["packages"].items() if v))
    print(f"# git {m['git']}, load average {m['loadavg']} (1/5/15 min)", flush=True)


def table(rows: list[dict], columns: list[str]) -> None:
    """Print rows (dicts) as a plain aligned table; floats get 4 significant digits."""
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return "" if v is None else str(v)

    cells = [[fmt(r.get(c)) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)))
    for row in cells:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)), flush=True)


def _proc_stat() -> tuple[float, float, float] | None:
    """(busy, total, steal) jiffies of all CPUs from /proc/stat, or None off Linux."""
    try:
        f = [float(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    idle = f[3] + (f[4] if len(f) > 4 else 0.0)
    steal = f[7] if len(f) > 7 else 0.0
    total = sum(f[:8])
    return total - idle, total, steal


class LoadMonitor:
    """How busy the machine was while a measurement ran, besides this process.

    ``others`` is the share of all CPUs used by other processes (machine busy time minus this
    process's CPU time), ``steal`` the share the hypervisor gave to other guests; both in
    0..1 of ``nproc`` CPUs. A figure with ``others`` well above 0 was measured on a loaded
    machine.
    """

    def __enter__(self):
        self._stat = _proc_stat()
        self._cpu = sum(os.times()[:4])
        self._t = time.perf_counter()
        return self

    def __exit__(self, *exc):
        wall = time.perf_counter() - self._t
        mine = sum(os.times()[:4]) - self._cpu
        end = _proc_stat()
        self.result = {"wall_s": wall, "own_cpu_s": mine}
        if self._stat and end:
            tick = os.sysconf("SC_CLK_TCK")
            busy = (end[0] - self._stat[0]) / tick
            total = (end[1] - self._stat[1]) / tick
            steal = (end[2] - self._stat[2]) / tick
            if total > 0:
                self.result.update(others=max(busy - steal - mine, 0.0) / total,
                                   steal=steal / total)
        return False

    def note(self) -> str:
        r = self.result
        if "others" not in r:
            return ""
        return f"others {r['others']:.0%} of the CPUs, steal {r['steal']:.0%}"


def write_json(path: str | None, payload: dict) -> None:
    if not path:
        return
    payload = {"machine": machine(), **payload}
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(payload, indent=2, default=float) + "\n")
    print(f"# wrote {p}")


def stats(times: list[float], loads: list[dict] | None = None) -> dict:
    """Best and median of repeated timings, with the load seen by each (LoadMonitor.result)."""
    a = np.asarray(times, dtype=float)
    out = {"min_s": float(a.min()), "median_s": float(np.median(a)), "all_s": a.tolist()}
    if loads:
        out["loads"] = loads
        others = [x["others"] for x in loads if "others" in x]
        if others:
            out["others_max"] = max(others)
    return out


def timed(fn, repeat: int):
    """Call fn() repeat times under a LoadMonitor: (stats dict, last return value)."""
    times, loads, out = [], [], None
    for _ in range(repeat):
        with LoadMonitor() as mon:
            out = fn()
        times.append(mon.result["wall_s"])
        loads.append(mon.result)
    return stats(times, loads), out
