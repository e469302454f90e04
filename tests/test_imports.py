"""Lazy imports (issue 12): `nhstab query` and `nhstab runs` load neither the numerics (numba,
scipy) nor Hydra nor the reports' matplotlib; `import nhstab` alone loads no numba."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("numba", "scipy", "hydra", "omegaconf", "matplotlib", "nhstab.simulate",
         "nhstab.controllers")


def _loaded(code: str, cwd) -> dict[str, bool]:
    probe = (f"{code}\nimport sys, json\n"
             f"print(json.dumps({{m: m in sys.modules for m in {HEAVY!r}}}))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=cwd, capture_output=True, text=True,
                         check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from nhstab.store import Store

    root = tmp_path_factory.mktemp("lazy") / "st"
    Store(root).write_segment([{"run_id": "r1", "status": "ok"}])
    return root


@pytest.mark.parametrize("argv", [["query", "SELECT count(*) AS n FROM runs"],
                                  ["runs", "list"], ["runs", "show", "r1"]])
def test_store_commands_import_only_what_they_use(store, argv):
    code = f"from runner.cli import run\nassert run({[*argv, '--store', str(store)]!r}) == 0"
    loaded = _loaded(code, store.parent)
    assert not any(loaded.values()), {m for m, v in loaded.items() if v}


def test_import_nhstab_is_light_and_its_names_load_on_use(tmp_path):
    loaded = _loaded("import nhstab, nhstab.store", tmp_path)
    assert not any(loaded.values()), {m for m, v in loaded.items() if v}
    loaded = _loaded("import nhstab\nassert nhstab.simulate and nhstab.PPR", tmp_path)
    assert loaded["nhstab.simulate"] and loaded["numba"]
    # the function, not the submodule of the same name, once that is imported too
    loaded = _loaded("import nhstab\nimport nhstab.simulate, nhstab.trajectories\n"
                     "assert callable(nhstab.simulate) and nhstab.simulate.__name__ == "
                     "'simulate'", tmp_path)
    import nhstab

    assert "simulate" in dir(nhstab) and set(nhstab.__all__) <= set(dir(nhstab))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = nhstab.nope


def test_a_fresh_interpreter_knows_every_builtin_target(tmp_path):
    """The registry finds nhstab's classes although nothing loaded them yet (they load lazily:
    a fresh nhstab-run said 'nhstab.PPR: not a nhstab plant class')."""
    code = ("from nhstab.registry import builtin_targets\n"
            "assert {'nhstab.PPR', 'nhstab.FreeLink'} <= set(builtin_targets('plant'))\n"
            "assert 'nhstab.Backstepping' in builtin_targets('controller')")
    _loaded(code, tmp_path)


def test_a_single_run_imports_no_pandas(tmp_path):
    """``nhstab-run case=...`` stores its run without pandas (issue 12: 0.19 s of a 1.7 s
    single run; pyarrow's ``pa.array`` imports it, :mod:`nhstab.store.arrow` does not)."""
    argv = ["case=bs_ppr_1", "sim.horizon=0.5", f"store.root={tmp_path / 'st'}",
            f"hydra.run.dir={tmp_path / 'out'}"]
    code = (f"import sys\nsys.argv = ['nhstab-run', *{argv!r}]\nfrom runner.app import main\n"
            "try:\n    main()\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
            "print('pandas' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "False", out
    from nhstab.store import Store

    runs = Store(tmp_path / "st").load_runs()
    assert list(runs["status"]) == ["ok"] and runs["trajectory_rows"].iloc[0] > 0


def test_a_batched_sweep_and_its_repeat_import_no_pandas(tmp_path):
    """Planning against the store, running and summarizing a sweep need no data frame
    (issue 12: the repeat of a 10,000-run sweep spent 0.2 s of ~2 s importing pandas)."""
    argv = ["-m", "hydra/sweeper=batched", "case=bs_ppr_1", "sim.horizon=0.2",
            "controller.k1=1,2", f"store.root={tmp_path / 'st'}",
            f"hydra.sweep.dir={tmp_path / 'm'}"]
    code = (f"import sys\nsys.argv = ['nhstab-run', *{argv!r}]\nfrom runner.app import main\n"
            "try:\n    main()\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
            "print('pandas' in sys.modules)")
    for expect in ("0 skipped", "2 skipped"):
        out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                             text=True, check=True).stdout
        assert expect in out and out.strip().splitlines()[-1] == "False", out
