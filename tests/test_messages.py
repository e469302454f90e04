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
