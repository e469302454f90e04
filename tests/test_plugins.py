"""Plug-in laws (issue 10, step 4): registration by entry point, the allow-list of ``_target_``,
broken declarations, and a plug-in's source in the kernel cache key and the run id.

The plug-in package is written into a temporary directory with a ``.dist-info`` holding its
entry points, which is what an installed distribution is to ``importlib.metadata``; the
directory is put on ``sys.path`` (and ``PYTHONPATH`` for subprocesses).
"""

from __future__ import annotations

import math
import shutil
import sys
from pathlib import Path

import pytest
from plugin_util import on_path, probe, write_package

from nhstab import Controller, kernels, registry
from runner.execute import run_experiments
from runner.schema import ConfigError, resolve_target

PKG = "nhstab_testplug"

ASMC_PLUGIN = '''
"""The built-in asmc law registered as a plug-in (same compiled law, own class and kernel)."""
from dataclasses import dataclass
from typing import ClassVar

from nhstab import ASMC
from nhstab.controllers.asmc import law  # noqa: F401 - the compiled law the kernel binds


@dataclass(frozen=True)
class AsmcPlugin(ASMC):
    name: ClassVar[str] = "asmc_plugin"
'''

BROKEN_GAIN = '''
"""Reads a gain its layout does not declare: fails at import, naming the slot."""
from dataclasses import dataclass
from typing import ClassVar

from numba import njit

from nhstab import Controller
from nhstab.layout import layout

P = layout("BrokenParams", ("k1",))
K9 = P.k9


@dataclass(frozen=True)
class Broken(Controller):
    params: ClassVar = P


@njit
def law(t, tf, x, z, p, u, dz, aux, work):
    u[0] = p[P.k1]
'''

NO_LAW = '''
"""Declares a law class but no compiled law function."""
from dataclasses import dataclass
from typing import ClassVar

from nhstab import Controller
from nhstab.layout import layout


@dataclass(frozen=True)
class NoLaw(Controller):
    params: ClassVar = layout("NoLawParams", ("k1",))
    k1: float = 1.0
'''

ENTRY_POINTS = f"""
[nhstab.controllers]
asmc_plugin = {PKG}.asmc_plugin:AsmcPlugin
broken_gain = {PKG}.broken:Broken
no_law = {PKG}.no_law:NoLaw
"""


def write_plugin(root: Path, version: str = "0.1") -> Path:
    return write_package(root, PKG, {"asmc_plugin": ASMC_PLUGIN, "broken": BROKEN_GAIN,
                                     "no_law": NO_LAW}, ENTRY_POINTS, version)


@pytest.fixture()
def plugin_path(tmp_path):
    yield from on_path(write_plugin(tmp_path / "site"), PKG)


def test_only_nhstab_classes_and_registered_plugins_are_instantiable(plugin_path):
    with pytest.raises(ConfigError, match="not a nhstab controller class nor a registered"):
        resolve_target("controller", "subprocess.Popen", Controller)
    with pytest.raises(ConfigError, match="registered plug-in"):
        resolve_target("controller", "os.system", Controller)
    by_name = resolve_target("controller", "asmc_plugin", Controller)
    by_path = resolve_target("controller", f"{PKG}.asmc_plugin.AsmcPlugin", Controller)
    assert by_name is by_path and by_name.name == "asmc_plugin"


def test_an_unregistered_target_is_not_imported(plugin_path, tmp_path):
    (plugin_path / "evil_module.py").write_text("raise SystemExit('imported!')\n")
    with pytest.raises(ConfigError, match="evil_module.Thing"):
        resolve_target("controller", "evil_module.Thing", Controller)
    assert "evil_module" not in sys.modules


@pytest.mark.parametrize(("target", "words"), [
    ("broken_gain", ["plug-in 'broken_gain'", "nhstab-testplug 0.1", "k9"]),
    ("no_law", ["plug-in 'no_law'", "numba-compiled function law"]),
])
def test_a_broken_plugin_is_one_clear_error_naming_it(plugin_path, target, words):
    with pytest.raises(ConfigError) as info:
        resolve_target("controller", target, Controller)
    msg = str(info.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg


PROBE = f"""
import json, sys
from nhstab import Controller, kernels, registry
from nhstab.store import run_id
cls = registry.resolve("controller", "asmc_plugin")
exp = {{"plant": {{"_target_": "nhstab.FreeLink"}},
       "controller": {{"_target_": "{PKG}.asmc_plugin.AsmcPlugin", "k1": 1}},
       "fidelity": "thesis", "disturbance": {{}}, "ic": {{}}, "sim": {{}}, "metrics": {{}}}}
builtin = dict(exp, controller={{"_target_": "nhstab.ASMC", "k1": 1}})
feats = kernels.features_for(controller=cls(k1=1.3, k2=2, k3=1, k4=1.6, k5=1.5))
print(json.dumps([kernels.kernel_key(cls), run_id(exp), run_id(builtin),
                  kernels.is_compiled(cls, features=feats)]))
"""


def _probe(root: Path) -> list:
    return probe(root, PROBE)


def test_editing_a_plugin_changes_its_kernel_key_and_run_ids_only(plugin_path):
    key0, rid0, builtin0, _ = _probe(plugin_path)
    mod = plugin_path / PKG / "asmc_plugin.py"
    mod.write_text(mod.read_text() + "\n# an edit\n")
    key1, rid1, builtin1, _ = _probe(plugin_path)
    assert key1 != key0 and rid1 != rid0
    assert builtin1 == builtin0  # nhstab's own runs keep their ids
    shutil.rmtree(plugin_path / f"{PKG}-0.1.dist-info")
    write_plugin(plugin_path, version="0.2")
    mod.write_text(mod.read_text() + "\n# an edit\n")  # the source as before the upgrade
    key2, rid2, _, _ = _probe(plugin_path)
    assert key2 != key1 and rid2 != rid1  # a new version alone changes both



def test_a_builtin_laws_kernel_key_reads_no_entry_points(monkeypatch, plugin_path):
    """nhstab's own classes are no plug-in's: their kernel key does not scan the installed
    packages (~50 ms of a single run); a plug-in class is still found. (The plug-in metrics,
    bound into every kernel, are read once per process.)"""
    from nhstab import ASMC, PPR, metrics

    assert registry.plugin_of(registry.resolve("controller", "asmc_plugin")) is not None
    metrics.plugin_key()

    def scan(**kw):
        raise AssertionError("entry points read for a built-in class")

    monkeypatch.setattr(registry.metadata, "entry_points", scan)
    registry.plugins.cache_clear()  # (restored by the next caller: it is read again)
    assert registry.plugin_of(ASMC) is None and registry.plugin_of(PPR) is None
    assert kernels.kernel_key.__wrapped__(ASMC, PPR) == kernels.kernel_key(ASMC, PPR)


CASE = {
    "plant": {"_target_": "nhstab.FreeLink"},
    "controller": {"_target_": "nhstab.ASMC", "k1": 1.3, "k2": 2, "k3": 1, "k4": 1.6,
                   "k5": 1.5},
    "fidelity": "physical",
    "disturbance": {},
    "ic": {"values": [0.3, -0.4, 0.5, -0.2, 0.6, -0.3]},
    "sim": {"horizon": 1.0},
    "metrics": {},
}


@pytest.mark.slow
def test_a_plugin_law_runs_like_the_builtin_and_an_edit_recompiles(plugin_path):
    plug = dict(CASE, controller=dict(CASE["controller"], _target_="asmc_plugin"))
    out = run_experiments([CASE, plug])
    a, b = out.records
    assert a["status"] == b["status"] == "ok", (a["message"], b["message"])
    assert a["run_id"] != b["run_id"]
    for name in ("settling_s", "iae", "energy", "peak_v2", "chattering_tv_v2", "peak_force"):
        assert a[name] == b[name] or (math.isnan(a[name]) and math.isnan(b[name])), name
    cls = registry.resolve("controller", "asmc_plugin")
    # the kernel the run compiled: the law's constants (its switch kind) are part of it
    ctrl = cls(**{k: v for k, v in CASE["controller"].items() if k != "_target_"})
    assert kernels.is_compiled(cls, features=kernels.features_for(controller=ctrl))
    assert _probe(plugin_path)[3] is True  # another process finds it cached
    mod = plugin_path / PKG / "asmc_plugin.py"
    mod.write_text(mod.read_text() + "\n# an edit\n")
    assert _probe(plugin_path)[3] is False  # the edited plug-in's kernel is not cached yet

