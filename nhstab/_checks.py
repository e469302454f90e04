"""The checks a law or plant class passes before nhstab compiles it into a kernel.

Shared by :mod:`nhstab.kernels` (which compiles them) and :mod:`nhstab.registry` (which checks
a plug-in's declaration when it is resolved, before anything is compiled), so neither imports
the other's internals.
"""

from __future__ import annotations

import sys
from types import ModuleType

from .plants import Plant, PlantFunctions

__all__ = ["KernelError", "law_module", "check_law", "check_plant"]


class KernelError(ValueError):
    """A law or plant whose compiled functions are missing or do not compile (names it)."""


def law_module(cls: type) -> ModuleType:
    """The imported module of a law (or plant) class."""
    mod = sys.modules.get(cls.__module__)
    if mod is None:  # pragma: no cover - a class always has its module imported
        raise KernelError(f"law {cls.__name__}: module {cls.__module__} is not imported")
    return mod


def check_law(cls: type) -> tuple[str, bool]:
    """(module name, has update) of a law class; a missing compiled function is an error."""
    mod = law_module(cls)
    name = getattr(cls, "name", cls.__name__)
    law = getattr(mod, "law", None)
    if law is None or not hasattr(law, "py_func"):
        raise KernelError(
            f"law {name!r} ({cls.__module__}.{cls.__qualname__}): its module must define a"
            " numba-compiled function law(t, tf, x, z, p, u, dz, aux, work) (@njit)"
        )
    update = getattr(mod, "update", None)
    if getattr(cls, "discrete", False) and (update is None or not hasattr(update, "py_func")):
        raise KernelError(
            f"law {name!r} ({cls.__module__}): declares discrete state but its module defines"
            " no numba-compiled update(t, x, z, p, first)"
        )
    return mod.__name__, bool(getattr(cls, "discrete", False))


def check_plant(cls: type) -> None:
    """A plant class's kernel declaration: layout and five compiled functions, or an error."""
    name = getattr(cls, "name", cls.__name__)
    where = f"plant {name!r} ({cls.__module__}.{cls.__qualname__})"
    if not (isinstance(cls, type) and issubclass(cls, Plant)) or cls is Plant:
        raise KernelError(f"{where}: is not a subclass of nhstab.Plant")
    if getattr(cls.params, "_fields", None) is None:
        raise KernelError(f"{where}: declares no parameter layout"
                          " (params = nhstab.layout.layout(...))")
    fns = cls.functions
    if not isinstance(fns, PlantFunctions):
        raise KernelError(f"{where}: declares no compiled functions"
                          " (functions = nhstab.PlantFunctions(chart, chart_inv, input_map,"
                          " dynamics, angle))")
    for role in PlantFunctions.ROLES:
        fn = getattr(fns, role)
        if not hasattr(fn, "py_func"):
            raise KernelError(f"{where}: functions.{role} = {fn!r} is not a numba-compiled"
                              " function (@njit)")
        if sys.modules.get(fn.py_func.__module__) is None or getattr(
                sys.modules[fn.py_func.__module__], fn.py_func.__name__, None) is not fn:
            raise KernelError(f"{where}: functions.{role} ({fn.py_func.__name__}) must be a"
                              " module-level function of an importable module")
    if len(cls.coord_names) != 6 or len(cls.force_names) != 2:
        raise KernelError(f"{where}: coord_names must name 6 state entries and force_names"
                          f" 2 forces, got {cls.coord_names!r} and {cls.force_names!r}")
    if cls.angle_index not in (0, 1, 2, None) or isinstance(cls.angle_index, bool):
        raise KernelError(f"{where}: angle_index must be 0, 1, 2 or None, got"
                          f" {cls.angle_index!r}")
