"""One bad value must not lose a batch (issue 11): integer ranges checked at config time, and a
batch whose records cannot all be stored keeps its good runs and records the bad one failed."""

from __future__ import annotations

import pandas as pd
import pytest

from nhstab.store import Store
from runner.execute import run_and_store
from runner.experiment import ConfigError, experiment_id, normalize_experiment
from tests.test_runner import PLAIN_BS

BIG = 18446744073709551616  # 2**64: no 64-bit column holds it


def rid(i: int) -> str:
    return f"{i:016x}"


def test_an_out_of_range_integer_is_a_config_error_naming_the_key():
    bad = dict(PLAIN_BS, sim=dict(PLAIN_BS.get("sim") or {}, noise_seed=BIG))
    with pytest.raises(ConfigError, match=r"sim\.noise_seed = 18446744073709551616: out of "
                                          r"range"):
        normalize_experiment(bad)
    ok = dict(PLAIN_BS, sim=dict(PLAIN_BS.get("sim") or {}, noise_seed=2**63 - 1))
    normalize_experiment(ok)


def test_write_salvaging_keeps_the_good_runs_and_fails_the_bad_one(tmp_path):
    store = Store(tmp_path / "s")
    recs = [{"run_id": rid(i), "status": "ok", "seed": i} for i in range(4)]
    recs[2]["seed"] = BIG
    traj = pd.DataFrame({"run_id": [rid(i) for i in range(4) for _ in range(3)],
                         "t": [0.0, 0.1, 0.2] * 4})
    with pytest.raises(ValueError, match=r"record '0000000000000002': column 'seed' = "
                                         r"18446744073709551616 is outside the 64-bit"):
        store.write_segment(recs, traj)  # the plain write refuses the whole segment
    failed = store.write_salvaging(recs, traj)
    assert list(failed) == [rid(2)]
    got = store.query("SELECT run_id, status, seed, message FROM runs ORDER BY run_id")
    assert got["status"].tolist() == ["ok", "ok", "failed", "ok"]
    assert got["seed"].tolist()[:2] == [0, 1] and pd.isna(got["seed"][2])
    assert "column 'seed' = 18446744073709551616" in got["message"][2]
    assert len(store.load_trajectory(rid(3))) == 3
    with pytest.raises(KeyError, match="failed"):
        store.load_trajectory(rid(2))
    assert store.verify() == []


def test_records_that_only_conflict_with_each_other_go_to_separate_segments(tmp_path):
    store = Store(tmp_path / "s")
    recs = [{"run_id": rid(0), "status": "ok", "x": 1},
            {"run_id": rid(1), "status": "ok", "x": "text"},
            {"run_id": rid(2), "status": "ok", "x": 2}]
    assert store.write_salvaging(recs) == {}
    assert store.stored_status([rid(i) for i in range(3)]) == {rid(i): "ok" for i in range(3)}
    assert len(store.snapshot().segments) == 2


def test_run_and_store_stores_the_batch_beside_an_unstorable_record(tmp_path):
    bad = dict(PLAIN_BS, sim=dict(PLAIN_BS.get("sim") or {}, noise_seed=BIG))
    out = run_and_store(tmp_path, [PLAIN_BS, bad], sweep_id="s1")
    good, bid = experiment_id(PLAIN_BS), out.run_ids[1]
    assert out.ran == {good: "ok", bid: "failed"}
    store = Store(tmp_path)
    assert store.stored_status([good, bid]) == {good: "ok", bid: "failed"}
    msg = store.query(f"SELECT message FROM runs WHERE run_id = '{bid}'")["message"][0]
    assert "noise_seed" in msg and "out of range" in msg
    again = run_and_store(tmp_path, [PLAIN_BS, bad], sweep_id="s2")  # the good one is kept
    assert again.stored == {good: "ok"} and again.ran == {bid: "failed"}
