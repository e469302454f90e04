"""nhstab.kernels: per-law kernels, their cache key, and the compile message (issues 9, 10)."""

from __future__ import annotations

import nhstab
from nhstab import kernels


def test_compile_message_says_what_and_how_long_then_progress(monkeypatch):
    """A cold start is not silent: one line naming the laws and a rough duration, then one line
    per kernel compiled; a warm start says nothing."""
    compiled = set()
    monkeypatch.setattr(kernels, "is_compiled", lambda cls: cls in compiled)
    monkeypatch.setattr(kernels, "compile_one", lambda cls: compiled.add(cls) or 12.0)
    monkeypatch.setattr(kernels.os, "cpu_count", lambda: 1)
    lines: list[str] = []
    done = kernels.compile_kernels([nhstab.ASMC, nhstab.Backstepping, nhstab.ASMC], lines.append)
    assert done == {"asmc": 12.0, "backstepping": 12.0}
    assert lines[0].startswith("compiling the simulation kernel of asmc, backstepping")
    assert f"about {2 * kernels.COMPILE_ESTIMATE_S} s" in lines[0]
    assert lines[1:] == ["  compiled asmc (1/2) in 12 s", "  compiled backstepping (2/2) in 12 s"]
    lines.clear()
    assert kernels.compile_kernels([nhstab.ASMC], lines.append) == {}
    assert lines == []


def test_kernel_key_differs_per_law_and_the_source_names_the_law():
    assert kernels.kernel_key(nhstab.ASMC) != kernels.kernel_key(nhstab.ASMCBF)
    src = kernels._source("nhstab.controllers.asmc", False)
    assert "from nhstab.controllers.asmc import law as _law" in src
    assert "from nhstab.kernels import no_update as _update" in src
    src = kernels._source("nhstab.controllers.sigma_process", True)
    assert "from nhstab.controllers.sigma_process import update as _update" in src
