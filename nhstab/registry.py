"""Which classes a config may instantiate: nhstab's own laws and plants, and registered plug-ins.

A plug-in law is a :class:`~nhstab.controllers.Controller` subclass in the user's own installed
package, registered under the entry-point group ``nhstab.controllers`` (docs/plugins.md)::

    [project.entry-points."nhstab.controllers"]
    super_twisting = "nhstab_supertwisting:SuperTwisting"

A config names it by its dotted path (``_target_: nhstab_supertwisting.SuperTwisting``) or by
its entry-point name (``_target_: super_twisting``). Nothing else is instantiable: a
``_target_`` that is neither one of nhstab's classes nor a registered plug-in is refused before
any module is imported (a YAML file can never name an arbitrary callable).

A plug-in's declaration is checked when it is first resolved (:func:`check_controller`); a
broken one raises :class:`PluginError` naming the plug-in and the problem. Its name, version
and source hash (:func:`plugin_provenance`) enter the kernel cache key
(:mod:`nhstab.kernels`) and the run id (:func:`code_provenance`).

A plug-in plant is a :class:`~nhstab.plants.Plant` subclass registered under
``nhstab.plants`` the same way; it declares its parameter layout and its compiled chart,
inverse chart, input map, dynamics and angle (:class:`~nhstab.plants.PlantFunctions`), which
the kernel generator binds into the compiled loop as it binds a law (:func:`check_plant`).

A plug-in metric is a :class:`~nhstab.metrics.Metric` registered under ``nhstab.metrics``
(checked by :func:`nhstab.metrics.plugin_metrics`); every installed one is a metric of every
run, and their names, versions and sources enter every kernel's cache key.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
from dataclasses import dataclass
from functools import cache
from importlib import metadata
from pathlib import Path

from . import _checks
from ._checks import KernelError

__all__ = ["GROUPS", "PluginError", "Plugin", "resolve", "plugins", "builtin_targets",
           "check_controller", "check_plant", "plugin_provenance", "plugin_of", "load_plugin",
           "code_provenance"]

#: the entry-point group of each kind of component
GROUPS = {"controller": "nhstab.controllers", "plant": "nhstab.plants",
          "metric": "nhstab.metrics"}


class PluginError(ValueError):
    """A plug-in that cannot be used; the message names it and the problem."""


@dataclass(frozen=True)
class Plugin:
    """One registered plug-in: entry-point name, dotted target, distribution and version."""

    kind: str
    name: str
    target: str
    dist: str
    version: str
    entry_point: metadata.EntryPoint

    @property
    def label(self) -> str:
        return f"plug-in {self.name!r} ({self.target}, {self.dist} {self.version})"


def _bases():
    from .controllers.base import Controller
    from .plants import Plant

    return {"controller": Controller, "plant": Plant}


@cache
def builtin_targets(kind: str) -> dict[str, type]:
    """``nhstab.<Name>`` (and the class's module path, e.g. ``nhstab.plants.PPR``) -> class,
    for every class nhstab exports of that kind."""
    import nhstab

    base = _bases().get(kind)
    if base is None:  # a metric: nhstab's own are declarations, not classes (nhstab.metrics)
        return {}
    out = {}
    for n in nhstab.__all__:  # the public names load on first use (nhstab/__init__.py)
        obj = getattr(nhstab, n)
        if isinstance(obj, type) and issubclass(obj, base) and obj is not base:
            out[f"nhstab.{n}"] = obj
            out[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return out


@cache
def plugins(kind: str) -> dict[str, Plugin]:
    """Registered plug-ins of ``kind``, keyed by entry-point name and by dotted target."""
    out: dict[str, Plugin] = {}
    for ep in metadata.entry_points(group=GROUPS[kind]):
        module, _, attr = ep.value.partition(":")
        target = f"{module}.{attr}" if attr else module
        dist = ep.dist.name if ep.dist is not None else "?"
        version = ep.dist.version if ep.dist is not None else "?"
        p = Plugin(kind, ep.name, target, dist, version, ep)
        out[ep.name] = p
        out[target] = p
    return out


def check_controller(cls: type, label: str) -> None:
    """Check a law's declaration; :class:`PluginError` names ``label`` and the problem."""
    from .controllers.base import Controller

    def bad(problem: str):
        return PluginError(f"{label}: {problem}")

    if not (isinstance(cls, type) and issubclass(cls, Controller)) or cls is Controller:
        raise bad("is not a subclass of nhstab.Controller")
    if getattr(cls.params, "_fields", None) is None:
        raise bad("declares no parameter layout (params = nhstab.layout.layout(...))")
    internals = cls.internals
    if not isinstance(internals, tuple) or not all(isinstance(s, str) for s in internals):
        raise bad(f"internals must be a tuple of names, got {internals!r}")
    surfaces = cls.surfaces
    if len(surfaces) > 3 or any(s not in internals for s in surfaces):
        raise bad(f"surfaces = {surfaces!r}: at most 3, each one of its internals")
    try:
        _checks.check_law(cls)
    except KernelError as exc:
        raise bad(str(exc)) from None


def check_plant(cls: type, label: str) -> None:
    """Check a plant's declaration; :class:`PluginError` names ``label`` and the problem."""
    try:
        _checks.check_plant(cls)
    except KernelError as exc:
        raise PluginError(f"{label}: {exc}") from None


def load_plugin(p: Plugin):
    """What the entry point names, imported; :class:`PluginError` if its import fails."""
    try:
        return p.entry_point.load()
    except AttributeError as exc:  # a gain read but not declared: P.<name> at import
        raise PluginError(f"{p.label}: fails to import: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - any import error of user code: one line
        raise PluginError(f"{p.label}: fails to import: {type(exc).__name__}: {exc}") from None


def _load(p: Plugin) -> type:
    cls = load_plugin(p)
    (check_plant if p.kind == "plant" else check_controller)(cls, p.label)
    return cls


@cache
def _resolve_plugin(kind: str, key: str) -> type:
    return _load(plugins(kind)[key])


def resolve(kind: str, target: str) -> type:
    """The class a config's ``_target_`` names: one of nhstab's, or a registered plug-in.

    Raises
    ------
    KeyError
        ``target`` is neither (nothing is imported).
    PluginError
        A registered plug-in that cannot be used.
    """
    builtin = builtin_targets(kind)
    if target in builtin:
        return builtin[target]
    if target in plugins(kind):
        return _resolve_plugin(kind, target)
    raise KeyError(target)


def plugin_of(cls: type) -> Plugin | None:
    """The plug-in that registered ``cls`` (None for nhstab's own classes, without reading
    the installed packages' entry points: that costs ~50 ms, 3 % of a single run)."""
    if cls.__module__ == "nhstab" or cls.__module__.startswith("nhstab."):
        return None
    for kind in GROUPS:
        for p in plugins(kind).values():
            if p.target == f"{cls.__module__}.{cls.__qualname__}":
                return p
    return None


def _package_files(module_name: str) -> list[Path]:
    top = importlib.import_module(module_name.split(".")[0])
    paths = getattr(top, "__path__", None)
    if paths:
        return sorted(Path(list(paths)[0]).resolve().rglob("*.py"))
    return [Path(inspect.getfile(top)).resolve()]


@cache
def plugin_provenance(kind: str, target: str) -> str:
    """``name version sha256[:16]`` of a plug-in's package sources; "" for nhstab's classes."""
    if target in builtin_targets(kind) or target not in plugins(kind):
        return ""
    p = plugins(kind)[target]
    h = hashlib.sha256()
    module = p.target.rpartition(".")[0]
    for path in _package_files(module):
        h.update(path.name.encode())
        h.update(b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return f"{p.dist} {p.version} {h.hexdigest()[:16]}"


def code_provenance(experiment: dict) -> str:
    """The plug-ins an experiment runs on, as ``name version hash`` (notes: issue 10).

    Part of the run id (:func:`nhstab.store.run_id`) beside :func:`source_hash`: editing a
    plug-in's source, or upgrading it, gives its runs new ids. Empty for nhstab's own laws and
    plants, so their run ids are unchanged.
    """
    out = []
    for kind in ("controller", "plant"):
        section = experiment.get(kind)
        target = section.get("_target_") if isinstance(section, dict) else None
        if isinstance(target, str):
            prov = plugin_provenance(kind, target)
            if prov:
                out.append(f"{kind}={prov}")
    return ";".join(out)
