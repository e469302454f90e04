"""docs/benchmarks.md's table is what benchmarks/run_all.py writes from the raw figures
committed beside it, so the two cannot drift; and a row is judged only at its target's size."""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import run_all  # noqa: E402


def _block(text: str) -> str:
    start = text.index(run_all.BEGIN)
    return text[start:text.index(run_all.END, start) + len(run_all.END)]


def test_the_table_is_generated_from_the_committed_raw_figures():
    raw = json.loads(run_all.RAW.read_text())
    assert _block(run_all.DOC.read_text()) == run_all.render_table(raw)


def test_every_job_in_the_raw_figures_is_a_job_of_run_all():
    raw = json.loads(run_all.RAW.read_text())
    assert set(raw["jobs"]) <= {j.name for j in run_all.JOBS}


def test_a_row_below_its_target_size_is_not_judged():
    small = run_all._row("t", "21", reference="r", measured="m", ratio=0.1, limit=0.35,
                         size=200, full=10000)
    assert small["met"] is None
    assert "not measured at size" in run_all._fmt_met(small)
    assert run_all._row("t", "21", reference="r", measured="m", ratio=0.4, limit=0.35,
                        size=10000, full=10000)["met"] is False
    assert run_all._row("t", "21", reference="r", measured="m", ratio=0.3, limit=0.35,
                        size=10000, full=10000)["met"] is True


def test_a_trial_run_is_not_judged():
    row = run_all._row("t", "12", reference="r", measured="m", ratio=2.0, limit=3.0, size=1,
                       full=1)
    row.update(met=None, trial_scale=0.02)
    assert run_all._fmt_met(row).startswith("not judged")


def test_write_doc_replaces_only_the_generated_block(tmp_path):
    doc = tmp_path / "b.md"
    doc.write_text(f"# T\n\n{run_all.BEGIN}\nSTALE TABLE\n{run_all.END}\n\nrest\n")
    raw = {"jobs": {}}
    run_all.write_doc(raw, doc)
    text = doc.read_text()
    assert "STALE TABLE" not in text and text.endswith("\n\nrest\n")
    assert _block(text) == run_all.render_table(raw)


def test_no_target_is_claimed_met_without_a_side_by_side_measurement():
    text = run_all.DOC.read_text()
    assert "not side by side" not in text
