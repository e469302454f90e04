"""Capture the golden outputs that every change of the kernel's numerics is checked against.

Run from the repository root (it writes only under ``tests/golden/``)::

    python tests/golden/make_golden.py

Writes, as Parquet (style guide: golden trajectories are Parquet, never pickles):

* ``trajectories.parquet``: a fixed, small set of runs, every law x plant x fidelity plus a few
  runs on the other kernel axes (Heun, Euler, sampled control, measurement noise, saturation),
  2 s each, every stored channel, with a ``label`` column naming the run (:data:`RUNS`);
* ``metrics.parquet``: status, t_end, n_rows, the trajectory's column names and every metric
  of those runs, one row per label;
* ``reproduction.parquet``: status and every metric of each ``nhstab reproduce`` job
  (``runner.studies.reproduce.plan()``), composed and run through the runner (no store), keyed by
  (case, controller, fidelity, ic_mapping, adaptation);
* ``reproduction_table.parquet``: the verdict table ``nhstab reproduce`` wrote.

Each file's Parquet key-value metadata ``nhstab.golden`` (JSON, :func:`machine`) names the
machine that wrote the values: CPU model, the CPU numba compiled for, the OpenBLAS kernels in
use, and the numpy, numba, llvmlite and scipy versions; ``tests/test_golden.py`` prints it beside
this machine's when a comparison fails. ``python tests/golden/make_golden.py --metadata-only
FILE.json`` rewrites only that metadata from FILE.json and checks that every value stayed
the same.

``tests/test_golden.py`` reads them. Regenerate only from a commit whose numerics are the
reference (the first capture: f04d104), and say so in the commit message.
"""

from __future__ import annotations

import ctypes
import json
import math
import platform
import subprocess
import sys
import tempfile
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from cases import case, make_controller  # noqa: E402

import nhstab  # noqa: E402
from nhstab.metrics import BUILTIN_NAMES  # noqa: E402 - the golden files hold these

#: the IC of every golden run (thesis notation; inside both plants' charts, not the origin)
IC = (0.3, -0.4, 0.5, -0.2, 0.6, -0.3)
HORIZON = 2.0
DT = 0.001
OUTPUT_DT = 0.01

LINEAR_K = ((1.0, 2.0, 0, 0, 0, 0), (0, 0, 1.0, 2.0, 0, 0), (0, 0, 0, 0, 1.0, 2.0))


def laws() -> dict[str, tuple[nhstab.Controller, str]]:
    """label -> (controller, disturbance preset); the thesis cases' gains (tests/cases.py)."""
    return {
        "linear": (nhstab.LinearFeedback(K=LINEAR_K), "none"),
        "backstepping": (make_controller(case("bs_ppr_1")), "none"),
        "asmc": (make_controller(case("asmc_fl_1")), "none"),
        "asmc_bf": (make_controller(case("asmcbf_fl_1")), "thesis"),
        "asmc_bf_oracle": (make_controller(case("asmcbf_fl_1"), adaptation="oracle"), "thesis"),
        "sigma_process": (nhstab.SigmaProcess(), "none"),
    }


#: extra runs on the kernel's other axes: label -> (law, plant, fidelity, simulate keywords)
EXTRA = {
    "asmc-free_link-physical-heun": ("asmc", "free_link", "physical", dict(method="heun")),
    "asmc-ppr-thesis-euler": ("asmc", "ppr", "thesis", dict(method="euler")),
    "backstepping-ppr-physical-sampled": (
        "backstepping", "ppr", "physical", dict(control="sampled", sample_period=0.005)),
    "asmc_bf-free_link-chained-noise": (
        "asmc_bf", "free_link", "chained", dict(noise_std=1e-3, noise_seed=7)),
    "backstepping-free_link-physical-noise": (
        "backstepping", "free_link", "physical", dict(noise_std=[0, 0, 1e-3, 1e-3, 0, 0],
                                                      noise_seed=3)),
    "asmc-ppr-physical-limits": (
        "asmc", "ppr", "physical", dict(v_limit=[2.0, 3.0, 4.0], force_limit=[5.0, 5.0])),
    "asmc_bf-ppr-thesis-bias": ("asmc_bf", "ppr", "thesis", dict(bias=0.2)),
}

PLANTS = {"free_link": nhstab.FreeLink, "ppr": nhstab.PPR}


def run_one(law: str, plant: str, fidelity: str, **kw) -> nhstab.SimulationResult:
    ctrl, dist = laws()[law]
    disturbance = nhstab.THESIS_DISTURBANCE if dist == "thesis" else nhstab.Disturbance()
    bias = kw.pop("bias", None)
    if bias is not None:
        disturbance = nhstab.Disturbance(terms=disturbance.terms, bias=bias)
    model = nhstab.Model(PLANTS[plant](), fidelity)
    x0 = model.initial_state(np.array(IC))
    return nhstab.simulate(model, ctrl, x0, horizon=HORIZON, dt=DT, output_dt=OUTPUT_DT,
                           disturbance=disturbance, **kw)


def runs() -> dict[str, tuple[str, str, str, dict]]:
    """Every golden run: label -> (law, plant, fidelity, simulate keywords)."""
    out = {}
    for law in laws():
        for plant in PLANTS:
            for fid in nhstab.FIDELITIES:
                out[f"{law}-{plant}-{fid}"] = (law, plant, fid, {})
    out.update(EXTRA)
    return out


RUNS = runs()


def trajectory_and_metrics(label: str) -> tuple[pd.DataFrame, dict]:
    law, plant, fid, kw = RUNS[label]
    res = run_one(law, plant, fid, **dict(kw))
    df = res.to_frame(0)
    df.insert(0, "label", label)
    row = {"label": label, "status": res.status[0], "t_end": float(res.t_end[0]),
           "n_rows": int(res.n_rows[0]), "columns": ",".join(df.columns[1:])}
    row.update({k: float(res.metrics[k][0]) for k in BUILTIN_NAMES})
    return df, row


REPRO_KEY = ["case", "controller", "fidelity", "ic_mapping", "adaptation"]


def reproduction_metrics() -> pd.DataFrame:
    """Every ``nhstab reproduce`` job, composed and run through the runner (no store)."""
    from runner.compose import hydra_context
    from runner.execute import run_experiments
    from runner.studies.reproduce import _compose_jobs, plan

    # the jobs of f04d104's plan: issue 9 added thesis/chained jobs from the chart IC
    # (``ic.mapping=chart``), which the golden capture predates
    jobs = [j for j in plan() if "ic.mapping=chart" not in j]
    with hydra_context():
        pairs = _compose_jobs(jobs)
    experiments, metas = [exp for exp, _ in pairs], [meta for _, meta in pairs]
    out = run_experiments(experiments, metas)
    rows = []
    for rec in out.records:
        row = {k: rec[k] for k in REPRO_KEY}
        row["adaptation"] = "" if row["adaptation"] is None or (
            isinstance(row["adaptation"], float) and math.isnan(row["adaptation"])) \
            else str(row["adaptation"])
        row["status"] = rec["status"]
        row.update({k: float(rec[k]) for k in BUILTIN_NAMES})
        rows.append(row)
    return pd.DataFrame(rows)


#: the golden files, and the key of their Parquet metadata that names the capturing machine
FILES = ("trajectories", "metrics", "reproduction", "reproduction_table")
META_KEY = b"nhstab.golden"


def _openblas() -> dict[str, str]:
    """Every OpenBLAS loaded in this process (numpy's and scipy's): its build configuration
    and the kernel set it chose for this CPU at run time (DYNAMIC_ARCH builds)."""
    import scipy.linalg  # noqa: F401  (loads scipy's OpenBLAS)

    out = {}
    with open("/proc/self/maps") as maps:
        paths = sorted({line.split()[-1] for line in maps
                        if "openblas" in line.split()[-1].lower()})
    for path in paths:
        lib = ctypes.CDLL(path)
        for suffix in ("", "64_"):
            for prefix in ("scipy_openblas_", "openblas_"):
                try:
                    config, core = (getattr(lib, f"{prefix}get_{f}{suffix}")
                                    for f in ("config", "corename"))
                except AttributeError:
                    continue
                config.restype = core.restype = ctypes.c_char_p
                out[Path(path).name] = f"{config().decode()}; kernels: {core().decode()}"
    return out


def machine() -> dict:
    """What decides the last bits here: the CPU (numba compiles for the host CPU; OpenBLAS
    picks its kernels per CPU, and sigma_process's gains come from scipy's place_poles) and the
    versions of the libraries that compile and compute."""
    import llvmlite.binding as llvm

    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f
                       if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "numba_target_cpu": llvm.get_host_cpu_name(),
            "python": platform.python_version(),
            **{name: version(name) for name in ("numpy", "numba", "llvmlite", "scipy")},
            "openblas": _openblas()}


def stored_machine(path: Path) -> dict:
    """The ``nhstab.golden`` metadata of a golden file ({} when it has none)."""
    meta = pq.read_schema(path).metadata or {}
    return json.loads(meta[META_KEY]) if META_KEY in meta else {}


def _write(df: pd.DataFrame, path: Path, meta: dict) -> None:
    table = pa.Table.from_pandas(df, preserve_index=False)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                           META_KEY: json.dumps(meta, sort_keys=True)})
    pq.write_table(table, path)


def rewrite_metadata(meta: dict) -> None:
    """Set every golden file's ``nhstab.golden`` metadata to ``meta``; the values must not
    change (checked after writing: the same table, column by column, bit for bit)."""
    for name in FILES:
        path = HERE / f"{name}.parquet"
        before = pq.read_table(path)
        _write(pd.read_parquet(path), path, meta)
        after = pq.read_table(path)
        if not after.equals(before, check_metadata=False):
            raise SystemExit(f"{path}: the values changed while rewriting the metadata")


def main() -> None:
    if sys.argv[1:2] == ["--metadata-only"]:
        rewrite_metadata(json.loads(Path(sys.argv[2]).read_text()))
        print(f"rewrote the metadata of {len(FILES)} golden files; their values are unchanged")
        return
    meta = {"commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE,
                                     capture_output=True, text=True).stdout.strip(),
            **machine()}
    frames, rows = [], []
    for label in RUNS:
        df, row = trajectory_and_metrics(label)
        frames.append(df)
        rows.append(row)
    _write(pd.concat(frames, ignore_index=True), HERE / "trajectories.parquet", meta)
    _write(pd.DataFrame(rows), HERE / "metrics.parquet", meta)
    _write(reproduction_metrics(), HERE / "reproduction.parquet", meta)
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-c", "from runner.cli import main; main()",
                        "reproduce", "--store", f"{tmp}/res", "--out", f"{tmp}/rep"], check=True)
        table = pd.read_csv(f"{tmp}/rep/reproduction.csv")
    _write(table, HERE / "reproduction_table.parquet", meta)
    print(f"wrote {len(RUNS)} golden runs and {len(table)} reproduction rows to {HERE}")


if __name__ == "__main__":
    main()
