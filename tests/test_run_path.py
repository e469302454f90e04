"""The runner's per-run path (issues 12 and 13): a batch is checked, identified, recorded and
stored at the batch level, and what it stores is what the one-by-one path stored."""

from __future__ import annotations

import pytest
from runner_util import PLAIN_BS

import nhstab.store.ids as ids_mod
import runner.experiment as experiment_mod
from nhstab.store import Store, run_id
from runner.execute import run_and_store
from runner.experiment import Normalized, normalize_experiment, normalize_many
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
    assert all(type(g) is Normalized for g in got[:3])
    assert got[:3] == [normalize_experiment(j) for j in jobs]
    assert got[0]["plant"] is got[1]["plant"] is got[2]["plant"]  # one normalized section
    assert got[0]["controller"] is got[2]["controller"] and got[0]["ic"] is not got[1]["ic"]
    assert isinstance(got[3], ConfigError) and "sim.horizon" in str(got[3])
    assert got[4] is done and got[5] == 7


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
    assert out.run_ids == [run_id(normalize_experiment(j)) for j in jobs]
    assert set(out.ran.values()) == {"ok"}


def test_run_and_store_bad_experiment_keeps_its_place(tmp_path):
    jobs = _jobs(3)
    jobs.insert(1, dict(PLAIN_BS, sim={"horizon": -1.0}))
    jobs.insert(2, dict(PLAIN_BS, nonsense=1))
    out = run_and_store(Store(tmp_path / "s"), jobs)
    assert [out.ran[r] for r in out.run_ids] == ["ok", "failed", "failed", "ok", "ok"]
    assert out.run_ids[0] == run_id(normalize_experiment(jobs[0]))
    recs = {r["run_id"]: r for r in out.records}
    assert "sim.horizon" in recs[out.run_ids[1]]["message"]
    assert "nonsense" in recs[out.run_ids[2]]["message"]


if __name__ == "__main__":
    pytest.main([__file__])
