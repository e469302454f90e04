"""Golden outputs: the kernel's numbers as captured at f04d104 (tests/golden/make_golden.py).

Every refactor of the numerics (declared layouts, specialized kernels, issue 10) must keep
them. Tolerances (issue 10): bitwise where the operation order is kept; otherwise the same
status and row count, settling times within one step, smooth laws' trajectories within
rtol 1e-10 / atol 1e-12 * max|x| of each column. A law with sign() may switch one step earlier
or later under reordered arithmetic; such runs are listed in :data:`REORDERED` with the reason
and are held to the verdict-level checks only.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import nhstab

GOLDEN = Path(__file__).resolve().parent / "golden"
sys.path.insert(0, str(GOLDEN))

import make_golden  # noqa: E402

#: labels whose arithmetic order changed since the capture, with the reason (none so far)
REORDERED: dict[str, str] = {}

SETTLING = [m for m in nhstab.METRIC_NAMES if m.startswith(("settling", "surface_settling"))]


@pytest.fixture(scope="module")
def golden_traj() -> pd.DataFrame:
    return pd.read_parquet(GOLDEN / "trajectories.parquet")


@pytest.fixture(scope="module")
def golden_metrics() -> pd.DataFrame:
    return pd.read_parquet(GOLDEN / "metrics.parquet").set_index("label")


def _same_settling(a: float, b: float, dt: float) -> bool:
    if math.isinf(a) or math.isinf(b) or math.isnan(a) or math.isnan(b):
        return (a == b) or (math.isnan(a) and math.isnan(b))
    return abs(a - b) <= dt * (1 + 1e-9)


def check_metrics(label: str, got: dict, want: pd.Series, dt: float, exact: bool) -> None:
    assert got["status"] == want["status"], label
    assert got["n_rows"] == want["n_rows"], label
    for name in nhstab.METRIC_NAMES:
        a, b = float(got[name]), float(want[name])
        if exact:
            assert (a == b) or (math.isnan(a) and math.isnan(b)), (label, name, a, b)
        elif name in SETTLING:
            assert _same_settling(a, b, dt), (label, name, a, b)


def check_columns(label: str, got: pd.DataFrame, want: pd.DataFrame, exact: bool) -> None:
    assert list(got.columns) == list(want.columns), label
    for col in want.columns:
        a = got[col].to_numpy(float)
        b = want[col].to_numpy(float)
        if exact:
            np.testing.assert_array_equal(a, b, err_msg=f"{label}: {col}")
        else:
            scale = np.nanmax(np.abs(b)) if np.any(np.isfinite(b)) else 0.0
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * scale,
                                       err_msg=f"{label}: {col}")


@pytest.mark.parametrize("label", list(make_golden.RUNS))
def test_golden_run(label, golden_traj, golden_metrics):
    df, row = make_golden.trajectory_and_metrics(label)
    exact = label not in REORDERED
    check_metrics(label, row, golden_metrics.loc[label], make_golden.DT, exact)
    if exact or not make_golden.RUNS[label][0].startswith("asmc"):
        cols = golden_metrics.loc[label, "columns"].split(",")
        want = golden_traj.loc[golden_traj.label == label, cols]
        check_columns(label, df.drop(columns="label").reset_index(drop=True),
                      want.reset_index(drop=True), exact)


def test_golden_reproduction_metrics():
    """Every ``nhstab reproduce`` job (20 s, the thesis cases) gives the captured metrics."""
    want = pd.read_parquet(GOLDEN / "reproduction.parquet").set_index(make_golden.REPRO_KEY)
    got = make_golden.reproduction_metrics().set_index(make_golden.REPRO_KEY)
    assert sorted(got.index) == sorted(want.index)
    for key, w in want.iterrows():
        g = got.loc[key]
        assert g["status"] == w["status"], key
        for name in nhstab.METRIC_NAMES:
            a, b = float(g[name]), float(w[name])
            assert (a == b) or (math.isnan(a) and math.isnan(b)), (key, name, a, b)


def test_golden_files_cover_every_law_plant_and_fidelity():
    labels = set(make_golden.RUNS)
    for law in make_golden.laws():
        for plant in make_golden.PLANTS:
            for fid in nhstab.FIDELITIES:
                assert f"{law}-{plant}-{fid}" in labels
    assert set(pd.read_parquet(GOLDEN / "metrics.parquet").label) == labels


@pytest.mark.parametrize("label", [lab for lab, (law, _, fid, kw) in make_golden.RUNS.items()
                                   if fid == "thesis" and law != "sigma_process" and not kw])
def test_reference_law_equals_the_kernel_at_t0(label, golden_traj, golden_metrics):
    """Controller.reference (plain numpy) gives the inputs and internals the kernel recorded."""
    law, _, _, _ = make_golden.RUNS[label]
    ctrl, dist = make_golden.laws()[law]
    disturbance = nhstab.THESIS_DISTURBANCE if dist == "thesis" else nhstab.Disturbance()
    row = golden_traj[golden_traj.label == label].iloc[0]
    x = row[["x1", "x2", "x3", "x4", "x5", "x6"]].to_numpy(float)
    u, _, aux = ctrl.reference(0.0, x, disturbance=disturbance)
    want_u = row[["v1", "v2", "w"]].to_numpy(float)
    np.testing.assert_allclose(u, want_u, rtol=1e-14, atol=0, err_msg=label)
    np.testing.assert_allclose(aux, row[list(ctrl.internals)].to_numpy(float), rtol=1e-14,
                               atol=0, err_msg=label)


PERMUTED = """
import importlib.util, json, math, sys
spec = importlib.util.spec_from_file_location("nhstab.layout", sys.argv[1])
lay = importlib.util.module_from_spec(spec)
spec.loader.exec_module(lay)
orig = lay.layout
lay.layout = lambda typename, slots: orig(typename, tuple(reversed(tuple(slots))))
sys.modules["nhstab.layout"] = lay
sys.path.insert(0, sys.argv[2])
import make_golden
import nhstab
from nhstab.controllers.asmc import P
assert P.k1 == len(P) - 1, "not permuted"
out = {}
for label in sys.argv[3:]:
    df, row = make_golden.trajectory_and_metrics(label)
    out[label] = {"metrics": {k: row[k] for k in nhstab.METRIC_NAMES},
                  "traj": {c: df[c].tolist() for c in df.columns if c != "label"}}
print(json.dumps(out))
"""


@pytest.mark.slow
def test_permuted_declarations_reproduce_the_golden_outputs(tmp_path, golden_traj,
                                                             golden_metrics):
    """Every layout declared in reverse order (a fresh kernel cache) gives bitwise the same
    trajectories and metrics: nothing reads a slot by its position."""
    import json
    import os
    import subprocess

    labels = ["asmc-free_link-physical", "backstepping-ppr-thesis",
              "asmc_bf_oracle-free_link-thesis", "sigma_process-ppr-physical",
              "linear-free_link-chained"]
    layout_py = Path(nhstab.__file__).with_name("layout.py")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"),
               PYTHONPATH=str(GOLDEN.parent))
    proc = subprocess.run([sys.executable, "-c", PERMUTED, str(layout_py), str(GOLDEN),
                           *labels], env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-2000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    for label in labels:
        want = golden_metrics.loc[label]
        for name, a in got[label]["metrics"].items():
            b = float(want[name])
            assert a == b or (math.isnan(a) and math.isnan(b)), (label, name, a, b)
        cols = want["columns"].split(",")
        assert sorted(got[label]["traj"]) == sorted(cols), label
        ref = golden_traj[golden_traj.label == label]
        for c in cols:
            np.testing.assert_array_equal(np.asarray(got[label]["traj"][c], float),
                                          ref[c].to_numpy(float), err_msg=f"{label}: {c}")
