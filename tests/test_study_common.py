"""runner.studies._common: the sweep id, command line, progress and result every study shares."""

from __future__ import annotations

import io
import re

import pytest

from runner.studies._common import (
    StudyResult,
    command_line,
    progress_line,
    progress_printer,
    record_sweep,
    study_sweep_id,
)


def test_sweep_id_is_the_planners_format_prefixed_by_the_study():
    sid = study_sweep_id("robustness")
    assert re.fullmatch(r"robustness-\d{8}T\d{6}Z-[0-9a-f]{6}", sid)
    assert study_sweep_id("tune-demo").startswith("tune-demo-")
    assert sid != study_sweep_id("robustness")  # the random part
    for bad in ("", "a b", "a/b"):
        with pytest.raises(ValueError, match="kind"):
            study_sweep_id(bad)


def test_command_line_is_what_was_typed_or_the_commands_name():
    assert command_line("robustness", ["nhstab", "robustness", "--draws", "20"]) == \
        "nhstab robustness --draws 20"
    assert command_line("robustness", ["pytest", "-q"]) == "nhstab robustness"
    assert command_line("tune", ["nhstab", "reproduce"]) == "nhstab tune"


def test_progress_prints_one_line_per_step():
    buf = io.StringIO()
    progress_printer("reproduce", buf)(3, 10)
    assert buf.getvalue() == progress_line("reproduce", 3, 10) + "\n" == \
        "reproduce: 3 of 10 run(s) planned so far are stored\n"


def test_record_sweep_writes_the_finished_manifest_with_distinct_ids():
    seen = {}

    class Store:
        def write_sweep_manifest(self, sweep_id, ids, info):
            seen.update(sweep_id=sweep_id, ids=ids, info=info)

    res = StudyResult("reproduce", "reproduce-x", ["a", "b", "a"], ran=1, skipped=2)
    record_sweep(Store(), res, command="nhstab reproduce", n_jobs=3, options={"k": 1})
    assert seen == {"sweep_id": "reproduce-x", "ids": ["a", "b"], "info": {
        "command": "nhstab reproduce", "kind": "reproduce", "n_jobs": 3, "state": "finished",
        "ran": 1, "skipped": 2, "options": {"k": 1}}}
    assert res.n_runs == 2
