"""A metric of a plug-in package (docs/plugins.md, "Your own metric"): declared once, it is in
every place the metric names reach (``nhstab.METRIC_NAMES``, the kernels, the store's runs,
``nhstab query``, the reports), and its compiled value is its numpy reference.

Most of these need the example plug-in (examples/nhstab-supertwisting, which registers the
metric ``ise_x``) installed, and say so where it is absent; CI installs it.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from plugin_util import probe, write_package
from runner_util import NHSTAB_RUN, run

import nhstab
from nhstab import kernels, metrics
from nhstab.store import Store

NEEDS = "needs the example plug-in: pip install -e examples/nhstab-supertwisting"


@pytest.fixture(scope="module")
def ise_x():
    pytest.importorskip("nhstab_supertwisting", reason=NEEDS)
    from nhstab_supertwisting.metrics import ISE_X

    return ISE_X


def test_the_plugin_metric_is_in_every_place_the_names_reach(ise_x, monkeypatch):
    from reports.comparison import group_metrics
    from reports.tables import config_columns, key_metrics, label

    assert metrics.plugin_metrics() == (ise_x,)
    assert nhstab.METRIC_NAMES == (*metrics.BUILTIN_NAMES, "ise_x")
    parts, names = metrics.metric_parts(["ise_x"])
    assert names == ("ise_x",) and parts[-1] and sum(parts) == 2  # its flag and t_end's
    assert "ise_x" in key_metrics() and label("ise_x") == "ISE ‖x‖₂²"
    assert ("ise_x", "median", "ISE ‖x‖₂² median") in group_metrics()
    assert config_columns(pd.DataFrame(columns=["ise_x", "controller"])) == ["controller"]
    # the kernel binds its functions; not selected, its value is NaN
    src = kernels._source("nhstab.controllers.asmc", False)
    assert "import ise_x_sample as _m0_sample" in src
    assert f"out[{metrics.N_METRICS}] = _m0_final(" in src
    other = kernels._source("nhstab.controllers.asmc", False, None, metrics.metric_parts("iae")[0])
    assert "_m0_sample(" not in other and f"out[{metrics.N_METRICS}] = np.nan" in other
    # a kernel compiled before the metric was installed is not the one used now
    from nhstab import ASMC

    with_plugin = kernels.kernel_key(ASMC), kernels.kernel_parts(ASMC)
    monkeypatch.setattr(kernels, "plugin_key", lambda: "")
    kernels.clear_caches()
    try:
        assert kernels.kernel_key(ASMC) != with_plugin[0]
        # the loop binds the plug-in metrics; the law's and the plant's parts do not
        loop, law, plant = kernels.kernel_parts(ASMC)
        assert loop != with_plugin[1][0] and (law, plant) == with_plugin[1][1:]
    finally:
        monkeypatch.undo()
        kernels.clear_caches()


BROKEN = {
    "not_a_metric": ("X = 1.0\n", "is not a nhstab.metrics.Metric"),
    "settling_s": ("from nhstab.metrics import Metric\nX = Metric('settling_s', 'mine')\n",
                   "must be the entry point's, a Python identifier, and not a built-in"),
    "my_mean": ("from nhstab.metrics import Metric\nX = Metric('my_mean', 'mine', group=('mean',))"
                "\n", "group = ('mean',) must be a tuple of 'median', 'max'"),
}


@pytest.mark.parametrize("name", list(BROKEN))
def test_a_broken_metric_plugin_is_one_error_naming_it(tmp_path, name):
    src, words = BROKEN[name]
    write_package(tmp_path, "nhstab_badmetric", {"m": src},
                  f"[nhstab.metrics]\n{name} = nhstab_badmetric.m:X\n")
    code = ("import json\nfrom nhstab import metrics\nfrom nhstab.registry import PluginError\n"
            "try:\n    metrics.plugin_metrics()\n    print(json.dumps(['no error']))\n"
            "except PluginError as exc:\n    print(json.dumps([str(exc)]))")
    (msg,) = probe(tmp_path, code)
    assert f"plug-in {name!r} (nhstab_badmetric.m.X" in msg and words in msg, msg


def test_a_sweep_stores_it_query_reads_it_reports_show_it(ise_x, tmp_path):
    """Every step's sample stored (output_dt = dt): the stored value is the reference's."""
    from runner.cli import run as cli

    root = tmp_path / "res"
    run([*NHSTAB_RUN, "-m", "case=asmc_fl_3", "controller=super_twisting,asmc",
         "fidelity=thesis", "sim.horizon=2", "sim.output_dt=0.001", "sweep.id=ise",
         f"store.root={root}"], tmp_path, timeout=1200)
    out = tmp_path / "q.json"
    assert cli(["query", "SELECT run_id, controller, ise_x FROM runs ORDER BY controller",
                "--store", str(root), "-f", "json", "-o", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["controller"] for r in rows] == ["asmc", "super_twisting"]
    store = Store(root)
    for r in rows:
        traj = store.load_trajectory(r["run_id"])
        X = traj[[f"x{i}" for i in range(1, 7)]].to_numpy()
        ref = ise_x.reference(traj["t"].to_numpy(), X, None, None)
        assert len(traj) == 2001 and r["ise_x"] == pytest.approx(ref, rel=1e-12, abs=0)
    assert rows[0]["ise_x"] != rows[1]["ise_x"]
    for opts, header in (("{}", "ISE ‖x‖₂²"), ('{"sweep_threshold": 1}', "ISE ‖x‖₂² median")):
        page = tmp_path / "r.html"
        assert cli(["report", "--sweep", "ise", "--store", str(root), "--options", opts,
                    "-o", str(page)]) == 0
        html = page.read_text()
        assert f">{header}<" in html, header
        if opts == "{}":  # the per-run summary: each run's value
            for r in rows:
                assert f"{r['ise_x']:.4g}" in html
    assert np.isfinite([r["ise_x"] for r in rows]).all()


def test_the_builtin_metrics_are_those_of_a_kernel_without_it_and_both_loops_agree(
        ise_x, monkeypatch):
    """Bit for bit: the plug-in's slots follow the built-in accumulator, which it never
    touches; the batch-major loop (``run_chunk``) gives the run-by-run loop's values."""
    model = nhstab.Model(nhstab.FreeLink(), "thesis")
    law = nhstab.LinearFeedback(K=((1.0, 2.0, 0, 0, 0, 0), (0, 0, 1.0, 2.0, 0, 0),
                                   (0, 0, 0, 0, 1.0, 2.0)))
    x0 = model.initial_state(np.random.default_rng(1).uniform(-0.5, 0.5, (5, 6)))
    kw = dict(horizon=1.0, dt=1e-3, store_trajectory=False)
    full = nhstab.simulate(model, law, x0, **kw)
    monkeypatch.setattr(kernels, "LOOP", "run_chunk")
    chunk = nhstab.simulate(model, law, x0, **kw)
    monkeypatch.undo()
    assert full.metrics.keys() == chunk.metrics.keys() and "ise_x" in full.metrics
    for name in full.metrics:
        assert np.array_equal(full.metrics[name], chunk.metrics[name], equal_nan=True), name
    monkeypatch.setattr(metrics, "plugin_metrics", lambda: ())
    monkeypatch.setattr(kernels, "plugin_key", lambda: "")
    kernels.clear_caches()
    try:
        bare = nhstab.simulate(model, law, x0, **kw)
    finally:
        monkeypatch.undo()
        kernels.clear_caches()
    assert tuple(bare.metrics) == metrics.BUILTIN_NAMES
    for name in metrics.BUILTIN_NAMES:
        assert np.array_equal(full.metrics[name], bare.metrics[name], equal_nan=True), name
