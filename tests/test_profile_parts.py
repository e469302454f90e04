"""benchmarks/profile_parts.py's one use of numba's private API still works: the object code of
the parts numba loads from its cache is kept, and every part's symbols resolve to addresses
(what lets the profile map perf's samples; perf itself is not needed here)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from runner_util import env

BENCH = Path(__file__).resolve().parent.parent / "benchmarks"

_CODE = """
import json, sys, tempfile
from pathlib import Path
sys.path.insert(0, sys.argv[1])
import profile_parts
kept = profile_parts.capture_object_code()
profile_parts._common.target1(4, horizon=0.01)()
rows = profile_parts.symbols(kept, Path(tempfile.mkdtemp()))
print(json.dumps(rows))
"""


@pytest.mark.slow  # two processes, each loading target 1's parts (a compile on a cold cache)
def test_the_parts_object_code_is_kept_and_their_symbols_resolve():
    warm = [sys.executable, str(BENCH / "profile_parts.py"), "--runs", "4", "--horizon",
            "0.01", "--warm-only"]
    subprocess.run(warm, check=True, env=env(), timeout=600)
    out = subprocess.run([sys.executable, "-c", _CODE, str(BENCH)], capture_output=True,
                         text=True, env=env(), timeout=600, check=True).stdout
    rows = json.loads(out.splitlines()[-1])
    parts = {r["part"] for r in rows}
    assert {"run_chunk", "law_chunk", "derivative_chunk", "chart_chunk"} <= parts, parts
    assert all(r["address"] > 0 and r["size"] > 0 for r in rows)
    for part in ("run_chunk", "law_chunk"):
        (obj,) = {r["object"] for r in rows if r["part"] == part}
        assert Path(obj).stat().st_size > 1000
