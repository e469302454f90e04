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


def simulate_target1(n: int, horizon: float = 10.0, dt: float = 1e-3, seed0: int = 0,
                     store_trajectory: bool = False, **kw):
    """Run target 1 through :func:`nhstab.simulate`; returns (result, wall seconds of the call).

    The ICs are drawn before the clock starts: the figure is the simulator's.
    """
    import nhstab

    model, ctrl, x0, dist = problem(n, seed0)
    t0 = time.perf_counter()
    res = nhstab.simulate(model, ctrl, x0, horizon=horizon, dt=dt, method="rk4",
                          disturbance=dist, store_trajectory=store_trajectory, **kw)
    return res, time.perf_counter() - t0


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


def write_json(path: str | None, payload: dict) -> None:
    if not path:
        return
    payload = {"machine": machine(), **payload}
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(payload, indent=2, default=float) + "\n")
    print(f"# wrote {p}")


def stats(times: list[float]) -> dict:
    a = np.asarray(times, dtype=float)
    return {"min_s": float(a.min()), "median_s": float(np.median(a)), "all_s": a.tolist()}
