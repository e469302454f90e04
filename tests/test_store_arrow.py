"""nhstab.store.arrow.column is pa.array without the pandas import (issue 12): the same
arrays, types and errors, on generated inputs."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nhstab.store.arrow import column

INT64 = st.integers(-(2**63), 2**63 - 1)
AWARE = st.datetimes(min_value=dt.datetime(1900, 1, 1), max_value=dt.datetime(2200, 1, 1),
                     timezones=st.sampled_from([dt.UTC, dt.timezone(dt.timedelta(hours=5))]))
SCALARS = st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True), INT64,
                    st.booleans(), st.text(max_size=6), AWARE,
                    st.integers(2**63, 2**70))  # too large: pyarrow's own error
TYPES = st.sampled_from([None, pa.float64(), pa.int64(), pa.int32(), pa.bool_(), pa.string(),
                         pa.timestamp("us", tz="UTC")])


def _same(values, type):
    try:
        want = pa.array(values, type=type)
    except Exception as exc:  # noqa: BLE001 - whatever pyarrow raises, column raises too
        with pytest.raises(type_of(exc)):
            column(values, type)
        return
    got = column(values, type)
    assert got.type == want.type and got.null_count == want.null_count, (values, type)
    assert _plain(got) == _plain(want), (values, type, got, want)  # equals(): NaN != NaN
    got.validate(full=True)


def _plain(arr):
    if pa.types.is_timestamp(arr.type):  # as instants: year 0 has no Python datetime
        arr = arr.view(pa.int64())
    return ["nan" if isinstance(v, float) and v != v else v for v in arr.to_pylist()]


def type_of(exc):
    return exc.__class__


@settings(max_examples=400, deadline=None)
@given(st.one_of(
    st.lists(SCALARS, max_size=12),  # mixed kinds: mostly handed to pa.array
    st.lists(st.one_of(st.none(), st.floats()), max_size=12),
    st.lists(st.one_of(st.none(), INT64), max_size=12),
    st.lists(st.one_of(st.none(), st.floats(), st.integers(-10, 10)), max_size=12),
    st.lists(st.one_of(st.none(), st.booleans()), max_size=20),
    st.lists(st.one_of(st.none(), st.text()), max_size=12),
    st.lists(st.one_of(st.none(), AWARE), max_size=6),
), TYPES)
def test_lists_convert_as_pa_array_does(values, type):
    _same(values, type)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from([np.float64, np.int64, np.int32, np.bool_, np.float32]),
       st.integers(0, 40), st.booleans(), st.sampled_from([None, pa.float64(), pa.int64()]))
def test_numpy_arrays_convert_as_pa_array_does(dtype, n, strided, type):
    rng = np.random.default_rng(n)
    arr = (rng.standard_normal(2 * n) * 100).astype(dtype)
    if dtype == np.float64 and n:
        arr[0] = np.nan
    _same(arr[::2] if strided else arr[:n], type)


def test_a_mixed_column_keeps_pyarrows_error():
    with pytest.raises(pa.ArrowInvalid):
        column([True, 1.5], pa.bool_())
    with pytest.raises(OverflowError):
        column([1, 2**63], None)
