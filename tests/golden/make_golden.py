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

``tests/test_golden.py`` reads them. Regenerate only from a commit whose numerics are the
reference (the first capture: f04d104), and say so in the commit message.
"""

from __future__ import annotations

import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from cases import case, make_controller  # noqa: E402

import nhstab  # noqa: E402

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
    row.update({k: float(v[0]) for k, v in res.metrics.items()})
    return df, row


REPRO_KEY = ["case", "controller", "fidelity", "ic_mapping", "adaptation"]


def reproduction_metrics() -> pd.DataFrame:
    """Every ``nhstab reproduce`` job, composed and run through the runner (no store)."""
    from runner.execute import run_experiments
    from runner.studies.reproduce import _compose, plan

    # the jobs of f04d104's plan: issue 9 added thesis/chained jobs from the chart IC
    # (``ic.mapping=chart``), which the golden capture predates
    jobs = [j for j in plan() if "ic.mapping=chart" not in j]
    experiments, metas, _, _ = _compose(jobs)
    out = run_experiments(experiments, metas)
    rows = []
    for rec in out.records:
        row = {k: rec[k] for k in REPRO_KEY}
        row["adaptation"] = "" if row["adaptation"] is None or (
            isinstance(row["adaptation"], float) and math.isnan(row["adaptation"])) \
            else str(row["adaptation"])
        row["status"] = rec["status"]
        row.update({k: float(rec[k]) for k in nhstab.METRIC_NAMES})
        rows.append(row)
    return pd.DataFrame(rows)


def main() -> None:
    frames, rows = [], []
    for label in RUNS:
        df, row = trajectory_and_metrics(label)
        frames.append(df)
        rows.append(row)
    pd.concat(frames, ignore_index=True).to_parquet(HERE / "trajectories.parquet", index=False)
    pd.DataFrame(rows).to_parquet(HERE / "metrics.parquet", index=False)
    reproduction_metrics().to_parquet(HERE / "reproduction.parquet", index=False)
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-c", "from runner.cli import main; main()",
                        "reproduce", "--store", f"{tmp}/res", "--out", f"{tmp}/rep"], check=True)
        table = pd.read_csv(f"{tmp}/rep/reproduction.csv")
    table.to_parquet(HERE / "reproduction_table.parquet", index=False)
    print(f"wrote {len(RUNS)} golden runs and {len(table)} reproduction rows to {HERE}")


if __name__ == "__main__":
    main()
