"""The results store (nhstab.store, docs/store.md): ids, segments, views, dedupe, crash safety,
concurrency, compaction, verify and gc."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import nhstab
from nhstab.store import (
    Store,
    canonical_json,
    experiment_hash,
    integrity,
    run_id,
    to_csv,
    to_json,
)

REPO = Path(__file__).resolve().parents[1]
INF, NAN = math.inf, math.nan


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
def rid(i: int) -> str:
    return f"{i:016x}"


def record(i: int, status: str = "ok", **extra) -> dict:
    r = {"run_id": rid(i), "status": status, "message": f"message {i}", "controller": "asmc",
         "k1": 0.5 + i, "seed": i, "settling_s": 1.0 + i, "settled": True,
         "config": json.dumps({"i": i})}
    r.update(extra)
    return r


def traj(ids, rows: int = 7) -> pd.DataFrame:
    frames = []
    for j, r in enumerate(ids):
        t = np.arange(rows) * 0.1
        frames.append(pd.DataFrame({"run_id": r, "t": t, "x1": np.sin(t + j),
                                    "v2": np.cos(t) * j}))
    return pd.concat(frames, ignore_index=True)


def raw_run_ids(store: Store) -> list[str]:
    """Every record in every visible segment (no dedupe): what was physically written."""
    out = []
    for d in sorted((store.root / "segments").iterdir()):
        if d.name.startswith(".") or not (d / "manifest.json").exists():
            continue
        out += pq.read_table(d / "records.parquet", columns=["run_id"]).column(0).to_pylist()
    return out


def kinds(problems) -> list[str]:
    return sorted(p.kind for p in problems)


def run_child(code: str, *args: str, wait_for: Path | None = None, kill: bool = False,
              timeout: float = 60.0) -> subprocess.Popen:
    """Run ``code`` in a fresh interpreter; optionally wait for a marker file, then SIGKILL."""
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *args], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    if wait_for is not None:
        deadline = time.monotonic() + timeout
        while not wait_for.exists():
            if p.poll() is not None:
                out, err = p.communicate()
                raise AssertionError(f"child exited early ({p.returncode}): {err.decode()}")
            if time.monotonic() > deadline:
                p.kill()
                raise AssertionError("child did not reach the marker in time")
            time.sleep(0.02)
    if kill:
        p.send_signal(signal.SIGKILL)
    p.wait(timeout=timeout)  # reaps the child, so its pid reads as dead
    return p


# --------------------------------------------------------------------------------------------
# run ids
# --------------------------------------------------------------------------------------------
EXPERIMENT = {
    "plant": {"name": "ppr", "m": 1.0, "params": [1, 2.5]},
    "controller": {"name": "asmc", "k1": 1.3, "adaptive": True},
    "fidelity": "thesis",
    "disturbance": {"terms": [{"amp": 0.1, "freq": 2}]},
    "ic": {"mapping": "chart", "seed": 12345678901234567, "values": None},
    "sim": {"horizon": 10, "dt": 0.001, "method": "rk4"},
    "metrics": {"eps_rel": 0.02},
}


def _reorder(obj):
    if isinstance(obj, dict):
        return {k: _reorder(obj[k]) for k in reversed(list(obj))}
    if isinstance(obj, list):
        return [_reorder(v) for v in obj]
    return obj


def _leaves(obj, path=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, path + (i,))
    else:
        yield path, obj


def _set(obj, path, value):
    obj = json.loads(json.dumps(obj))
    node = obj
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return obj


def _changed(value):
    if value is None:
        return 0
    if isinstance(value, bool):
        return not value
    if isinstance(value, str):
        return value + "x"
    return value + 1 if abs(value) < 1e15 else value - 1


def test_run_id_is_stable_under_key_order_and_int_float():
    r = run_id(EXPERIMENT)
    assert len(r) == 16 and int(r, 16) >= 0
    assert run_id(_reorder(EXPERIMENT)) == r
    as_float = _set(EXPERIMENT, ("plant", "params", 0), 1.0)
    as_float = _set(as_float, ("sim", "horizon"), 10.0)
    assert run_id(as_float) == r
    assert run_id(_set(EXPERIMENT, ("plant", "m"), 1)) == r
    as_tuple = _set(EXPERIMENT, ("plant", "params"), [1, 2.5])
    as_tuple["plant"]["params"] = (1, 2.5)
    assert run_id(as_tuple) == r
    assert run_id(_set(EXPERIMENT, ("controller", "k1"), np.float64(1.3))) == r
    assert canonical_json(_set(EXPERIMENT, ("metrics", "eps_rel"), -0.0)) == canonical_json(
        _set(EXPERIMENT, ("metrics", "eps_rel"), 0))


def test_run_id_changes_with_every_value():
    base = run_id(EXPERIMENT)
    seen = {base}
    for path, value in _leaves(EXPERIMENT):
        other = run_id(_set(EXPERIMENT, path, _changed(value)))
        assert other not in seen, f"changing {path} did not change the run id"
        seen.add(other)
    assert run_id(_set(EXPERIMENT, ("controller", "adaptive"), 1)) != run_id(
        _set(EXPERIMENT, ("controller", "adaptive"), True))
    assert run_id(_set(EXPERIMENT, ("sim", "method"), "1")) != run_id(
        _set(EXPERIMENT, ("sim", "method"), 1))
    assert run_id({**EXPERIMENT, "case": "x"}) != base
    inf = run_id(_set(EXPERIMENT, ("sim", "horizon"), INF))
    assert inf != run_id(_set(EXPERIMENT, ("sim", "horizon"), "Infinity"))


def test_run_id_includes_version_and_source_hash(monkeypatch):
    base, ehash = run_id(EXPERIMENT), experiment_hash(EXPERIMENT)
    monkeypatch.setattr(nhstab, "__version__", nhstab.__version__ + ".post1")
    bumped = run_id(EXPERIMENT)
    assert bumped != base
    monkeypatch.setattr(nhstab, "source_hash", lambda: "0" * 16)
    assert run_id(EXPERIMENT) not in (base, bumped)
    assert experiment_hash(EXPERIMENT) == ehash  # the version-independent part


@pytest.mark.parametrize("bad,where", [
    ({"ic": {"seed": np.int64(3)}}, "experiment['ic']['seed']"),
    ({"plant": {"set": {1, 2}}}, "experiment['plant']['set']"),
    ({"plant": {1: 2}}, "experiment['plant']"),
])
def test_run_id_rejects_non_plain_values_naming_the_key(bad, where):
    with pytest.raises(TypeError) as e:
        run_id(bad)
    assert where in str(e.value)
    with pytest.raises(TypeError, match="plain dict"):
        run_id([EXPERIMENT])


# --------------------------------------------------------------------------------------------
# round trip
# --------------------------------------------------------------------------------------------
def test_round_trip_records_and_trajectories(tmp_path):
    store = Store(tmp_path / "s")
    recs = [
        record(0, settling_s=INF, settled=False, note="ünïcode, \"quoted\"", peak=NAN),
        record(1, status="diverged", peak=-INF, note=None),
        record(2, status="left_domain", peak=2.5, note="x"),
        record(3, status="failed", message="singular chart at theta = pi/2",
               traceback="Traceback...\nValueError", peak=NAN, note="y"),
    ]
    tr = traj([rid(0), rid(1), rid(2)])
    tr.loc[3, "x1"] = INF
    tr.loc[9, "x1"] = NAN
    seg = store.write_segment(recs, tr, sweep_id="sw-1")
    assert seg.parent == store.root / "segments" and (seg / "manifest.json").exists()

    runs = store.load_runs()
    assert list(runs["run_id"]) == [rid(i) for i in range(4)]
    assert list(runs["status"]) == ["ok", "diverged", "left_domain", "failed"]
    assert runs.loc[0, "settling_s"] == INF and not runs.loc[0, "settled"]
    assert runs["settled"].dtype == bool and runs["seed"].dtype == np.int64
    assert math.isnan(runs.loc[0, "peak"]) and runs.loc[1, "peak"] == -INF
    assert runs.loc[0, "note"] == "ünïcode, \"quoted\"" and pd.isna(runs.loc[1, "note"])
    assert runs.loc[3, "traceback"].endswith("ValueError")
    assert set(runs["sweep_id"]) == {"sw-1"}
    assert list(runs["has_trajectory"]) == [True, True, True, False]
    assert list(runs["trajectory_rows"]) == [7, 7, 7, 0]
    assert json.loads(runs.loc[2, "config"]) == {"i": 2}
    assert str(runs["recorded_at"].dtype).startswith("datetime64")

    for i in range(3):
        got = store.load_trajectory(rid(i))
        want = tr[tr["run_id"] == rid(i)].reset_index(drop=True)
        pd.testing.assert_frame_equal(got, want, check_dtype=False)
        assert got["x1"].dtype == np.float64
    assert store.load_trajectory(rid(0))["x1"].iloc[3] == INF
    assert math.isnan(store.load_trajectory(rid(1))["x1"].iloc[2])
    counts = store.query("SELECT run_id, count(*) AS n FROM trajectories GROUP BY 1 ORDER BY 1")
    assert list(counts["n"]) == [7, 7, 7]
    sql = "SELECT run_id, count(*) AS n FROM trajectories GROUP BY 1 ORDER BY 1"
    assert store.query(sql, rows=True) == list(counts.itertuples(index=False, name=None))
    with pytest.raises(KeyError, match="status is 'failed'"):
        store.load_trajectory(rid(3))
    with pytest.raises(KeyError, match="not stored"):
        store.load_trajectory(rid(99))
    assert store.load_runs("status = 'ok' AND settling_s = 'inf'::DOUBLE")["run_id"].tolist() == [
        rid(0)]
    few = store.load_runs(run_ids=[rid(1), rid(0), "0" * 16], columns=["run_id", "status"],
                          column_pattern="^settl")
    full = store.load_runs(run_ids=[rid(0), rid(1)])
    assert list(few.columns) == ["run_id", "status"] + [c for c in full.columns
                                                        if c.startswith("settl")]
    pd.testing.assert_frame_equal(few, full[list(few.columns)])
    assert store.verify(deep=True) == []


def test_metrics_only_and_columns_differing_between_segments(tmp_path):
    store = Store(tmp_path / "s")
    store.write_segment([record(0, only_a=1.5)], None)
    store.write_segment([record(1, only_b="b")], traj([rid(1)]))
    runs = store.load_runs()
    assert runs.loc[0, "only_a"] == 1.5 and pd.isna(runs.loc[1, "only_a"])
    assert runs.loc[1, "only_b"] == "b" and pd.isna(runs.loc[0, "only_b"])
    with pytest.raises(KeyError, match="metrics only"):
        store.load_trajectory(rid(0))
    assert len(store.load_trajectory(rid(1))) == 7


def test_streamed_chunks_and_small_row_groups_find_each_run(tmp_path):
    store = Store(tmp_path / "s", row_group_rows=10)
    ids = [rid(i) for i in range(12)]
    with store.open_segment(sweep_id="big") as w:
        w.add([record(i) for i in range(12)])
        w.add(None, traj(ids[:5], rows=4))
        chunk = traj(ids[5:], rows=3).sort_values("t", kind="stable")  # runs interleaved
        w.add(None, pa.Table.from_pandas(chunk, preserve_index=False))
    man = json.loads(next((store.root / "segments").glob("*/manifest.json")).read_text())
    assert max(man["trajectory_index"]["row_group"]) >= 4  # several row groups were written
    for j, r in enumerate(ids):
        got = store.load_trajectory(r)
        assert set(got["run_id"]) == {r} and len(got) == (4 if j < 5 else 3)
        assert list(got["t"]) == sorted(got["t"])  # a run's rows keep their order
    assert store.verify(deep=True) == []


def test_real_simulation_round_trip(tmp_path):
    model = nhstab.Model(nhstab.PPR(), "thesis")
    ctrl = nhstab.Backstepping.from_config(dict(k1=1, k2=2.1, k3=2, k4=2.7, k5=1.2, k6=1,
                                                k7=1.2))
    ics = [[math.pi, 1.8, -1.2, 1, 0.5, -0.5], [0.0, 1.0, -0.6, -1.0, 0.1, 0.0]]
    x0 = np.stack([model.initial_state(ic, "chart") for ic in ics])
    res = nhstab.simulate(model, ctrl, x0, horizon=1.0, dt=0.01, output_dt=0.05)
    ids = [run_id({**EXPERIMENT, "ic": {"values": ic}}) for ic in ics]
    recs = []
    for b, r in enumerate(ids):
        rec = {"run_id": r, "status": res.status[b], "message": res.message[b]}
        rec.update({k: v[b].item() for k, v in res.metrics.items()})
        rec["settled"] = bool(rec["settled"])
        recs.append(rec)
    frame = res.to_frame()
    frame.insert(0, "run_id", [ids[b] for b in frame.pop("run")])
    Store(tmp_path / "s").write_segment(recs, frame)
    store = Store(tmp_path / "s")
    runs = store.load_runs().set_index("run_id")
    for b, r in enumerate(ids):
        for k, v in res.metrics.items():
            got = runs.loc[r, k]
            assert got == v[b] or (math.isnan(v[b]) and math.isnan(got)), k
        want = res.to_frame(b)
        got = store.load_trajectory(r).drop(columns="run_id")
        pd.testing.assert_frame_equal(got, want)


def test_write_errors_name_the_offending_value(tmp_path):
    store = Store(tmp_path / "s")
    with pytest.raises(ValueError, match=r"status = 'done'"):
        store.write_segment([record(0, status="done")])
    with pytest.raises(ValueError, match=rid(0) + ".*twice"):
        store.write_segment([record(0), record(0)])
    with pytest.raises(ValueError, match=r"column 'gains' = \{"):
        store.write_segment([record(0, gains={"k1": 1})])
    with pytest.raises(ValueError, match=r"'segment' is set by the store"):
        store.write_segment([record(0, segment="x")])
    with pytest.raises(ValueError, match=r"column 'k1' mixes"):
        store.write_segment([record(0), record(1, k1="high")])
    with pytest.raises(ValueError, match=r"\['run_id'\] = '\.\./x'"):
        store.write_segment([record(0, run_id="../x")])
    with pytest.raises(ValueError, match=rid(5) + ".*no record"):
        store.write_segment([record(0)], traj([rid(0), rid(5)]))
    with pytest.raises(ValueError, match=r"no rows: \['" + rid(1)):
        store.write_segment([record(0), record(1)], traj([rid(0)]))
    assert store.load_runs().empty
    assert list((store.root / "segments").iterdir()) == []  # aborted writes left nothing


# --------------------------------------------------------------------------------------------
# visibility and crashes
# --------------------------------------------------------------------------------------------
def test_readers_ignore_segments_without_manifest(tmp_path):
    store = Store(tmp_path / "s")
    store.write_segment([record(0)], traj([rid(0)]))
    store.write_segment([record(1)])
    half = store.write_segment([record(2)], traj([rid(2)]))
    (half / "manifest.json").unlink()  # a visible directory without manifest
    done = store.write_segment([record(3)])  # a complete segment that was never renamed:
    os.rename(done, done.with_name(".tmp_otherhost_1_abcd_" + done.name))
    assert store.load_runs()["run_id"].tolist() == [rid(0), rid(1)]
    assert store.stored_status([rid(0), rid(1)]) == {rid(0): "ok", rid(1): "ok"}
    problems = store.verify()
    assert kinds(problems) == ["no_manifest"] and problems[0].path.endswith(half.name)
    store.compact()
    assert store.load_runs()["run_id"].tolist() == [rid(0), rid(1)]
    assert half.exists() and store.gc()["left_alone"]  # not ours to delete


CHILD_WRITE = """
    import sys, time, pathlib
    import numpy as np, pandas as pd
    from nhstab.store import Store
    root, marker = sys.argv[1], pathlib.Path(sys.argv[2])
    store = Store(root)
    ids = [f"{i:016x}" for i in range(100, 400)]
    w = store.open_segment(sweep_id="killed")
    w.add([{"run_id": r, "status": "ok", "settling_s": 1.0} for r in ids])
    n = 2000
    w.add(None, pd.DataFrame({"run_id": np.repeat(ids[:150], n), "t": np.tile(np.arange(n), 150),
                              "x": np.random.default_rng(0).random(150 * n)}))
    marker.touch()
    time.sleep(120)
"""


def _store_with_a_writer_killed_mid_write(tmp_path) -> tuple[Store, pd.DataFrame]:
    """A store holding one run, and a writer SIGKILLed in the middle of its segment; returns
    the store and its runs before the killed write."""
    store = Store(tmp_path / "s")
    store.write_segment([record(0)], traj([rid(0)]))
    before = store.load_runs()
    marker = tmp_path / "reached"
    p = run_child(CHILD_WRITE, str(store.root), str(marker), wait_for=marker, kill=True)
    assert p.returncode == -signal.SIGKILL
    return store, before


def test_sigkill_mid_write_leaves_only_an_ignorable_temp_dir(tmp_path):
    store, before = _store_with_a_writer_killed_mid_write(tmp_path)
    tmp_dirs = [d for d in (store.root / "segments").iterdir() if d.name.startswith(".tmp_")]
    assert len(tmp_dirs) == 1 and any(tmp_dirs[0].iterdir())  # a partial write was on disk
    pd.testing.assert_frame_equal(store.load_runs(), before)
    assert store.stored_status([rid(100)]) == {}
    problems = store.verify()
    assert kinds(problems) == ["temp_leftover"] and tmp_dirs[0].name in problems[0].path
    summary = store.gc()
    assert summary["temp_removed"] == 1 and not tmp_dirs[0].exists()
    assert store.verify() == []
    pd.testing.assert_frame_equal(store.load_runs(), before)


def test_remove_leftovers_keeps_live_writers_and_published_segments(tmp_path):
    store, before = _store_with_a_writer_killed_mid_write(tmp_path)
    live = store.open_segment(sweep_id="live")  # this process's own unpublished segment
    live.add([record(1)])
    tmp = sorted(d.name for d in (store.root / "segments").iterdir()
                 if d.name.startswith(".tmp_"))
    assert len(tmp) == 2
    assert store.remove_leftovers() == 1
    left = [d.name for d in (store.root / "segments").iterdir() if d.name.startswith(".tmp_")]
    assert len(left) == 1 and f"_{os.getpid()}_" in left[0]
    live.commit()
    assert store.verify() == []
    assert sorted(store.load_runs().run_id) == sorted([*before.run_id, rid(1)])



def test_an_interrupted_command_removes_its_own_unpublished_segment(tmp_path, capsys):
    """Ctrl-C inside a segment write (the open segment is never committed nor aborted):
    ``report_interrupt`` removes this process's own temporary entries, which no other check
    could (its pid is alive, so they are never stale to it), and the store verifies clean in
    the next process too (CI failure: a ``temp_leftover`` after ``nhstab reproduce`` +
    Ctrl-C)."""
    from nhstab.store import _fs
    from runner.interrupts import report_interrupt

    store = Store(tmp_path / "res")
    store.write_segment([record(0)], None)
    cut = store.open_segment(sweep_id="cut")
    cut.add([record(1)])
    assert store.remove_leftovers() == 0  # alive and ours: a plain pass keeps it
    assert report_interrupt("nhstab", store, [rid(0), rid(1)]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "interrupted: 1 of 2 run(s)" in err[0], err
    assert not [d for d in (store.root / "segments").iterdir()
                if d.name.startswith(_fs.TMP_PREFIX)]
    assert store.verify() == [] and list(store.load_runs().run_id) == [rid(0)]

CHILD_KILL_AT = """
    import os, signal, sys
    from nhstab.store import Store, compaction, segments
    root, where = sys.argv[1], sys.argv[2]
    def die(*a, **k):
        os.kill(os.getpid(), signal.SIGKILL)
    store = Store(root)
    if where == "publish_dir":
        segments.SegmentWriter._publish_dir = die
        store.write_segment([{"run_id": "00000000000000aa", "status": "ok"}])
    else:
        compaction.publish_index = die
        store.compact()
"""


def test_sigkill_between_manifest_and_rename_is_invisible(tmp_path):
    store = Store(tmp_path / "s")
    store.write_segment([record(0)])
    p = run_child(CHILD_KILL_AT, str(store.root), "publish_dir")
    assert p.returncode == -signal.SIGKILL, p.stderr.read().decode()
    tmp_dirs = [d for d in (store.root / "segments").iterdir() if d.name.startswith(".tmp_")]
    assert len(tmp_dirs) == 1 and (tmp_dirs[0] / "manifest.json").exists()
    assert store.load_runs()["run_id"].tolist() == [rid(0)]
    assert kinds(store.verify()) == ["temp_leftover"]
    store.gc()
    assert store.verify() == [] and store.load_runs()["run_id"].tolist() == [rid(0)]


def test_sigkill_mid_compaction_loses_nothing(tmp_path):
    store = Store(tmp_path / "s")
    store.write_segment([record(0)], traj([rid(0)]))
    store.compact()
    store.write_segment([record(1), record(0, status="failed")])
    before = store.load_runs()
    p = run_child(CHILD_KILL_AT, str(store.root), "compact")
    assert p.returncode == -signal.SIGKILL, p.stderr.read().decode()
    pd.testing.assert_frame_equal(store.load_runs(), before)
    # the dead compactor's lock and its unpublished records file
    assert kinds(store.verify()) == ["stale_claim", "temp_leftover"]
    summary = store.gc()
    assert summary["claims_removed"] == 1 and summary["temp_removed"] == 1
    assert summary["compaction"]["changed"]
    assert store.verify() == []
    pd.testing.assert_frame_equal(store.load_runs(), before)
    assert store.compact()["changed"] is False
    pd.testing.assert_frame_equal(store.load_runs(), before)


def test_verify_detects_corrupt_and_truncated_files(tmp_path):
    store = Store(tmp_path / "s")
    a = store.write_segment([record(0), record(1)], traj([rid(0), rid(1)], rows=500))
    b = store.write_segment([record(2)], traj([rid(2)]))
    c = store.write_segment([record(3)])
    assert store.verify() == []
    # flip bytes in the middle of the trajectory data
    path = a / "trajectories.parquet"
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid: mid + 8] = bytes(x ^ 0xFF for x in data[mid: mid + 8])
    path.write_bytes(bytes(data))
    # truncate a records file
    rec = b / "records.parquet"
    rec.write_bytes(rec.read_bytes()[:-20])
    # garbage whose size and checksum the manifest agrees with: only decoding can tell
    junk = c / "records.parquet"
    junk.write_bytes(b"PAR1" + b"\0" * 100 + b"PAR1")
    man = json.loads((c / "manifest.json").read_text())
    from nhstab.store._fs import file_digest

    size, digest = file_digest(junk)
    man["files"]["records.parquet"].update(size=size, sha256=digest, footer_sha256=None)
    (c / "manifest.json").write_bytes(integrity.seal(man))  # a manifest that agrees
    problems = {p.kind: p for p in store.verify()}
    assert set(problems) == {"checksum_mismatch", "size_mismatch", "unreadable_parquet"}
    assert problems["checksum_mismatch"].path.endswith(f"{a.name}/trajectories.parquet")
    assert set(problems["checksum_mismatch"].run_ids) == {rid(0), rid(1)}
    assert problems["size_mismatch"].path.endswith(f"{b.name}/records.parquet")
    assert problems["unreadable_parquet"].path.endswith(f"{c.name}/records.parquet")


def test_verify_detects_records_missing_their_trajectories(tmp_path):
    store = Store(tmp_path / "s")
    seg = store.write_segment([record(0), record(1), record(2, status="failed")],
                              traj([rid(0), rid(1)]))
    man = json.loads((seg / "manifest.json").read_text())
    tix = man["trajectory_index"]
    for k in tix:
        tix[k] = tix[k][:1]  # the index lost run 1
    (seg / "manifest.json").write_bytes(integrity.seal(man))  # sealed: only verify can tell
    problems = store.verify()
    assert kinds(problems) == ["missing_trajectory"] and problems[0].run_ids == (rid(1),)


# --------------------------------------------------------------------------------------------
# dedupe and resume
# --------------------------------------------------------------------------------------------
def test_latest_record_wins_failed_is_retried_final_is_skipped(tmp_path):
    store = Store(tmp_path / "s")
    store.write_segment([record(0, status="failed", message="boom"), record(1)],
                        traj([rid(1)]))
    assert store.stored_status([rid(0), rid(1), rid(2)]) == {rid(0): "failed", rid(1): "ok"}
    with store.claim([rid(0), rid(1), rid(2)]) as mine:
        assert list(mine) == [rid(0), rid(2)] and mine.stored == {rid(1): "ok"}
        store.write_segment([record(0, k1=99.0), record(2, status="left_domain")],
                            traj([rid(0), rid(2)], rows=3))
    runs = store.load_runs()
    assert runs["run_id"].tolist() == [rid(0), rid(1), rid(2)]
    assert runs["status"].tolist() == ["ok", "ok", "left_domain"]
    assert runs.loc[0, "k1"] == 99.0 and runs.loc[0, "message"] == "message 0"
    assert len(store.load_trajectory(rid(0))) == 3
    with store.claim([rid(0), rid(1), rid(2)]) as mine:
        assert list(mine) == []
    # a forced re-run (the caller's business) still leaves one row per run: the latest
    with store.claim([rid(1)], skip_stored=False) as mine:
        assert list(mine) == [rid(1)]
        store.write_segment([record(1, status="diverged")], traj([rid(1)], rows=2))
    runs = store.load_runs()
    assert len(runs) == 3 and runs.set_index("run_id").loc[rid(1), "status"] == "diverged"
    assert len(store.load_trajectory(rid(1))) == 2
    counts = store.query("SELECT run_id, count(*) AS n FROM trajectories GROUP BY 1 ORDER BY 1")
    assert counts["n"].tolist() == [3, 2, 3]  # superseded rows are not in the view
    assert sorted(raw_run_ids(store)) == sorted([rid(0), rid(0), rid(1), rid(1), rid(2)])


def test_gc_removes_superseded_records_and_keeps_the_view(tmp_path):
    store = Store(tmp_path / "s")
    store.write_segment([record(0, status="failed"), record(1)], traj([rid(1)]))
    store.write_segment([record(2, status="failed")])
    store.compact()
    store.write_segment([record(0), record(2)], traj([rid(0), rid(2)]))
    before = store.load_runs().drop(columns="segment")
    traj_before = store.query("SELECT * FROM trajectories ORDER BY run_id, t")
    summary = store.gc()
    _views(store)  # stored_status agrees with the view after the rewrite too
    assert summary["records_removed"] == 2
    assert summary["segments_removed"] == 1 and summary["segments_rewritten"] == 1
    assert sorted(raw_run_ids(store)) == [rid(0), rid(1), rid(2)]
    pd.testing.assert_frame_equal(store.load_runs().drop(columns="segment"), before)
    pd.testing.assert_frame_equal(store.query("SELECT * FROM trajectories ORDER BY run_id, t"),
                                  traj_before)
    assert len(store.load_trajectory(rid(1))) == 7
    assert store.verify(deep=True) == []
    assert store.gc()["records_removed"] == 0


# --------------------------------------------------------------------------------------------
# claims and concurrent writers
# --------------------------------------------------------------------------------------------
CHILD_SWEEP = """
    import sys, time
    from nhstab.store import Store
    from pathlib import Path
    root, spec, name, barrier = sys.argv[1], sys.argv[2], sys.argv[3], Path(sys.argv[4])
    ids = [f"{i:016x}" for part in spec.split(",")
           for i in range(*map(int, part.split(":")))]
    store = Store(root)
    # both writers begin together, on the same runs: a barrier, not a clock time (under load
    # one child's imports outlasted a fixed start delay and the other took every run)
    (barrier / name).touch()
    deadline = time.time() + 60
    while len(list(barrier.iterdir())) < 2 and time.time() < deadline:
        time.sleep(0.001)
    ran = []
    for b in range(0, len(ids), 5):
        with store.claim(ids[b:b + 5]) as mine:
            if mine:
                time.sleep(0.03)  # "simulate": the window in which the other writer arrives
                store.write_segment([{"run_id": r, "status": "ok", "writer": name}
                                     for r in mine], sweep_id=name)
                ran += list(mine)
    store.write_sweep_manifest(name, sorted(ids), {"ran": len(ran)})
    store.compact()
    print(len(ran))
"""


def test_two_concurrent_writers_store_each_run_once(tmp_path):
    store = Store(tmp_path / "s")
    store.write_segment([record(i) for i in range(40, 45)])  # some runs stored already
    barrier = tmp_path / "barrier"
    barrier.mkdir()
    start = str(barrier)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    # both walk the overlap 30..79 first, in the same order, then their own runs
    sweeps = (("30:80,0:30", "sweep-a"), ("30:80,80:110", "sweep-b"))
    procs = [subprocess.Popen([sys.executable, "-c", textwrap.dedent(CHILD_SWEEP),
                               str(store.root), spec, name, start], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for spec, name in sweeps]
    outs = [p.communicate(timeout=120) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err.decode()
    ran = [int(out) for out, _ in outs]
    raw = raw_run_ids(store)
    assert len(raw) == len(set(raw)) == 110  # every run exactly once
    assert sum(ran) == 105  # 110 runs, 5 of them stored before
    runs = store.load_runs()
    assert runs["run_id"].tolist() == [rid(i) for i in range(110)]
    overlap = runs[(runs["run_id"] >= rid(30)) & (runs["run_id"] < rid(80))]
    by = overlap["writer"].value_counts()
    assert by.get("sweep-a", 0) > 0 and by.get("sweep-b", 0) > 0  # they really competed
    assert store.sweep_run_ids("sweep-a") == [rid(i) for i in range(80)]
    assert store.sweep_run_ids("sweep-b") == [rid(i) for i in range(30, 110)]
    assert sorted(store.sweeps()["sweep_id"]) == ["sweep-a", "sweep-b"]
    assert list((store.root / "claims").iterdir()) == []  # all released
    assert store.verify() == []


def test_claims_of_dead_processes_are_taken_over_live_ones_are_not(tmp_path):
    store = Store(tmp_path / "s", stale_after=3600)
    cdir = store.root / "claims"
    dead = run_child("pass")  # a pid that existed and has exited
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        store.write_segment([record(9)])
        host = __import__("nhstab.store._fs", fromlist=["hostname"]).hostname()
        for i, pid in ((0, dead.pid), (1, sleeper.pid)):
            (cdir / f"{rid(i)}.claim").write_text(json.dumps(
                {"host": host, "pid": pid, "time": time.time(), "token": f"t{i}"}))
        (cdir / f"{rid(2)}.claim").write_text(json.dumps(
            {"host": "another-node", "pid": 1, "time": 0, "token": "t2"}))
        old = time.time() - 7200
        os.utime(cdir / f"{rid(2)}.claim", (old, old))  # untouched for 2 h > stale_after
        (cdir / f"{rid(3)}.claim").write_text(json.dumps(
            {"host": "another-node", "pid": 1, "time": time.time(), "token": "t3"}))
        assert sorted(p.path.split("/")[-1] for p in store.verify()) == [
            f"{rid(0)}.claim", f"{rid(2)}.claim"]
        with store.claim([rid(i) for i in range(4)]) as mine:
            assert list(mine) == [rid(0), rid(2)] and mine.busy == [rid(1), rid(3)]
            body = json.loads((cdir / f"{rid(0)}.claim").read_text())
            assert body["pid"] == os.getpid()
            with store.claim([rid(0), rid(2)]) as again:  # held by us in another claim
                assert list(again) == [] and again.busy == [rid(0), rid(2)]
        assert not (cdir / f"{rid(0)}.claim").exists()
        assert (cdir / f"{rid(1)}.claim").exists()  # another process's claim is left alone
    finally:
        sleeper.kill()
        sleeper.wait()
    assert store.gc()["claims_removed"] == 1  # the sleeper is dead now; rid(3) is fresh
    assert [p.name for p in cdir.iterdir()] == [f"{rid(3)}.claim"]


CHILD_KILLED_CLAIMING = """
    import os, signal, sys
    from nhstab.store import Store, _fs
    root, where = sys.argv[1], sys.argv[2]
    real_link, real_open = os.link, open
    def die(*a, **k):
        os.kill(os.getpid(), signal.SIGKILL)
    def link_then_die(src, dst, *a, **k):
        real_link(src, dst, *a, **k)
        if "claims" in str(dst):
            die()
    def open_then_die(path, mode="r", *a, **k):
        if "claims" in str(path) and "w" in mode:
            real_open(path, mode, *a, **k).close()  # the file exists, nothing written yet
            die()
        return real_open(path, mode, *a, **k)
    if where == "after_link":
        os.link = link_then_die
    else:
        import builtins
        builtins.open = open_then_die
    with Store(root).claim(["00000000000000aa"]):
        pass
"""


@pytest.mark.parametrize("where", ["before_write", "after_link"])
def test_a_claimer_killed_mid_claim_never_blocks_the_run(tmp_path, where):
    store = Store(tmp_path / "s", stale_after=3600)
    p = run_child(CHILD_KILLED_CLAIMING, str(store.root), where)
    assert p.returncode == -signal.SIGKILL, p.stderr.read().decode()
    visible = [c.name for c in (store.root / "claims").iterdir() if not c.name.startswith(".")]
    # never a claim without its owner's record: either none, or a complete one of a dead pid
    assert visible == ([] if where == "before_write" else ["00000000000000aa.claim"])
    for name in visible:
        assert json.loads((store.root / "claims" / name).read_text())["pid"] == p.pid
    with store.claim(["00000000000000aa"]) as mine:  # not busy: its claimer is dead
        assert list(mine) == ["00000000000000aa"] and mine.busy == []
    assert kinds(store.verify()) == ["temp_leftover"]  # the dead claimer's temporary file
    assert store.remove_leftovers() == 1 and store.verify() == []


# --------------------------------------------------------------------------------------------
# compaction
# --------------------------------------------------------------------------------------------
def _views(store: Store):
    runs = store.query("SELECT run_id, status FROM runs")
    asked = list(runs["run_id"]) + [rid(999)]  # plus one never stored
    want = dict(zip(runs["run_id"], runs["status"], strict=True))
    assert store.stored_status(asked) == want  # a scan of the compacted file
    few = asked[:3] + asked[-4:]  # up to 8 ids: looked up by row-group statistics
    assert store.stored_status(few) == {r: want[r] for r in few if r in want}
    return (store.query("SELECT * FROM runs ORDER BY run_id"),
            store.query("SELECT * FROM trajectories ORDER BY run_id, t"),
            store.query("SELECT status, count(*) AS n, sum(k1) AS k FROM runs GROUP BY 1 "
                        "ORDER BY 1"))


def _assert_views_equal(a, b):
    for x, y in zip(a, b, strict=True):
        pd.testing.assert_frame_equal(x, y)


def test_compaction_keeps_results_identical_and_is_idempotent(tmp_path):
    store = Store(tmp_path / "s")
    for j in range(6):
        ids = list(range(4 * j, 4 * j + 6))  # overlapping: later records supersede
        status = "failed" if j % 3 == 0 else "ok"
        store.write_segment([record(i, status=status, k1=float(j), **{f"col{j}": j})
                             for i in ids], traj([rid(i) for i in ids]) if j % 2 else None)
    before = _views(store)
    assert len(before[0]) == 26
    first = store.compact()
    assert first["changed"] and first["runs"] == 26
    _assert_views_equal(_views(store), before)
    again = store.compact()
    assert again["changed"] is False and again["generation"] == first["generation"]
    _assert_views_equal(_views(store), before)
    assert {r: store.load_trajectory(rid(r)).shape for r in (5, 13)} == {
        r: (7, 4) for r in (5, 13)}

    store.write_segment([record(3, status="diverged", k1=-1.0), record(40)], traj(
        [rid(3), rid(40)], rows=2))
    mixed = _views(store)
    assert mixed[0].set_index("run_id").loc[rid(3), "status"] == "diverged"
    third = store.compact()
    assert third["changed"] and third["generation"] == first["generation"] + 1
    _assert_views_equal(_views(store), mixed)
    assert len(store.load_trajectory(rid(3))) == 2
    assert store.verify() == []
    # generations are kept one behind, older ones removed
    store.write_segment([record(41)])
    store.compact()
    assert len(list((store.root / "index").glob("index-*.json"))) == 2


def test_auto_compaction_keeps_uncovered_segments_few(tmp_path):
    store = Store(tmp_path / "s", auto_compact=3)
    for i in range(7):
        store.write_segment([record(i)])
    assert len(store.snapshot().uncovered) == 1  # compacted at the 3rd and the 6th write
    assert store.snapshot().index.generation == 2
    assert store.load_runs()["run_id"].tolist() == [rid(i) for i in range(7)]
    manual = Store(tmp_path / "m", auto_compact=None)
    for i in range(4):
        manual.write_segment([record(i)])
    assert manual.snapshot().index is None and len(manual.snapshot().uncovered) == 4


# --------------------------------------------------------------------------------------------
# sweeps and text formats
# --------------------------------------------------------------------------------------------
def test_sweep_manifests(tmp_path):
    store = Store(tmp_path / "s")
    assert store.sweeps().empty
    store.write_segment([record(0)], sweep_id="a")
    store.write_sweep_manifest("a", [rid(0), rid(1)], {"command": "nhstab-run -m", "n": 2})
    assert store.sweep_run_ids("a") == [rid(0), rid(1)]
    assert store.sweep_meta("a") == {"command": "nhstab-run -m", "n": 2}
    df = store.sweeps()
    assert df["sweep_id"].tolist() == ["a"] and df["n_runs"].tolist() == [2]
    with pytest.raises(KeyError, match="'nope'"):
        store.sweep_run_ids("nope")
    with pytest.raises(ValueError, match="sweep_id = '../up'"):
        store.write_sweep_manifest("../up", [], {})
    with pytest.raises(ValueError, match="not JSON-serializable"):
        store.write_sweep_manifest("b", [], {"x": object()})
    assert store.load_runs("sweep_id = 'a'")["run_id"].tolist() == [rid(0)]


def test_json_and_csv_conventions_for_inf_and_nan(tmp_path):
    store = Store(tmp_path / "s")
    store.write_segment([record(0, settling_s=INF, settled=False, peak=NAN),
                         record(1, settling_s=2.5, peak=-INF)])
    df = store.query("SELECT run_id, settling_s, settled, peak, recorded_at FROM runs "
                     "ORDER BY run_id")
    rows = json.loads(to_json(df))
    assert rows[0]["settling_s"] is None and rows[0]["settled"] is False
    assert rows[0]["peak"] is None and rows[1]["peak"] is None
    assert rows[1]["settling_s"] == 2.5 and rows[0]["recorded_at"].endswith("+00:00")
    lines = to_csv(df.drop(columns="recorded_at")).splitlines()
    assert lines[0] == "run_id,settling_s,settled,peak"
    assert lines[1] == f"{rid(0)},,False," and lines[2] == f"{rid(1)},2.5,True,"


def test_run_ids_equal_run_id_one_by_one_with_shared_sections(monkeypatch):
    from nhstab.store import run_ids

    shared = {k: v for k, v in EXPERIMENT.items()}
    variants = [EXPERIMENT, _reorder(EXPERIMENT), shared, dict(shared), {**EXPERIMENT,
                                                                        "case": "x"}]
    variants += [_set(EXPERIMENT, path, _changed(value)) for path, value in _leaves(EXPERIMENT)]
    variants += [dict(shared, ic=dict(EXPERIMENT["ic"], seed=i)) for i in range(3)]
    variants += [{"é": [1.0, INF, -INF], "k": {"z": None, "a": True}}]
    assert run_ids(variants) == [run_id(v) for v in variants]
    assert len(set(run_ids(variants))) == len(variants) - 3  # the reordered/shared copies
    monkeypatch.setattr(nhstab, "source_hash", lambda: "0" * 16)
    assert run_ids(variants[:1]) == [run_id(EXPERIMENT)]
    for bad, where in (({"ic": {"seed": np.int64(3)}}, "experiment['ic']['seed']"),
                       ({"plant": {1: 2}}, "experiment['plant']"), ({1: 2}, "experiment")):
        with pytest.raises(TypeError) as e:
            run_ids([EXPERIMENT, bad])
        assert where in str(e.value)
    with pytest.raises(TypeError, match="plain dict"):
        run_ids([[EXPERIMENT]])


_SCALARS = (st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.text(max_size=6)
            | st.floats(allow_nan=True, allow_infinity=True)
            | st.sampled_from([0.0, -0.0, 1.0, 2.5e300, 1e16, 3.0, -7.0, 0.1]))
_VALUES = st.recursive(_SCALARS, lambda inner: st.lists(inner, max_size=4)
                       | st.tuples(inner, inner)
                       | st.dictionaries(st.text(max_size=4), inner, max_size=4), max_leaves=12)


@settings(max_examples=300, deadline=None)
@given(sections=st.dictionaries(st.text(max_size=5), _VALUES, min_size=1, max_size=5),
       swept=st.lists(_VALUES, min_size=1, max_size=4), key=st.text(max_size=5))
def test_run_ids_fast_text_equals_run_id_on_varied_experiments(sections, swept, key):
    """run_ids writes each section's JSON itself (nhstab.store.ids._text: no normalized copy,
    a list or dict seen before written once): the ids equal run_id's one by one, for sweeps
    whose jobs share sections and nested objects and vary one (any plain value: unicode,
    integral and non-finite floats, -0.0, big ints, tuples, nested dicts and lists)."""
    from nhstab.store import experiment_hashes, run_ids
    from nhstab.store.ids import experiment_hash

    shared = list(sections.values())[0]
    jobs = [dict(sections, **{key: value}) for value in swept]
    jobs += [dict(sections, **{key: [value, shared]}) for value in swept]  # nested sharing
    memo: dict = {}
    assert run_ids(jobs, memo) == [run_id(j) for j in jobs]
    assert run_ids(jobs, memo) == [run_id(j) for j in jobs]  # the memo's texts reused
    assert experiment_hashes(jobs, memo) == [experiment_hash(j) for j in jobs]
