"""The runner's per-run path (issues 12 and 13): a batch is checked, identified, recorded and
stored at the batch level, and what it stores is what the one-by-one path stored."""

from __future__ import annotations

import time

import pytest
from runner_util import PLAIN_BS

import nhstab.store.ids as ids_mod
import runner.experiment as experiment_mod
from nhstab.store import Store, run_id
from runner.execute import run_and_store
from runner.experiment import Experiment, normalize_experiment, normalize_many
from runner.schema import ConfigError


def _jobs(n: int) -> list[dict]:
    """n experiments sharing every section object but ``ic`` (as a sweep's jobs do)."""
    return [dict(PLAIN_BS, ic={"values": [0.5, 0.3, 0.2 + 0.01 * i, 0, 0, 0]})
            for i in range(n)]


def test_normalize_many_shares_sections_and_keeps_errors_in_place():
    jobs = _jobs(3)
    bad = dict(PLAIN_BS, sim={"horizon": "soon"})
    done = normalize_experiment(jobs[0])
    got = normalize_many([*jobs, bad, done, 7])
    assert all(type(g) is Experiment for g in got[:3])
    assert got[:3] == [normalize_experiment(j) for j in jobs]
    assert got[0]["plant"] is got[1]["plant"] is got[2]["plant"]  # one normalized section
    assert got[0]["controller"] is got[2]["controller"] and got[0]["ic"] is not got[1]["ic"]
    assert isinstance(got[3], ConfigError) and "sim.horizon" in str(got[3])
    assert got[4] is done and got[5] == 7


def test_normalize_many_shares_the_unswept_lists_of_a_swept_section():
    """A sweep's swept section (ic: a new dict per job, its low/high lists the composed
    config's objects) is normalized per job, and its lists are shared between the jobs, so
    run_ids writes their JSON once; each job still equals its own normalization."""
    low, high = [-1, -1.0, -0.5, -0.5, -0.5, -0.5], [1.0, 1, 0.5, 0.5, 0.5, 0.5]
    jobs = [dict(PLAIN_BS, ic={"kind": "random_box", "seed": i, "low": low, "high": high})
            for i in range(3)]
    other = dict(PLAIN_BS, ic={"kind": "random_box", "seed": 9, "low": list(low),
                               "high": [2.0] * 6})
    got = normalize_many([*jobs, other])
    assert got == [normalize_experiment(j) for j in [*jobs, other]]
    assert got[0]["ic"] is not got[1]["ic"] and got[0]["ic"]["seed"] == 0
    assert got[0]["ic"]["low"] is got[1]["ic"]["low"] is got[2]["ic"]["low"]
    assert got[0]["ic"]["high"] is got[2]["ic"]["high"]
    assert got[3]["ic"]["low"] is not got[0]["ic"]["low"]  # another object: its own
    assert got[0]["ic"]["low"] == [-1.0, -1.0, -0.5, -0.5, -0.5, -0.5]
    assert [run_id(g.config) for g in got] == ids_mod.run_ids([g.config for g in got])


def test_run_and_store_checks_and_identifies_a_shared_section_once(tmp_path, monkeypatch):
    """A batch's shared sections are checked once and each run hashed once (it was
    normalized twice and identified twice per run: ~1 ms per run of a 10,000-run sweep)."""
    checks, digests = [], []
    real_check, real_digest = experiment_mod.check_component, ids_mod._digest

    def check(*a, **k):
        checks.append(a[0])
        return real_check(*a, **k)

    def digest(*a, **k):
        digests.append(1)
        return real_digest(*a, **k)

    monkeypatch.setattr(experiment_mod, "check_component", check)
    monkeypatch.setattr(ids_mod, "_digest", digest)
    jobs = _jobs(12)
    out = run_and_store(Store(tmp_path / "s"), jobs)
    assert sorted(checks) == ["controller", "plant"]
    assert len(digests) == 12
    monkeypatch.undo()
    assert out.run_ids == [run_id(normalize_experiment(j).config) for j in jobs]
    assert set(out.ran.values()) == {"ok"}


def test_run_and_store_bad_experiment_keeps_its_place(tmp_path):
    jobs = _jobs(3)
    jobs.insert(1, dict(PLAIN_BS, sim={"horizon": -1.0}))
    jobs.insert(2, dict(PLAIN_BS, nonsense=1))
    out = run_and_store(Store(tmp_path / "s"), jobs)
    assert [out.ran[r] for r in out.run_ids] == ["ok", "failed", "failed", "ok", "ok"]
    assert out.run_ids[0] == run_id(normalize_experiment(jobs[0]).config)
    recs = {r["run_id"]: r for r in out.records}
    assert "sim.horizon" in recs[out.run_ids[1]]["message"]
    assert "nonsense" in recs[out.run_ids[2]]["message"]


if __name__ == "__main__":
    pytest.main([__file__])


VOLATILE = ("utc_start", "utc_end", "wall_s", "batch_size", "pid")


def _mixed() -> list[dict]:
    """Shared sections, a belief, random draws of the plant and of the input gains, a scaled
    disturbance, a sampled loop and a bad gain: the records of each kind of run."""
    fl = {"_target_": "nhstab.FreeLink"}
    asmc = {"_target_": "nhstab.ASMC", "k1": 1.3, "k2": 2.0, "k3": 1.0, "k4": 1.6, "k5": 1.5,
            "c1": 3.0, "c2": 3.0, "switch": {"kind": "sat", "width": 0.05}}
    phys = dict(PLAIN_BS, plant=fl, controller=asmc, fidelity="physical",
                ic={"values": [0.2, 0.1, 0.1, 0, 0, 0]}, sim={"horizon": 0.05})
    out = _jobs(3)
    out += [dict(phys, uncertainty={"kind": "random", "delta": 0.2, "seed": s,
                                    "perturb": ["plant"]}) for s in range(3)]
    out += [dict(phys, belief={"m": 1.3}, uncertainty={"kind": "random", "delta": 0.1,
                                                       "seed": 4, "perturb": ["input_gain"]})]
    out += [dict(PLAIN_BS, disturbance={"scale": 2.0})]
    out += [dict(PLAIN_BS, controller=dict(PLAIN_BS["controller"], k1=-1.0))]
    return out


def test_batch_records_equal_run_by_run_records(tmp_path):
    """The records of a batch (a shared section's columns and JSON made once, metrics read
    column-wise) equal those of each run alone, and their config JSON and experiment hash are
    json.dumps and experiment_hash of the normalized experiment."""
    import json

    from nhstab.store import experiment_hash

    jobs = _mixed()
    batch = run_and_store(Store(tmp_path / "batch"), jobs)
    alone = [run_and_store(Store(tmp_path / f"one{i}"), [j]) for i, j in enumerate(jobs)]
    by_id = {r["run_id"]: r for r in batch.records}
    assert len(by_id) == len(jobs)
    for one in alone:
        (want,) = one.records
        got = by_id[want["run_id"]]
        assert list(got) == list(want)  # the same columns in the same order
        for k in got:
            if k not in VOLATILE and k != "traceback":
                assert got[k] == want[k] or (got[k] != got[k] and want[k] != want[k]), k
        if got["status"] != "failed":
            exp = normalize_experiment(jobs[alone.index(one)]).config
            assert got["config"] == json.dumps(exp, sort_keys=True)
            assert got["experiment_hash"] == experiment_hash(exp)
    assert [batch.ran[r] for r in batch.run_ids] == ["ok"] * 8 + ["failed"]


def test_records_table_column_wise_equals_value_by_value(tmp_path):
    """The store converts a batch's records column by column; the table equals the one the
    value-by-value checks build, and records those checks must convert or refuse go to them."""
    import datetime as dt

    import numpy as np
    import pandas as pd

    from nhstab.store import segments

    def same(a, b):  # NaN equals NaN (Table.equals says it does not)
        assert a is not None and a.schema == b.schema
        pd.testing.assert_frame_equal(a.to_pandas(), b.to_pandas(), check_exact=True)

    recs = run_and_store(Store(tmp_path / "s"), _mixed(), sweep_id="s1").records
    for sweep in ("s1", None):
        fast = segments._plain_records_table(recs, sweep)
        same(fast, segments._checked_records_table(recs, sweep))
    assert fast.column_names[:4] == ["run_id", "status", "message", "traceback"]
    base = {"run_id": "r1", "status": "ok", "when": dt.datetime(2026, 1, 1, tzinfo=dt.UTC)}
    ok = [base, {"run_id": "r2", "status": "ok", "extra": 3}]
    same(segments._plain_records_table(ok, None), segments._checked_records_table(ok, None))
    for bad in ({"x": np.float64(1.0)}, {"x": 2**64}, {"config": {"a": 1}}, {"message": 3},
                {"status": "nope"}, {"run_id": "../x"}, {"segment": "s"}, {"x": [1]},
                {"sweep_id": "other"}):
        assert segments._plain_records_table([dict(base, **bad)], "s1") is None, bad
    assert segments._records_table([dict(base, x=np.float64(1.5))], None).column("x")[0].as_py() \
        == 1.5
    with pytest.raises(ValueError, match="'x'"):
        segments._records_table([dict(base, x=[1])], None)


def test_a_batch_of_claims_links_one_owner_file_and_releases_each_alone(tmp_path):
    """Store.claim writes the owner record once and links every claim of the batch to it; a
    claim held by another live process stays theirs (busy), releasing one claim removes only
    its name, and nothing temporary is left behind."""
    import json
    import os

    store = Store(tmp_path / "s")
    rids = [f"r{i:03d}" for i in range(6)]
    cdir = store.root / "claims"
    with store.claim(rids[:1]):  # lays out the store
        pass
    theirs = {"host": "elsewhere", "pid": 1, "time": 0, "token": "theirs"}
    (cdir / f"{rids[2]}.claim").write_text(json.dumps(theirs))
    with store.claim(rids) as mine:
        assert list(mine) == [r for r in rids if r != rids[2]] and mine.busy == [rids[2]]
        inodes = {os.stat(cdir / f"{r}.claim").st_ino for r in mine}
        assert len(inodes) == 1
        assert sorted(p.name for p in cdir.iterdir()) == sorted(f"{r}.claim" for r in rids)
        mine.release([rids[0]])
        assert not (cdir / f"{rids[0]}.claim").exists()
        assert json.loads((cdir / f"{rids[1]}.claim").read_text())["token"] == mine._token
    assert [p.name for p in cdir.iterdir()] == [f"{rids[2]}.claim"]
    assert json.loads((cdir / f"{rids[2]}.claim").read_text())["token"] == "theirs"


def test_the_planners_normalized_experiments_are_not_checked_again(tmp_path, monkeypatch):
    """plan_sweep keeps each job's experiment as it identified it (sections shared); the
    batched sweeper hands those to run_and_store, which neither checks nor normalizes them
    again, and stores them under the planner's run ids."""
    from runner.sweep import Job, plan_sweep

    meta = {"store": {"root": str(tmp_path / "s")}}
    jobs = [Job(e, meta, []) for e in _jobs(4)]
    plan = plan_sweep(jobs, "sw1")
    assert [type(e) for e in plan.experiments] == [Experiment] * 4
    assert plan.experiments == [normalize_experiment(j.experiment) for j in jobs]
    assert plan.experiments[0]["sim"] is plan.experiments[3]["sim"]
    calls = []
    real = experiment_mod._normalized
    monkeypatch.setattr(experiment_mod, "_normalized", lambda e, m: calls.append(1) or real(e, m))
    out = run_and_store(plan.store, plan.experiments, [meta] * 4, sweep_id=plan.sweep_id)
    assert calls == [] and out.run_ids == plan.run_ids
    assert set(plan.store.stored_status(plan.run_ids).values()) == {"ok"}


def test_the_planners_ids_are_not_computed_again_and_store_the_same_records(tmp_path,
                                                                            monkeypatch):
    """The batched sweeper's chunks in the planning process take the planner's run ids and
    their memo (run_and_store's ``identified``): no run is hashed again, and the records
    (ids, experiment_hash, config, metrics) equal those of a run_and_store that identifies
    the experiments itself. Ids of other experiments (a length that does not match, or not
    parsed experiments) are not taken."""
    from runner.sweep import Job, plan_sweep

    meta = {"store": {"root": str(tmp_path / "s")}}
    jobs = [Job(e, meta, []) for e in _jobs(6)]
    plan = plan_sweep(jobs, "sw1")
    digests = []
    real_digest = ids_mod._digest
    monkeypatch.setattr(ids_mod, "_digest", lambda *a, **k: digests.append(1)
                        or real_digest(*a, **k))
    out = run_and_store(plan.store, plan.experiments, [meta] * 6, sweep_id=plan.sweep_id,
                        identified=(plan.run_ids, plan.ids_memo))
    assert digests == [] and out.run_ids == plan.run_ids
    monkeypatch.undo()
    other = run_and_store(Store(tmp_path / "t"), plan.experiments, [meta] * 6,
                          sweep_id=plan.sweep_id)
    assert other.run_ids == plan.run_ids
    cols = ["run_id", "experiment_hash", "config", "status", "settling_s", "iae", "ic_dx"]
    a = plan.store.load_runs().sort_values("run_id")[cols].reset_index(drop=True)
    b = Store(tmp_path / "t").load_runs().sort_values("run_id")[cols].reset_index(drop=True)
    assert a.equals(b)
    wrong = run_and_store(Store(tmp_path / "u"), plan.experiments[:3], [meta] * 3,
                          identified=(["0" * 16] * 6, {}))
    assert wrong.run_ids == plan.run_ids[:3]
    raw = run_and_store(Store(tmp_path / "v"), [j.experiment for j in jobs[:2]], [meta] * 2,
                        identified=(["0" * 16] * 2, {}))
    assert raw.run_ids == plan.run_ids[:2]


def test_a_batched_sweep_identifies_its_runs_once(tmp_path, monkeypatch, capsys):
    """nhstab-run -m hydra/sweeper=batched: each run is hashed once, by the planner (it was
    again per chunk in run_and_store)."""
    from runner.app import run_cli

    digests = []
    real_digest = ids_mod._digest
    monkeypatch.setattr(ids_mod, "_digest", lambda *a, **k: digests.append(1)
                        or real_digest(*a, **k))
    assert run_cli(["-m", "hydra/sweeper=batched", "hydra.sweeper.max_batch_size=2",
                    "case=bs_ppr_2", "controller.k1=1,2,3,4,5", "sim.horizon=0.05",
                    f"store.root={tmp_path / 's'}", f"hydra.sweep.dir={tmp_path / 'm'}"]) == 0
    assert "5 ok, 0 diverged" in capsys.readouterr().out
    assert len(digests) == 5


def test_a_batch_of_draws_builds_the_nominal_plant_once(monkeypatch):
    """prepare_many of random draws of one plant builds the configured plant once (each draw
    lies around it) and each drawn plant once."""
    import nhstab
    from runner.experiment import prepare_many

    built = []
    real = nhstab.FreeLink.__post_init__
    monkeypatch.setattr(nhstab.FreeLink, "__post_init__",
                        lambda self: built.append((self.m, self.I, self.d)) or real(self))
    asmc = {"_target_": "nhstab.ASMC", "k1": 1.3, "k2": 2.0, "k3": 1.0, "k4": 1.6, "k5": 1.5,
            "c1": 3.0, "c2": 3.0}
    base = dict(PLAIN_BS, plant={"_target_": "nhstab.FreeLink"}, controller=asmc,
                fidelity="physical", ic={"values": [0.2, 0.1, 0.1, 0, 0, 0]})
    draws = [dict(base, uncertainty={"kind": "random", "delta": 0.2, "seed": s,
                                     "perturb": ["plant"]}) for s in range(5)]
    got = prepare_many(draws)
    assert len({id(p.model.plant) for p in got}) == 5
    nominal = nhstab.FreeLink()
    assert built.count((nominal.m, nominal.I, nominal.d)) == 2  # here, and once for the batch


def _traj_jobs(n: int) -> list[dict]:
    return [dict(j, sim={"horizon": 0.1, "store_trajectory": True}) for j in _jobs(n)]


def test_run_experiments_runs_every_batch_in_the_calling_thread(monkeypatch):
    """Without a store there are no claims to release on Ctrl-C: run_experiments runs its
    batches one after the other in the caller's thread (no worker left running)."""
    import threading

    import runner.execute as execute_mod
    from runner.execute import run_experiments

    where, real = [], execute_mod._simulate

    def spy(batch):
        where.append((len(batch), threading.current_thread().name))
        return real(batch)

    monkeypatch.setattr(execute_mod, "_simulate", spy)
    out = run_experiments(_jobs(7), max_batch=3)
    assert [n for n, _ in where] == [3, 3, 1]
    assert {name for _, name in where} == {threading.current_thread().name}
    assert [r["status"] for r in out.records] == ["ok"] * 7


def test_a_batchs_kernel_runs_while_the_one_before_is_written(tmp_path, monkeypatch):
    """With more than one batch, batch k+1's kernel runs in a background thread while batch k
    is written (runner.execute._run_groups); the records (but their timing) and trajectories equal
    those of batches run one after the other, each batch's wall_s is its own kernel's."""
    import threading

    import runner.execute as execute_mod

    where, spans, real = [], [], execute_mod._simulate

    def spy(batch):
        where.append((len(batch), threading.current_thread().name))
        t0 = time.monotonic()
        try:
            return real(batch)
        finally:
            spans.append((t0, time.monotonic()))

    monkeypatch.setattr(execute_mod, "_simulate", spy)
    jobs = _traj_jobs(7)
    piped = run_and_store(Store(tmp_path / "piped"), jobs, max_batch=3)
    assert [n for n, _ in where] == [3, 3, 1]
    assert all(name.startswith("nhstab-batch") for _, name in where)
    where.clear()
    spans.clear()
    monkeypatch.setattr(execute_mod, "_pipelined", lambda *a: False)
    plain = run_and_store(Store(tmp_path / "plain"), jobs, max_batch=3)
    # without the pipeline each kernel still runs in the thread (the main thread takes
    # Ctrl-C and SIGTERM meanwhile), one after the other
    assert all(name.startswith("nhstab-batch") for _, name in where) and len(where) == 3
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:], strict=False))
    assert piped.run_ids == plain.run_ids
    got = {r["run_id"]: r for r in piped.records}
    for want in plain.records:
        rec = got[want["run_id"]]
        assert list(rec) == list(want)
        for k in rec:
            if k not in VOLATILE:
                assert rec[k] == want[k] or (rec[k] != rec[k] and want[k] != want[k]), k
        assert 0 < rec["wall_s"] < 60 and rec["utc_start"] <= rec["utc_end"]
    for rid in piped.run_ids:
        a = Store(tmp_path / "piped").load_trajectory(rid)
        assert len(a) > 0 and a.equals(Store(tmp_path / "plain").load_trajectory(rid))


def test_a_batch_that_raises_in_the_background_is_run_by_run(tmp_path, monkeypatch):
    """A batch whose kernel raises in the background thread is retried run by run in this
    thread, as without the pipeline: only the run that raises is recorded failed."""
    import runner.execute as execute_mod

    real = execute_mod._simulate
    bad = 0.2 + 0.01 * 4  # the fifth job's theta: in the second batch

    def boom(batch):
        if any(abs(p.ic[2] - bad) < 1e-12 for p in batch):
            raise RuntimeError("kernel fault")
        return real(batch)

    monkeypatch.setattr(execute_mod, "_simulate", boom)
    out = run_and_store(Store(tmp_path / "s"), _jobs(7), max_batch=3)
    status = [out.ran[r] for r in out.run_ids]
    assert status == ["ok"] * 4 + ["failed"] + ["ok"] * 2
    rec = {r["run_id"]: r for r in out.records}[out.run_ids[4]]
    assert "kernel fault" in rec["message"]


def test_pipelining_is_kept_within_the_memory_budget(tmp_path):
    """Two batches in flight only where two of the largest batches' trajectories fit."""
    from runner.execute import _groups, _pipelined, _prepare_all, _run_bytes

    items = _prepare_all(_traj_jobs(4))
    groups = _groups(items, 2, 2**40)
    per_run = _run_bytes(items[0])
    assert _pipelined(items, groups, 4 * per_run)
    assert not _pipelined(items, groups, 4 * per_run - 1)
    assert not _pipelined(items, _groups(items, 4, 2**40), 2**40)  # one batch: nothing ahead
