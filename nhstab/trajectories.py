"""A batch's trajectories as one Arrow table, straight from the simulator's arrays.

:func:`run_chunk` turns the valid rows of every run of a :class:`~nhstab.SimulationResult`
(``data[b, :n_rows[b]]``) into Arrow columns — the kernel writes channel-major, so each
column is the kernel's own block when every run kept all its rows and one contiguous copy
otherwise; no pandas frame per run, no concatenation — and passes the row counts along to the
store's segment writer (:class:`nhstab.store.RunChunk`), so it does not find the run boundaries
again. The table is the long trajectory table of docs/trajectory-schema.md with a leading
``run_id`` column (a dictionary array: each id once, one index per row): exactly the rows and
values of ``result.to_frame(b)`` for each run ``b``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa

from . import buffers
from .controllers.base import Controller
from .kernel import BASE_CHANNELS
from .models import Model
from .simulate import SimulationResult
from .store import RunChunk
from .store.arrow import column

__all__ = ["run_chunk", "output_shape", "trajectory_bytes"]


def run_chunk(result: SimulationResult, run_ids: Sequence[str]) -> RunChunk:
    """The trajectories of every run of ``result`` (run ``b`` named ``run_ids[b]``).

    The kernel writes channel-major (``result.data[:, :, c]`` is contiguous), so when every
    run kept all its rows a channel's column is that block itself, shared with the result,
    not copied; otherwise (a run stopped early) each channel's valid rows are one contiguous
    copy. A result in another layout (e.g. unpickled, C-ordered) gives the same table.
    """
    nb = result.batch_size
    if len(run_ids) != nb:
        raise ValueError(f"run_ids: {len(run_ids)} ids for a batch of {nb}")
    counts = np.asarray(result.n_rows, dtype=np.int64)
    n_out = result.data.shape[1]
    if np.all(counts == n_out):  # every run has every row: the planes as they are
        def rows(plane: np.ndarray) -> np.ndarray:
            return plane.reshape(-1)

        t = buffers.empty((nb, n_out))
        t[:] = result.t
        t = t.reshape(-1)
        index = buffers.empty((nb, n_out), np.int32)
        index[:] = np.arange(nb, dtype=np.int32)[:, None]
        index = index.reshape(-1)
    else:
        keep = (np.arange(n_out)[None, :] < counts[:, None]).reshape(-1)  # the valid rows
        total = int(counts.sum())

        def rows(plane: np.ndarray) -> np.ndarray:
            return np.compress(keep, plane.reshape(-1), out=buffers.empty(total, plane.dtype))

        t = rows(np.broadcast_to(result.t, (nb, n_out)))
        index = np.repeat(np.arange(nb, dtype=np.int32), counts)
    names = column(list(run_ids), pa.string())
    columns = {
        "run_id": pa.DictionaryArray.from_arrays(column(index), names),
        "t": column(t),
    }
    for c, name in enumerate(result.channels):
        columns[name] = column(rows(result.data[:, :, c]))
    return RunChunk(pa.table(columns), tuple(run_ids), tuple(int(n) for n in counts))


def output_shape(model: Model, controller: Controller, *, horizon: float, dt: float,
                 output_dt: float | None) -> tuple[int, int]:
    """``(rows, channels)`` of one run's trajectory array in :func:`nhstab.simulate` (its
    output grid: every ``output_dt`` from 0 and the horizon itself; its channels: the base
    channels, the law's internals and, at physical fidelity, the plant's coordinates and
    forces; docs/trajectory-schema.md)."""
    n_steps = round(horizon / dt)
    every = 1 if output_dt is None else max(1, round(output_dt / dt))
    rows = n_steps // every + 1 + (1 if n_steps % every else 0)
    channels = len(BASE_CHANNELS) + len(controller.internals)
    if model.physical:
        channels += len(model.plant.coord_names) + len(model.plant.force_names)
    return rows, channels


def trajectory_bytes(n_runs: int, rows: int, channels: int) -> int:
    """Bytes a batch's trajectories hold at most on their way to the store: the simulator's
    float64 array (runs x rows x channels) and the one copy :func:`run_chunk` makes of it
    when a run stopped early (none when every run kept its rows), with its time column."""
    return 8 * int(n_runs) * int(rows) * (2 * int(channels) + 1)
