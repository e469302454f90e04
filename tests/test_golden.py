"""Golden outputs: the kernel's numbers as captured at f04d104 (tests/golden/make_golden.py).

Every refactor of the numerics (declared layouts, specialized kernels, a batch-major loop) must
keep them. The golden files were written on another machine, and the last bits of a result are
a property of the machine, not of the code: numba compiles for the host CPU, and OpenBLAS picks
its kernels per CPU (sigma_process's gains come from ``scipy.signal.place_poles``). Measured:
this CPU's sigma_process runs differ from the files by up to 3.8e-12 of a column's largest
value (the physical forces near the chart edge, where v2 grows like 1/|x1|, notes §5). So:

* **bitwise** only against outputs of the same machine in the same test run: the same
  computation twice (:func:`test_golden_run`) and the layouts declared in reverse order
  (:func:`test_permuted_declarations_reproduce_the_same_bits`);
* the stored files with tolerances that follow from the computation:

  - every law: the same status and row count; every settling time within one integrator step
    (a reordered sum may put the state on the other side of the settling band at one step),
    and the same ``settled`` (the verdicts ``nhstab reproduce`` draws from them);
  - **smooth laws** (linear, backstepping: the control is a smooth function of the state):
    every trajectory column and every metric within ``rtol = 2 n eps`` and ``atol = rtol *``
    the column's largest value, ``n`` the integrator steps. A reordered computation rounds
    differently by at most an ulp per operation; added up in the same direction over ``n``
    steps that is ``n eps`` of the values' size, doubled for the capture's own rounding:
    8.9e-13 for the 2 s golden runs, 8.9e-12 for the 20 s reproduce jobs. (Measured here:
    inputs moved by 8 ulps move these runs by at most 1.1e-14 of a column's largest value.)
    The atol is in the column's scale because errors propagate in absolute terms: a state
    converging to 0 keeps the absolute error of its largest values;
  - **switching laws** (ASMC's sign(s), notes §4; sigma_process's phase switch, notes §5): a
    switching decision taken one step earlier changes the input by a jump, not by rounding,
    so after it no relative tolerance holds; their metrics are held to the checks every law
    gets (status, rows, settling within a step, ``settled``). A sign law is smooth until its
    first switching decision: its rows before the first sign change of a sliding variable
    (s1, s2, s3) are held to the smooth laws' tolerance. sigma_process gets no trajectory
    comparison: besides its phases, its v2 grows like 1/|x1|, so its conditioning is not
    bounded by the step count (the 3.8e-12 above is its physical forces).

A failure prints the machine that wrote the files (their ``nhstab.golden`` metadata) beside
this one, so it says what differs.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import nhstab
from nhstab.controllers.switching import as_switch
from nhstab.metrics import BUILTIN_NAMES  # the golden outputs hold nhstab's own metrics

GOLDEN = Path(__file__).resolve().parent / "golden"
sys.path.insert(0, str(GOLDEN))

import make_golden  # noqa: E402

EPS = float(np.finfo(float).eps)
SETTLING = [m for m in BUILTIN_NAMES if m.startswith(("settling", "surface_settling"))]
#: the horizon (s) of every ``nhstab reproduce`` job (runner.studies.reproduce.plan)
REPRO_HORIZON = 20.0
#: the integrator step (s) of the reproduce jobs (conf/sim/default.yaml's sim.dt)
REPRO_DT = 0.001


def rtol(horizon: float, dt: float) -> float:
    """2 n eps for n = horizon / dt steps: the module docstring says why."""
    return 2 * round(horizon / dt) * EPS


def kind(ctrl: nhstab.Controller) -> str:
    """How the law's output depends on the state: ``"mode"`` for a discrete mode
    (sigma_process's phases, notes §5), ``"sign"`` for a sign(s) switch (notes §4),
    ``"smooth"`` otherwise (a sat or tanh switch is smooth)."""
    sw = getattr(ctrl, "switch", None)
    if ctrl.discrete:
        return "mode"
    return "sign" if sw is not None and as_switch(sw).kind == "sign" else "smooth"


#: law label -> its kind
KIND = {law: kind(ctrl) for law, (ctrl, _) in make_golden.laws().items()}
SWITCHING = {law: k != "smooth" for law, k in KIND.items()}
#: law label -> the sliding variables its sign switch acts on (s1, s2[, s3]: notes §4)
SLIDING = {law: [a for a in ctrl.internals if a[0] == "s" and a[1:].isdigit()]
           for law, (ctrl, _) in make_golden.laws().items()}


def before_first_switch(df: pd.DataFrame, law: str) -> int:
    """The number of rows before any sliding variable's sign differs from the first row's."""
    s = np.sign(df[SLIDING[law]].to_numpy(float))
    changed = (s != s[0]).any(axis=1)
    return int(np.argmax(changed)) if changed.any() else len(df)


def _machines() -> str:
    """The machine that wrote the golden files and this one, for a failure message."""
    there = make_golden.stored_machine(GOLDEN / "metrics.parquet")
    here = make_golden.machine()
    differ = sorted(k for k in here if here[k] != there.get(k))
    return (f"\n  golden files written by: {json.dumps(there, sort_keys=True)}"
            f"\n  this machine:            {json.dumps(here, sort_keys=True)}"
            f"\n  differing: {', '.join(differ) or 'nothing recorded'}")


@pytest.fixture(scope="module")
def machines() -> str:
    return _machines()


@pytest.fixture(scope="module")
def golden_traj() -> pd.DataFrame:
    return pd.read_parquet(GOLDEN / "trajectories.parquet")


@pytest.fixture(scope="module")
def golden_metrics() -> pd.DataFrame:
    return pd.read_parquet(GOLDEN / "metrics.parquet").set_index("label")


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


def _same_settling(a: float, b: float, dt: float) -> bool:
    if not (math.isfinite(a) and math.isfinite(b)):
        return _same(a, b)
    return abs(a - b) <= dt * (1 + 1e-9)


def _close(a, b, tol: float, scale: float) -> np.ndarray:
    """|a - b| <= tol |b| + tol * scale elementwise (NaN and inf must match)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    with np.errstate(invalid="ignore"):
        ok = np.abs(a - b) <= tol * np.abs(b) + tol * scale
    return ok | (a == b) | (np.isnan(a) & np.isnan(b))


def _scale(values) -> float:
    """The column's largest finite |value| (0 for a column of NaN)."""
    v = np.abs(np.asarray(values, float))
    v = v[np.isfinite(v)]
    return float(v.max()) if v.size else 0.0


def check_metrics(label: str, got: dict, want: pd.Series, dt: float, tol: float | None,
                  scales: dict[str, float], where: str = "") -> None:
    """Status, rows, settling within a step and ``settled`` for every law; every other metric
    within ``tol`` (column scale ``scales[name]``) for a smooth law (``tol`` None: none)."""
    assert got["status"] == want["status"], (label, got["status"], want["status"], where)
    if "n_rows" in want:
        assert got["n_rows"] == want["n_rows"], (label, got["n_rows"], want["n_rows"], where)
    for name in BUILTIN_NAMES:
        a, b = float(got[name]), float(want[name])
        if name in SETTLING:
            assert _same_settling(a, b, dt), (label, name, a, b, where)
        elif name == "settled" or tol is not None:
            t = 0.0 if name == "settled" else tol
            assert _close(a, b, t, scales.get(name, 0.0)), (label, name, a, b, tol, where)


def check_columns(label: str, got: pd.DataFrame, want: pd.DataFrame, tol: float,
                  where: str = "") -> None:
    """Every column within ``tol`` relative to each value plus ``tol`` times the column's
    largest value."""
    assert list(got.columns) == list(want.columns), (label, where)
    for col in want.columns:
        a, b = got[col].to_numpy(float), want[col].to_numpy(float)
        ok = _close(a, b, tol, _scale(b))
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            raise AssertionError(f"{label}: {col}[{i}] = {a[i]!r}, golden {b[i]!r} (rtol {tol:.1e}"
                                 f", atol {tol:.1e} x {_scale(b):.3g}); {(~ok).sum()} values "
                                 f"differ{where}")


def _metric_scales(table: pd.DataFrame) -> dict[str, float]:
    return {name: _scale(table[name]) for name in BUILTIN_NAMES}


GOLDEN_RTOL = rtol(make_golden.HORIZON, make_golden.DT)


@pytest.mark.parametrize("label", list(make_golden.RUNS))
def test_golden_run(label, golden_traj, golden_metrics, machines):
    """The run twice gives the same bits; against the file: the tolerances of its law."""
    df, row = make_golden.trajectory_and_metrics(label)
    df2, row2 = make_golden.trajectory_and_metrics(label)
    pd.testing.assert_frame_equal(df, df2, check_exact=True)
    assert all(_same(float(row[m]), float(row2[m])) for m in BUILTIN_NAMES), label
    law = make_golden.RUNS[label][0]
    tol = None if SWITCHING[law] else GOLDEN_RTOL
    check_metrics(label, row, golden_metrics.loc[label], make_golden.DT, tol,
                  _metric_scales(golden_metrics), machines)
    cols = golden_metrics.loc[label, "columns"].split(",")
    assert list(df.columns[1:]) == cols, label
    want = golden_traj.loc[golden_traj.label == label, cols].reset_index(drop=True)
    got = df.drop(columns="label").reset_index(drop=True)
    if KIND[law] == "smooth":
        check_columns(label, got, want, GOLDEN_RTOL, machines)
    elif KIND[law] == "sign":
        n = before_first_switch(want, law)
        assert n >= 2, (label, n)  # the reaching phase is compared, not zero rows
        check_columns(label, got[:n], want[:n], GOLDEN_RTOL, f" before the first switch{machines}")


def test_golden_reproduction_metrics(machines):
    """Every ``nhstab reproduce`` job (20 s, the thesis cases) gives the captured metrics, to
    the tolerances of its law."""
    want = pd.read_parquet(GOLDEN / "reproduction.parquet").set_index(make_golden.REPRO_KEY)
    got = make_golden.reproduction_metrics().set_index(make_golden.REPRO_KEY)
    assert sorted(got.index) == sorted(want.index)
    smooth = want[[not SWITCHING[c] for c in want.index.get_level_values("controller")]]
    scales = _metric_scales(smooth)
    tol = rtol(REPRO_HORIZON, REPRO_DT)
    for key, w in want.iterrows():
        law_tol = None if SWITCHING[key[1]] else tol
        check_metrics(str(key), got.loc[key], w, REPRO_DT, law_tol, scales, machines)


def test_the_tolerances_pass_a_few_ulps_and_fail_past_them(golden_traj, golden_metrics):
    """What another CPU does to the golden values (a few ulps) passes; a change just past the
    tolerance fails, for trajectories and metrics; a switching law's settling time may move by
    one step, not two; a status or ``settled`` may not change."""
    label = "backstepping-free_link-physical"
    cols = golden_metrics.loc[label, "columns"].split(",")
    want = golden_traj.loc[golden_traj.label == label, cols].reset_index(drop=True)
    rng = np.random.default_rng(0)

    def moved(rel: float) -> pd.DataFrame:
        return want * (1 + rel * rng.choice([-1.0, 1.0], size=want.shape))

    check_columns(label, moved(4 * EPS), want, GOLDEN_RTOL)
    check_columns(label, want + 3 * EPS * want.abs().max(), want, GOLDEN_RTOL)  # near zero
    with pytest.raises(AssertionError, match="values differ"):
        check_columns(label, moved(3 * GOLDEN_RTOL), want, GOLDEN_RTOL)
    w = golden_metrics.loc[label]
    scales = _metric_scales(golden_metrics)
    dt = make_golden.DT
    ulps = {k: (v * (1 + 4 * EPS) if isinstance(v, float) else v) for k, v in w.items()}
    check_metrics(label, ulps, w, dt, GOLDEN_RTOL, scales)
    with pytest.raises(AssertionError):
        check_metrics(label, {**w, "iae": w["iae"] + 3 * GOLDEN_RTOL * scales["iae"]}, w, dt,
                      GOLDEN_RTOL, scales)
    sw = golden_metrics.loc["asmc-free_link-thesis"]
    sts = "surface_settling_s"
    assert math.isfinite(sw[sts])
    far = {**sw, "iae": sw["iae"] * 1.01, sts: sw[sts] + dt}
    check_metrics("asmc", far, sw, dt, None, scales)  # a switching law: one step is allowed
    for bad in ({sts: sw[sts] + 2 * dt}, {"status": "diverged"},
                {"settled": 1.0 - sw["settled"]}, {"n_rows": sw["n_rows"] + 1}):
        with pytest.raises(AssertionError):
            check_metrics("asmc", {**sw, **bad}, sw, dt, None, scales)


def test_the_golden_files_name_the_machine_that_wrote_them():
    """Every file's ``nhstab.golden`` metadata has the fields :func:`make_golden.machine`
    writes, so a failure message can say what differs."""
    fields = set(make_golden.machine())
    for name in make_golden.FILES:
        stored = make_golden.stored_machine(GOLDEN / f"{name}.parquet")
        assert fields <= set(stored) and stored.get("commit"), (name, sorted(stored))


def test_golden_files_cover_every_law_plant_and_fidelity():
    labels = set(make_golden.RUNS)
    for law in make_golden.laws():
        for plant in make_golden.PLANTS:
            for fid in nhstab.FIDELITIES:
                assert f"{law}-{plant}-{fid}" in labels
    assert set(pd.read_parquet(GOLDEN / "metrics.parquet").label) == labels
    assert not all(SWITCHING.values()) and any(SWITCHING.values())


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
def reversed_units(slots):  # the in_* sample block (nhstab.metrics.ACC) is one unit: a vector
    units = []                # copied whole, its slots consecutive by an import-time check
    for s in slots:
        if s.startswith("in_") and units and units[-1][0].startswith("in_"):
            units[-1].append(s)
        else:
            units.append([s])
    return tuple(s for u in reversed(units) for s in u)
lay.layout = lambda typename, slots: orig(typename, reversed_units(tuple(slots)))
sys.modules["nhstab.layout"] = lay
sys.path.insert(0, sys.argv[2])
import make_golden
from nhstab.controllers.asmc import P
from nhstab.metrics import BUILTIN_NAMES
assert P.k1 == len(P) - 1, "not permuted"
out = {}
for label in sys.argv[3:]:
    df, row = make_golden.trajectory_and_metrics(label)
    out[label] = {"metrics": {k: row[k] for k in BUILTIN_NAMES},
                  "traj": {c: df[c].tolist() for c in df.columns if c != "label"}}
print(json.dumps(out))
"""


@pytest.mark.slow
def test_permuted_declarations_reproduce_the_same_bits(tmp_path):
    """Every layout declared in reverse order (a fresh kernel cache) gives bitwise the same
    trajectories and metrics as the declared order on this machine: nothing reads a slot by
    its position. The accumulator's ``in_*`` sample block moves as one unit: it is a vector
    the batch-major loop copies whole (nhstab.metrics checks its slots are consecutive)."""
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
        df, row = make_golden.trajectory_and_metrics(label)
        for name, a in got[label]["metrics"].items():
            assert _same(a, float(row[name])), (label, name, a, row[name])
        cols = list(df.columns[1:])
        assert sorted(got[label]["traj"]) == sorted(cols), label
        for c in cols:
            np.testing.assert_array_equal(np.asarray(got[label]["traj"][c], float),
                                          df[c].to_numpy(float), err_msg=f"{label}: {c}")
