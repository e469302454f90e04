"""What nhstab-run says while it runs (issue 25): each line once, the numbers it means."""

from __future__ import annotations

import copy

from runner_util import PLAIN_BS

from runner.execute import run_and_store


def test_memory_budget_split_is_said_once_for_all_laws(tmp_path, capsys):
    """A batch split to stay within the memory budget was announced once per law and plant
    (two identical lines for a two-law sweep), and a budget of 0.5 MiB read "0 MiB"."""
    exps = []
    for k in range(12):
        for fid in ("thesis", "chained"):  # two batches: the fidelity is part of the batch key
            e = copy.deepcopy(PLAIN_BS)
            e["ic"]["values"][0] = 0.1 + 0.01 * k
            e["fidelity"], e["sim"] = fid, {"horizon": 2.0}
            exps.append(e)
    run_and_store(tmp_path / "st", exps, memory_budget_mb=0.05)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "memory budget" in ln]
    assert len(lines) == 1, lines
    assert lines[0].startswith("24 runs need") and "of 0.05 MiB" in lines[0]


def test_a_runs_summary_line_names_its_fidelity(tmp_path):
    """Issue 25: "ok (settling_s = 2 s)" read as real stabilization at fidelity thesis, where
    the virtual input w is applied."""
    import subprocess

    from runner_util import NHSTAB_RUN, env

    out = subprocess.run([*NHSTAB_RUN, "case=bs_ppr_1", "sim.horizon=0.2",
                          f"store.root={tmp_path / 'st'}", f"hydra.run.dir={tmp_path / 'o'}"],
                         cwd=tmp_path, capture_output=True, text=True, env=env(), timeout=300)
    assert out.returncode == 0, out.stderr
    line = [ln for ln in (out.stdout + out.stderr).splitlines() if ln.startswith("run ")][-1]
    assert ": ok at fidelity thesis (the virtual input w applied) (" in line


def test_a_misspelled_key_names_the_known_keys_at_the_first_error(tmp_path):
    """Issue 25: ``controller.kk1=2`` got Hydra's hint "use +controller.kk1=2", which then
    failed with "unknown key(s) kk1 for nhstab.ASMC": a second error for one typo."""
    import subprocess

    from runner_util import NHSTAB_RUN, env

    for sweep in ([], ["-m"]):
        out = subprocess.run([*NHSTAB_RUN, *sweep, "controller=asmc", "controller.kk1=2",
                              f"store.root={tmp_path / 'st'}", f"hydra.run.dir={tmp_path / 'o'}",
                              f"hydra.sweep.dir={tmp_path / 'm'}"], cwd=tmp_path,
                             capture_output=True, text=True, env=env(), timeout=300)
        assert out.returncode == 2, out.stderr
        assert out.stderr.strip().splitlines() == [
            "nhstab-run: error: controller.kk1=2: controller has no key 'kk1' (known: k1, k2,"
            " k3, k4, k5, c1, c2, switch, adaptation)"], out.stderr
        assert not (tmp_path / "st").exists()
