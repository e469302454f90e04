"""Template of the compiled closed loop: one copy is generated per law and plant class.

Never imported as it stands: :mod:`nhstab.kernels` writes, per law (built-in or plug-in) and
plant class (built-in or plug-in), a module made of the header below with every line tagged
``# bound: <role>`` replaced by that law's and that plant's compiled functions and constants,
followed by everything after the END-OF-HEADER marker, into a cache directory keyed by the hash
of every file involved, and imports it. numba then compiles and caches each kernel separately:
the law and the plant's chart, inverse chart, input map and dynamics are called directly (no
dispatch on a law or plant code) and inlined. ``_WANT`` is the parts of the metric
accumulator the kernel computes (:data:`nhstab.metrics.PARTS`; all of them unless the caller
selected metrics): a constant, so the compiler drops the others from the loop. ``_METHOD``,
``_SAMPLED``, ``_NOISE`` and ``_HAS_UPDATE`` are the run-time paths the kernel
carries (:class:`nhstab.kernels.Features`): every site of a path tests its constant first, so
numba's dead-branch pruning removes an unused path before type inference (docs/simulator.md,
"Specialized kernels"). ``_LAW_CONSTANTS`` are module globals of the law bound as constants
(:attr:`nhstab.kernels.Features.constants`: its switch kind, its loop bounds), so that LLVM
drops the code of the other values; the law is then a copy of itself over those globals
(:func:`~nhstab._numba_pipeline.with_constants`).

The loop (technical notes §6-7): :func:`run_batch` integrates a range of the runs of a batch
(the caller runs ranges in parallel threads), the model state and the controller's own state
together, with fixed-step Euler, Heun or RK4; :func:`evaluate` is one evaluation of the
closed loop, shared with the adaptive path (:func:`evaluate_single`). :func:`run_chunk` is
the same loop batch-major (the step loop outside, a chunk of runs per pass, the same numbers
bit for bit; docs/simulator.md, "Batch-major loop"); :data:`nhstab.kernels.LOOP` says which
one the fixed-step methods run. See :mod:`nhstab.kernel` for the plant-independent pieces.

Plant parameters come as two vectors: ``pc`` is what the controller believes (its chart,
inverse chart and input map), ``pd`` the plant's true parameters (its dynamics, and the chained
state that the disturbances, the metrics and the recorded trajectory see). They hold the same
values unless a run's model has a belief of its own (``nhstab.Model.belief``, issue 13); then,
at ``physical`` fidelity, the controller maps the measured joint state through *its* chart and
converts (v1, v2) to forces with *its* input map, while the plant integrates its true
parameters (docs/robustness.md).
"""

import math

import numpy as np
from numba import njit

from nhstab._numba_pipeline import KernelPipeline, column, rows, with_constants
from nhstab.controllers.linear import law as _law  # bound: law
from nhstab.kernel import (
    CHUNK,
    HALF_PI,
    ITERM,
    RESYNC,
    TERM,
    chained_derivative,
    clip,
    disturbance,
    exact_time_factors,
    gaussian_noise,
    int_terms,
    out_of_bounds,
    record_row,
    rotate_time_factors,
)
from nhstab.kernels import no_update as _update  # bound: update
from nhstab.metrics import (
    ACC,
    ACC_IN_F,
    ACC_IN_U,
    ACC_IN_X,
    ALL_PARTS,
    N_ACC,
    metrics_final,
    metrics_init,
    metrics_sample,
    metrics_surfaces,
)
from nhstab.plants import fl_angle as _angle  # bound: angle
from nhstab.plants import fl_chart as _chart  # bound: chart
from nhstab.plants import fl_chart_inv as _chart_inv  # bound: chart_inv
from nhstab.plants import fl_dynamics as _dynamics  # bound: dynamics
from nhstab.plants import fl_input_map as _input_map  # bound: input_map

_ANGLE = 2  # bound: angle_index
_WANT = ALL_PARTS  # bound: metric_parts
_METHOD = 2  # bound: method
_SAMPLED = True  # bound: sampled
_NOISE = True  # bound: noise
_HAS_UPDATE = True  # bound: has_update
#: the installed plug-in metrics (:func:`nhstab.metrics.kernel_binding`: with any, the metric
#: functions above become wrappers that also run theirs, and N_ACC counts their slots)
_PLUGIN_METRICS = ()  # bound: plugin_metrics
#: whether the controller's measured state is needed before the stages (its discrete update,
#: noise; a belief is tested at run time); otherwise the first stage's evaluate computes it
_MEASURE = _HAS_UPDATE or _NOISE
#: the law's module globals this kernel binds as constants (its switch kind, its loop bounds:
#: the law's ``kernel_constants``), so that LLVM prunes the other paths
_LAW_CONSTANTS = ()  # bound: law_constants
_law = with_constants(_law, _LAW_CONSTANTS)

# END-OF-HEADER


# --------------------------------------------------------------------------------------------
# The plant's pieces (its bound functions; notes §1-3)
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
def theta_arg(fid, y, x):
    """What the kernel maximizes for max |theta|: the joint angle at ``physical`` (for a plant
    whose q holds it, ``angle_index`` >= 0), else x3.

    theta = :func:`theta_from_arg` of its maximum modulus (the plant's ``angle`` is monotone
    in x3), so the kernel takes one arctangent per run instead of one per step.
    """
    if fid == 2 and _ANGLE >= 0:
        return y[_ANGLE]
    return x[2]


@njit(cache=True, inline="always")
def theta_from_arg(fid, pc, a):
    return a if fid == 2 and _ANGLE >= 0 else abs(_angle(pc, a))


@njit(cache=True)
def theta_of(fid, pc, y, x):
    """The passive angle: the joint coordinate at ``physical``, else the plant's ``angle``."""
    if fid == 2 and _ANGLE >= 0:
        return y[_ANGLE]
    return _angle(pc, x[2])


@njit(cache=True, inline="always")
def left_domain(physical, y, margin):
    """Whether the arm reached the chart's edge |angle| >= pi/2 - margin (``physical``; a
    plant without a passive joint angle, ``angle_index`` None, has no edge)."""
    return physical and _ANGLE >= 0 and abs(y[_ANGLE]) >= HALF_PI - margin


@njit(cache=True, inline="always")
def physical_forces(pc, y, xm, use_noise, u, fmax, ierr, f):
    """Forces (x component first) that realize (v1, v2) through the input map, as the
    actuators deliver them: ``gain * f + bias`` (:func:`chained_inputs`), then clipped.

    The input map is part of the controller: it uses the joint state the controller measures,
    the chart inverse (notes §2–3) of the measured chained state ``xm`` when there is noise,
    else the joint state ``y`` itself (bit-identical without noise). The actuators' error
    acts on the commanded force, their limit on what they deliver (docs/simulator.md, "Input
    channels").
    """
    if _NOISE and use_noise:
        fx, fy = _input_map(pc, _chart_inv(pc, xm), u[0], u[1])
    else:
        fx, fy = _input_map(pc, y, u[0], u[1])
    if ierr.shape[0] > 0:
        fx = ierr[0, 0] * fx + ierr[1, 0]
        fy = ierr[0, 1] * fy + ierr[1, 1]
    f[0] = clip(fx, fmax[0])
    f[1] = clip(fy, fmax[1])


@njit(cache=True, inline="always")
def chained_inputs(fid, ierr, u):
    """The chained inputs as the actuators deliver them (``thesis``: v1, v2, w; ``chained``:
    v1, v2, w not being applied): ``gain * u + bias`` per channel, ``ierr`` holding the gains
    (row 0) and biases (row 1), or no rows for the nominal inputs (untouched, bit for bit). A
    law without w commands 0 on it (notes §1), so at ``thesis`` a bias on w acts alone. (A
    loop of three with a test, not a loop of 2 or 3: a trip count known when compiling is
    unrolled, and an inner loop left in ``run_chunk``'s loop over the runs keeps that loop
    from vectorizing.)"""
    if ierr.shape[0] > 0:
        for i in range(3):
            if i < 2 or fid == 0:
                c = u[i]
                if math.isnan(c) and i == 2:
                    c = 0.0
                u[i] = ierr[0, i] * c + ierr[1, i]


@njit(cache=True, inline="always")
def delayed_inputs(fid, buf, u, f):
    """Actuator delay of ``buf.shape[0]`` control periods (sampled control; called once per
    sampling instant): the inputs delivered now (``f`` at ``physical``, else ``u``) join the
    delay line ``buf`` (oldest first; at the start every row is the delivery of a zero
    command) and its oldest row, the delivery of that many periods earlier, takes their
    place. A line of no rows is no delay."""
    nd = buf.shape[0]
    if nd == 0:
        return
    n = 2 if fid == 2 else 3
    for i in range(n):
        now = f[i] if fid == 2 else u[i]
        old = buf[0, i]
        for j in range(nd - 1):
            buf[j, i] = buf[j + 1, i]
        buf[nd - 1, i] = now
        if fid == 2:
            f[i] = old
        else:
            u[i] = old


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


@njit(cache=True, inline="always")
def input_errors(gain, ibias):
    """The input-channel errors as :func:`evaluate` reads them: rows (gains, biases), or no
    rows when every gain is 1 and every bias 0 (the nominal path, bit for bit)."""
    nominal = True
    for i in range(3):
        if gain[i] != 1.0 or ibias[i] != 0.0:
            nominal = False
    out = np.empty((0 if nominal else 2, 3))
    if not nominal:
        for i in range(3):
            out[0, i] = gain[i]
            out[1, i] = ibias[i]
    return out


# --------------------------------------------------------------------------------------------
# One evaluation of the closed loop
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def evaluate(fid, pc, pd, bias, cp, terms, iterm, nterm, vmax, fmax, clip_v, ierr, buf, t, tf,
             ya, noise, use_noise, believe, held, u, dz, aux, d, f, x, xm, z, dya, work):
    """Derivative of the augmented state ya = (model state, controller state) at time t.

    ``tf`` holds the time factors at t (:func:`time_basis`); ``clip_v`` is whether any entry of
    ``vmax`` is finite. The caller passes views made once per run (a view made per call costs
    two atomic reference-count updates): ``x`` is a scratch array at ``physical`` fidelity,
    where the chained state is computed into it, and the view ``ya[:6]`` elsewhere; ``z`` is
    ``ya[6:]``; ``xm`` receives the measured state ``x + noise`` if ``use_noise``, else it is
    ``x`` itself. With ``believe`` (``physical`` only: ``pc`` differs from ``pd``) ``x`` is the
    true chained state (chart of ``pd``) and ``xm`` the controller's own (chart of ``pc``,
    plus the noise).

    With ``held`` False the law is evaluated at the measured state and writes ``u``, ``dz``,
    ``aux``; with ``held`` True the given ``u`` and ``dz`` are used (zero-order hold). At
    ``physical`` fidelity the forces ``f`` are the controller's output: computed with the law,
    held with it. Always writes the disturbance ``d`` and ``dya``.

    Input channels (issue 13, docs/simulator.md "Input channels"): the delivered inputs are
    ``gain * command + bias`` per channel (``ierr``, :func:`chained_inputs`: v1, v2 and at
    ``thesis`` w; the forces at ``physical``), then saturated; with a delay line ``buf`` of
    rows (sampled control, where held is False only at a sampling instant) the delivery of
    that many periods earlier replaces it (:func:`delayed_inputs`). ``u`` and ``f`` hold what
    is delivered, so the recorded rows and the metrics see the delivered inputs. (At most 30
    arguments: CPython compiles a call with more through ``*args``, which numba cannot
    inline.)
    """
    nz = dz.shape[0]
    if fid == 2:
        chained_state(fid, pd, ya, x)
    if not held:
        if believe:
            chained_state(fid, pc, ya, xm)
            if _NOISE and use_noise:
                for i in range(6):
                    xm[i] += noise[i]
        elif _NOISE and use_noise:
            for i in range(6):
                xm[i] = x[i] + noise[i]
        law_inputs(fid, t, tf, xm, z, cp, u, dz, aux, work, ierr, clip_v, vmax)
    disturbance(terms, iterm, nterm, tf, x, d)
    if fid == 2 and not held:
        physical_forces(pc, ya, xm, use_noise, u, fmax, ierr, f)
    if _SAMPLED and not held:
        delayed_inputs(fid, buf, u, f)
    model_derivative(fid, pd, bias, ya, u, d, f, dya)
    for i in range(nz):
        dya[6 + i] = dz[i]



@njit(cache=True, inline="always")
def tableau():
    """(stages, coef, weights) of the explicit method ``_METHOD``, whose stage s uses
    ``y + h * coef[s] * k_{s-1}``: Euler, Heun, classic RK4."""
    if _METHOD == 0:
        return 1, np.array([0.0]), np.array([1.0])
    if _METHOD == 1:
        return 2, np.array([0.0, 1.0]), np.array([0.5, 0.5])
    return 4, np.array([0.0, 0.5, 0.5, 1.0]), np.array([1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0,
                                                        1.0 / 6.0])


@njit(cache=True, inline="always")
def zero_delivery(i, bias_i, nominal, has_w, fid, fmax, vmax):
    """What input channel i delivers for a zero command (its bias, saturated): the initial
    rows of the actuator delay line. A law without w leaves w NaN ("applies 0") unless a bias
    on w delivers something (at ``thesis``)."""
    c = bias_i
    if i == 2 and not has_w and (nominal or fid != 0):
        c = np.nan
    return clip(c, fmax[i]) if fid == 2 and i < 2 else clip(c, vmax[i])


@njit(cache=True, error_model="numpy", nogil=True, pipeline_class=KernelPipeline)
def run_batch(fid, pc, pd, bias, cp, n_aux, n_work, n_surf, surf, has_w, terms, nterm,
              omega, nfreq, y0, z0, method, sampled, hold, n_steps, h, out_every, n_out, out,
              noise_std, seeds, vmax, fmax, gain, ibias, delay, eps_rel, eps_abs, bound, margin,
              metrics, status, n_rows, t_event, lo, hi):
    """Integrate runs ``lo`` to ``hi - 1`` of the batch; see the module docstring.

    Serial and without the GIL: the caller runs disjoint ranges of runs in threads
    (:func:`nhstab.simulate`). numba's ``parallel=True`` did the same with ``prange`` but
    tripled the compile time of the kernel (docs/benchmarks.md, "Cold start"). Compiled with
    :class:`~nhstab._numba_pipeline.KernelPipeline`: without its copy propagation every array
    parameter of the inlined ``evaluate`` and law costs two atomic reference-count updates per
    stage, which made this loop 5x slower than the parallel one (docs/benchmarks.md).

    Writes, per run b: ``out[:, b, :n_rows[b]]`` (decimated rows; ``out`` is channel-major,
    ``(channel, run, row)``, the channels :data:`BASE_CHANNELS` + internals + plant
    coordinates and forces at ``physical``),
    ``metrics[b]`` (:data:`nhstab.metrics.OUT`), ``status[b]`` (index into
    :data:`STATUS_NAMES`) and ``t_event[b]`` (time of termination, or the horizon).
    ``omega[b, :nfreq[b]]`` are the frequencies of run b's time factors (:func:`time_basis`).
    ``gain[b]``, ``ibias[b]`` are run b's input-channel gains and biases (3 entries: v1, v2, w,
    or the two forces first at ``physical``; unused entries 1 and 0) and ``delay`` the
    actuator delay in control periods (sampled control only; :func:`evaluate`).
    """
    nz = z0.shape[1]
    na = 6 + nz
    physical = fid == 2
    n_st, coef, wts = tableau()
    record = n_out > 0
    nfm = omega.shape[1]
    for b in range(lo, hi):
        ya = np.empty(na)
        ya[:6] = y0[b]
        ya[6:] = z0[b]
        ys = np.empty(na)
        k1 = np.empty(na)
        kacc = np.empty(na)
        u = np.zeros(3)
        dz = np.zeros(nz)
        aux = np.zeros(max(n_aux, 1))
        d = np.zeros(3)
        f = np.zeros(2)
        x = np.zeros(6)
        xm = np.zeros(6)
        noise = np.zeros(6)
        acc = np.zeros(N_ACC)
        work = np.full(n_work, np.nan)
        # private copies: views of shared arrays share one reference count, whose atomic
        # updates on every call would serialize the threads
        pcb = pc[b].copy()
        pdb = pd[b].copy()
        cpb = cp[b].copy()
        tb = terms[b].copy()
        ntb = nterm[b]
        itb = np.empty((ntb, 4), dtype=np.int64)
        int_terms(tb, ntb, itb)
        vmx = vmax.copy()
        clip_v = False
        for i in range(3):
            if math.isfinite(vmx[i]):
                clip_v = True
        fmx = fmax.copy()
        surfb = surf.copy()
        nstd = noise_std.copy()
        # input-channel errors (issue 13): off unless a gain differs from 1 or a bias from 0,
        # so that the nominal run takes exactly the nominal path
        ierr = input_errors(gain[b], ibias[b])
        # the actuator delay line: every row starts as the delivery of a zero command (a law
        # without w leaves w NaN, "applies 0", unless a bias on w delivers something)
        buf = np.zeros((delay if _SAMPLED else 0, 3))
        if _SAMPLED:
            for i in range(3):
                c = zero_delivery(i, ierr[1, i] if ierr.shape[0] > 0 else 0.0,
                                  ierr.shape[0] == 0, has_w, fid, fmx, vmx)
                for j in range(delay):
                    buf[j, i] = c
        # time factors: tf0 at t_k, exact every RESYNC steps; rc/rs[s] rotate t_k to stage s's
        # time, rc/rs[n_st] by one step
        om = omega[b].copy()
        nf = nfreq[b]
        tf0 = np.zeros(2 * nfm)
        tfs = np.zeros(2 * nfm)
        rc = np.empty((n_st + 1, nfm))
        rs = np.empty((n_st + 1, nfm))
        for sg in range(n_st + 1):
            cf = coef[sg] if sg < n_st else 1.0
            for j in range(nf):
                rc[sg, j] = math.cos(om[j] * (cf * h))
                rs[sg, j] = math.sin(om[j] * (cf * h))
        use_noise = False
        if _NOISE:
            for i in range(6):
                if nstd[i] > 0.0:
                    use_noise = True
        # the controller's belief of the plant differs from the plant (issue 13): it measures
        # through its own chart, so its measured state needs its own array
        believe = False
        if physical:
            for i in range(pcb.shape[0]):
                if pcb[i] != pdb[i]:
                    believe = True
        # views made once per run (see evaluate): chained and controller parts of ys and ya,
        # and the measured state
        xs = x if physical else ys[:6]
        xa = x if physical else ya[:6]
        zs = ys[6:]
        za = ya[6:]
        xms = xm if use_noise or believe else xs
        xma = xm if use_noise or believe else xa
        chained_state_call(fid, pdb, ya, x)
        metrics_init(acc, x, eps_rel, eps_abs)
        st = 0
        r = 0
        t_end = n_steps * h
        completed = True
        for k in range(n_steps + 1):
            t = k * h
            if out_of_bounds(ya, bound):
                st = 1
            elif left_domain(physical, ya, margin):
                st = 2
            if st != 0:
                t_end = t
                completed = False
                if record and k == 0 and n_out > 0:
                    # a run stopped at t = 0 (its IC is already past the bound or the chart's
                    # edge) keeps its initial state as its one row; inputs are not evaluated
                    chained_state_call(fid, pdb, ya, x)
                    for i in range(3):
                        u[i] = np.nan
                        d[i] = np.nan
                    aux[:] = np.nan
                    f[:] = np.nan
                    record_row(out, b, r, t, x, u, d, aux, n_aux, physical, ya, f)
                    r += 1
                break
            if k % RESYNC == 0:
                exact_time_factors(om, nf, t, tf0)
            evaluate_now = True
            if _SAMPLED:
                evaluate_now = (not sampled) or (k % hold == 0)
            if evaluate_now:
                if _NOISE and use_noise:
                    gaussian_noise(seeds[b], k, nstd, noise)
                if physical and (_MEASURE or believe):
                    chained_state(fid, pdb, ya, x)
                if believe:
                    chained_state_call(fid, pcb, ya, xm)
                    if _NOISE and use_noise:
                        for i in range(6):
                            xm[i] += noise[i]
                elif _NOISE and use_noise:
                    for i in range(6):
                        xm[i] = xa[i] + noise[i]
                _update(t, xma, za, cpb, k == 0)
            # the stages of the explicit method (tableau above), at one call site so that the
            # inlined closed loop is compiled once; stage 0 is also the sample recorded and fed
            # to the metrics. In sampled mode later stages hold u and dz (zero-order hold).
            for sg in range(n_st):
                if sg == 0:
                    for i in range(na):
                        ys[i] = ya[i]
                    for i in range(2 * nf):
                        tfs[i] = tf0[i]
                    held = not evaluate_now
                else:
                    for i in range(na):
                        ys[i] = ya[i] + h * coef[sg] * k1[i]
                    rotate_time_factors(tf0, rc, rs, sg, nf, tfs)
                    held = False
                    if _SAMPLED:
                        held = sampled
                evaluate(fid, pcb, pdb, bias[b], cpb, tb, itb, ntb, vmx, fmx, clip_v, ierr, buf,
                         (k + coef[sg]) * h, tfs, ys, noise, use_noise, believe, held, u, dz, aux,
                         d, f, xs, xms, zs, k1, work)
                if sg == 0:  # ys = ya here, so xs is the chained state at t
                    th = theta_arg(fid, ya, xs)  # max |th| -> max |theta| at the end
                    if record and (k % out_every == 0 or k == n_steps):
                        record_row(out, b, r, t, xs, u, d, aux, n_aux, physical, ya, f)
                        r += 1
                    metrics_surfaces(acc, aux, surfb)
                    metrics_sample(acc, k, t, h, xs, u, aux, n_surf, has_w, f, physical, th,
                                   eps_abs, _WANT)
                    if k == n_steps:
                        break
                    for i in range(na):
                        kacc[i] = 0.0
                for i in range(na):
                    kacc[i] += wts[sg] * k1[i]
            if k == n_steps:
                break
            for i in range(na):
                ya[i] += h * kacc[i]
            rotate_time_factors(tf0, rc, rs, n_st, nf, tfs)
            for i in range(2 * nf):
                tf0[i] = tfs[i]
        acc[ACC.max_theta] = theta_from_arg(fid, pdb, acc[ACC.max_theta])
        metrics_final(acc, h, n_surf, has_w, physical, completed, metrics[b])
        status[b] = st
        n_rows[b] = r
        t_event[b] = t_end


@njit(cache=True, inline="always")
def law_inputs(fid, t, tf, xm, z, cp, u, dz, aux, work, ierr, clip_v, vmax):
    """The law at the measured state and the inputs as delivered, for one run (:func:`evaluate`'s
    law step; :func:`law_chunk` does the same per chunk in three loops)."""
    _law(t, tf, xm, z, cp, u, dz, aux, work)
    if fid != 2:
        chained_inputs(fid, ierr, u)
    if clip_v:
        for i in range(3):
            u[i] = clip(u[i], vmax[i])


@njit(cache=True, error_model="numpy", nogil=True, pipeline_class=KernelPipeline)
def law_chunk(fid, ts, arena, o_tf, n_tf, o_x, o_z, nz, o_cp, n_cp, o_u, o_dz, o_aux, n_aux,
              o_work, n_work, o_ierr, nierr, clip_v, vmax, n):
    """The law and the delivered inputs (:func:`law_inputs`) of every run of a chunk, a
    function of its own (docs/simulator.md,
    "Where run_chunk's time goes"): the law inlined into :func:`run_chunk` at numba's IR level
    left its locals as the kernel's variables, and LLVM refused the loop ("value ... used
    outside the loop"). What the law reads it takes from the ONE arena of :func:`run_chunk`
    (row offsets, views made here: views passed as separate arguments would each need a
    run-time overlap check, and LLVM gives up); what it writes (inputs, controller state
    derivative, internals, its scratch) goes to arrays allocated here, which LLVM knows overlap
    nothing, so the loop over the runs needs no run-time overlap check; they are copied into
    the arena after it."""
    TF = arena[o_tf:o_tf + n_tf]
    XL = arena[o_x:o_x + 6]
    ZL = arena[o_z:o_z + nz]
    CPL = arena[o_cp:o_cp + n_cp]
    IE = arena[o_ierr:o_ierr + nierr * 3].reshape((nierr, 3, CHUNK))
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
    # law_inputs in three loops, each run's operations in the same order: LLVM does not
    # unswitch the input-error and clip branches out of one loop, and a loop holding them
    # does not vectorize
    for b in range(n):
        _law(ts, column(TF, b), column(XL, b), column(ZL, b), column(CPL, b), column(UL, b),
             column(DZL, b), column(AUXL, b), column(WL, b))
    if fid != 2 and nierr > 0:
        for b in range(n):
            chained_inputs(fid, column(IE, b), column(UL, b))
    if clip_v:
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


@njit(cache=True, inline="always")
def rotate_chunk(tf0, rc, rs, sg, nfm, n, tfs):
    """:func:`~nhstab.kernel.rotate_time_factors` of every run of a chunk: ``tfs`` = the time
    factors ``tf0`` rotated by stage ``sg``'s angles (``rc``, ``rs``). One loop over the runs
    per output row: a loop writing the sine and the cosine row together kept to its scalar
    copy (its run-time overlap check failed), one row per loop vectorizes (3.3x faster alone)."""
    for j in range(nfm):
        for b in range(n):
            tfs[2 * j, b] = tf0[2 * j, b] * rc[sg, j, b] + tf0[2 * j + 1, b] * rs[sg, j, b]
        for b in range(n):
            tfs[2 * j + 1, b] = tf0[2 * j + 1, b] * rc[sg, j, b] - tf0[2 * j, b] * rs[sg, j, b]


@njit(cache=True, inline="always")
def disturbance_chunk(tb, nt, pwm, ntm, tu, tf, xc, d, val, n):
    """:func:`~nhstab.kernel.disturbance` of every run of a chunk, term by term (each term one
    loop over the runs, the same operations per run in the same order): ``tb[j, :, b]`` is
    term j of run b (its integer columns read as floats: every array the loops read lives in
    the chunk's arena, see :func:`run_chunk`), ``nt[b]`` run b's number of terms, ``pwm[j]``
    the largest power of term j in the chunk, ``xc[:6, b]`` run b's chained state, ``val``
    scratch. ``tu[j]`` is term j's (channel, state, power, freq) when every run of the chunk
    has it with the same ones (a disturbance shared by the batch), else its channel is -1:
    a uniform term reads one row of the time factors and of the state for every run, so its
    loops over the runs have no select and vectorize; the others take the general loops."""
    for i in range(3):
        for b in range(n):
            d[i, b] = 0.0
    for j in range(ntm):
        if tu[j, ITERM.channel] >= 0:
            ch = tu[j, ITERM.channel]
            si = tu[j, ITERM.state]
            q = tu[j, ITERM.freq]
            if q >= 0:
                for b in range(n):
                    val[b] = tb[j, TERM.coef, b] * (tb[j, TERM.alpha, b] * tf[2 * q, b]
                                                    + tb[j, TERM.beta, b] * tf[2 * q + 1, b])
            else:
                for b in range(n):
                    val[b] = tb[j, TERM.coef, b]
            if si >= 0:
                for _ in range(tu[j, ITERM.power]):
                    for b in range(n):
                        val[b] = val[b] * xc[si, b]
            r = min(ch, 2)
            for b in range(n):
                d[r, b] = d[r, b] + val[b]
            continue
        for b in range(n):
            v = tb[j, TERM.coef, b]
            fj = int(tb[j, TERM.freq, b])
            q = max(fj, 0)
            fac = tb[j, TERM.alpha, b] * tf[2 * q, b] + tb[j, TERM.beta, b] * tf[2 * q + 1, b]
            val[b] = v * fac if fj >= 0 else v
        for p in range(pwm[j]):
            for b in range(n):
                si = int(tb[j, TERM.state, b])
                xs = xc[max(si, 0), b]
                on = si >= 0 and p < tb[j, TERM.power, b]
                val[b] = val[b] * xs if on else val[b]
        for b in range(n):
            ch = tb[j, TERM.channel, b]
            on = j < nt[b]
            d0 = d[0, b]
            d1 = d[1, b]
            d2 = d[2, b]
            d[0, b] = d0 + val[b] if on and ch == 0.0 else d0
            d[1, b] = d1 + val[b] if on and ch == 1.0 else d1
            d[2, b] = d2 + val[b] if on and ch != 0.0 and ch != 1.0 else d2


@njit(cache=True, error_model="numpy", nogil=True, pipeline_class=KernelPipeline)
def run_chunk(fid, pc, pd, bias, cp, n_aux, n_work, n_surf, surf, has_w, terms, nterm,
              omega, nfreq, y0, z0, method, sampled, hold, n_steps, h, out_every, n_out, out,
              noise_std, seeds, vmax, fmax, gain, ibias, delay, eps_rel, eps_abs, bound, margin,
              metrics, status, n_rows, t_event, lo, hi):
    """:func:`run_batch` batch-major: the runs ``lo`` to ``hi - 1`` (a chunk) advance together.

    The step loop is outside; each run's augmented state, stage derivative, inputs, internals,
    disturbance, forces, parameters, time factors and metric accumulator are columns of
    ``[channel, run]`` arrays, and each stage is one pass over the chunk in which the closed
    loop (:func:`evaluate`, the law written for one run) reads and writes run ``b``'s columns
    (:func:`~nhstab._numba_pipeline.column`, views without a reference count). What the stage
    needs of time alone (the rotation of the time factors, the stage state ``y + h c k``) is a
    loop of its own over the chunk; the run loop of a stage has no branch on a run's status: a
    stopped run (diverged, left the chart's domain) is still evaluated, but its state is frozen
    and its samples are not recorded (``act``). The operations of each run are those of
    :func:`run_batch`, in the same order, so the results are the same bit for bit.

    The caller cuts chunks where the input-channel errors switch between nominal and not
    (a chunk applies them to all its runs or none; :func:`input_errors`).
    """
    n = hi - lo
    if n <= 0:
        return
    if n > CHUNK:
        raise ValueError("run_chunk: a chunk holds at most CHUNK runs")
    nz = z0.shape[1]
    na = 6 + nz
    physical = fid == 2
    n_st, coef, wts = tableau()
    record = n_out > 0
    nfm = omega.shape[1]
    ntm = 0
    for b in range(n):
        ntm = max(ntm, nterm[lo + b])
    # every per-run channel is a row block of one arena of CHUNK columns: a constant row
    # stride from one allocation lets LLVM prove that the rows do not overlap, so the loops
    # over the runs vectorize without run-time alias checks (docs/simulator.md)
    ntb = max(ntm, 1)
    nierr = 0
    for b in range(n):
        for i in range(3):
            if gain[lo + b, i] != 1.0 or ibias[lo + b, i] != 0.0:
                nierr = 2
    nbuf = delay if _SAMPLED else 0
    sizes = (na, na, na, na, 3, nz, max(n_aux, 1), 3, 2, 6, 6, 6, N_ACC, n_work, pc.shape[1],
             pd.shape[1], cp.shape[1], ntb * 7, nfm, 2 * nfm, 2 * nfm, (n_st + 1) * nfm,
             (n_st + 1) * nfm, nierr * 3, nbuf * 3, 1, 1)
    total = 0
    for sz in sizes:
        total += sz
    arena = np.zeros((total, CHUNK))
    o = 0
    YA = arena[o:o + na]
    o += na
    o_ys = o
    YS = arena[o:o + na]
    o += na
    K1 = arena[o:o + na]
    o += na
    KACC = arena[o:o + na]
    o += na
    o_u = o
    U = arena[o:o + 3]
    o += 3
    o_dz = o
    DZ = arena[o:o + nz]
    o += nz
    o_aux = o
    AUX = arena[o:o + max(n_aux, 1)]
    o += max(n_aux, 1)
    D = arena[o:o + 3]
    o += 3
    F = arena[o:o + 2]
    o += 2
    o_x = o
    X = arena[o:o + 6]
    o += 6
    o_xm = o
    XM = arena[o:o + 6]
    o += 6
    NOISE = arena[o:o + 6]
    o += 6
    MACC = arena[o:o + N_ACC]
    o += N_ACC
    o_work = o
    WORK = arena[o:o + n_work]
    WORK[:, :] = np.nan
    o += n_work
    PC = arena[o:o + pc.shape[1]]
    o += pc.shape[1]
    PD = arena[o:o + pd.shape[1]]
    o += pd.shape[1]
    o_cp = o
    CP = arena[o:o + cp.shape[1]]
    o += cp.shape[1]
    TB = arena[o:o + ntb * 7].reshape((ntb, 7, CHUNK))
    o += ntb * 7
    OM = arena[o:o + nfm]
    o += nfm
    TF0 = arena[o:o + 2 * nfm]
    o += 2 * nfm
    o_tfs = o
    TFS = arena[o:o + 2 * nfm]
    o += 2 * nfm
    RC = arena[o:o + (n_st + 1) * nfm].reshape((n_st + 1, nfm, CHUNK))
    o += (n_st + 1) * nfm
    RS = arena[o:o + (n_st + 1) * nfm].reshape((n_st + 1, nfm, CHUNK))
    o += (n_st + 1) * nfm
    o_ierr = o
    IERR = arena[o:o + nierr * 3].reshape((nierr, 3, CHUNK))
    o += nierr * 3
    BUF = arena[o:o + nbuf * 3].reshape((nbuf, 3, CHUNK))
    o += nbuf * 3
    V = arena[o]
    o += 1
    NT = arena[o]  # each run's number of terms
    ITB = np.zeros((ntb, 4, CHUNK), dtype=np.int64)
    SAVED = np.empty((N_ACC, n))  # the accumulator of a run as it stopped
    PWM = np.zeros(ntb, dtype=np.int64)  # per term, its largest power in the chunk
    TU = np.zeros((ntb, 4), dtype=np.int64)  # per term, its integer columns if uniform
    R = np.zeros(n, dtype=np.int64)
    ST = np.zeros(n, dtype=np.int64)
    TEND = np.full(n, n_steps * h)
    act = np.ones(n, dtype=np.bool_)
    vmx = vmax.copy()
    clip_v = False
    for i in range(3):
        if math.isfinite(vmx[i]):
            clip_v = True
    fmx = fmax.copy()
    # a tuple, not an array: a read from memory outside the arena would need run-time alias
    # checks against every row the metrics write, and LLVM gives up vectorizing
    surft = (surf[0], surf[1], surf[2])
    nstd = noise_std.copy()
    use_noise = False
    if _NOISE:
        for i in range(6):
            if nstd[i] > 0.0:
                use_noise = True
    # input-channel errors: the chunk's runs are all nominal or all not (see the docstring)
    nominal = nierr == 0
    believe = False
    for b in range(n):
        g = lo + b
        for i in range(pc.shape[1]):
            PC[i, b] = pc[g, i]
            if physical and pc[g, i] != pd[g, i]:
                believe = True
        for i in range(pd.shape[1]):
            PD[i, b] = pd[g, i]
        for i in range(cp.shape[1]):
            CP[i, b] = cp[g, i]
        for i in range(6):
            YA[i, b] = y0[g, i]
        for i in range(nz):
            YA[6 + i, b] = z0[g, i]
        for j in range(nterm[g]):
            for c in range(7):
                TB[j, c, b] = terms[g, j, c]
        int_terms(terms[g], nterm[g], column(ITB, b))
        NT[b] = nterm[g]
        for j in range(nterm[g]):
            if ITB[j, ITERM.state, b] >= 0:
                PWM[j] = max(PWM[j], ITB[j, ITERM.power, b])
        if not nominal:
            for i in range(3):
                IERR[0, i, b] = gain[g, i]
                IERR[1, i, b] = ibias[g, i]
        if _SAMPLED:
            for i in range(3):
                c = zero_delivery(i, IERR[1, i, b] if not nominal else 0.0, nominal, has_w, fid,
                                  fmx, vmx)
                for j in range(delay):
                    BUF[j, i, b] = c
        for j in range(nfreq[g]):
            OM[j, b] = omega[g, j]
        for sg in range(n_st + 1):
            cf = coef[sg] if sg < n_st else 1.0
            for j in range(nfm):
                RC[sg, j, b] = math.cos(OM[j, b] * (cf * h))
                RS[sg, j, b] = math.sin(OM[j, b] * (cf * h))
        chained_state_call(fid, column(PD, b), column(YA, b), column(X, b))
        metrics_init(column(MACC, b), column(X, b), eps_rel, eps_abs)
    # terms every run of the chunk has with the same integer columns (disturbance_chunk)
    for j in range(ntm):
        for c in range(4):
            TU[j, c] = ITB[j, c, 0]
        for b in range(n):
            same = j < nterm[lo + b]
            for c in range(4):
                same = same and ITB[j, c, b] == TU[j, c]
            if not same:
                TU[j, ITERM.channel] = -1
    # rows 0..5 of the stage and step states, the chained and controller parts (views once)
    YS6 = X if physical else YS[:6]
    o_ys6 = o_x if physical else o_ys
    YA6 = X if physical else YA[:6]
    XC = X if physical else YS  # rows 0..5: the chained state the disturbance reads
    measured = use_noise or believe
    for k in range(n_steps + 1):
        t = k * h
        alive = 0
        for b in range(n):
            if act[b]:
                ya = column(YA, b)
                st = 0
                if out_of_bounds(ya, bound):
                    st = 1
                elif left_domain(physical, ya, margin):
                    st = 2
                if st != 0:
                    act[b] = False
                    ST[b] = st
                    TEND[b] = t
                    for i in range(N_ACC):
                        SAVED[i, b] = MACC[i, b]
                    if record and k == 0:
                        x = column(X, b)
                        u = column(U, b)
                        d = column(D, b)
                        aux = column(AUX, b)
                        f = column(F, b)
                        chained_state_call(fid, column(PD, b), ya, x)
                        for i in range(3):
                            u[i] = np.nan
                            d[i] = np.nan
                        for i in range(aux.shape[0]):
                            aux[i] = np.nan
                        f[0] = np.nan
                        f[1] = np.nan
                        record_row(out, lo + b, R[b], t, x, u, d, aux, n_aux, physical, ya, f)
                        R[b] += 1
                else:
                    alive += 1
        if alive == 0:
            break
        if k % RESYNC == 0:
            for b in range(n):
                exact_time_factors(column(OM, b), nfm, t, column(TF0, b))
        evaluate_now = True
        if _SAMPLED:
            evaluate_now = (not sampled) or (k % hold == 0)
        if evaluate_now and (_MEASURE or believe):
            for b in range(n):
                if not act[b]:
                    continue
                ya = column(YA, b)
                xa = column(YA6, b)
                xm = column(XM, b)
                noise = column(NOISE, b)
                if _NOISE and use_noise:
                    gaussian_noise(seeds[lo + b], k, nstd, noise)
                if physical:
                    chained_state(fid, column(PD, b), ya, xa)
                if believe:
                    chained_state_call(fid, column(PC, b), ya, xm)
                    if _NOISE and use_noise:
                        for i in range(6):
                            xm[i] += noise[i]
                elif _NOISE and use_noise:
                    for i in range(6):
                        xm[i] = xa[i] + noise[i]
                _update(t, xm if measured else xa, ya[6:], column(CP, b), k == 0)
        for sg in range(n_st):
            # the stage's state and time factors: loops over the chunk of their own
            if sg == 0:
                for i in range(na):
                    for b in range(n):
                        YS[i, b] = YA[i, b]
                for i in range(2 * nfm):
                    for b in range(n):
                        TFS[i, b] = TF0[i, b]
                held = not evaluate_now
            else:
                hc = h * coef[sg]
                for i in range(na):
                    for b in range(n):
                        YS[i, b] = YA[i, b] + hc * K1[i, b]
                rotate_chunk(TF0, RC, RS, sg, nfm, n, TFS)
                held = False
                if _SAMPLED:
                    held = sampled
            ts = (k + coef[sg]) * h
            # the closed loop of the chunk (evaluate, piece by piece): each piece one loop over
            # the runs, with no branch on a run's status
            if physical:
                for b in range(n):
                    chained_state(fid, column(PD, b), column(YS, b), column(X, b))
            if not held:
                if measured:
                    for b in range(n):
                        xm = column(XM, b)
                        if believe:
                            chained_state(fid, column(PC, b), column(YS, b), xm)
                            if _NOISE and use_noise:
                                for i in range(6):
                                    xm[i] += NOISE[i, b]
                        elif _NOISE and use_noise:
                            for i in range(6):
                                xm[i] = YS6[i, b] + NOISE[i, b]
                law_chunk(fid, ts, arena, o_tfs, 2 * nfm, o_xm if measured else o_ys6, o_ys + 6,
                          nz, o_cp, cp.shape[1], o_u, o_dz, o_aux, max(n_aux, 1), o_work,
                          n_work, o_ierr, nierr, clip_v, vmx, n)
            disturbance_chunk(TB, NT, PWM, ntm, TU, TFS, XC, D, V, n)
            if physical and not held:
                for b in range(n):
                    physical_forces(column(PC, b), column(YS, b), column(XM, b), use_noise,
                                    column(U, b), fmx, column(IERR, b), column(F, b))
            if _SAMPLED and not held:
                for b in range(n):
                    delayed_inputs(fid, column(BUF, b), column(U, b), column(F, b))
            for b in range(n):
                model_derivative(fid, column(PD, b), bias[lo + b], column(YS, b), column(U, b),
                                 column(D, b), column(F, b), column(K1, b))
            for i in range(nz):
                for b in range(n):
                    K1[6 + i, b] = DZ[i, b]
            if sg == 0:  # YS = YA here: the sample fed to the metrics and recorded
                # every run's accumulator takes the sample (a stopped run's was set aside when
                # it stopped and is put back at the end). The sample is copied into the
                # accumulator's in_* rows first, one loop per row, so that the metric loop
                # reads rows at constant distances only and vectorizes (nhstab.metrics.ACC_IN_X)
                for b in range(n):
                    metrics_surfaces(column(MACC, b), column(AUX, b), surft)
                for i in range(6):
                    r = ACC_IN_X + i
                    for b in range(n):
                        MACC[r, b] = YS6[i, b]
                for i in range(3):
                    r = ACC_IN_U + i
                    for b in range(n):
                        MACC[r, b] = U[i, b]
                for i in range(2):
                    r = ACC_IN_F + i
                    for b in range(n):
                        MACC[r, b] = F[i, b]
                for b in range(n):
                    MACC[ACC.in_theta, b] = theta_arg(fid, column(YA, b), column(YS6, b))
                for b in range(n):
                    acc = column(MACC, b)
                    metrics_sample(acc, k, t, h, rows(acc, ACC_IN_X, 6),
                                   rows(acc, ACC_IN_U, 3), column(AUX, b), n_surf, has_w,
                                   rows(acc, ACC_IN_F, 2), physical, acc[ACC.in_theta],
                                   eps_abs, _WANT)
                if record and (k % out_every == 0 or k == n_steps):
                    for b in range(n):
                        if act[b]:
                            record_row(out, lo + b, R[b], t, column(YS6, b), column(U, b),
                                       column(D, b), column(AUX, b), n_aux, physical,
                                       column(YA, b), column(F, b))
                            R[b] += 1
                if k == n_steps:
                    break
                for i in range(na):
                    for b in range(n):
                        KACC[i, b] = 0.0
            wt = wts[sg]
            for i in range(na):
                for b in range(n):
                    KACC[i, b] += wt * K1[i, b]
        if k == n_steps:
            break
        # a stopped run's state is frozen
        for i in range(na):
            for b in range(n):
                YA[i, b] = YA[i, b] + h * KACC[i, b] if act[b] else YA[i, b]
        # the time factors at the next step: rotated into TFS, then copied back
        rotate_chunk(TF0, RC, RS, n_st, nfm, n, TFS)
        for i in range(2 * nfm):
            for b in range(n):
                TF0[i, b] = TFS[i, b]
    for b in range(n):
        g = lo + b
        acc = column(MACC, b)
        if ST[b] != 0:
            for i in range(N_ACC):
                acc[i] = SAVED[i, b]
        acc[ACC.max_theta] = theta_from_arg(fid, column(PD, b), acc[ACC.max_theta])
        metrics_final(acc, h, n_surf, has_w, physical, ST[b] == 0, metrics[g])
        status[g] = ST[b]
        n_rows[g] = R[b]
        t_event[g] = TEND[b]



@njit(cache=True, pipeline_class=KernelPipeline)
def evaluate_single(fid, pc, pd, bias, cp, n_aux, n_work, terms, nterm, omega, nfreq,
                    vmax, fmax, gain, ibias, t, ya):
    """One evaluation for the adaptive path: returns (dya, u, aux, d, f, x)."""
    nz = ya.shape[0] - 6
    u = np.zeros(3)
    dz = np.zeros(nz)
    aux = np.zeros(max(n_aux, 1))
    d = np.zeros(3)
    f = np.zeros(2)
    x = np.zeros(6)
    dya = np.zeros(ya.shape[0])
    tf = np.zeros(2 * omega.shape[0])
    exact_time_factors(omega, nfreq, t, tf)
    iterm = np.empty((nterm, 4), dtype=np.int64)
    int_terms(terms, nterm, iterm)
    believe = False
    if fid == 2:
        for i in range(pc.shape[0]):
            if pc[i] != pd[i]:
                believe = True
    xm = np.zeros(6) if believe else x
    chained_state(fid, pd, ya, x)
    evaluate(fid, pc, pd, bias, cp, terms, iterm, nterm, vmax, fmax, True,
             input_errors(gain, ibias), np.zeros((0, 3)), t, tf, ya, np.zeros(6), False,
             believe, False, u, dz, aux, d, f, x, xm, ya[6:], dya, np.full(n_work, np.nan))
    return dya, u, aux, d, f, x
