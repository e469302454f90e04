"""Template of the batch-major loop: one copy per set of run-time paths, for every law and plant.

Never imported as it stands: :mod:`nhstab.kernels` writes the header below with every line
tagged ``# bound: <role>`` replaced by the paths compiled in (:class:`nhstab.kernels.Features`:
``_METHOD``, ``_SAMPLED``, ``_NOISE``), the parts of the metric accumulator computed
(``_WANT``, :data:`nhstab.metrics.PARTS`) and the installed plug-in metrics, followed by
everything after the END-OF-HEADER marker, into a cache file keyed by the hash of every file
involved, and imports it. Every site of a path tests its constant first, so numba's
dead-branch pruning removes an unused path before type inference (docs/simulator.md,
"Specialized kernels").

The loop (technical notes §6-7): :func:`run_chunk` integrates a chunk of the runs of a batch
(the caller runs chunks in parallel threads), the model state and the controller's own state
together, with fixed-step Euler, Heun or RK4, batch-major: the step loop outside, every run's
state a column of ``[channel, run]`` arrays (docs/simulator.md, "Batch-major loop"). The law
and the plant are not in this file: they are its first arguments, the law's and the plant's
parts (:mod:`nhstab.law_part`, :mod:`nhstab.plant_part`), compiled once each and called through
numba's first-class function type, so this loop is compiled once for every law and plant
(docs/simulator.md, "Compile once per part"). The same numbers as the run-by-run loop of
:mod:`nhstab.kernel_loop`, bit for bit.
"""

import math

import numpy as np
from numba import njit

from nhstab._numba_pipeline import KernelPipeline, column, rows
from nhstab.kernel import (
    CHUNK,
    FV,
    HALF_PI,
    ITERM,
    RESYNC,
    SLOT,
    TERM,
    delayed_inputs,
    exact_time_factors,
    gaussian_noise,
    int_terms,
    record_row,
    tableau,
    theta_arg,
    zero_delivery,
)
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

_WANT = ALL_PARTS  # bound: metric_parts
_METHOD = 2  # bound: method
_SAMPLED = True  # bound: sampled
_NOISE = True  # bound: noise
#: the installed plug-in metrics (:func:`nhstab.metrics.kernel_binding`: with any, the metric
#: functions above become wrappers that also run theirs, and N_ACC counts their slots)
_PLUGIN_METRICS = ()  # bound: plugin_metrics

# END-OF-HEADER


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
def run_chunk(law_chunk, update_chunk, chart_chunk, forces_chunk, derivative_chunk,
              theta_final_chunk, angle_index, has_update, fid, pc, pd, bias, cp, n_aux,
              n_work, n_surf, surf, has_w, terms, nterm,
              omega, nfreq, y0, z0, method, sampled, hold, n_steps, h, out_every, n_out, out,
              noise_std, seeds, vmax, fmax, gain, ibias, delay, eps_rel, eps_abs, bound, margin,
              metrics, status, n_rows, t_event, lo, hi):
    """The runs ``lo`` to ``hi - 1`` (a chunk) advance together, batch-major.

    The first arguments are the law's parts (``law_chunk``, ``update_chunk``: ``has_update``
    says whether the law has discrete state) and the plant's (``chart_chunk``,
    ``forces_chunk``, ``derivative_chunk``, ``theta_final_chunk``; ``angle_index`` is its
    passive joint angle's index in the model state, -1 for none), each
    ``part(fid, t, arena, off, fv, n)`` (:data:`nhstab.kernel.PART_SIG`) over the arena's
    first ``n`` columns, with the rows it reads and writes named in ``off``
    (:data:`nhstab.kernel.SLOT`) and the input limits in ``fv`` (:data:`nhstab.kernel.FV`).
    The other arguments are those of :mod:`nhstab.kernel_loop`'s ``run_batch``.

    The step loop is outside; each run's augmented state, stage derivative, inputs, internals,
    disturbance, forces, parameters, time factors and metric accumulator are columns of
    ``[channel, run]`` arrays, and each stage is one pass over the chunk in which the closed
    loop (the parts, each over the chunk's runs) reads and writes run ``b``'s columns
    (:func:`~nhstab._numba_pipeline.column`, views without a reference count). What the stage
    needs of time alone (the rotation of the time factors, the stage state ``y + h c k``) is a
    loop of its own over the chunk; the run loop of a stage has no branch on a run's status: a
    stopped run (diverged, left the chart's domain) is still evaluated, but its state is frozen
    and its samples are not recorded (``act``). The operations of each run are those of
    ``run_batch``, in the same order, so the results are the same bit for bit.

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
    n_st, coef, wts = tableau(_METHOD)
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
    # the first row of each block, in the arena's order, then the arena and its views
    o_ya = 0
    o_ys = o_ya + na
    o_k1 = o_ys + na
    o_kacc = o_k1 + na
    o_u = o_kacc + na
    o_dz = o_u + 3
    o_aux = o_dz + nz
    o_d = o_aux + max(n_aux, 1)
    o_f = o_d + 3
    o_x = o_f + 2
    o_xm = o_x + 6
    o_noise = o_xm + 6
    o_macc = o_noise + 6
    o_work = o_macc + N_ACC
    o_pc = o_work + n_work
    o_pd = o_pc + pc.shape[1]
    o_cp = o_pd + pd.shape[1]
    o_tb = o_cp + cp.shape[1]
    o_om = o_tb + ntb * 7
    o_tf0 = o_om + nfm
    o_tfs = o_tf0 + 2 * nfm
    o_rc = o_tfs + 2 * nfm
    o_rs = o_rc + (n_st + 1) * nfm
    o_ierr = o_rs + (n_st + 1) * nfm
    o_buf = o_ierr + nierr * 3
    o_v = o_buf + nbuf * 3
    o_nt = o_v + 1
    o_bias = o_nt + 1
    o_act = o_bias + 1
    arena = np.zeros((o_act + 1, CHUNK))
    YA = arena[o_ya:o_ys]
    YS = arena[o_ys:o_k1]
    K1 = arena[o_k1:o_kacc]
    KACC = arena[o_kacc:o_u]
    U = arena[o_u:o_dz]
    DZ = arena[o_dz:o_aux]
    AUX = arena[o_aux:o_d]
    D = arena[o_d:o_f]
    F = arena[o_f:o_x]
    X = arena[o_x:o_xm]
    XM = arena[o_xm:o_noise]
    NOISE = arena[o_noise:o_macc]
    MACC = arena[o_macc:o_work]
    WORK = arena[o_work:o_pc]
    WORK[:, :] = np.nan
    PC = arena[o_pc:o_pd]
    PD = arena[o_pd:o_cp]
    CP = arena[o_cp:o_tb]
    TB = arena[o_tb:o_om].reshape((ntb, 7, CHUNK))
    OM = arena[o_om:o_tf0]
    TF0 = arena[o_tf0:o_tfs]
    TFS = arena[o_tfs:o_rc]
    RC = arena[o_rc:o_rs].reshape((n_st + 1, nfm, CHUNK))
    RS = arena[o_rs:o_ierr].reshape((n_st + 1, nfm, CHUNK))
    IERR = arena[o_ierr:o_buf].reshape((nierr, 3, CHUNK))
    BUF = arena[o_buf:o_v].reshape((nbuf, 3, CHUNK))
    V = arena[o_v]
    NT = arena[o_nt]  # each run's number of terms
    BIAS = arena[o_bias]  # each run's bias b (the plant's derivative part reads it)
    ACT = arena[o_act]  # 1 while a run runs (the law's update part reads it)
    ITB = np.zeros((ntb, 4, CHUNK), dtype=np.int64)
    SAVED = np.empty((N_ACC, n))  # the accumulator of a run as it stopped
    PWM = np.zeros(ntb, dtype=np.int64)  # per term, its largest power in the chunk
    TU = np.zeros((ntb, 4), dtype=np.int64)  # per term, its integer columns if uniform
    R = np.zeros(n, dtype=np.int64)
    ST = np.zeros(n, dtype=np.int64)
    TEND = np.full(n, n_steps * h)
    act = np.ones(n, dtype=np.bool_)
    STOP = np.zeros(n)  # per step: 0 running, 1 out of bounds, 2 left the chart's domain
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
        BIAS[b] = bias[g]
        ACT[b] = 1.0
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
    # the rows each part reads (nhstab.kernel.SLOT); the chart's p, src and dst per call
    off = np.zeros(len(SLOT), dtype=np.int64)
    off[SLOT.tf] = o_tfs
    off[SLOT.n_tf] = 2 * nfm
    off[SLOT.nz] = nz
    off[SLOT.cp] = o_cp
    off[SLOT.n_cp] = cp.shape[1]
    off[SLOT.u] = o_u
    off[SLOT.dz] = o_dz
    off[SLOT.aux] = o_aux
    off[SLOT.n_aux] = max(n_aux, 1)
    off[SLOT.work] = o_work
    off[SLOT.n_work] = n_work
    off[SLOT.ierr] = o_ierr
    off[SLOT.nierr] = nierr
    off[SLOT.clip_v] = 1 if clip_v else 0
    off[SLOT.ys] = o_ys
    off[SLOT.xm] = o_xm
    off[SLOT.use_noise] = 1 if use_noise else 0
    off[SLOT.d] = o_d
    off[SLOT.f] = o_f
    off[SLOT.k1] = o_k1
    off[SLOT.bias] = o_bias
    off[SLOT.act] = o_act
    off[SLOT.macc] = o_macc
    off[SLOT.pd] = o_pd
    off[SLOT.n_pd] = pd.shape[1]
    off[SLOT.pc] = o_pc
    off[SLOT.n_pc] = pc.shape[1]
    fv = np.empty(len(FV))
    for i in range(3):
        fv[FV.vmax0 + i] = vmx[i]
    for i in range(2):
        fv[FV.fmax0 + i] = fmx[i]
    # the chained state at the start, then the accumulators
    _chart(chart_chunk, fid, arena, off, fv, o_pd, pd.shape[1], 0, o_x, n)
    for b in range(n):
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
    o_ya6 = o_x if physical else 0  # YA is the arena's first block
    XC = X if physical else YS  # rows 0..5: the chained state the disturbance reads
    measured = use_noise or believe
    for k in range(n_steps + 1):
        t = k * h
        # the status test of every run as row loops of selects (each vectorizes), then one
        # pass over the runs whose test failed: out_of_bounds and left_domain of each column
        for b in range(n):
            STOP[b] = 0.0
        for i in range(na):
            for b in range(n):
                STOP[b] = STOP[b] if abs(YA[i, b]) <= bound else 1.0  # NaN fails too
        if physical and angle_index >= 0:
            edge = HALF_PI - margin
            for b in range(n):
                STOP[b] = 2.0 if STOP[b] == 0.0 and abs(YA[angle_index, b]) >= edge else STOP[b]
        alive = 0
        for b in range(n):
            if act[b]:
                ya = column(YA, b)
                st = int(STOP[b])
                if st != 0:
                    act[b] = False
                    ACT[b] = 0.0
                    ST[b] = st
                    TEND[b] = t
                    for i in range(N_ACC):
                        SAVED[i, b] = MACC[i, b]
                    if record and k == 0:  # X holds the chained state of YA still
                        x = column(X, b)
                        u = column(U, b)
                        d = column(D, b)
                        aux = column(AUX, b)
                        f = column(F, b)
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
        if evaluate_now and (has_update or _NOISE or believe):
            # the measured state, then the law's discrete update (each run as run_batch does)
            if _NOISE and use_noise:
                for b in range(n):
                    if act[b]:
                        gaussian_noise(seeds[lo + b], k, nstd, column(NOISE, b))
            if physical:
                _chart(chart_chunk, fid, arena, off, fv, o_pd, pd.shape[1], 0, o_x, n)
            _measured(chart_chunk, fid, arena, off, fv, o_pc, pc.shape[1], 0, o_xm, XM, NOISE,
                      YA6, believe, use_noise, n)
            off[SLOT.src] = o_xm if measured else o_ya6
            off[SLOT.first] = 1 if k == 0 else 0
            off[SLOT.z] = 6  # YA's controller rows
            update_chunk(fid, t, arena, off, fv, n)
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
            # the closed loop of the chunk piece by piece (kernel_loop's evaluate): each piece one
            # loop over the runs, with no branch on a run's status
            if physical:
                _chart(chart_chunk, fid, arena, off, fv, o_pd, pd.shape[1], o_ys, o_x, n)
            if not held:
                if measured:
                    _measured(chart_chunk, fid, arena, off, fv, o_pc, pc.shape[1], o_ys, o_xm,
                              XM, NOISE, YS6, believe, use_noise, n)
                off[SLOT.x] = o_xm if measured else o_ys6
                off[SLOT.z] = o_ys + 6  # YS's controller rows
                law_chunk(fid, ts, arena, off, fv, n)
            disturbance_chunk(TB, NT, PWM, ntm, TU, TFS, XC, D, V, n)
            if physical and not held:
                forces_chunk(fid, ts, arena, off, fv, n)
            if _SAMPLED and not held:
                for b in range(n):
                    delayed_inputs(fid, column(BUF, b), column(U, b), column(F, b))
            derivative_chunk(fid, ts, arena, off, fv, n)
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
                    MACC[ACC.in_theta, b] = theta_arg(fid, angle_index, column(YA, b),
                                                      column(YS6, b))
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
        if ST[b] != 0:
            for i in range(N_ACC):
                MACC[i, b] = SAVED[i, b]
    theta_final_chunk(fid, 0.0, arena, off, fv, n)
    for b in range(n):
        g = lo + b
        acc = column(MACC, b)
        metrics_final(acc, h, n_surf, has_w, physical, ST[b] == 0, metrics[g])
        status[g] = ST[b]
        n_rows[g] = R[b]
        t_event[g] = TEND[b]


@njit(cache=True, inline="always")
def _chart(chart_chunk, fid, arena, off, fv, o_p, n_p, o_src, o_dst, n):
    """Rows ``o_dst`` = the chained state of rows ``o_src`` through the chart of the parameter
    rows ``o_p`` (the plant's ``chart_chunk``)."""
    off[SLOT.p] = o_p
    off[SLOT.n_p] = n_p
    off[SLOT.src] = o_src
    off[SLOT.dst] = o_dst
    chart_chunk(fid, 0.0, arena, off, fv, n)


@njit(cache=True, inline="always")
def _measured(chart_chunk, fid, arena, off, fv, o_pc, n_pc, o_src, o_xm, XM, NOISE, X6, believe,
              use_noise, n):
    """``XM`` = the state the controller measures: the chart of its belief ``o_pc`` of the
    state rows ``o_src`` with ``believe``, else the chained state ``X6``, plus the noise."""
    if believe:
        _chart(chart_chunk, fid, arena, off, fv, o_pc, n_pc, o_src, o_xm, n)
        if _NOISE and use_noise:
            for i in range(6):
                for b in range(n):
                    XM[i, b] += NOISE[i, b]
    elif _NOISE and use_noise:
        for i in range(6):
            for b in range(n):
                XM[i, b] = X6[i, b] + NOISE[i, b]
