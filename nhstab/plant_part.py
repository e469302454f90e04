"""Template of a plant's part of the loop: one copy is generated per plant class.

Never imported as it stands: :mod:`nhstab.kernels` writes the header below with every line
tagged ``# bound: <role>`` replaced by the plant's compiled functions
(:class:`nhstab.plants.PlantFunctions`: ``chart``, ``chart_inv``, ``input_map``, ``dynamics``,
``angle``) and its angle index, followed by everything after the END-OF-HEADER marker, into a
cache file keyed by the hash of every file involved, and imports it. It holds:

- the plant's one-run pieces (notes §1-3): :func:`chained_state`, :func:`physical_forces`,
  :func:`model_derivative`, :func:`theta_from_arg`, :func:`theta_of`, which the per-pair
  kernel (:mod:`nhstab.kernel_loop`: the run-by-run loop and the adaptive path) inlines;
- the same pieces over a chunk of runs, the plant's parts of the batch-major loop
  (:mod:`nhstab.chunk_loop`): :func:`chart_chunk`, :func:`forces_chunk`,
  :func:`derivative_chunk`, :func:`theta_final_chunk`, each ``part(fid, t, arena, off, fv, n)``
  (:data:`nhstab.kernel.PART_SIG`), compiled once per plant and cached by numba, and called by
  the loop through a function pointer (docs/simulator.md, "Compile once per part").

Plant parameters come as two vectors: ``pc`` is what the controller believes (its chart,
inverse chart and input map), ``pd`` the plant's true parameters (its dynamics); they differ
only for a run whose model has a belief of its own (``nhstab.Model.belief``, issue 13).
"""

from numba import njit

from nhstab._numba_pipeline import KernelPipeline, column
from nhstab.kernel import CHUNK, FV, SLOT, chained_derivative, clip
from nhstab.metrics import ACC
from nhstab.plants import fl_angle as _angle  # bound: angle
from nhstab.plants import fl_chart as _chart  # bound: chart
from nhstab.plants import fl_chart_inv as _chart_inv  # bound: chart_inv
from nhstab.plants import fl_dynamics as _dynamics  # bound: dynamics
from nhstab.plants import fl_input_map as _input_map  # bound: input_map

_ANGLE = 2  # bound: angle_index

# END-OF-HEADER


# --------------------------------------------------------------------------------------------
# The plant's pieces for one run (its bound functions; notes §1-3)
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def chained_state(fid, pc, y, x):
    """The chained state of model state y (through the chart at ``physical`` fidelity)."""
    if fid == 2:
        x[0], x[1], x[2], x[3], x[4], x[5] = _chart(pc, y)
    else:
        for i in range(6):
            x[i] = y[i]


@njit(cache=True, error_model="numpy")  # as run_batch, where it was inlined
def chained_state_call(fid, pc, y, x):
    """:func:`chained_state` as a call, where it runs once per run (or per step only with a
    belief): the chart inlined there made the loop's IR, hence its compile, larger for
    nothing (docs/benchmarks.md, "Kernel compile time")."""
    chained_state(fid, pc, y, x)


@njit(cache=True, inline="always")
def theta_from_arg(fid, pc, a):
    """max |theta| from the maximum modulus of :func:`nhstab.kernel.theta_arg`."""
    return a if fid == 2 and _ANGLE >= 0 else abs(_angle(pc, a))


@njit(cache=True)
def theta_of(fid, pc, y, x):
    """The passive angle: the joint coordinate at ``physical``, else the plant's ``angle``."""
    if fid == 2 and _ANGLE >= 0:
        return y[_ANGLE]
    return _angle(pc, x[2])


@njit(cache=True, inline="always")
def physical_forces(pc, y, xm, use_noise, u, fmax, ierr, f):
    """Forces (x component first) that realize (v1, v2) through the input map, as the
    actuators deliver them: ``gain * f + bias`` (:func:`nhstab.kernel.chained_inputs`), then
    clipped.

    The input map is part of the controller: it uses the joint state the controller measures,
    the chart inverse (notes §2–3) of the measured chained state ``xm`` when there is noise
    (``use_noise``), else the joint state ``y`` itself (bit-identical without noise). The
    actuators' error acts on the commanded force, their limit on what they deliver
    (docs/simulator.md, "Input channels").
    """
    if use_noise:
        fx, fy = _input_map(pc, _chart_inv(pc, xm), u[0], u[1])
    else:
        fx, fy = _input_map(pc, y, u[0], u[1])
    if ierr.shape[0] > 0:
        fx = ierr[0, 0] * fx + ierr[1, 0]
        fy = ierr[0, 1] * fy + ierr[1, 1]
    f[0] = clip(fx, fmax[0])
    f[1] = clip(fy, fmax[1])


@njit(cache=True, inline="always")
def model_derivative(fid, pd, bias, y, u, d, f, dy):
    """dy/dt of the model (notes §1–3); at ``physical`` ``f`` must hold the forces already."""
    if fid == 2:
        a0, a1, a2 = _dynamics(pd, y, f[0], f[1], d[0], d[1], d[2])
        dy[0] = y[3]
        dy[1] = y[4]
        dy[2] = y[5]
        dy[3] = a0
        dy[4] = a1
        dy[5] = a2
    else:
        chained_derivative(fid, bias, y, u, d, dy)


# --------------------------------------------------------------------------------------------
# The plant's parts of the batch-major loop: the pieces above over a chunk's runs
# --------------------------------------------------------------------------------------------
@njit(cache=True, error_model="numpy", nogil=True, pipeline_class=KernelPipeline)
def chart_chunk(fid, t, arena, off, fv, n):
    """Rows ``dst`` (6) = the chained state of rows ``src`` through the chart of parameters
    ``p`` (:func:`chained_state`), for every run of the chunk."""
    P = arena[off[SLOT.p]:off[SLOT.p] + off[SLOT.n_p]]
    Y = arena[off[SLOT.src]:off[SLOT.src] + 6]
    X = arena[off[SLOT.dst]:off[SLOT.dst] + 6]
    for b in range(n):
        chained_state(fid, column(P, b), column(Y, b), column(X, b))


@njit(cache=True, error_model="numpy", nogil=True, pipeline_class=KernelPipeline)
def forces_chunk(fid, t, arena, off, fv, n):
    """The delivered forces ``f`` of every run of the chunk (:func:`physical_forces`; the
    ``physical`` fidelity)."""
    PC = arena[off[SLOT.pc]:off[SLOT.pc] + off[SLOT.n_pc]]
    YS = arena[off[SLOT.ys]:off[SLOT.ys] + 6]
    XM = arena[off[SLOT.xm]:off[SLOT.xm] + 6]
    U = arena[off[SLOT.u]:off[SLOT.u] + 3]
    F = arena[off[SLOT.f]:off[SLOT.f] + 2]
    nierr = off[SLOT.nierr]
    IE = arena[off[SLOT.ierr]:off[SLOT.ierr] + nierr * 3].reshape((nierr, 3, CHUNK))
    use_noise = off[SLOT.use_noise] != 0
    fmax = fv[FV.fmax0:FV.fmax1 + 1]
    for b in range(n):
        physical_forces(column(PC, b), column(YS, b), column(XM, b), use_noise, column(U, b),
                        fmax, column(IE, b), column(F, b))


@njit(cache=True, error_model="numpy", nogil=True, pipeline_class=KernelPipeline)
def derivative_chunk(fid, t, arena, off, fv, n):
    """Rows ``k1`` (the model's 6) = dy/dt of every run of the chunk (:func:`model_derivative`)."""
    PD = arena[off[SLOT.pd]:off[SLOT.pd] + off[SLOT.n_pd]]
    YS = arena[off[SLOT.ys]:off[SLOT.ys] + 6]
    U = arena[off[SLOT.u]:off[SLOT.u] + 3]
    D = arena[off[SLOT.d]:off[SLOT.d] + 3]
    F = arena[off[SLOT.f]:off[SLOT.f] + 2]
    K = arena[off[SLOT.k1]:off[SLOT.k1] + 6]
    BIAS = arena[off[SLOT.bias]]
    for b in range(n):
        model_derivative(fid, column(PD, b), BIAS[b], column(YS, b), column(U, b),
                         column(D, b), column(F, b), column(K, b))


@njit(cache=True, error_model="numpy", nogil=True, pipeline_class=KernelPipeline)
def theta_final_chunk(fid, t, arena, off, fv, n):
    """The accumulator's max |theta| slot of every run, from its maximum modulus
    (:func:`theta_from_arg`), once at the end."""
    PD = arena[off[SLOT.pd]:off[SLOT.pd] + off[SLOT.n_pd]]
    M = arena[off[SLOT.macc] + ACC.max_theta]
    for b in range(n):
        M[b] = theta_from_arg(fid, column(PD, b), M[b])
