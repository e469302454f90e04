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

__all__ = ["run_chunk", "output_shape", "trajectory_bytes", "TRAJECTORY_DTYPES",
           "output_rows", "output_columns", "stored_bytes"]

#: the precisions a trajectory's channels can be stored at (``sim.trajectory_dtype``,
#: docs/trajectory-schema.md) and their bytes per value before compression; ``t`` and
#: ``run_id`` are stored as they are at either (time stays exact to float64)
TRAJECTORY_DTYPES = {"float64": 8, "float32": 4}


def run_chunk(result: SimulationResult, run_ids: Sequence[str],
              dtype: str = "float64") -> RunChunk:
    """The trajectories of every run of ``result`` (run ``b`` named ``run_ids[b]``), its
    channels at ``dtype`` (:data:`TRAJECTORY_DTYPES`; ``t`` stays float64).

    The kernel writes channel-major (``result.data[:, :, c]`` is contiguous), so when every
    run kept all its rows a channel's column is that block itself, shared with the result,
    not copied; otherwise (a run stopped early) each channel's valid rows are one contiguous
    copy. A result in another layout (e.g. unpickled, C-ordered) gives the same table.
    """
    if dtype not in TRAJECTORY_DTYPES:
        raise ValueError(f"dtype = {dtype!r}: one of {', '.join(TRAJECTORY_DTYPES)}")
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
        values = rows(result.data[:, :, c])
        if dtype != "float64":  # rounded to nearest (IEEE 754), one copy per channel
            values = values.astype(dtype)
        columns[name] = column(values)
    return RunChunk(pa.table(columns), tuple(run_ids), tuple(int(n) for n in counts))


def output_shape(model: Model, controller: Controller, *, horizon: float, dt: float,
                 output_dt: float | None) -> tuple[int, int]:
    """``(rows, channels)`` of one run's trajectory array in :func:`nhstab.simulate` (its
    output grid: every ``output_dt`` from 0 and the horizon itself; its channels: the base
    channels, the law's internals and, at physical fidelity, the plant's coordinates and
    forces; docs/trajectory-schema.md)."""
    rows = output_rows(horizon=horizon, dt=dt, output_dt=output_dt)
    return rows, output_columns(type(model.plant), type(controller), model.fidelity) - 1


def output_rows(*, horizon: float, dt: float, output_dt: float | None) -> int:
    """Rows of one run's trajectory (a run that stops early keeps fewer): every
    ``output_dt`` from 0 and the horizon itself."""
    n_steps = round(horizon / dt)
    every = 1 if output_dt is None else max(1, round(output_dt / dt))
    return n_steps // every + 1 + (1 if n_steps % every else 0)


def output_columns(plant_cls: type, controller_cls: type, fidelity: str) -> int:
    """Value columns of a stored trajectory (``t`` and every channel; ``run_id`` aside):
    the base channels, the law's internals and, at physical fidelity, the plant's coordinates
    and forces (docs/trajectory-schema.md)."""
    channels = len(BASE_CHANNELS) + len(controller_cls.internals)
    if fidelity == "physical":
        channels += len(plant_cls.coord_names) + len(plant_cls.force_names)
    return 1 + channels


def stored_bytes(rows: int, columns: int, dtype: str = "float64") -> int:
    """Bytes of one run's trajectory values as the store receives them, before compression:
    ``t`` at float64, the other ``columns - 1`` at ``dtype`` (:data:`TRAJECTORY_DTYPES`)."""
    return int(rows) * (8 + (int(columns) - 1) * TRAJECTORY_DTYPES[dtype])


def trajectory_bytes(n_runs: int, rows: int, channels: int) -> int:
    """Bytes a batch's trajectories hold at most on their way to the store: the simulator's
    float64 array (runs x rows x channels) and the one copy :func:`run_chunk` makes of it
    when a run stopped early (none when every run kept its rows), with its time column."""
    return 8 * int(n_runs) * int(rows) * (2 * int(channels) + 1)
