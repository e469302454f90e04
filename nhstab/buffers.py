"""Large arrays a batch writes once: the kernel's trajectory buffer and the columns built
from it, in ordinary (4 KiB) pages.

numpy advises the kernel to back every array of 4 MiB or more with transparent huge pages
(``madvise(MADV_HUGEPAGE)``). Where the kernel's THP ``defrag`` setting is ``madvise`` (the
default of many distributions, and this project's VM), a first touch of such an array makes
the kernel compact memory to find free 2 MiB pages; on a machine whose memory is fragmented
by its page cache that costs seconds: a fresh 290 MiB ``np.full`` took 1.8-2.3 s here,
against 0.1 s in ordinary pages (docs/benchmarks.md, "The trajectory path of a sweep"),
and a batch's
trajectory buffer is always fresh (freed and unmapped after its segment is written).
:func:`empty` maps such arrays anonymously with :mod:`mmap` (public API; the mapping is
released with the last array that uses it), which the advice does not reach; small arrays
come from numpy as usual. The values are the same either way: only where the pages come from
differs.
"""

from __future__ import annotations

import mmap

import numpy as np

__all__ = ["empty", "full", "MIN_BYTES"]

#: arrays from this size on are mapped by :func:`empty` (numpy's huge-page threshold)
MIN_BYTES = 4 << 20


def empty(shape: int | tuple[int, ...], dtype=np.float64) -> np.ndarray:
    """An uninitialized C-ordered array, in ordinary pages when it is large (module doc)."""
    dtype = np.dtype(dtype)
    count = int(np.prod(shape, dtype=np.int64))
    nbytes = count * dtype.itemsize
    if nbytes < MIN_BYTES:
        return np.empty(shape, dtype)
    return np.frombuffer(mmap.mmap(-1, nbytes), dtype=dtype, count=count).reshape(shape)


def full(shape: int | tuple[int, ...], value, dtype=np.float64) -> np.ndarray:
    """:func:`empty` filled with ``value`` (``np.full``)."""
    out = empty(shape, dtype)
    out.fill(value)
    return out
