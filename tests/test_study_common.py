"""runner.studies._common: the sweep id, command line, progress and result every study shares."""

from __future__ import annotations

import io
import re

import pytest

from runner.studies._common import (
    StudyResult,
    command_errors,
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


def test_command_errors_turn_a_studys_failures_into_its_exit(tmp_path, capsys):
    """One block for every study: bad input is a CommandError (exit 2), Ctrl-C in
    run_and_store is reported and a CommandExit with its code; any other Ctrl-C propagates,
    or with ``resume`` is "between batches" and followed by the resume line."""
    from runner.cli import CommandError, CommandExit
    from runner.interrupts import Interrupted
    from runner.schema import ConfigError

    def outcome(exc: BaseException, **kw) -> BaseException:
        with pytest.raises(BaseException) as info, command_errors("demo", **kw):
            raise exc
        return info.value

    got = outcome(ConfigError("sim.dt = 0: bad"))
    assert type(got) is CommandError and str(got).startswith("sim.dt = 0: bad")
    assert type(outcome(ValueError("x"), own=(ValueError,))) is CommandError
    assert type(outcome(TypeError("x"))) is TypeError  # not a study's error: as it is
    assert type(outcome(KeyboardInterrupt())) is KeyboardInterrupt
    capsys.readouterr()
    got = outcome(KeyboardInterrupt(), resume="run it again")
    assert type(got) is CommandExit and got.args == (130,)
    assert capsys.readouterr().err.splitlines() == ["nhstab demo: interrupted between batches",
                                                    "nhstab demo: run it again"]
    got = outcome(Interrupted(None, []))
    assert type(got) is CommandExit and got.args == (130,)
    assert "nhstab demo: interrupted; nothing was stored" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    with pytest.raises(CommandError, match="--store .*existing file"), command_errors(
            "demo", str(tmp_path / "file")):
        raise AssertionError("the block runs after the store is checked")
