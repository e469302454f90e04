"""An installed plug-in's configs are found by installing it (hydra_plugins/nhstab_plugin_configs,
docs/plugins.md): its ``nhstab.configs`` entry point puts its package of config groups on
Hydra's search path, with no ``--config-dir``; a plug-in law installed without one is named
in the error with what makes its config visible."""

from __future__ import annotations

import subprocess
import sys

import pytest
from plugin_util import on_path, write_package

LAW = """_target_: nhstab.ASMC
k1: 1.5
"""


@pytest.fixture
def installed(tmp_path):
    root = write_package(tmp_path, "cfg_plugin", {}, """\
[nhstab.controllers]
cfg_law = nhstab.controllers.asmc:ASMC
bare_law = nhstab.controllers.asmc:ASMC

[nhstab.configs]
cfg_plugin = cfg_plugin.conf
""")
    (root / "cfg_plugin" / "conf" / "controller").mkdir(parents=True)
    (root / "cfg_plugin" / "conf" / "controller" / "cfg_law.yaml").write_text(LAW)
    yield from on_path(root, "cfg_plugin")


def test_an_installed_plugins_config_group_is_on_the_search_path(installed):
    from runner.compose import compose_container, hydra_context, plugin_config_packages

    assert plugin_config_packages()["cfg_plugin"] == "cfg_plugin.conf"
    with hydra_context():
        container, choices = compose_container(["controller=cfg_law"])
        assert choices["controller"] == "cfg_law"
        assert container["controller"]["k1"] == 1.5
        # nhstab's own options come first and stay as they are
        container, _ = compose_container(["controller=asmc"])
        assert container["controller"]["_target_"] == "nhstab.ASMC"


def test_a_plugin_law_without_a_config_says_how_to_make_it_visible(installed, capsys):
    from runner.compose import (
        COMPOSE_ERRORS,
        bad_input,
        compose_container,
        describe_error,
        hydra_context,
    )

    with hydra_context(), pytest.raises(COMPOSE_ERRORS) as err:
        compose_container(["controller=bare_law"])
    assert bad_input(describe_error(err.value)) == 2
    line = capsys.readouterr().err.strip()
    assert "\n" not in line and "Could not find 'controller/bare_law'" in line
    assert "plug-in 'bare_law'" in line and "nhstab.configs" in line
    assert "--config-dir DIR (DIR/controller/bare_law.yaml)" in line


def test_an_unknown_option_that_is_no_plugin_gets_no_hint(capsys):
    from runner.compose import bad_input

    bad_input("Could not find 'controller/nope'. Available options in 'controller': asmc.")
    assert "plug-in" not in capsys.readouterr().err


def test_the_example_plugin_runs_by_name_after_pip_install(tmp_path):
    """Needs the example plug-in (examples/nhstab-supertwisting) installed; CI installs it.
    With a ``--config-dir`` too, Hydra checks every source: a plug-in's config groups without
    an ``__init__.py`` warned "provider=nhstab-plugin:nhstab_supertwisting ... is not
    available" (here an error)."""
    pytest.importorskip("nhstab_supertwisting", reason="needs the example plug-in: pip install -e "
                        "examples/nhstab-supertwisting")
    code = ("from runner.compose import compose_container, config_dir_override, hydra_context\n"
            "with hydra_context():\n"
            "    c, _ = compose_container(['controller=super_twisting',"
            " *config_dir_override('.')])\n"
            "print(c['controller']['_target_'])")
    proc = subprocess.run([sys.executable, "-W", "error:provider=nhstab-plugin:UserWarning",
                           "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "super_twisting"


def test_a_runner_without_plugin_configs_first_on_the_path_breaks_no_hydra_app(tmp_path):
    """The search-path plug-in runs for every Hydra app in the environment. With another
    ``runner`` first on the path (an older nhstab, as the benchmarks' reference checkout is,
    or another project's package of that name) it adds nothing, and the app composes."""
    (tmp_path / "runner").mkdir()
    (tmp_path / "runner" / "__init__.py").write_text("")
    (tmp_path / "runner" / "compose.py").write_text("# no plugin_config_packages here\n")
    (tmp_path / "conf").mkdir()
    (tmp_path / "conf" / "config.yaml").write_text("a: 1\n")
    code = ("from hydra import compose, initialize_config_dir\n"
            f"with initialize_config_dir(config_dir={str(tmp_path / 'conf')!r},"
            " version_base='1.3'):\n"
            "    print(compose('config').a)\n")
    import os

    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(tmp_path)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "1"
