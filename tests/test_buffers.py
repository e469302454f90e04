"""nhstab.buffers: a batch's large arrays in ordinary pages, out of numpy's huge-page advice
(issue 12: a fresh huge-page array cost seconds to touch on this VM)."""

from __future__ import annotations

import mmap

import numpy as np
import pytest

from nhstab import buffers


def _owner(a: np.ndarray):
    while isinstance(a, np.ndarray) and a.base is not None:
        a = a.base
    return a.obj if isinstance(a, memoryview) else a


@pytest.mark.parametrize("dtype", [np.float64, np.int32])
def test_a_large_array_is_an_anonymous_mapping_equal_to_numpys(dtype):
    shape = (3, 700, 1001)  # 8.4 / 16.8 MB: over numpy's 4 MiB huge-page threshold
    a = buffers.full(shape, 7, dtype)
    assert isinstance(_owner(a), mmap.mmap)
    assert a.shape == shape and a.dtype == dtype and a.flags.c_contiguous and a.flags.writeable
    np.testing.assert_array_equal(a, np.full(shape, 7, dtype))
    a[1, 2, 3] = 5
    assert a[1, 2, 3] == 5 and a.sum() == np.full(shape, 7, dtype).sum() - 2


def test_a_small_array_comes_from_numpy():
    a = buffers.full((2, 3), np.nan)
    assert not isinstance(_owner(a), mmap.mmap)
    assert np.isnan(a).all() and a.shape == (2, 3)
    assert buffers.empty(0).shape == (0,)


def test_simulate_writes_its_trajectories_into_one_such_buffer():
    from runner_util import PLAIN_BS

    import nhstab
    from runner.experiment import prepare

    p = prepare(dict(PLAIN_BS, sim={"horizon": 20.0, "dt": 0.001, "output_dt": 0.001}))
    res = nhstab.simulate([p.model] * 2, [p.controller] * 2, np.stack([p.x0] * 2),
                          **dict(p.sim_kwargs, horizon=20.0, dt=0.001, output_dt=0.001))
    assert res.data.nbytes >= buffers.MIN_BYTES
    assert isinstance(_owner(res.data), mmap.mmap)
