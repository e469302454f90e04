"""Template of the per-pair kernel: the run-by-run loop and the adaptive path, one copy per law
and plant class.

Never imported as it stands: :mod:`nhstab.kernels` writes, per law (built-in or plug-in) and
plant class (built-in or plug-in), a module made of the header below with every line tagged
``# bound: <role>`` replaced by that law's compiled functions and constants and the plant's
part (:mod:`nhstab.plant_part`, whose one-run pieces are inlined here), followed by everything
after the END-OF-HEADER marker, into a cache directory keyed by the hash of every file
involved, and imports it. ``_WANT`` is the parts of the metric accumulator the kernel computes
(:data:`nhstab.metrics.PARTS`; all of them unless the caller selected metrics). ``_METHOD``,
``_SAMPLED``, ``_NOISE`` and ``_HAS_UPDATE`` are the run-time paths the kernel carries
(:class:`nhstab.kernels.Features`): every site of a path tests its constant first, so numba's
dead-branch pruning removes an unused path before type inference (docs/simulator.md,
"Specialized kernels"). ``_LAW_CONSTANTS`` are module globals of the law bound as constants,
the law then a copy of itself over those globals
(:func:`~nhstab._numba_pipeline.with_constants`).

The loop (technical notes §6-7): :func:`run_batch` integrates a range of the runs of a batch
(the caller runs ranges in parallel threads), the model state and the controller's own state
together, with fixed-step Euler, Heun or RK4, each run's whole horizon in turn;
:func:`evaluate` is one evaluation of the closed loop, shared with the adaptive path
(:func:`evaluate_single`). The fixed-step methods run the batch-major loop of
:mod:`nhstab.chunk_loop` by default (:data:`nhstab.kernels.LOOP`), which is compiled once
for every law and plant and gives the same numbers bit for bit; this kernel is compiled only
when a batch uses an adaptive method or ``LOOP`` is ``run_batch``. See :mod:`nhstab.kernel`
for the plant-independent pieces.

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

import nhstab.plant_part as _plant  # bound: plant_part
from nhstab._numba_pipeline import KernelPipeline, with_constants
from nhstab.controllers.linear import law as _law  # bound: law
from nhstab.kernel import (
    RESYNC,
    chained_inputs,
    clip,
    delayed_inputs,
    disturbance,
    exact_time_factors,
    gaussian_noise,
    input_errors,
    int_terms,
    left_domain,
    out_of_bounds,
    record_row,
    rotate_time_factors,
    tableau,
    theta_arg,
    zero_delivery,
)
from nhstab.kernels import no_update as _update  # bound: update
from nhstab.metrics import (
    ACC,
    ALL_PARTS,
    N_ACC,
    metrics_final,
    metrics_init,
    metrics_sample,
    metrics_surfaces,
)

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


#: the plant's passive angle (its part, :mod:`nhstab.plant_part`), for the adaptive path
theta_of = _plant.theta_of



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
        _plant.chained_state(fid, pd, ya, x)
    if not held:
        if believe:
            _plant.chained_state(fid, pc, ya, xm)
            if _NOISE and use_noise:
                for i in range(6):
                    xm[i] += noise[i]
        elif _NOISE and use_noise:
            for i in range(6):
                xm[i] = x[i] + noise[i]
        law_inputs(fid, t, tf, xm, z, cp, u, dz, aux, work, ierr, clip_v, vmax)
    disturbance(terms, iterm, nterm, tf, x, d)
    if fid == 2 and not held:
        _plant.physical_forces(pc, ya, xm, _NOISE and use_noise, u, fmax, ierr, f)
    if _SAMPLED and not held:
        delayed_inputs(fid, buf, u, f)
    _plant.model_derivative(fid, pd, bias, ya, u, d, f, dya)
    for i in range(nz):
        dya[6 + i] = dz[i]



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
    n_st, coef, wts = tableau(_METHOD)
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
        _plant.chained_state_call(fid, pdb, ya, x)
        metrics_init(acc, x, eps_rel, eps_abs)
        st = 0
        r = 0
        t_end = n_steps * h
        completed = True
        for k in range(n_steps + 1):
            t = k * h
            if out_of_bounds(ya, bound):
                st = 1
            elif left_domain(physical, _ANGLE, ya, margin):
                st = 2
            if st != 0:
                t_end = t
                completed = False
                if record and k == 0 and n_out > 0:
                    # a run stopped at t = 0 (its IC is already past the bound or the chart's
                    # edge) keeps its initial state as its one row; inputs are not evaluated
                    _plant.chained_state_call(fid, pdb, ya, x)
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
                    _plant.chained_state(fid, pdb, ya, x)
                if believe:
                    _plant.chained_state_call(fid, pcb, ya, xm)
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
                    th = theta_arg(fid, _ANGLE, ya, xs)  # max |th| -> max |theta| at the end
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
        acc[ACC.max_theta] = _plant.theta_from_arg(fid, pdb, acc[ACC.max_theta])
        metrics_final(acc, h, n_surf, has_w, physical, completed, metrics[b])
        status[b] = st
        n_rows[b] = r
        t_event[b] = t_end


@njit(cache=True, inline="always")
def law_inputs(fid, t, tf, xm, z, cp, u, dz, aux, work, ierr, clip_v, vmax):
    """The law at the measured state and the inputs as delivered, for one run (:func:`evaluate`'s
    law step; a law's part, ``nhstab.law_part.law_chunk``, does the same per chunk in three
    loops)."""
    _law(t, tf, xm, z, cp, u, dz, aux, work)
    if fid != 2:
        chained_inputs(fid, ierr, u)
    if clip_v:
        for i in range(3):
            u[i] = clip(u[i], vmax[i])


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
    _plant.chained_state(fid, pd, ya, x)
    evaluate(fid, pc, pd, bias, cp, terms, iterm, nterm, vmax, fmax, True,
             input_errors(gain, ibias), np.zeros((0, 3)), t, tf, ya, np.zeros(6), False,
             believe, False, u, dz, aux, d, f, x, xm, ya[6:], dya, np.full(n_work, np.nan))
    return dya, u, aux, d, f, x
