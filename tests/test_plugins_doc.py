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
    pat = re.compile(r"<!-- (file: (?P<path>\S+)|(?P<cmd>sweep|report)) -->\n"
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
            "nhstab-supertwisting/conf/controller/super_twisting.yaml",
            "nhstab-supertwisting/test_super_twisting.py"} <= set(files)
    assert set(commands) == {"sweep", "report"}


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
    assert len(runs) == 4 and set(runs["status"]) == {"ok"}, runs[["controller", "status"]]
    sta = runs[runs["controller"] == "super_twisting"]
    assert len(sta) == 2 and sta["chattering_tv_v2"].notna().all()
    report = shlex.split(commands["report"])
    assert report[0] == "nhstab"
    _run([str(BIN / "nhstab"), report[1], "--store", str(tmp_path / "res"), *report[2:]],
         tmp_path, env)
    html = (tmp_path / "sta-vs-asmc.html").read_text()
    assert "super_twisting" in html and "<svg" in html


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
