"""``hydra/launcher=ray`` with current Ray (issue 14; docs/cluster.md, "Ray").

The launcher is hydra-ray-launcher, nhstab's optional extra ``ray`` (CI installs it:
CI_EXTRAS in .ci/common.sh). ``hydra.launcher.ray.init.address`` stays null, so the sweep
starts a local Ray instance on this machine and stops it when it ends. Without the extra the
test is skipped, saying what to install; CI refuses the skip (tests/conftest.py).
"""

from __future__ import annotations

import importlib.util
import subprocess

import pytest
from runner_util import NHSTAB_RUN, assert_stored_once, env

pytestmark = pytest.mark.slow


def _need_ray() -> None:
    if importlib.util.find_spec("hydra_plugins.hydra_ray_launcher") is None:
        pytest.skip("needs the ray extra (hydra-ray-launcher): pip install -e '.[ray]'")


def test_ray_launcher_runs_a_sweep_on_a_local_ray(tmp_path):
    _need_ray()
    root = tmp_path / "res"
    cmd = [*NHSTAB_RUN, "-m", "hydra/launcher=ray", "plant=free_link", "controller=asmc",
           "ic=random_box", "ic.seed=range(3)", "sim.horizon=0.2", f"store.root={root}",
           f"hydra.run.dir={tmp_path / 'out'}", f"hydra.sweep.dir={tmp_path / 'multirun'}"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env())
    stdout, stderr = proc.communicate(timeout=600)
    out = stdout + stderr
    assert proc.returncode == 0, out
    assert "Ray Launcher is launching 3 jobs" in out, out
    assert "3 ok, 0 diverged, 0 left_domain, 0 failed, 0 skipped" in stdout, out
    runs = assert_stored_once(root, 3)
    # the runs were simulated and stored by Ray's worker processes, not by nhstab-run
    assert proc.pid not in set(runs.pid), (proc.pid, list(runs.pid))
    again = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, env=env(),
                           timeout=600)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "nothing to run: every run of the sweep is already stored" in again.stdout
