"""docs/plugins.md is a working recipe: its files, installed from a fresh directory, give a
plug-in law that passes its own test and runs through a sweep, the store and a report.

The package is installed with ``pip install --target`` into the test's own directory (not into
the environment running the tests), which puts its ``.dist-info`` and entry points beside it;
the commands run with that directory on ``PYTHONPATH``.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from nhstab.store import Store

DOC = Path(__file__).resolve().parent.parent / "docs" / "plugins.md"
BIN = Path(sys.executable).parent


def blocks(text: str) -> tuple[dict[str, str], dict[str, str]]:
    """(path -> content of every ``<!-- file: path -->`` block, marker -> command)."""
    files, commands = {}, {}
    pat = re.compile(r"<!-- (file: (?P<path>\S+)|(?P<cmd>sweep|report|bench)) -->\n"
                     r"```\w*\n(?P<body>.*?)```", re.S)
    for m in pat.finditer(text):
        if m["path"]:
            files[m["path"]] = m["body"]
        else:
            commands[m["cmd"]] = m["body"].strip()
    return files, commands


def test_the_page_has_the_files_and_commands_it_promises():
    files, commands = blocks(DOC.read_text())
    assert {"nhstab-supertwisting/pyproject.toml",
            "nhstab-supertwisting/nhstab_supertwisting/__init__.py",
            "nhstab-supertwisting/nhstab_supertwisting/conf/__init__.py",
            "nhstab-supertwisting/nhstab_supertwisting/conf/controller/super_twisting.yaml",
            "nhstab-supertwisting/test_super_twisting.py",
            "nhstab-supertwisting/bench_super_twisting.py"} <= set(files)
    assert set(commands) == {"sweep", "report", "bench"}


def _run(cmd: list[str], cwd: Path, env: dict) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, (cmd, proc.stdout[-1500:], proc.stderr[-3000:])
    return proc


@pytest.mark.slow
def test_plugins_page_end_to_end(tmp_path):
    files, commands = blocks(DOC.read_text())
    for rel, body in files.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(body)
    site = tmp_path / "site"
    env = dict(os.environ, PYTHONPATH=str(site))
    env.pop("HYDRA_FULL_ERROR", None)
    _run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
          "--target", str(site), str(tmp_path / "nhstab-supertwisting")], tmp_path, env)
    _run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
          str(tmp_path / "nhstab-supertwisting" / "test_super_twisting.py")], tmp_path, env)
    store = ["store.root=" + str(tmp_path / "res")]
    sweep = shlex.split(commands["sweep"])
    assert sweep[0] == "nhstab-run"
    _run([str(BIN / "nhstab-run"), *sweep[1:], *store], tmp_path, env)
    runs = Store(tmp_path / "res").load_runs()
    assert len(runs) == 6 and set(runs["status"]) == {"ok"}, runs[["controller", "status"]]
    sta = runs[runs["controller"] == "super_twisting"]
    assert set(sta["fidelity"]) == {"thesis", "chained", "physical"}
    assert sta["chattering_tv_v2"].notna().all() and sta["peak_force"].notna().sum() == 1
    report = shlex.split(commands["report"])
    assert report[0] == "nhstab"
    _run([str(BIN / "nhstab"), report[1], "--store", str(tmp_path / "res"), *report[2:]],
         tmp_path, env)
    html = (tmp_path / "sta-vs-asmc.html").read_text()
    assert "super_twisting" in html and "<svg" in html
    bench = shlex.split(commands["bench"])
    assert bench[0] == "python"
    # the page's benchmark, on a small batch (the last of a repeated option wins)
    out = _run([sys.executable, *bench[1:], "--runs", "20", "--horizon", "0.5", "--repeat", "1"],
               tmp_path, env).stdout
    assert "super_twisting / asmc: " in out and "asmc: best of 1" in out, out


def test_the_example_package_is_the_page():
    """examples/nhstab-supertwisting holds exactly the files docs/plugins.md shows."""
    files, _ = blocks(DOC.read_text())
    examples = DOC.parent.parent / "examples"
    for rel, body in files.items():
        assert (examples / rel).read_text() == body, rel
    on_disk = {p.relative_to(examples).as_posix()
               for p in (examples / "nhstab-supertwisting").rglob("*") if p.is_file()
               and "__pycache__" not in p.parts and ".egg-info" not in p.as_posix()}
    assert on_disk == set(files)


ROOT = DOC.parent.parent
STA_PAGE = ROOT / "docs" / "laws" / "super_twisting.md"


@pytest.mark.slow
def test_super_twisting_comparison_is_what_its_script_gives(tmp_path):
    """docs/laws/super_twisting.md's comparison with asmc is what tools/sta_table.py gives from
    a fresh store: the installed example plug-in runs every thesis ASMC case at all three
    fidelities through a sweep and the store; a report renders the sweep; a page whose numbers
    drift fails the check."""
    pytest.importorskip("nhstab_supertwisting", reason="needs the example plug-in: "
                        "pip install -e examples/nhstab-supertwisting")
    res = tmp_path / "res"
    script = [sys.executable, str(ROOT / "tools" / "sta_table.py"), "--store", str(res)]
    proc = subprocess.run([*script, "--check"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, (proc.stdout[-4000:], proc.stderr[-3000:])
    runs = Store(res).load_runs()
    assert len(runs) == 36 and set(runs["status"]) == {"ok"}
    assert set(runs["fidelity"]) == {"thesis", "chained", "physical"}
    assert (runs.groupby("controller")["fidelity"].nunique() == 3).all()
    _run([str(BIN / "nhstab"), "report", "--store", str(res), "--sweep", "sta-vs-asmc-sampled",
          "-o", str(tmp_path / "sta.html")], tmp_path, dict(os.environ))
    html = (tmp_path / "sta.html").read_text()
    assert "super_twisting" in html and "physical" in html and "<svg" in html
    drifted = tmp_path / "drifted.md"
    text = STA_PAGE.read_text()
    cell = "| asmc_fl_3 | thesis | positional | super_twisting | "
    assert text.count(cell) == 2
    drifted.write_text(text.replace(cell, cell + "9", 1))
    proc = subprocess.run([*script, "--check", "--page", str(drifted)], cwd=tmp_path,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 1 and "differs from the stored runs" in proc.stdout, proc.stdout
