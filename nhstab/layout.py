"""Named layouts: every float vector the compiled code reads is declared once, by name.

A layout is an instance of a namedtuple type whose fields are the slot names and whose values
are their indices (``P.k1 == 0``). numba freezes a global namedtuple of ints as constants, so a
compiled function reads ``p[P.k1]`` at no cost, and the packing on the Python side is derived
from the same declaration (:func:`pack`): a slot cannot be read without being declared, and a
declaration cannot be packed without a value for every slot.
"""

from __future__ import annotations

from collections import namedtuple
from collections.abc import Iterable, Mapping

import numpy as np

__all__ = ["layout", "pack", "names", "CHAINED", "CHAINED_NAMES"]


def layout(typename: str, slots: Iterable[str]):
    """A layout named ``typename`` with slots ``slots`` in that order (indices 0, 1, ...)."""
    slots = tuple(slots)
    if len(set(slots)) != len(slots):
        dup = sorted({s for s in slots if slots.count(s) > 1})
        raise ValueError(f"layout {typename}: slot(s) declared twice: {', '.join(dup)}")
    cls = namedtuple(typename, slots)
    return cls(*range(len(slots)))


def names(lay) -> tuple[str, ...]:
    """The slot names of a layout, in index order."""
    return tuple(lay._fields)


def pack(lay, values: Mapping[str, float], tail: Iterable[float] = ()) -> np.ndarray:
    """The float vector of ``lay`` from a mapping of every slot name (then ``tail``).

    Raises
    ------
    ValueError
        A slot without a value, or a value for no slot, naming the layout and the slot.
    """
    missing = [s for s in lay._fields if s not in values]
    extra = sorted(set(values) - set(lay._fields))
    if missing or extra:
        what = []
        if missing:
            what.append(f"no value for {', '.join(missing)}")
        if extra:
            what.append(f"undeclared {', '.join(extra)}")
        raise ValueError(f"layout {type(lay).__name__}: {'; '.join(what)}")
    head = [float(values[s]) for s in lay._fields]
    return np.array(head + [float(v) for v in tail], dtype=float)


#: the chained state x1..x6 (technical notes §1), the one declaration of the state's names:
#: nhstab.models, the disturbance terms, the kernel's channels, the linear law's columns and
#: the reports read them from here
CHAINED = layout("ChainedState", ("x1", "x2", "x3", "x4", "x5", "x6"))
CHAINED_NAMES = names(CHAINED)
