"""Template of a law's part of the batch-major loop: one copy is generated per law (and per
set of its constants).

Never imported as it stands: :mod:`nhstab.kernels` writes the header below with every line
tagged ``# bound: <role>`` replaced by the law's compiled ``law`` and ``update`` and the law's
module globals it binds as constants (:attr:`nhstab.kernels.Features.constants`: its switch
kind, its loop bounds; the law is then a copy of itself over those globals,
:func:`~nhstab._numba_pipeline.with_constants`), followed by everything after the
END-OF-HEADER marker, into a cache file keyed by the hash of every file involved, and imports
it. Its two functions, ``part(fid, t, arena, off, fv, n)`` (:data:`nhstab.kernel.PART_SIG`),
are the law written for one run wrapped in a loop over a chunk's runs, compiled once per law
and cached by numba; the batch-major loop (:mod:`nhstab.chunk_loop`) calls them through a
function pointer (docs/simulator.md, "Compile once per part").
"""

import numpy as np
from numba import njit

from nhstab._numba_pipeline import KernelPipeline, column, with_constants
from nhstab.controllers.linear import law as _law  # bound: law
from nhstab.kernel import CHUNK, FV, SLOT, chained_inputs, clip
from nhstab.kernels import no_update as _update  # bound: update

#: the law's module globals this part binds as constants (its switch kind, its loop bounds:
#: the law's ``kernel_constants``), so that LLVM prunes the other paths
_LAW_CONSTANTS = ()  # bound: law_constants
_law = with_constants(_law, _LAW_CONSTANTS)

# END-OF-HEADER


@njit(cache=True, error_model="numpy", nogil=True, pipeline_class=KernelPipeline)
def law_chunk(fid, ts, arena, off, fv, n):
    """The law and the delivered inputs of every run of a chunk at stage time ``ts``.

    What the law reads it takes from the loop's ONE arena (row offsets ``off``, views made
    here: views passed as separate arguments would each need a run-time overlap check, and
    LLVM gives up); what it writes (inputs, controller state derivative, internals, its
    scratch) goes to arrays allocated here, which LLVM knows overlap nothing, so the loop over
    the runs needs no run-time overlap check; they are copied into the arena after it
    (docs/simulator.md, "The law's loop as a function of its own")."""
    o_u, o_dz, o_aux, o_work = off[SLOT.u], off[SLOT.dz], off[SLOT.aux], off[SLOT.work]
    nz, n_aux, n_work, nierr = off[SLOT.nz], off[SLOT.n_aux], off[SLOT.n_work], off[SLOT.nierr]
    TF = arena[off[SLOT.tf]:off[SLOT.tf] + off[SLOT.n_tf]]
    XL = arena[off[SLOT.x]:off[SLOT.x] + 6]
    ZL = arena[off[SLOT.z]:off[SLOT.z] + nz]
    CPL = arena[off[SLOT.cp]:off[SLOT.cp] + off[SLOT.n_cp]]
    IE = arena[off[SLOT.ierr]:off[SLOT.ierr] + nierr * 3].reshape((nierr, 3, CHUNK))
    vmax = fv[FV.vmax0:FV.vmax2 + 1]
    UL = np.empty((3, CHUNK))
    DZL = np.empty((nz, CHUNK))
    AUXL = np.empty((n_aux, CHUNK))
    WL = np.empty((n_work, CHUNK))
    for i in range(n_work):
        for b in range(n):
            WL[i, b] = arena[o_work + i, b]
    for i in range(n_aux):
        for b in range(n):
            AUXL[i, b] = arena[o_aux + i, b]
    for i in range(nz):
        for b in range(n):
            DZL[i, b] = arena[o_dz + i, b]
    # the law, the input errors and the clip in three loops, each run's operations in the
    # same order as the run-by-run loop's: LLVM does not unswitch the input-error and clip
    # branches out of one loop, and a loop holding them does not vectorize
    for b in range(n):
        _law(ts, column(TF, b), column(XL, b), column(ZL, b), column(CPL, b), column(UL, b),
             column(DZL, b), column(AUXL, b), column(WL, b))
    if fid != 2 and nierr > 0:
        for b in range(n):
            chained_inputs(fid, column(IE, b), column(UL, b))
    if off[SLOT.clip_v] != 0:
        for i in range(3):
            for b in range(n):
                UL[i, b] = clip(UL[i, b], vmax[i])
    for i in range(3):
        for b in range(n):
            arena[o_u + i, b] = UL[i, b]
    for i in range(nz):
        for b in range(n):
            arena[o_dz + i, b] = DZL[i, b]
    for i in range(n_aux):
        for b in range(n):
            arena[o_aux + i, b] = AUXL[i, b]
    for i in range(n_work):
        for b in range(n):
            arena[o_work + i, b] = WL[i, b]


@njit(cache=True, error_model="numpy", nogil=True, pipeline_class=KernelPipeline)
def update_chunk(fid, t, arena, off, fv, n):
    """The law's discrete update (its ``update``; nothing for a law without discrete state)
    of every running run of the chunk: the controller state rows ``z`` from the measured state
    rows ``src``, ``first`` at the first step."""
    X = arena[off[SLOT.src]:off[SLOT.src] + 6]
    Z = arena[off[SLOT.z]:off[SLOT.z] + off[SLOT.nz]]
    CP = arena[off[SLOT.cp]:off[SLOT.cp] + off[SLOT.n_cp]]
    ACT = arena[off[SLOT.act]]
    first = off[SLOT.first] != 0
    for b in range(n):
        if ACT[b] != 0.0:
            _update(t, column(X, b), column(Z, b), column(CP, b), first)
