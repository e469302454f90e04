"""Test plug-in packages: written into a temporary directory with a ``.dist-info`` holding their
entry points (what an installed distribution is to ``importlib.metadata``), put on
``sys.path``; shared by tests/test_plugins.py (laws) and tests/test_plant_plugins.py (plants).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from nhstab import kernels, metrics, registry


def write_package(root: Path, pkg: str, modules: dict[str, str], entry_points: str,
                  version: str = "0.1") -> Path:
    """Package ``pkg`` (``modules``: file stem -> source) and its dist-info under ``root``."""
    d = root / pkg
    d.mkdir(parents=True, exist_ok=True)
    (d / "__init__.py").write_text('"""A test plug-in package."""\n')
    for stem, src in modules.items():
        (d / f"{stem}.py").write_text(src)
    info = root / f"{pkg}-{version}.dist-info"
    info.mkdir(exist_ok=True)
    (info / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {pkg.replace('_', '-')}\nVersion: {version}\n")
    (info / "entry_points.txt").write_text(entry_points)
    return root


def clear_caches() -> None:
    for fn in (registry.plugins, registry._resolve_plugin, registry.plugin_provenance,
               metrics.plugin_metrics, metrics.plugin_key):
        fn.cache_clear()
    kernels.clear_caches()


def on_path(root: Path, pkg: str):
    """Generator for a fixture: ``root`` on sys.path with fresh registry caches, then undone."""
    sys.path.insert(0, str(root))
    clear_caches()
    yield root
    sys.path.remove(str(root))
    for name in [m for m in sys.modules if m.startswith(pkg)]:
        del sys.modules[name]
    clear_caches()


def probe(root: Path, code: str) -> list:
    """Run ``code`` in a fresh interpreter with ``root`` on PYTHONPATH; its last line as JSON."""
    env = dict(os.environ, PYTHONPATH=str(root))
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])
