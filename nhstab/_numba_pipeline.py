"""The one place nhstab uses numba internals: a compiler pipeline with copy propagation, a
reference-count-free column view for the batch-major kernel (:func:`column`), and a select
that stays one (:func:`select`).

Why (docs/benchmarks.md, "Issue 10: the 5x regression"): a function compiled with
``inline="always"`` is inlined at numba's IR level, where each of its parameters becomes a copy
``param = caller_var``. For an array that copy is an atomic reference-count increment, and its
end a decrement; LLVM's reference-count pruning (numba's ``refprune`` pass) removed only some of
them in the kernel's loop. The closed loop inlines ``evaluate`` (19 array parameters) and the
law (8) at every stage, so a serial kernel paid ~54 atomic operations per stage, ~5x its
arithmetic. numba's ``parallel=True`` hides this: its parfor pass runs copy propagation
(``numba.core.ir_utils.simplify``) on the loop body, so no copy and no reference count is left.
:class:`KernelPipeline` runs numba's copy propagation on a serial function, after type
inference, so the kernel keeps the serial loop (a third of the compile time of ``parallel=True``)
without the reference counts. It propagates array copies only (the full ``simplify`` took
3.3-3.7 s of a 17-20 s compile; restricted to arrays, 0.8 s, the per-run cost and the numbers
unchanged: docs/benchmarks.md, "Copy propagation: the 5x regression").

Private numba API used here and nowhere else: ``numba.core.compiler.CompilerBase``,
``DefaultPassBuilder``, ``numba.core.compiler_machinery``, ``numba.core.ir`` and
``numba.core.ir_utils.copy_propagate`` / ``apply_copy_propagate`` / ``get_name_var_table``
(tests/test_kernels.py checks the pipeline compiles and removes the copies); for
:func:`column`, ``numba.core.cgutils`` and ``numba.np.arrayobj.make_array`` /
``populate_array``.
"""

from __future__ import annotations

import types as _pytypes

from numba import njit
from numba.core import cgutils, ir, ir_utils, types
from numba.core.compiler import CompilerBase, DefaultPassBuilder
from numba.core.compiler_machinery import FunctionPass, register_pass
from numba.core.typed_passes import NopythonRewrites
from numba.extending import intrinsic
from numba.np.arrayobj import make_array, populate_array

__all__ = ["KernelPipeline", "column", "rows", "select", "with_constants"]


class _ArraysOnly(dict):
    """A typemap view for numba's copy analysis in which only array copies are copies.

    ``get_block_copies`` treats ``a = b`` as a copy when ``typemap[a] == typemap[b]``; every
    other variable is given a type of its own here, so the data-flow sets hold the few array
    copies only (the phi nodes stripped before this pass leave thousands of scalar copies, which
    made the full analysis cost 2.7 s of a 17 s compile: docs/benchmarks.md).
    """

    def __missing__(self, name):
        return ("not an array", name)


def _array_typemap(typemap) -> _ArraysOnly:
    return _ArraysOnly({k: v for k, v in typemap.items() if isinstance(v, types.Array)})


def _drop_dead_array_copies(blocks, typemap) -> int:
    """Remove ``a = b`` array copies whose target is read nowhere any more; how many."""
    removed = 0
    while True:
        used = {v.name for blk in blocks.values() for st in blk.body
                if not (isinstance(st, ir.Assign) and isinstance(st.value, ir.Var))
                for v in st.list_vars()}
        used |= {st.value.name for blk in blocks.values() for st in blk.body
                 if isinstance(st, ir.Assign) and isinstance(st.value, ir.Var)}
        n = removed
        for blk in blocks.values():
            keep = [st for st in blk.body
                    if not (isinstance(st, ir.Assign) and isinstance(st.value, ir.Var)
                            and isinstance(typemap.get(st.target.name), types.Array)
                            and st.target.name not in used)]
            removed += len(blk.body) - len(keep)
            blk.body = keep
        if removed == n:
            return removed


@register_pass(mutates_CFG=True, analysis_only=False)
class CopyPropagation(FunctionPass):
    """Replace array copies by their source and drop the dead copies, as parfors do, with
    numba's own copy analysis restricted to arrays (:class:`_ArraysOnly`)."""

    _name = "nhstab_copy_propagation"

    def __init__(self):
        FunctionPass.__init__(self)

    def run_pass(self, state):
        blocks = state.func_ir.blocks
        arrays = _array_typemap(state.typemap)
        in_copies, _ = ir_utils.copy_propagate(blocks, arrays)
        ir_utils.apply_copy_propagate(blocks, in_copies, ir_utils.get_name_var_table(blocks),
                                      arrays, state.calltypes)
        meta = state.metadata.setdefault("nhstab_copy_propagation", {})
        meta["removed"] = _drop_dead_array_copies(blocks, state.typemap)
        return True


class KernelPipeline(CompilerBase):
    """numba's nopython pipeline plus :class:`CopyPropagation` after its rewrites."""

    def define_pipelines(self):
        pm = DefaultPassBuilder.define_nopython_pipeline(self.state)
        pm.add_pass_after(CopyPropagation, NopythonRewrites)
        pm.finalize()
        return [pm]


@intrinsic
def column(typingctx, arr, b):
    """``arr[..., b]`` as an array of one dimension less, with no reference count.

    The batch-major kernel (:mod:`nhstab.kernel_loop`, ``run_chunk``) keeps a chunk's state as
    ``[channel, run]`` arrays and hands each run's column to a law written for one run. A numba
    slice ``arr[:, b]`` would carry the parent's reference count (two atomic operations per
    view per stage, which also stop LLVM from vectorizing the loop over runs); this view has
    no meminfo (it borrows ``arr``, which outlives it), and its data pointer is a GEP from
    ``arr``'s, so LLVM's loop vectorizer sees that consecutive runs read consecutive addresses.
    """
    if not isinstance(arr, types.Array) or arr.ndim < 2:
        return None
    rettype = types.Array(arr.dtype, arr.ndim - 1, "A")
    sig = rettype(arr, types.intp)

    def codegen(context, builder, signature, args):
        src = make_array(signature.args[0])(context, builder, args[0])
        shapes = cgutils.unpack_tuple(builder, src.shape)
        strides = cgutils.unpack_tuple(builder, src.strides)
        if signature.args[0].layout == "C":
            data = builder.gep(src.data, [args[1]], inbounds=True)
        else:
            raw = builder.bitcast(src.data, cgutils.voidptr_t)
            data = builder.bitcast(builder.gep(raw, [builder.mul(args[1], strides[-1])]),
                                   src.data.type)
        out = make_array(rettype)(context, builder)
        populate_array(out, data=data, shape=cgutils.pack_array(builder, shapes[:-1]),
                       strides=cgutils.pack_array(builder, strides[:-1]),
                       itemsize=src.itemsize, meminfo=None)
        return out._getvalue()

    return sig, codegen


def with_constants(disp, constants: tuple):
    """The IR-inlined law ``disp`` (``inline="always"``) with module globals of its own
    replaced by ``constants`` ((name, value) pairs), as a kernel binds them: numba reads the
    globals of an inlined function from its Python function, so a copy of the function over a
    copy of its globals is the same law with those names constant for LLVM (a switch kind, a
    loop's trip count). No constants: ``disp`` itself. Not cached on its own: it is only
    inlined into the kernel, whose file holds the constants."""
    if not constants:
        return disp
    fn = disp.py_func
    glb = dict(fn.__globals__)
    glb.update(dict(constants))
    copy = _pytypes.FunctionType(fn.__code__, glb, fn.__name__, fn.__defaults__, fn.__closure__)
    copy.__qualname__ = fn.__qualname__
    opts = {k: v for k, v in disp.targetoptions.items() if k not in ("cache", "nopython")}
    return njit(**opts)(copy)


@intrinsic
def select(typingctx, cond, a, b):
    """``a if cond else b`` with both values already computed: one LLVM ``select``.

    A conditional expression compiles to a branch, which LLVM turns back into a ``select``
    only when the work on the branch is small (it sinks a value computed before the branch
    into it, then keeps the branch): a loop over runs with a branch in its body does not
    vectorize. A ``select`` stays one, so the loop's body is straight-line code
    (:func:`nhstab.metrics.metrics_sample`; docs/simulator.md, "Batch-major loop").
    """
    if not isinstance(cond, types.Boolean):
        return None
    ty = typingctx.unify_types(a, b)
    if ty is None:
        return None

    def codegen(context, builder, signature, args):
        c, x, y = args
        return builder.select(c, context.cast(builder, x, signature.args[1], ty),
                              context.cast(builder, y, signature.args[2], ty))

    return ty(cond, a, b), codegen


@intrinsic
def rows(typingctx, arr, start, n):
    """``arr[start:start + n]`` of a one-dimensional array, as a view with no reference count
    and no clamping of the bounds (the caller keeps them inside ``arr``).

    numba's slice clamps its bounds to the array's length, a run-time value in the
    batch-major kernel, so LLVM cannot tell where the view begins; this view's data pointer is
    ``arr``'s plus ``start`` strides, so a view of the same accumulator column at constant
    slots is at a constant distance from the column (:func:`nhstab.metrics.metrics_sample`).
    """
    if not isinstance(arr, types.Array) or arr.ndim != 1:
        return None
    rettype = types.Array(arr.dtype, 1, "A")

    def codegen(context, builder, signature, args):
        src = make_array(signature.args[0])(context, builder, args[0])
        stride = cgutils.unpack_tuple(builder, src.strides)[0]
        raw = builder.bitcast(src.data, cgutils.voidptr_t)
        data = builder.bitcast(builder.gep(raw, [builder.mul(args[1], stride)]), src.data.type)
        out = make_array(rettype)(context, builder)
        populate_array(out, data=data, shape=cgutils.pack_array(builder, [args[2]]),
                       strides=cgutils.pack_array(builder, [stride]), itemsize=src.itemsize,
                       meminfo=None)
        return out._getvalue()

    return rettype(arr, types.intp, types.intp), codegen
