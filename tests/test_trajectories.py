"""nhstab.trajectories: a batch's rows go from the kernel's array to Arrow directly, run
boundaries passed along (issue 12); the runner's memory budget and its split batches."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from runner_util import PLAIN_BS, raw_record_ids

import nhstab
from nhstab.store import Store
from nhstab.trajectories import output_shape, run_chunk
from runner import execute
from runner.execute import memory_budget, run_and_store, run_experiments
from runner.experiment import prepare
from runner.schema import ConfigError


def _batch(fidelity: str):
    prepared = [prepare(dict(PLAIN_BS, fidelity=fidelity, ic={"values": [v, 0.3, 0.2, 0, 0, 0]}))
                for v in (0.5, 0.4, 0.3)]
    p0 = prepared[0]
    res = nhstab.simulate([p.model for p in prepared], [p.controller for p in prepared],
                          np.stack([p.x0 for p in prepared]), **p0.sim_kwargs)
    return prepared, res


def _plain(table: pa.Table) -> pa.Table:
    """``table`` with ``run_id`` as plain strings (a chunk's is a dictionary array)."""
    at = table.schema.get_field_index("run_id")
    return table.set_column(at, "run_id", table.column(at).cast(pa.string()))


def _per_run_frames(res, ids) -> pa.Table:
    frames = []
    for b, rid in enumerate(ids):
        df = res.to_frame(b)
        df.insert(0, "run_id", rid)
        frames.append(df)
    want = pa.Table.from_pandas(pd.concat(frames, ignore_index=True), preserve_index=False)
    return _plain(want.replace_schema_metadata(None))


@pytest.mark.parametrize("fidelity", ["thesis", "physical"])
def test_run_chunk_equals_the_per_run_frames(fidelity):
    prepared, res = _batch(fidelity)
    p0 = prepared[0]
    # as if the second run had stopped early (an event): fewer valid rows than the others
    res = dataclasses.replace(res, n_rows=np.array([11, 4, 11]))
    ids = [p.run_id + str(i) for i, p in enumerate(prepared)]
    chunk = run_chunk(res, ids)
    want = _per_run_frames(res, ids)
    assert chunk.plain().equals(want)
    assert chunk.table.num_rows == 26
    assert chunk.counts == tuple(int(n) for n in res.n_rows)
    assert [b[0] for b in chunk.blocks()] == ids
    assert output_shape(p0.model, p0.controller, horizon=p0.sim_kwargs["horizon"],
                        dt=p0.sim_kwargs["dt"], output_dt=p0.sim_kwargs["output_dt"]) == \
        res.data.shape[1:]


@pytest.mark.parametrize("fidelity", ["thesis", "physical"])
def test_full_runs_become_columns_without_a_copy_in_either_layout(fidelity):
    """The kernel writes channel-major: with every row of every run kept, each stored column
    is the kernel's block itself; a C-ordered (e.g. unpickled) result gives the same table."""
    prepared, res = _batch(fidelity)
    assert all(res.data[:, :, c].flags.c_contiguous for c in range(res.data.shape[2]))
    ids = [p.run_id + str(i) for i, p in enumerate(prepared)]
    chunk = run_chunk(res, ids)
    want = _per_run_frames(res, ids)
    assert chunk.plain().equals(want)
    for name in res.channels:
        assert np.shares_memory(chunk.table.column(name).chunk(0).to_numpy(), res.data), name
    ordered = dataclasses.replace(res, data=np.ascontiguousarray(res.data))
    assert ordered.data.flags.c_contiguous
    assert run_chunk(ordered, ids).table.equals(chunk.table)


def test_output_shape_counts_the_last_partial_interval():
    p = prepare(dict(PLAIN_BS, sim={"horizon": 0.105, "dt": 0.005, "output_dt": 0.01}))
    res = nhstab.simulate([p.model], [p.controller], p.x0[None], **p.sim_kwargs)
    assert output_shape(p.model, p.controller, horizon=0.105, dt=0.005, output_dt=0.01) == \
        res.data.shape[1:]


def test_memory_budget_splits_batches_and_says_so(tmp_path, capsys):
    exps = [dict(PLAIN_BS, ic={"values": [0.1 * i, 0.3, 0.2, 0, 0, 0]}) for i in range(5)]
    whole = run_experiments(exps)
    # 0.1 s at h = 1 ms, rows every 10 ms: 11 rows of ~20 channels, ~3.6 kB a run
    out = run_and_store(tmp_path, exps, memory_budget_mb=8e-3)
    err = capsys.readouterr().err
    assert "5 runs need" in err and "memory budget" in err and "batch(es) of <= 2 runs" in err
    assert {r["batch_size"] for r in out.records} == {2, 1}
    store = Store(tmp_path)
    for rec in whole.records:
        got = store.load_trajectory(rec["run_id"]).drop(columns=["run_id"], errors="ignore")
        want = whole.trajectories[whole.trajectories.run_id == rec["run_id"]]
        pd.testing.assert_frame_equal(got.reset_index(drop=True)[list(want.columns[1:])],
                                      want.drop(columns="run_id").reset_index(drop=True))
    with pytest.raises(ConfigError, match="memory_budget_mb = -1"):
        memory_budget(-1)
    assert 0 < memory_budget() <= 512 * 2**20


def test_a_batch_out_of_memory_is_run_in_halves_each_written_as_it_is_done(tmp_path, capsys,
                                                                           monkeypatch):
    real = execute._simulate
    written = []

    def simulate(batch):
        if len(batch) > 2:
            raise MemoryError("Unable to allocate the trajectories")
        written.append(len(raw_record_ids(tmp_path)) if (tmp_path / "segments").exists()
                       else 0)
        return real(batch)

    monkeypatch.setattr(execute, "_simulate", simulate)
    exps = [dict(PLAIN_BS, ic={"values": [0.1 * i, 0.3, 0.2, 0, 0, 0]}) for i in range(5)]
    out = run_and_store(tmp_path, exps)
    assert set(out.ran.values()) == {"ok"} and len(out.ran) == 5
    assert "ran out of memory: running it in batches of 3" in capsys.readouterr().err
    assert written == [0, 2, 3]  # each part was stored before the next one ran
    assert len(list((tmp_path / "segments").glob("[!.]*"))) == 3


def test_a_chunk_is_stored_as_plain_strings_with_each_row_groups_own_dictionary(tmp_path):
    """run_id reaches Parquet as a dictionary built per row group from the run boundaries
    (no string per row): the file gives back plain strings and the same table, each row
    group's dictionary holds only its runs, and run_id and t keep their statistics."""
    prepared, res = _batch("thesis")
    res = dataclasses.replace(res, n_rows=np.array([11, 4, 11]))
    ids = [p.run_id + str(i) for i, p in enumerate(prepared)]
    chunk = run_chunk(res, ids)
    store = Store(tmp_path, row_group_rows=15)  # runs 0 and 1 share a row group, 2 alone
    seg = store.write_segment([{"run_id": r, "status": "ok"} for r in ids], chunk)
    path = seg / "trajectories.parquet"
    back = pq.read_table(path)
    assert back.schema.field("run_id").type == pa.string()
    assert back.equals(chunk.plain())
    pf = pq.ParquetFile(path)
    assert pf.metadata.num_row_groups == 2
    coded = pq.ParquetFile(path, read_dictionary=["run_id"])
    sizes = [len(coded.read_row_group(i, columns=["run_id"]).column(0).chunk(0).dictionary)
             for i in range(2)]
    assert sizes == [2, 1]
    for i in range(2):
        for c in (0, 1):  # run_id, t
            assert pf.metadata.row_group(i).column(c).statistics.has_min_max
    assert {pf.metadata.row_group(0).column(c).compression for c in range(back.num_columns)
            } == {"LZ4"}  # Parquet's LZ4_RAW: 0.6x zstd's write time (docs/store.md)
    got = store.load_trajectory(ids[1])
    assert got["run_id"].tolist() == [ids[1]] * 4
    pd.testing.assert_frame_equal(got.drop(columns="run_id"), res.to_frame(1))


def test_a_table_with_other_types_keeps_them(tmp_path):
    """A trajectory table with a type Parquet alone does not give back (an int8) is stored
    with its Arrow schema beside it, as before."""
    table = pa.table({"run_id": ["a", "a", "b"], "t": [0.0, 0.1, 0.0],
                      "k": pa.array([1, 2, 3], pa.int8())})
    store = Store(tmp_path)
    seg = store.write_segment([{"run_id": r, "status": "ok"} for r in ("a", "b")], table)
    back = pq.read_table(seg / "trajectories.parquet")
    assert back.schema.field("k").type == pa.int8()
    assert back.equals(table)


def test_run_experiments_gives_the_trajectories_run_ids_as_strings():
    """run_experiments' frame has run_id as strings, not the chunks' dictionary codes (a run
    given twice appears twice: a categorical of it would have had duplicate categories)."""
    out = run_experiments([PLAIN_BS, PLAIN_BS])
    traj = out.trajectories
    assert not isinstance(traj["run_id"].dtype, pd.CategoricalDtype)
    assert traj["run_id"].tolist() == [out.records[0]["run_id"]] * len(traj)
    assert len(traj) % 2 == 0 and traj["t"].iloc[: len(traj) // 2].tolist() == \
        traj["t"].iloc[len(traj) // 2:].tolist()


def _channel_bytes_per_value(segment) -> float:
    """Compressed bytes per stored value of a segment's channels (every float column but t),
    from the Parquet footer's column chunks."""
    md = pq.ParquetFile(segment / "trajectories.parquet").metadata
    size = values = 0
    for g in range(md.num_row_groups):
        rg = md.row_group(g)
        for c in range(rg.num_columns):
            col = rg.column(c)
            if col.path_in_schema not in ("run_id", "t"):
                size += col.total_compressed_size
                values += col.num_values
    return size / values


def test_float32_trajectories_store_at_most_0_6_of_the_bytes_readers_unchanged(tmp_path):
    """sim.trajectory_dtype=float32 (issue 25): the same runs' channels take <= 0.6x the
    compressed bytes per value of float64 on a real segment, written through the segment
    writer (verify still passes: page checksums, footer digest); load_trajectory and the
    trajectories view give the same columns, the values float64's rounded to float32; the
    run ids differ (a float32 trajectory is not a float64 run's) and float64's are as before."""
    def exps(dtype):
        sim = {"horizon": 4.0} if dtype is None else {"horizon": 4.0, "trajectory_dtype": dtype}
        return [dict(PLAIN_BS, sim=sim, ic={"values": [0.05 * i, 0.3, 0.2, 0, 0, 0]})
                for i in range(12)]

    wide = run_and_store(tmp_path / "f64", exps(None))
    narrow = run_and_store(tmp_path / "f32", exps("float32"))
    assert [r["run_id"] for r in run_and_store(tmp_path / "f64b", exps("float64")).records] \
        == [r["run_id"] for r in wide.records]  # float64 spelled out: the default's ids
    ids64 = [r["run_id"] for r in wide.records]
    ids32 = [r["run_id"] for r in narrow.records]
    assert not set(ids64) & set(ids32)
    (seg64,) = (tmp_path / "f64" / "segments").glob("[!.]*")
    (seg32,) = (tmp_path / "f32" / "segments").glob("[!.]*")
    ratio = _channel_bytes_per_value(seg32) / _channel_bytes_per_value(seg64)
    print(f"bytes per value: float32 / float64 = {ratio:.3f}")
    assert ratio <= 0.6, ratio
    s64, s32 = Store(tmp_path / "f64"), Store(tmp_path / "f32")
    assert s32.verify() == []
    a, b = s64.load_trajectory(ids64[3]), s32.load_trajectory(ids32[3])
    assert list(a.columns) == list(b.columns)
    assert b["t"].dtype == np.float64 and b["x1"].dtype == np.float32
    np.testing.assert_array_equal(b["t"], a["t"])
    for name in a.columns[2:]:
        np.testing.assert_array_equal(b[name].to_numpy(), a[name].to_numpy().astype(np.float32))
    view = s32.query("SELECT * FROM trajectories WHERE run_id = ? ORDER BY t", [ids32[3]])
    assert list(view.columns) == list(a.columns)
    np.testing.assert_array_equal(view["x1"].to_numpy(np.float32), b["x1"].to_numpy())
    with pytest.raises(ValueError, match="dtype = 'float16'"):
        run_chunk(_batch("thesis")[1], ["a", "b", "c"], "float16")
