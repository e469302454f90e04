"""Plant plug-ins (issue 10, step 3): the chained form itself declared as a plant in a package
of its own, registered under ``nhstab.plants``, bound into the compiled kernel like nhstab's
plants; broken declarations; its source in the kernel cache key and the run id.

The plug-in package is written into a temporary directory with a ``.dist-info`` holding its
entry points (as in tests/test_plugins.py) and put on ``sys.path`` (``PYTHONPATH`` for
subprocesses).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from plugin_util import on_path, probe, write_package

import nhstab
from nhstab import Plant, kernels, registry
from runner.schema import ConfigError, resolve_target

PKG = "nhstab_testplant"

#: the chained form (notes §1) as a plant: q = (x1, x3, x5), dq = (x2, x4, x6), so the chart
#: only reorders (no trigonometry), the forces are the chained inputs and J = identity
CHAINED_PLANT = '''
"""The two-input chained form as a plant plug-in: physical on it is the chained fidelity."""
import math
from dataclasses import dataclass
from typing import ClassVar

from numba import njit

from nhstab import Plant, PlantFunctions
from nhstab.layout import layout

P = layout("ChainedPlantParams", ("unused",))


@njit(cache=True, inline="always")
def chart(p, y):
    return y[0], y[3], y[1], y[4], y[2], y[5]


@njit(cache=True, inline="always")
def chart_inv(p, x):
    return x[0], x[2], x[4], x[1], x[3], x[5]


@njit(cache=True, inline="always")
def input_map(p, y, v1, v2):
    return v1, v2


@njit(cache=True, inline="always")
def dynamics(p, y, f1, f2, d1, d2, d3):
    # x2' = v1 + d1, x4' = v2 + d2, x6' = x3 v1 + d3 with x3 = q2 (notes §1, two inputs)
    return f1 + d1, f2 + d2, y[1] * f1 + d3


@njit(cache=True, inline="always")
def angle(p, x3):
    return math.atan(x3)


@dataclass(frozen=True)
class ChainedPlant(Plant):
    unused: float = 1.0

    name: ClassVar[str] = "chained_plant"
    coord_names: ClassVar[tuple] = ("c1", "c3", "c5", "c2", "c4", "c6")
    force_names: ClassVar[tuple] = ("v1_force", "v2_force")
    angle_index: ClassVar = None
    params: ClassVar = P
    functions: ClassVar = PlantFunctions(chart, chart_inv, input_map, dynamics, angle)
'''

NOT_COMPILED = '''
"""Declares a plant whose dynamics is a plain Python function."""
from dataclasses import dataclass
from typing import ClassVar

from nhstab import Plant, PlantFunctions
from nhstab.layout import layout
from {pkg}.chained import angle, chart, chart_inv, input_map


def dynamics(p, y, f1, f2, d1, d2, d3):
    return f1, f2, 0.0


@dataclass(frozen=True)
class Uncompiled(Plant):
    name: ClassVar[str] = "uncompiled"
    coord_names: ClassVar[tuple] = ("a", "b", "c", "da", "db", "dc")
    force_names: ClassVar[tuple] = ("fa", "fb")
    params: ClassVar = layout("UncompiledParams", ())
    functions: ClassVar = PlantFunctions(chart, chart_inv, input_map, dynamics, angle)
'''.replace("{pkg}", PKG)

NO_LAYOUT = '''
"""Declares a plant without a parameter layout."""
from dataclasses import dataclass
from typing import ClassVar

from nhstab import Plant


@dataclass(frozen=True)
class NoLayout(Plant):
    name: ClassVar[str] = "no_layout"
'''

ENTRY_POINTS = f"""
[nhstab.plants]
chained_plant = {PKG}.chained:ChainedPlant
uncompiled = {PKG}.uncompiled:Uncompiled
no_layout = {PKG}.no_layout:NoLayout
"""


def write_plugin(root: Path, version: str = "0.1") -> Path:
    return write_package(root, PKG, {"chained": CHAINED_PLANT, "uncompiled": NOT_COMPILED,
                                     "no_layout": NO_LAYOUT}, ENTRY_POINTS, version)


@pytest.fixture()
def plugin_path(tmp_path):
    yield from on_path(write_plugin(tmp_path / "site"), PKG)


def test_a_registered_plant_resolves_by_name_and_path_and_nothing_else(plugin_path):
    by_name = resolve_target("plant", "chained_plant", Plant)
    by_path = resolve_target("plant", f"{PKG}.chained.ChainedPlant", Plant)
    assert by_name is by_path and by_name.name == "chained_plant"
    with pytest.raises(ConfigError, match="not a nhstab plant class nor a registered"):
        resolve_target("plant", f"{PKG}.chained.chart", Plant)


@pytest.mark.parametrize(("target", "words"), [
    ("uncompiled", ["plug-in 'uncompiled'", "nhstab-testplant 0.1", "functions.dynamics",
                    "numba-compiled"]),
    ("no_layout", ["plug-in 'no_layout'", "no parameter layout"]),
])
def test_a_broken_plant_is_one_clear_error_naming_it(plugin_path, target, words):
    with pytest.raises(ConfigError) as info:
        resolve_target("plant", target, Plant)
    msg = str(info.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg


def test_the_kernel_binds_the_plants_functions(plugin_path):
    cls = registry.resolve("plant", "chained_plant")
    head = kernels.kernel_parts(nhstab.ASMC, cls)[2].source().partition("# END-OF-HEADER")[0]
    for role in ("chart", "chart_inv", "input_map", "dynamics", "angle"):
        assert f"from {PKG}.chained import {role} as _{role}" in head
    assert "_ANGLE = -1" in head
    assert kernels.kernel_key(nhstab.ASMC, cls) != kernels.kernel_key(nhstab.ASMC)


@pytest.mark.slow
def test_physical_on_the_chained_plant_equals_chained(plugin_path):
    """The plant plug-in's kernel (chart, input map and dynamics bound from its declaration)
    at ``physical`` reproduces the chained fidelity to 1e-12, thesis disturbance included."""
    cls = registry.resolve("plant", "chained_plant")
    plant = cls()
    ctrl = nhstab.ASMC(k1=1.3, k2=2.0, k3=1.0, k4=1.6, k5=1.5)
    ic = np.array([[0.3, -0.4, 0.5, -0.2, 0.6, -0.3], [-0.2, 0.1, -0.3, 0.4, 0.2, 0.1]])
    runs = {}
    for fid in ("chained", "physical"):
        model = nhstab.Model(plant, fid)
        x0 = model.initial_state(ic, "chart")
        runs[fid] = nhstab.simulate(model, ctrl, x0, horizon=2.0, dt=1e-3,
                                    disturbance=nhstab.THESIS_DISTURBANCE)
    ch, ph = runs["chained"], runs["physical"]
    assert ch.status == ph.status == ("ok", "ok")
    for name in ch.channels:
        a = ch.data[:, :, ch.channels.index(name)]
        b = ph.data[:, :, ph.channels.index(name)]
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-12 * max(1.0, np.nanmax(np.abs(a))),
                                   err_msg=name)
    np.testing.assert_allclose(ph.data[:, :, ph.channels.index("v1_force")],
                               ch.data[:, :, ch.channels.index("v1")], rtol=0, atol=1e-12)
    for name in nhstab.METRIC_NAMES:
        if "force" in name:
            continue
        a, b = ch.metrics[name], ph.metrics[name]
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12, equal_nan=True), name
    assert kernels.is_compiled(nhstab.ASMC, cls, features=kernels.features_for(controller=ctrl))


PROBE = f"""
import json
from nhstab import ASMC, kernels, registry
from nhstab.store import run_id
cls = registry.resolve("plant", "chained_plant")
exp = {{"plant": {{"_target_": "{PKG}.chained.ChainedPlant"}},
       "controller": {{"_target_": "nhstab.ASMC", "k1": 1}},
       "fidelity": "physical", "disturbance": {{}}, "ic": {{}}, "sim": {{}}, "metrics": {{}}}}
builtin = dict(exp, plant={{"_target_": "nhstab.FreeLink"}})
print(json.dumps([kernels.kernel_key(ASMC, cls), run_id(exp), run_id(builtin),
                  kernels.kernel_key(ASMC)]))
"""


def _probe(root: Path) -> list:
    return probe(root, PROBE)


def test_editing_a_plant_plugin_changes_its_kernel_key_and_run_ids_only(plugin_path):
    key0, rid0, builtin0, asmc0 = _probe(plugin_path)
    mod = plugin_path / PKG / "chained.py"
    mod.write_text(mod.read_text() + "\n# an edit\n")
    key1, rid1, builtin1, asmc1 = _probe(plugin_path)
    assert key1 != key0 and rid1 != rid0
    assert (builtin1, asmc1) == (builtin0, asmc0)  # nhstab's own plants keep keys and ids
    shutil.rmtree(plugin_path / f"{PKG}-0.1.dist-info")
    write_plugin(plugin_path, version="0.2")
    mod.write_text(mod.read_text() + "\n# an edit\n")  # the source as before the upgrade
    key2, rid2, _, _ = _probe(plugin_path)
    assert key2 != key1 and rid2 != rid1  # a new version alone changes both


def test_the_plugins_page_shows_this_plant():
    page = (Path(__file__).resolve().parents[1] / "docs" / "plugins.md").read_text()
    block = page.partition("<!-- plant-example -->\n```python\n")[2].partition("```")[0]
    assert block.strip() == CHAINED_PLANT.strip()
