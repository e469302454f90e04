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
