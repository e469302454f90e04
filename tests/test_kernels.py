"""nhstab.kernels: per-law kernels, their cache key, and the compile message (issues 9, 10)."""

from __future__ import annotations

import nhstab
from nhstab import kernels


def test_compile_message_says_what_and_how_long_then_progress(monkeypatch):
    """A cold start is not silent: one line naming the laws and a rough duration, then one line
    per kernel compiled; a warm start says nothing."""
    compiled = set()
    monkeypatch.setattr(kernels, "is_compiled", lambda *pair: pair in compiled)
    monkeypatch.setattr(kernels, "compile_one", lambda *pair: compiled.add(pair) or 12.0)
    monkeypatch.setattr(kernels.os, "cpu_count", lambda: 1)
    lines: list[str] = []
    done = kernels.compile_kernels([nhstab.ASMC, nhstab.Backstepping, nhstab.ASMC], lines.append)
    assert done == {"asmc-free_link": 12.0, "backstepping-free_link": 12.0}
    assert lines[0].startswith(
        "compiling the simulation kernel of asmc-free_link, backstepping-free_link")
    assert f"about {2 * kernels.COMPILE_ESTIMATE_S} s" in lines[0]
    assert lines[1:] == ["  compiled asmc-free_link (1/2) in 12 s",
                         "  compiled backstepping-free_link (2/2) in 12 s"]
    lines.clear()
    assert kernels.compile_kernels([nhstab.ASMC], lines.append) == {}
    assert lines == []


def test_kernel_key_differs_per_law_and_the_source_names_the_law():
    assert kernels.kernel_key(nhstab.ASMC) != kernels.kernel_key(nhstab.ASMCBF)
    assert kernels.kernel_key(nhstab.ASMC, nhstab.PPR) != kernels.kernel_key(nhstab.ASMC)
    src = kernels._source("nhstab.controllers.asmc", False, nhstab.PPR)
    assert "from nhstab.controllers.asmc import law as _law" in src
    assert "from nhstab.kernels import no_update as _update" in src
    assert "from nhstab.plants import ppr_dynamics as _dynamics" in src
    assert not [line for line in src.partition("# END-OF-HEADER")[0].splitlines()
                if "  # bound: " in line]
    src = kernels._source("nhstab.controllers.sigma_process", True)
    assert "from nhstab.controllers.sigma_process import update as _update" in src


def _array_copies(dispatcher) -> list[str]:
    """Assignments ``array_var = other_var`` left in a compiled function's typed IR."""
    from numba.core import ir

    ann = dispatcher.overloads[dispatcher.signatures[0]].type_annotation
    return [str(st) for blk in ann.blocks.values() for st in blk.body
            if isinstance(st, ir.Assign) and isinstance(st.value, ir.Var)
            and "array" in str(ann.typemap[st.target.name])]


def test_kernel_pipeline_removes_the_copies_inlining_makes():
    """The 5x regression of the per-law kernels (docs/benchmarks.md): an ``inline="always"``
    callee's array parameters become copies of the caller's arrays, each an atomic reference
    count per call; the kernel's pipeline propagates them away, as numba's parfors do."""
    import numpy as np
    from numba import njit

    from nhstab._numba_pipeline import KernelPipeline

    @njit(inline="always")
    def axpy(a, b, c, i):
        c[i] = a[i] * b[i]

    def loop(a, b, c):
        for i in range(a.shape[0]):
            axpy(a, b, c, i)

    plain = njit(loop)
    kernel_like = njit(pipeline_class=KernelPipeline)(loop)
    for fn in (plain, kernel_like):
        a, c = np.arange(4.0), np.zeros(4)
        fn(a, a, c)
        assert c.tolist() == [0.0, 1.0, 4.0, 9.0]
    assert len(_array_copies(plain)) == 3  # numba's own pipeline: the copies are there
    assert _array_copies(kernel_like) == []


def test_generated_kernels_use_the_kernel_pipeline():
    from nhstab._numba_pipeline import KernelPipeline

    mod = kernels.kernel(nhstab.ASMC)
    for fn in (mod.run_batch, mod.evaluate_single):
        assert fn._compiler.pipeline_class is KernelPipeline
