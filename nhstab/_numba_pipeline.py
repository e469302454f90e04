"""The one place nhstab uses numba internals: a compiler pipeline with copy propagation.

Why (docs/benchmarks.md, "Issue 10: the 5x regression"): a function compiled with
``inline="always"`` is inlined at numba's IR level, where each of its parameters becomes a copy
``param = caller_var``. For an array that copy is an atomic reference-count increment, and its
end a decrement; LLVM's reference-count pruning (numba's ``refprune`` pass) removed only some of
them in the kernel's loop. The closed loop inlines ``evaluate`` (19 array parameters) and the
law (8) at every stage, so a serial kernel paid ~54 atomic operations per stage, ~5x its
arithmetic. numba's ``parallel=True`` hides this: its parfor pass runs copy propagation
(``numba.core.ir_utils.simplify``) on the loop body, so no copy and no reference count is left.
:class:`KernelPipeline` runs the same copy propagation on a serial function, after type
inference, so the kernel keeps the serial loop (a third of the compile time of ``parallel=True``)
without the reference counts.

Private numba API used here and nowhere else: ``numba.core.compiler.CompilerBase``,
``DefaultPassBuilder``, ``numba.core.compiler_machinery`` and ``numba.core.ir_utils.simplify``
(tests/test_kernels.py checks the pipeline compiles and removes the copies).
"""

from __future__ import annotations

from numba.core import ir_utils
from numba.core.compiler import CompilerBase, DefaultPassBuilder
from numba.core.compiler_machinery import FunctionPass, register_pass
from numba.core.typed_passes import NopythonRewrites

__all__ = ["KernelPipeline"]


@register_pass(mutates_CFG=True, analysis_only=False)
class CopyPropagation(FunctionPass):
    """Replace variable copies by their source (and drop the dead copies), as parfors do."""

    _name = "nhstab_copy_propagation"

    def __init__(self):
        FunctionPass.__init__(self)

    def run_pass(self, state):
        meta = state.metadata.setdefault("nhstab_copy_propagation", {})
        ir_utils.simplify(state.func_ir, state.typemap, state.calltypes, meta)
        return True


class KernelPipeline(CompilerBase):
    """numba's nopython pipeline plus :class:`CopyPropagation` after its rewrites."""

    def define_pipelines(self):
        pm = DefaultPassBuilder.define_nopython_pipeline(self.state)
        pm.add_pass_after(CopyPropagation, NopythonRewrites)
        pm.finalize()
        return [pm]
