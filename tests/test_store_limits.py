"""Limits (issue 24, item 7): a query cannot take the machine (memory limit, time-out), a run
too large for memory is refused before anything is allocated, and an error line is at most
300 characters however long the value it names."""

from __future__ import annotations

import copy
import resource

import pytest
from runner_util import PLAIN_BS

from nhstab.store import Store
from runner import cli
from runner.app import run_cli
from runner.messages import LINE_LIMIT, elide, error_line


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Store:
    s = Store(tmp_path_factory.mktemp("limits") / "s", auto_compact=None)
    s.write_segment([{"run_id": f"r{i:05d}", "status": "ok", "text": "x" * 200}
                     for i in range(2000)])
    return s


def one_line(capsys, argv, code=2) -> str:
    got = cli.run(argv)
    err = capsys.readouterr().err.strip()
    assert got == code and "\n" not in err and len(err) <= LINE_LIMIT, err
    return err


def test_a_query_past_its_time_out_is_stopped_with_one_line(store, capsys):
    err = one_line(capsys, ["query", "--store", str(store.root), "--timeout", "0.5",
                            "SELECT sum(hash(i)) FROM range(100000000000) t(i)"])
    assert "time-out of 0.5 s" in err and "--timeout" in err


def test_a_long_query_draws_no_progress_bar_into_its_output(store):
    """DuckDB draws a progress bar on file descriptor 1 for a query past 2 s once it has made
    1 % of progress, piped or not: it landed in ``nhstab query --format csv > file``. (Under
    pytest DuckDB draws none: the command runs as its own process.)"""
    import subprocess
    import sys

    sql = "SELECT sum(hash(i)) AS s FROM range(10000000000) t(i)"
    p = subprocess.run([sys.executable, "-c", "from runner import cli; raise SystemExit(cli.run("
                        f"['query', '--store', {str(store.root)!r}, '--timeout', '4', "
                        f"'--format', 'csv', {sql!r}]))"],
                       capture_output=True, text=True, timeout=120)
    assert "%" not in p.stdout and "\r" not in p.stdout, p.stdout[:200]
    assert p.returncode in (0, 2), p.stderr


def test_a_self_cross_join_is_stopped_by_the_memory_limit(store, capsys):
    """The issue's cross join reached 16 GB RSS in 60 s; 4 million rows of 200 characters
    here would be ~1.5 GB as a frame."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    err = one_line(capsys, ["query", "--store", str(store.root), "--memory-limit", "64MiB",
                            "SELECT a.run_id, b.text FROM runs a, runs b"])
    assert "memory limit of 64 MiB" in err and "--memory-limit" in err
    grew = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before  # KiB
    assert grew < 600 * 1024


def test_the_default_limits_apply_to_every_query(store, monkeypatch):
    from nhstab.store import query

    seen = {}
    real = query.connect

    def spy(snap, **kw):
        seen.update(kw)
        return real(snap, **kw)

    monkeypatch.setattr(query, "connect", spy)
    store.query("SELECT 1")
    ram = query.physical_memory()
    assert seen["memory_limit"] == int(ram * 0.25) and query.QUERY_TIMEOUT == 300


@pytest.mark.parametrize("argv, words", [
    (["--memory-limit", "10x"], "--memory-limit 10x"),
    (["--memory-limit", "150%"], "--memory-limit 150%"),
    (["--timeout", "-1"], "--timeout -1"),
    (["--timeout", "nan"], "--timeout nan"),
])
def test_bad_limits_are_exit_2_naming_the_option(store, capsys, argv, words):
    assert words in one_line(capsys, ["query", "--store", str(store.root), *argv, "SELECT 1"])


def test_install_is_refused_as_install(store, capsys):
    err = one_line(capsys, ["query", "--store", str(store.root), "INSTALL httpfs"])
    assert "INSTALL statements are not allowed" in err


def test_a_run_too_large_for_memory_is_refused_naming_the_keys(monkeypatch):
    """sim.horizon=1e6 tried to allocate > 6 GB before anything checked."""
    from runner import execute

    def no_simulation(batch):
        raise AssertionError("simulated a run that cannot fit")

    monkeypatch.setattr(execute, "_simulate", no_simulation)
    exp = copy.deepcopy(PLAIN_BS)
    exp["sim"] = {"horizon": 1e6}
    (rec,) = execute.run_experiments([exp]).records
    assert rec["status"] == "failed"
    assert "sim.horizon = 1000000.0" in rec["message"] and "sim.output_dt" in rec["message"]
    assert "sim.store_trajectory=false" in rec["message"] and len(rec["message"]) < LINE_LIMIT


def test_long_values_are_elided_on_the_error_line():
    message = "sim.noise_std = [" + ", ".join(["0.001"] * 100_000) + "]: one number or six"
    line = error_line("nhstab-run", message)
    assert len(line) <= LINE_LIMIT and line.startswith("nhstab-run: error: sim.noise_std = [")
    assert line.endswith("]: one number or six") and "700,000 characters" in line
    assert elide("a\nb") == "a b" and len(elide("y" * 10_000)) <= LINE_LIMIT


def test_a_long_bad_value_is_one_short_line_from_nhstab_run(tmp_path, capsys):
    code = run_cli(["sim.horizon=0.1", "sim.noise_std=[" + ",".join(["1"] * 3000) + "]",
                    f"store.root={tmp_path / 'res'}", f"hydra.run.dir={tmp_path / 'out'}"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and len(err) <= LINE_LIMIT, err[:400]
    assert "sim.noise_std" in err


@pytest.mark.parametrize("lease", ["0", "-5", "nan", "inf"])
def test_a_bad_store_lease_is_exit_2_naming_the_key(tmp_path, capsys, lease):
    code = run_cli(["sim.horizon=0.1", f"store.lease={lease}", f"store.root={tmp_path / 'res'}",
                    f"hydra.run.dir={tmp_path / 'out'}"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and f"store.lease = {float(lease)!r}" in err, err
    assert not (tmp_path / "res").exists()
