"""Arrow arrays built from their buffers: ``pa.array`` without pyarrow's pandas import.

Every conversion of Python objects or numpy arrays through ``pa.array`` (and ``pa.scalar``)
first asks pyarrow's pandas shim whether the input is a pandas object, and the shim imports
pandas to answer: 0.19 s, an eighth of a single run (docs/benchmarks.md, "Start-up and exit of
a single run"), for a run that never touches a data frame. :func:`column` builds the same array
from its buffers with ``pa.Array.from_buffers`` (public, zero-copy for a contiguous numpy
array) for the kinds the store writes — float64, int64, int32, bool, string and microsecond
timestamps of aware datetimes, with ``None`` as null — and hands anything else (other types,
values of another kind, a mix pyarrow would reject) to ``pa.array`` itself, so that what is
stored and every error message are pyarrow's.
``tests/test_store_arrow.py`` checks ``column(v, t).equals(pa.array(v, t))`` on generated
inputs.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Sequence
from typing import Any

import numpy as np
import pyarrow as pa

__all__ = ["column"]

_NUMPY = {pa.float64(): np.float64, pa.int64(): np.int64, pa.int32(): np.int32}
# the Python kinds (exact types: bool is an int, numpy's scalars are handed on) each type takes
_KINDS = {pa.float64(): (float, int), pa.int64(): (int,), pa.int32(): (int,),
          pa.bool_(): (bool,), pa.string(): (str,)}
_EPOCH = _dt.datetime(1970, 1, 1, tzinfo=_dt.UTC)
_US = _dt.timedelta(microseconds=1)
_UTC = pa.timestamp("us", tz="UTC")
_EXACT = 2**53  # the integers a float64 holds exactly
_INFER = {frozenset({float}): pa.float64(), frozenset({float, int}): pa.float64(),
          frozenset({int}): pa.int64(), frozenset({bool}): pa.bool_(),
          frozenset({str}): pa.string()}


def column(values: Sequence[Any] | np.ndarray, type: pa.DataType | None = None) -> pa.Array:
    """``pa.array(values, type)``, built from buffers where the kind allows (module doc).

    ``values`` is a 1-D numpy array (numeric or bool; NaN stays a value, as in ``pa.array``)
    or a sequence of Python scalars with ``None`` for null; ``type`` None infers it as
    ``pa.array`` does (int and float together are float64).
    """
    if isinstance(values, np.ndarray):
        return _from_numpy(values, type)
    kinds = {v.__class__ for v in values if v is not None}
    if type is None:
        if not kinds:
            return pa.nulls(len(values))
        type = _INFER.get(frozenset(kinds))
        if type is None and kinds == {_dt.datetime} and all(
                v is None or v.tzinfo is _dt.UTC for v in values):
            type = _UTC  # what pa.array infers for aware UTC datetimes
        if type is None:
            return pa.array(values)
    if pa.types.is_timestamp(type) and type.unit == "us" and kinds <= {_dt.datetime} and all(
            v is None or v.tzinfo is not None for v in values):
        us = [None if v is None else (v - _EPOCH) // _US for v in values]
        return column(us, pa.int64()).view(type)  # an aware datetime is its UTC instant
    allowed = _KINDS.get(type)
    if allowed is None or not kinds <= set(allowed) or (
            type == pa.float64() and int in kinds and not all(
                v.__class__ is not int or -_EXACT <= v <= _EXACT for v in values)):
        return pa.array(values, type=type)  # (an int a double does not hold exactly: refused)
    mask = [v is None for v in values]
    nulls = sum(mask)
    validity = (None if not nulls else
                pa.py_buffer(np.packbits(~np.asarray(mask), bitorder="little")))
    if type == pa.string():
        data = [b"" if v is None else v.encode() for v in values]
        offsets = np.zeros(len(data) + 1, dtype=np.int64)
        np.cumsum([len(b) for b in data], out=offsets[1:])
        if offsets[-1] > np.iinfo(np.int32).max:  # beyond a string array's 32-bit offsets
            return pa.array(values, type=type)
        return pa.Array.from_buffers(type, len(data), [validity,
                                     pa.py_buffer(offsets.astype(np.int32)),
                                     pa.py_buffer(b"".join(data))], null_count=nulls)
    fill = False if type == pa.bool_() else 0
    try:
        arr = np.array([fill if v is None else v for v in values],
                       dtype=np.bool_ if type == pa.bool_() else _NUMPY[type])
    except OverflowError:  # pyarrow says which value, in its words
        return pa.array(values, type=type)
    return _buffers(arr, type, validity, nulls)


def _from_numpy(arr: np.ndarray, type: pa.DataType | None) -> pa.Array:
    if arr.ndim != 1:
        return pa.array(arr, type=type)
    if arr.dtype == np.bool_:
        want = pa.bool_()
    else:
        want = next((t for t, d in _NUMPY.items() if arr.dtype == d), None)
    if want is None or (type is not None and type != want):
        return pa.array(arr, type=type)
    return _buffers(np.ascontiguousarray(arr), want, None, 0)


def _buffers(arr: np.ndarray, type: pa.DataType, validity, nulls: int) -> pa.Array:
    data = np.packbits(arr, bitorder="little") if type == pa.bool_() else arr
    return pa.Array.from_buffers(type, len(arr), [validity, pa.py_buffer(data)],
                                 null_count=nulls)
