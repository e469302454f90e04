"""The ``nhstab`` CLI: query formats, runs list/show/verify/gc, compact, report; the Python
API (load_runs, load_trajectory)."""

from __future__ import annotations

import json
import math

import pandas as pd
import pytest
from runner_util import NHSTAB, PLAIN_BS, kill_then_resume, raw_record_ids, warm_kernel

from nhstab.store import Store
from runner import load_runs, load_trajectory
from runner.cli import run
from runner.cli import run as nhstab_cli
from runner.execute import run_and_store


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory):
    """A store with two runs that did not settle in 0.1 s (settling_s = inf) and one failed."""
    root = tmp_path_factory.mktemp("cli") / "res"
    bad = dict(PLAIN_BS, plant={"_target_": "nhstab.PPR", "a1": -1.0})
    out = run_and_store(root, [PLAIN_BS, dict(PLAIN_BS, fidelity="chained"), bad],
                        [{"case": "demo"}] * 3, sweep_id="demo-sweep")
    assert sorted(out.ran.values()) == ["failed", "ok", "ok"]
    Store(root).write_sweep_manifest("demo-sweep", list(dict.fromkeys(out.run_ids)), {})
    return root


def _ids(store_dir):
    return Store(store_dir).load_runs().set_index("fidelity")["run_id"]


def test_query_json_writes_null_for_inf(store_dir, capsys):
    sql = "SELECT run_id, settling_s, settled FROM runs WHERE status = 'ok' ORDER BY run_id"
    assert run(["query", sql, "--format", "json", "--store", str(store_dir)]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 2 and all(r["settling_s"] is None and r["settled"] is False
                                  for r in rows)
    # the store itself keeps inf
    assert math.isinf(Store(store_dir).query(sql)["settling_s"].iloc[0])


def test_query_csv_writes_empty_for_inf(store_dir, capsys):
    sql = "SELECT run_id, settling_s, final_norm FROM runs WHERE status = 'ok' ORDER BY run_id"
    assert run(["--store", str(store_dir), "query", sql, "-f", "csv"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0] == "run_id,settling_s,final_norm"
    for line in lines[1:]:
        rid, settle, final = line.split(",")
        assert settle == "" and float(final) > 0


def test_query_table_and_parquet(store_dir, tmp_path, capsys):
    sql = "SELECT run_id, status, settling_s FROM runs ORDER BY run_id"
    assert run(["query", sql, "--store", str(store_dir)]) == 0
    table = capsys.readouterr().out
    assert table.splitlines()[0].split() == ["run_id", "status", "settling_s"]
    assert "inf" in table and "failed" in table
    out = tmp_path / "q.parquet"
    assert run(["query", sql, "-f", "parquet", "-o", str(out), "--store", str(store_dir)]) == 0
    df = pd.read_parquet(out)
    assert len(df) == 3 and math.isinf(df["settling_s"].dropna().iloc[0])
    assert run(["query", sql, "-f", "parquet", "--store", str(store_dir)]) == 2
    assert "needs -o" in capsys.readouterr().err


def test_query_trajectories_view(store_dir, capsys):
    sql = "SELECT count(DISTINCT run_id) AS n, min(t) AS t0 FROM trajectories"
    assert run(["query", sql, "-f", "json", "--store", str(store_dir)]) == 0
    assert json.loads(capsys.readouterr().out) == [{"n": 2, "t0": 0.0}]


def test_bad_sql_and_missing_store(store_dir, tmp_path, capsys):
    assert run(["query", "SELECT nope FROM runs", "--store", str(store_dir)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("nhstab: error: query failed:") and "nope" in err
    assert run(["runs", "list", "--store", str(tmp_path / "none")]) == 2
    assert "no results store" in capsys.readouterr().err


def test_runs_list_and_show(store_dir, capsys):
    assert run(["runs", "list", "--store", str(store_dir)]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 4 and "demo" in out and "backstepping" in out
    ids = _ids(store_dir)
    rid = ids["chained"]
    assert run(["runs", "show", rid[:6], "--store", str(store_dir)]) == 0
    out = capsys.readouterr().out
    assert "run_id" in out and rid in out and "chained" in out
    assert '"fidelity": "chained"' in out  # the experiment JSON
    assert run(["runs", "show", "ffffffffffff", "--store", str(store_dir)]) == 2
    assert "no stored run" in capsys.readouterr().err
    assert run(["runs", "list", "--where", "status = 'failed'", "--columns", "run_id,message",
                "--store", str(store_dir), "-f", "json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert "a1" in row["message"]


def test_verify_finds_a_corrupt_file(tmp_path, capsys):
    root = tmp_path / "res"
    run_and_store(root, [PLAIN_BS])
    assert run(["runs", "verify", "--store", str(root)]) == 0
    assert "no problem found" in capsys.readouterr().out
    (seg,) = [p for p in (root / "segments").iterdir() if not p.name.startswith(".")]
    target = seg / "trajectories.parquet"
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte in the middle of the data
    target.write_bytes(bytes(data))
    assert run(["runs", "verify", "--store", str(root)]) == 1
    out = capsys.readouterr().out
    assert "checksum_mismatch" in out and "trajectories.parquet" in out
    assert "1 problem(s) found" in out


def test_gc_and_compact(store_dir, capsys):
    assert run(["compact", "--store", str(store_dir)]) == 0
    assert "compact:" in capsys.readouterr().out
    assert run(["runs", "gc", "--store", str(store_dir)]) == 0
    assert capsys.readouterr().out.startswith("gc: ")
    assert len(raw_record_ids(store_dir)) == 3
    assert run(["runs", "verify", "--store", str(store_dir)]) == 0


def test_report_command_writes_html(store_dir, tmp_path, capsys):
    out = tmp_path / "r.html"
    assert run(["report", "--sweep", "demo-sweep", "-o", str(out), "--store",
                str(store_dir)]) == 0
    assert "report:" in capsys.readouterr().out
    html = out.read_text()
    assert html.lstrip().lower().startswith("<!doctype html") and "demo-sweep" in html
    assert run(["report", "--where", "status = 'nothing'", "-o", str(out), "--store",
                str(store_dir)]) == 2
    assert "empty" in capsys.readouterr().err


def test_report_group_by_typo_is_exit_2_at_every_sweep_size(store_dir, tmp_path, capsys):
    """Issue 25: below the sweep threshold a misspelled --group-by was ignored (exit 0)."""
    out = tmp_path / "y.html"
    assert run(["report", "--sweep", "demo-sweep", "--group-by", "contrller", "-o", str(out),
                "--store", str(store_dir)]) == 2
    assert "no column 'contrller'" in capsys.readouterr().err and not out.exists()


def test_help_texts_list_what_a_user_sets_most(capsys):
    """Issue 25: nhstab-run --help omitted --version, sim.store_trajectory, store.root,
    sweep.id and the batched sweeper's options; nhstab report --help had no example and did
    not list the --options keys; no help named exit codes."""
    import dataclasses

    from reports.sweep_report import ReportOptions
    from runner.app import _USAGE

    for key in ("--version", "sim.store_trajectory=false", "store.root=", "sweep.id=",
                "hydra.sweeper.max_batch_size=", "hydra.sweeper.memory_budget_mb=",
                "hydra.sweeper.workers=", "hydra.sweeper.executor=", "exit codes: 0"):
        assert key in _USAGE, key
    with pytest.raises(SystemExit) as exc:
        run(["report", "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "nhstab report --sweep ID" in text and "exit codes: 0 written, 2 bad input" in text
    assert all(f.name in text for f in dataclasses.fields(ReportOptions))


def test_python_api(store_dir):
    runs = load_runs("status = 'ok'", store=store_dir)
    assert len(runs) == 2 and set(runs.case) == {"demo"}
    traj = load_trajectory(runs.run_id.iloc[0], store=store_dir)
    assert list(traj.columns[:3]) == ["run_id", "t", "x1"] and traj.t.iloc[-1] == pytest.approx(
        0.1)
    failed = load_runs("status = 'failed'", store=store_dir).run_id.iloc[0]
    with pytest.raises(KeyError):
        load_trajectory(failed, store=store_dir)


@pytest.mark.parametrize("argv", [["query", "SELECT 1"], ["runs", "list"], ["runs", "show", "ab"],
                                  ["runs", "verify"], ["runs", "gc"], ["compact"], ["report"],
                                  ["reproduce"]])
@pytest.mark.parametrize("root", ["afile", "afile/res"])
def test_store_that_is_a_file(tmp_path, capsys, monkeypatch, argv, root):
    """--store naming an existing file (or a path under one): one line, exit 2, the file kept."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("keep")
    assert run([*argv, "--store", root]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"nhstab: error: --store {root}: ") and "\n" not in err, err
    assert "not a directory" in err and "Traceback" not in err
    assert (tmp_path / "afile").read_text() == "keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_reproduce_help_is_plain_text(capsys):
    with pytest.raises(SystemExit) as exc:
        run(["reproduce", "--help"])
    out = capsys.readouterr().out
    assert exc.value.code == 0
    assert "nhstab reproduce: the thesis's seven simulations" in out and "``" not in out


@pytest.mark.slow
def test_reproduce_step_check(tmp_path, capsys):
    """--step-check re-runs every row at half the step: the added columns are the stored
    half-step runs' own numbers, and RK4's settling times move by well under a step."""
    store_dir, out = tmp_path / "res", tmp_path / "rep"
    assert nhstab_cli(["reproduce", "--store", str(store_dir), "--out", str(out),
                       "--fidelity", "thesis", "--step-check", "--robustness-draws", "0"]) == 0
    table = pd.read_csv(out / "reproduction.csv")
    # 8 rows from the positional IC and 4 from the chart IC where the two differ (issue 9)
    assert len(table) == 12
    runs = Store(store_dir).load_runs()
    assert sorted(runs.sim_dt.unique()) == [0.0005, 0.001]
    assert (runs.sim_dt == 0.0005).sum() == (runs.sim_dt == 0.001).sum() == 12
    half = runs[runs.sim_dt == 0.0005]
    for _, r in table.iterrows():
        mapping = r.ic_mapping.split(" = ")[0]  # "positional = chart" ran as positional
        same = half[(half.case == r.case) & (half.controller == r.controller)
                    & (half.adaptation == r.adaptation) & (half.ic_mapping == mapping)]
        (stored,) = same.settling_s
        assert r.settling_s_half_dt == pytest.approx(stored, abs=1e-12), r.case
        assert r.delta_settling_s == pytest.approx(stored - r.settling_s, abs=1e-12), r.case
        # measured 2026-12-16: |delta| <= 0.0015 s (dt = 1e-3 s); a verdict never flips
        assert abs(r.delta_settling_s) <= 0.015, (r.case, r.delta_settling_s)
        assert r.verdict_half_dt == r.verdict, r.case
    assert any(s.endswith("-half-dt") for s in Store(store_dir).sweeps().sweep_id)


@pytest.mark.slow
def test_reproduce_ctrl_c_then_resume(tmp_path):
    """Ctrl-C during nhstab reproduce: exit 130, one line, no claim held; the same command
    then runs only what is missing."""
    import signal

    warm_kernel()
    root = tmp_path / "res"
    # a 400 s horizon spreads the 8 segments' writes over ~2 s (5 s did over 0.26 s once the
    # kernel was 5x faster, and CI saw the command finish before its Ctrl-C arrived)
    cmd = [*NHSTAB, "reproduce", "--store", str(root), "--out", str(tmp_path / "rep"),
           "--fidelity", "thesis,chained", "--horizon", "400", "--robustness-draws", "0"]
    kill_then_resume(cmd, tmp_path, root, n_runs=30, kill_at=1, timeout=300,
                     sig=signal.SIGINT, resumed="({todo} run, {done} already stored)")


def test_console_scripts_report_ctrl_c_while_importing(monkeypatch, capsys):
    """The console scripts (pyproject.toml) import their command only in runner.entry, so
    Ctrl-C in the first seconds, while Hydra and numba load, is one line and exit 130."""
    import importlib
    import tomllib
    from pathlib import Path

    import runner.entry

    scripts = tomllib.loads((Path(runner.__file__).parent.parent / "pyproject.toml")
                            .read_text())["project"]["scripts"]
    assert scripts == {"nhstab": "runner.entry:nhstab", "nhstab-run": "runner.entry:nhstab_run"}

    def interrupted(name):
        raise KeyboardInterrupt

    monkeypatch.setattr(importlib, "import_module", interrupted)
    for prog, entry in (("nhstab", runner.entry.nhstab), ("nhstab-run", runner.entry.nhstab_run)):
        with pytest.raises(SystemExit) as exc:
            entry()
        assert exc.value.code == 130
        assert capsys.readouterr().err == f"{prog}: interrupted; nothing was run\n"


def test_a_command_exits_with_its_objects_frozen_for_the_last_collections():
    """runner.entry.exit_process: the exit code is the command's, atexit handlers still run,
    and the objects alive at the end are frozen (gc.freeze), so the interpreter's final
    collections do not walk them (0.3 s of a single run)."""
    import subprocess
    import sys

    code = ("import atexit, gc\n"
            "atexit.register(lambda: print('frozen', gc.get_freeze_count() > 1000))\n"
            "import runner.app\n"
            "from runner.entry import exit_process\n"
            "exit_process(3)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 3, r.stderr
    assert r.stdout.strip() == "frozen True"
