"""docs/tuning.md's study figures are what ``nhstab tune`` gives now (tools/tuning_doc.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import tuning_doc  # noqa: E402

pytest.importorskip("optuna", reason="needs the tune extra: pip install -e '.[tune]'")


def test_the_page_has_one_generated_block_per_study_family():
    text = tuning_doc.DOC.read_text(encoding="utf-8")
    for start, end in (tuning_doc.MARKERS, tuning_doc.SIGMA_MARKERS):
        assert text.count(start) == 1 and text.count(end) == 1
        assert text.index(start) < text.index(end)


def test_pareto_keeps_the_non_dominated_trials_only():
    cols = {f"value_{o}": v for o, v in zip(tuning_doc.SIGMA_OBJECTIVES,
                                             ([1, 2, 1, 3], [2, 1, 2, 3], [5, 5, 4, 6]),
                                             strict=True)}
    feasible = pd.DataFrame({"trial": [10, 11, 12, 13], **cols})
    # 12 dominates 10 (equal in two, lower force); 13 is dominated by every other
    assert tuning_doc._pareto(feasible) == [11, 12]


@pytest.mark.slow  # runs the four studies and their references: minutes of CPU
def test_the_figures_are_what_the_studies_give(tmp_path):
    assert tuning_doc.main(["--store", str(tmp_path / "store"), "--check"]) == 0
