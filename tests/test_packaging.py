"""Packaging (issue 15): dependency ranges, the CI lock and the minimums, license, citation,
``--version``, the Python versions CI tests, and what the built wheel contains.

The wheel's installation outside the checkout (reproduce and a sweep from there) is
``.ci/wheel-check``; the lower-bound environment is ``.ci/minimums``; both run in ``.ci/run``.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import tomllib
import zipfile
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as dist_version
from pathlib import Path

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.utils import canonicalize_name
from packaging.version import Version

import nhstab

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PROJECT = PYPROJECT["project"]
THESIS_TITLE = "Non-Linear Control Techniques for Stabilization of Nonholonomic Systems"


def _ci_setting(name: str) -> str:
    """A plain ``NAME="value"`` line of .ci/common.sh."""
    m = re.search(rf'^{name}="?([^"\n#]*?)"?\s*(#.*)?$', (ROOT / ".ci/common.sh").read_text(),
                  re.M)
    assert m, f".ci/common.sh has no {name}="
    return m.group(1).strip()


CI_EXTRAS = _ci_setting("CI_EXTRAS").split(",")
CI_PYTHONS = _ci_setting("CI_PYTHONS").split()


def _pins(path: Path) -> dict[str, Version]:
    """``name==version`` lines of a constraints file (comments and blank lines skipped)."""
    pins = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            req = Requirement(line)
            (spec,) = req.specifier
            assert spec.operator == "==", f"{path.name}: {line!r} is not an exact pin"
            pins[canonicalize_name(req.name)] = Version(spec.version)
    return pins


def _requirements(*extras: str) -> list[Requirement]:
    reqs = list(PROJECT["dependencies"])
    for extra in extras:
        reqs += PROJECT["optional-dependencies"][extra]
    return [Requirement(r) for r in reqs]


def _direct() -> list[Requirement]:
    return _requirements(*CI_EXTRAS)


# --------------------------------------------------------------------------------------------
# Ranges, lock, minimums
# --------------------------------------------------------------------------------------------
#: upper bounds tighter than the next major, and why
TIGHTER = {
    "hydra-core": ("1.4", "runner/app.py mirrors Hydra 1.3's private run setup"),
    "ruff": ("0.18", "ruff's minor releases change its rules"),
}


def test_dependencies_are_ranges_from_the_tested_minimum_below_the_next_major():
    """``>=LOWEST,<NEXT``: LOWEST is what .ci/minimums tests, NEXT the next major after the
    locked (newest tested) version; 0.x packages below 1.0, with the exceptions above."""
    for req in _requirements(*PROJECT["optional-dependencies"]):
        ops = sorted(s.operator for s in req.specifier)
        assert ops == ["<", ">="], f"{req}: want a range >=LOWEST,<NEXT_MAJOR, no exact pin"
    lock = _pins(ROOT / "requirements/lock.txt")
    for req in _direct():
        name = canonicalize_name(req.name)
        high = next(Version(s.version) for s in req.specifier if s.operator == "<")
        want = (Version(TIGHTER[name][0]) if name in TIGHTER
                else Version(str(lock[name].major + 1)))
        assert high == want, f"{req}: upper bound {high}, want {want} (locked {lock[name]})"


def test_minimums_are_exactly_the_lower_bounds():
    minimums = _pins(ROOT / "requirements/minimums.txt")
    lower = {canonicalize_name(r.name): Version(s.version) for r in _direct()
             for s in r.specifier if s.operator == ">="}
    assert minimums == lower


def test_lock_pins_every_dependency_inside_its_range():
    lock = _pins(ROOT / "requirements/lock.txt")
    for req in _direct():
        name = canonicalize_name(req.name)
        assert name in lock, f"requirements/lock.txt lacks {req.name} (run bash .ci/lock)"
        assert lock[name] in req.specifier, f"lock has {name}=={lock[name]}, outside {req}"
    for tool in _ci_setting("CI_TOOLS").split():
        assert canonicalize_name(tool) in lock, tool
    (backend,) = (Requirement(r) for r in PYPROJECT["build-system"]["requires"])
    assert lock[canonicalize_name(backend.name)] in backend.specifier


@pytest.mark.parametrize("extra", ["", *CI_EXTRAS])
def test_this_environment_satisfies_the_ranges(extra):
    """The dependencies, then each extra CI installs: the README's install has only ``test``,
    so another extra that is absent skips, saying how to install it (CI refuses the skip)."""
    reqs = _requirements(*([extra] if extra else []))
    if extra:
        reqs = [r for r in reqs if r not in _requirements()]
        missing = [r.name for r in reqs if not _installed(r.name)]
        if missing and extra != "test":
            pytest.skip(f"the {extra} extra is not installed ({', '.join(missing)}): "
                        f"pip install -e '.[{extra}]'")
    for req in reqs:
        assert Version(dist_version(req.name)) in req.specifier, req


def _installed(name: str) -> bool:
    try:
        dist_version(name)
    except PackageNotFoundError:
        return False
    return True


# --------------------------------------------------------------------------------------------
# Version, license, citation
# --------------------------------------------------------------------------------------------
def test_version_has_one_source():
    assert "version" in PROJECT["dynamic"] and "version" not in PROJECT
    assert PYPROJECT["tool"]["setuptools"]["dynamic"]["version"] == {
        "attr": "nhstab._provenance.__version__"}
    assert dist_version("nhstab") == nhstab.__version__


@pytest.mark.parametrize("command", ["nhstab", "nhstab-run"])
def test_version_flag_names_version_source_hash_and_installation(command):
    script = Path(sys.executable).with_name(command)
    proc = subprocess.run([str(script), "--version"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    m = re.fullmatch(rf"{command} (\S+) \(source ([0-9a-f]{{16}}); Python (\S+); Hydra (\S+)\) "
                     r"from (.+)\n", proc.stdout)
    assert m, proc.stdout
    assert m.group(1) == nhstab.__version__
    assert m.group(2) == nhstab.source_hash()
    assert m.group(4) == dist_version("hydra-core")
    assert Path(m.group(5)) == Path(nhstab.__file__).resolve().parent


def test_license_is_mit_and_declared():
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License\n")
    assert re.search(r"^Copyright \(c\) \d{4} the nhstab developers$", text, re.M)
    assert PROJECT["license"] == "MIT" and PROJECT["license-files"] == ["LICENSE"]


def test_citation_cites_nhstab_and_the_thesis():
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["type"] == "software"
    assert cff["title"].startswith("nhstab")
    assert cff["version"] == nhstab.__version__
    assert cff["license"] == "MIT"
    assert cff["authors"] == [{"name": "the nhstab developers"}]
    (thesis,) = [r for r in cff["references"] if r["type"] == "thesis"]
    assert thesis["title"] == THESIS_TITLE
    assert thesis["authors"] == [{"family-names": "Hussain", "given-names": "Naveed"}]


# --------------------------------------------------------------------------------------------
# README and CI agree
# --------------------------------------------------------------------------------------------
def _quick_start() -> str:
    text = (ROOT / "README.md").read_text()
    return text.split("## Quick start", 1)[1].split("\n## ", 1)[0]


def _ci_lines(word: str) -> list[str]:
    return [line.strip() for line in (ROOT / ".ci/run").read_text().splitlines()
            if word in line and not line.lstrip().startswith("#")]


def test_readme_and_ci_run_the_same_test_command():
    """CI runs the README's test command as it stands (skips refused through the environment),
    then the slow tests it leaves out."""
    block = _quick_start().split("```bash", 1)[1].split("```", 1)[0]
    (readme_cmd,) = [line.split("#", 1)[0].strip() for line in block.splitlines()
                     if "pytest" in line]
    assert _ci_lines("pytest") == [f'step "tests" {readme_cmd}',
                                   f'step "slow tests" {readme_cmd} -m slow'], readme_cmd
    assert shlex.split(readme_cmd)[:3] == ["python", "-m", "pytest"]
    assert "export NHSTAB_REQUIRE_ALL=1" in _ci_lines("NHSTAB_REQUIRE_ALL")
    assert "-m slow" in _quick_start()  # the README says how to run the slow tests


def test_ci_runs_the_readme_commands_on_a_tested_python():
    """.ci/readme-check runs the Quick start's commands (read from README.md) in a fresh venv
    without the lock, on one of CI_PYTHONS."""
    (line,) = _ci_lines(".ci/readme-check")
    assert 'ci_python "${CI_PYTHONS##* }"' in line, line
    script = (ROOT / ".ci/readme-check").read_text()
    assert "README.md" in script and "$LOCK" not in script and "lock.txt" not in script


def test_python_versions_readme_requires_python_and_ci_agree():
    spec = PROJECT["requires-python"]
    allowed = SpecifierSet(spec)
    tested = [Version(v) for v in CI_PYTHONS]
    assert all(Version(f"{v}.0") in allowed for v in CI_PYTHONS), spec
    below = Version(f"{tested[0].major}.{tested[0].minor - 1}.0")
    above = Version(f"{tested[-1].major}.{tested[-1].minor + 1}.0")
    assert below not in allowed and above not in allowed, f"{spec} allows untested Pythons"
    assert spec == f">={CI_PYTHONS[0]},<{above.major}.{above.minor}"
    words = ", ".join(CI_PYTHONS[:-1]) + f" or {CI_PYTHONS[-1]}"
    assert f"Python {words}" in _quick_start()
    classifiers = {c for c in PROJECT["classifiers"] if c.startswith("Programming Language ::"
                                                                     " Python :: 3.")}
    assert classifiers == {f"Programming Language :: Python :: {v}" for v in CI_PYTHONS}


def test_the_install_check_fails_on_a_source_checkout(tmp_path):
    """.ci/check_installed.py must refuse an editable install (this environment)."""
    if not Path(nhstab.__file__).resolve().is_relative_to(ROOT):
        pytest.skip("nhstab is installed from a wheel here, not from this checkout")
    proc = subprocess.run([sys.executable, str(ROOT / ".ci/check_installed.py"), str(ROOT),
                           nhstab.source_hash()], capture_output=True, text=True,
                          cwd=tmp_path, timeout=120)
    assert proc.returncode == 1
    assert "nhstab imported from" in proc.stderr and "hydra_plugins" in proc.stderr


# --------------------------------------------------------------------------------------------
# The wheel
# --------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_the_wheel_ships_every_module_config_template_and_the_license(tmp_path):
    """Build the wheel (pip, isolated build from pyproject.toml) and read its file list."""
    env = {**os.environ, "PIP_CONSTRAINT": str(ROOT / "requirements/lock.txt")}
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w",
                           str(tmp_path), str(ROOT)], capture_output=True, text=True,
                          env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    (wheel,) = tmp_path.glob("nhstab-*.whl")
    assert wheel.name.startswith(f"nhstab-{nhstab.__version__}-")
    names = set(zipfile.ZipFile(wheel).namelist())
    tracked = subprocess.run(["git", "ls-files", "nhstab", "runner", "reports",
                              "hydra_plugins"], capture_output=True, text=True, cwd=ROOT,
                             check=True).stdout.split()
    want = {p for p in tracked if p.endswith((".py", ".yaml", ".j2"))}
    assert want and want <= names, sorted(want - names)
    assert not {n for n in names if n.startswith(("tests/", "benchmarks/", "docs/"))}
    dist_info = f"nhstab-{nhstab.__version__}.dist-info"
    assert f"{dist_info}/licenses/LICENSE" in names
    meta = zipfile.ZipFile(wheel).read(f"{dist_info}/METADATA").decode()
    assert "License-Expression: MIT" in meta
    (requires_python,) = re.findall(r"^Requires-Python: (.+)$", meta, re.M)
    assert SpecifierSet(requires_python) == SpecifierSet(PROJECT["requires-python"])
    entry = zipfile.ZipFile(wheel).read(f"{dist_info}/entry_points.txt").decode()
    for name, target in PROJECT["scripts"].items():  # the console scripts pyproject declares
        assert f"{name} = {target}" in entry, (name, entry)
