"""The compiled simulation kernel: one fixed-step loop for every model, law and batch.

One numba function, :func:`run_batch`, integrates a batch of runs in parallel (``prange`` over
runs): the model state (chained state at ``thesis``/``chained`` fidelity, joint coordinates at
``physical``) together with the controller's own state, with fixed-step Euler, Heun or RK4
(technical notes §7). The controller is evaluated at every stage (``continuous``) or held over a
sampling period (``sampled``, a digital controller). Metrics (technical notes §6) are accumulated
at every integrator step; the output is decimated separately.

The same per-stage function, :func:`evaluate`, serves the adaptive ``solve_ivp`` path, and the
same metric accumulator (:mod:`nhstab.metrics`) computes its metrics, so each formula is
written once.

Time factors: the sines and cosines of omega t that the disturbance terms and a law's basis need
(:func:`time_basis`) are computed once per stage time and shared. The fixed-step loop evaluates
them exactly (``math.sin``/``math.cos``) every :data:`_RESYNC` steps and advances them in
between by angle addition with the exact sin/cos of omega c_s h; they agree with a direct
evaluation to the rounding of omega t itself (a few 1e-14 at omega t ~ 500).

Models (technical notes §1):

* ``thesis``: ``x2' = v1 + d1, x4' = v2 + d2, x6' = x3 v1 + w + d3 - b`` (w applied; a law without
  w applies 0);
* ``chained``: the same with w not applied and no bias;
* ``physical``: ``M(q) q'' + h = tau(f) + M(q) J(q)^-1 d`` with forces f from the input map.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .controllers._dispatch import control_law, discrete_update
from .metrics import ACC, N_ACC, metrics_final, metrics_init, metrics_sample
from .plants import (
    FL,
    PP,
    _fl_accel,
    _fl_chart,
    _fl_forces,
    _fl_jinv,
    _ppr_accel,
    _ppr_chart,
    _ppr_forces,
    _ppr_jinv,
)

FIDELITY_CODES = {"thesis": 0, "chained": 1, "physical": 2}
METHOD_CODES = {"euler": 0, "heun": 1, "rk4": 2}
STATUS_NAMES = ("ok", "diverged", "left_domain")

#: channel layout of the output array: x1..x6, v1, v2, w, d1..d3, internals, [q, dq, forces]
BASE_CHANNELS = ("x1", "x2", "x3", "x4", "x5", "x6", "v1", "v2", "w", "d1", "d2", "d3")


_HALF_PI = 0.5 * math.pi
#: steps between exact evaluations of the time factors (angle addition in between)
_RESYNC = 64


# --------------------------------------------------------------------------------------------
# Model pieces
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def chained_state(fid, pcode, pp, y, x):
    """The chained state of model state y (through the chart at ``physical`` fidelity)."""
    if fid == 2:
        if pcode == 0:
            r = _fl_chart(pp[FL.gamma], y[0], y[1], y[2], y[3], y[4], y[5])
        else:
            r = _ppr_chart(pp[PP.a5], pp[PP.a6], y[0], y[1], y[2], y[3], y[4], y[5])
        x[0], x[1], x[2], x[3], x[4], x[5] = r
    else:
        for i in range(6):
            x[i] = y[i]


@njit(cache=True, inline="always")
def theta_arg(fid, pcode, pp, y, x):
    """The passive angle's argument: theta at ``physical``, else tan theta (scaled per chart).

    theta = :func:`theta_from_arg` of it, an odd increasing function, so max |theta| is
    theta_from_arg(max |arg|): the kernel takes one arctangent per run instead of one per step.
    """
    if fid == 2:
        return y[2]
    if pcode == 0:
        return x[2]
    return x[2] / pp[PP.a5]


@njit(cache=True, inline="always")
def theta_from_arg(fid, a):
    return a if fid == 2 else math.atan(a)


@njit(cache=True, inline="always")
def theta_of(fid, pcode, pp, y, x):
    """The passive angle: the joint coordinate at ``physical``, else via the chart inverse."""
    return theta_from_arg(fid, theta_arg(fid, pcode, pp, y, x))


@njit(cache=True, inline="always")
def int_terms(terms, nterm, iterm):
    """The integer columns (channel, state, power, j) of the kernel's term table."""
    for j in range(nterm):
        iterm[j, 0] = int(terms[j, 0])
        iterm[j, 1] = int(terms[j, 2])
        iterm[j, 2] = int(terms[j, 3])
        iterm[j, 3] = int(terms[j, 4])


@njit(cache=True, inline="always")
def disturbance(terms, iterm, nterm, tf, x, d):
    """(d1, d2, d3) = sum of coef * x_s**power * f(omega t + phase) (notes §4).

    ``terms`` is the kernel's term table (:func:`time_basis`): per term (channel, coef, state,
    power, j, alpha, beta) with ``f = alpha sin(omega_j t) + beta cos(omega_j t)`` from the time
    factors ``tf`` (j = -1: f = 1); ``iterm`` holds its integer columns (:func:`int_terms`).
    """
    d0 = 0.0
    d1 = 0.0
    d2 = 0.0
    for j in range(nterm):
        val = terms[j, 1]
        fj = iterm[j, 3]
        if fj >= 0:
            val *= terms[j, 5] * tf[2 * fj] + terms[j, 6] * tf[2 * fj + 1]
        si = iterm[j, 1]
        if si >= 0:
            xs = x[si]
            for _ in range(iterm[j, 2]):
                val *= xs
        ch = iterm[j, 0]
        if ch == 0:
            d0 += val
        elif ch == 1:
            d1 += val
        else:
            d2 += val
    d[0] = d0
    d[1] = d1
    d[2] = d2


def time_basis(freqs, table):
    """Frequency list and kernel term table of one run (see :func:`disturbance`).

    ``freqs`` are the law's :meth:`~nhstab.controllers.base.Controller.time_frequencies`; the
    disturbance's frequencies not among them are appended. ``table`` is
    :meth:`nhstab.disturbances.Disturbance.pack`. sin(w t + p) = cos p sin w t + sin p cos w t
    and cos(w t + p) = -sin p sin w t + cos p cos w t (p = 0 gives alpha, beta = 1, 0 exactly).
    """
    freqs = [float(w) for w in freqs]
    out = np.zeros((len(table), 7))
    for i, (ch, coef, st, pw, kind, om, ph) in enumerate(table):
        out[i, :4] = ch, coef, st, pw
        if kind == 2.0:  # const
            out[i, 4:] = -1.0, 0.0, 0.0
            continue
        if om not in freqs:
            freqs.append(float(om))
        cp, sp = (1.0, 0.0) if ph == 0.0 else (math.cos(ph), math.sin(ph))
        out[i, 4] = freqs.index(om)
        out[i, 5:] = (cp, sp) if kind == 0.0 else (-sp, cp)
    return freqs, out


@njit(cache=True, inline="always")
def exact_time_factors(om, nf, t, tf):
    """tf[2j], tf[2j + 1] = sin(om_j t), cos(om_j t)."""
    for j in range(nf):
        a = om[j] * t
        tf[2 * j] = math.sin(a)
        tf[2 * j + 1] = math.cos(a)


@njit(cache=True, inline="always")
def rotate_time_factors(src, rc, rs, r, nf, dst):
    """dst = src advanced by the angles whose (cos, sin) are (rc[r, j], rs[r, j])."""
    for j in range(nf):
        sn = src[2 * j]
        cs = src[2 * j + 1]
        dst[2 * j] = sn * rc[r, j] + cs * rs[r, j]
        dst[2 * j + 1] = cs * rc[r, j] - sn * rs[r, j]


@njit(cache=True, inline="always")
def _clip(v, lim):
    if math.isfinite(lim) and not math.isnan(v):
        if v > lim:
            return lim
        if v < -lim:
            return -lim
    return v


@njit(cache=True, inline="always")
def physical_forces(pcode, pp, y, xm, noise, u, fmax, f):
    """Forces (x component first) that realize (v1, v2) through the input map, clipped.

    The input map is part of the controller: it uses the angle and rate the controller
    measures, i.e. the chart inverse (notes §2–3) of the measured chained state ``xm`` when
    (x3, x4) carry noise, else the joint state ``y`` itself (bit-identical without noise).
    """
    th = y[2]
    dth = y[5]
    if noise[2] != 0.0 or noise[3] != 0.0:
        if pcode == 0:
            th = math.atan(xm[2])
            c = math.cos(th)
            dth = xm[3] * c * c
        else:
            th = math.atan(xm[2] / pp[PP.a5])
            c = math.cos(th)
            dth = xm[3] * c * c / pp[PP.a5]
    if pcode == 0:
        fx, fy = _fl_forces(pp[FL.m], pp[FL.d], pp[FL.gamma], th, dth, u[0], u[1])
    else:
        fx, fy = _ppr_forces(pp[PP.a1], pp[PP.a2], pp[PP.a4], pp[PP.a5], pp[PP.a6],
                            th, dth, u[0], u[1])
    f[0] = _clip(fx, fmax[0])
    f[1] = _clip(fy, fmax[1])


@njit(cache=True, inline="always")
def model_derivative(fid, pcode, pp, bias, y, u, d, f, dy):
    """dy/dt of the model (notes §1–3); at ``physical`` ``f`` must hold the forces already."""
    if fid == 2:
        if pcode == 0:
            a0, a1, a2 = _fl_accel(pp[FL.m], pp[FL.I], pp[FL.d], y[2], y[5], f[0], f[1])
            b0, b1, b2 = _fl_jinv(pp[FL.gamma], y[2], d[0], d[1], d[2])
        else:
            a0, a1, a2 = _ppr_accel(pp[PP.a1], pp[PP.a2], pp[PP.a3], pp[PP.a4], pp[PP.l3], y[2],
                                    y[5], f[0], f[1])
            b0, b1, b2 = _ppr_jinv(pp[PP.a5], pp[PP.a6], y[2], d[0], d[1], d[2])
        dy[0] = y[3]
        dy[1] = y[4]
        dy[2] = y[5]
        dy[3] = a0 + b0
        dy[4] = a1 + b1
        dy[5] = a2 + b2
    else:
        dy[0] = y[1]
        dy[1] = u[0] + d[0]
        dy[2] = y[3]
        dy[3] = u[1] + d[1]
        dy[4] = y[5]
        dy[5] = y[2] * u[0] + d[2]
        if fid == 0:
            w = u[2]
            if math.isnan(w):
                w = 0.0  # a law without the virtual input applies 0 (notes §1)
            dy[5] += w - bias


# --------------------------------------------------------------------------------------------
# Measurement noise: a counter-based generator, so each run's noise depends on its seed only.
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _u01(seed, k, i):
    z = (np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15)
         + np.uint64(k) * np.uint64(0xBF58476D1CE4E5B9)
         + np.uint64(i) * np.uint64(0x94D049BB133111EB) + np.uint64(0x2545F4914F6CDD1D))
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return (float(z >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def gaussian_noise(seed, k, std, out):
    """Standard normal (Box-Muller) times std[i], determined by (seed, k, i) alone."""
    for i in range(6):
        if std[i] > 0.0:
            u1 = _u01(seed, k, 2 * i)
            u2 = _u01(seed, k, 2 * i + 1)
            out[i] = std[i] * math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)
        else:
            out[i] = 0.0


# --------------------------------------------------------------------------------------------
# One evaluation of the closed loop
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def evaluate(fid, pcode, pp, bias, ccode, cp, terms, iterm, nterm, vmax, fmax, clip_v, t, tf,
             ya, noise, use_noise, held, u, dz, aux, d, f, x, xm, z, dya, work):
    """Derivative of the augmented state ya = (model state, controller state) at time t.

    ``tf`` holds the time factors at t (:func:`time_basis`); ``clip_v`` is whether any entry of
    ``vmax`` is finite. The caller passes views made once per run (a view made per call costs
    two atomic reference-count updates): ``x`` is a scratch array at ``physical`` fidelity,
    where the chained state is computed into it, and the view ``ya[:6]`` elsewhere; ``z`` is
    ``ya[6:]``; ``xm`` receives the measured state ``x + noise`` if ``use_noise``, else it is
    ``x`` itself.

    With ``held`` False the law is evaluated at the measured state and writes ``u``, ``dz``,
    ``aux``; with ``held`` True the given ``u`` and ``dz`` are used (zero-order hold). At
    ``physical`` fidelity the forces ``f`` are the controller's output: computed with the law,
    held with it. Always writes the disturbance ``d`` and ``dya``.
    """
    nz = dz.shape[0]
    if fid == 2:
        chained_state(fid, pcode, pp, ya, x)
    if not held:
        if use_noise:
            for i in range(6):
                xm[i] = x[i] + noise[i]
        control_law(ccode, t, tf, xm, z, cp, u, dz, aux, work)
        if clip_v:
            for i in range(3):
                u[i] = _clip(u[i], vmax[i])
    disturbance(terms, iterm, nterm, tf, x, d)
    if fid == 2 and not held:
        physical_forces(pcode, pp, ya, xm, noise, u, fmax, f)
    model_derivative(fid, pcode, pp, bias, ya, u, d, f, dya)
    for i in range(nz):
        dya[6 + i] = dz[i]


# --------------------------------------------------------------------------------------------
# The batch loop
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _out_of_bounds(ya, bound):
    for i in range(ya.shape[0]):
        if not abs(ya[i]) <= bound:  # true for NaN too
            return True
    return False


@njit(cache=True, inline="always")
def _record(out, b, r, t, x, u, d, aux, n_aux, physical, y, f):
    for i in range(6):
        out[b, r, i] = x[i]
    for i in range(3):
        out[b, r, 6 + i] = u[i]
        out[b, r, 9 + i] = d[i]
    for i in range(n_aux):
        out[b, r, 12 + i] = aux[i]
    if physical:
        for i in range(6):
            out[b, r, 12 + n_aux + i] = y[i]
        out[b, r, 18 + n_aux] = f[0]
        out[b, r, 19 + n_aux] = f[1]


@njit(parallel=True, cache=True, error_model="numpy")
def run_batch(fid, pcode, pp, bias, ccode, cp, n_aux, n_work, n_surf, has_w, terms, nterm,
              omega, nfreq, y0, z0, method, sampled, hold, n_steps, h, out_every, n_out, out,
              noise_std, seeds, vmax, fmax, eps_rel, eps_abs, bound, margin,
              metrics, status, n_rows, t_event):
    """Integrate every run of the batch; see the module docstring.

    Writes, per run b: ``out[b, :n_rows[b]]`` (decimated rows, channel layout as
    :data:`BASE_CHANNELS` + internals + plant coordinates and forces at ``physical``),
    ``metrics[b]`` (:data:`nhstab.metrics.OUT`), ``status[b]`` (index into
    :data:`STATUS_NAMES`) and ``t_event[b]`` (time of termination, or the horizon).
    ``omega[b, :nfreq[b]]`` are the frequencies of run b's time factors (:func:`time_basis`).
    """
    nb = y0.shape[0]
    nz = z0.shape[1]
    na = 6 + nz
    physical = fid == 2
    # explicit tableaux whose stage s uses y + h * coef[s] * k_{s-1}: Euler, Heun, classic RK4
    if method == 0:
        n_st = 1
        coef = np.array([0.0])
        wts = np.array([1.0])
    elif method == 1:
        n_st = 2
        coef = np.array([0.0, 1.0])
        wts = np.array([0.5, 0.5])
    else:
        n_st = 4
        coef = np.array([0.0, 0.5, 0.5, 1.0])
        wts = np.array([1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0])
    record = n_out > 0
    nfm = omega.shape[1]
    for b in prange(nb):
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
        ppb = pp[b].copy()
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
        nstd = noise_std.copy()
        # time factors: tf0 at t_k, exact every _RESYNC steps; rc/rs[s] rotate t_k to stage s's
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
        for i in range(6):
            if nstd[i] > 0.0:
                use_noise = True
        # views made once per run (see evaluate): chained and controller parts of ys and ya,
        # and the measured state
        xs = x if physical else ys[:6]
        xa = x if physical else ya[:6]
        zs = ys[6:]
        za = ya[6:]
        xms = xm if use_noise else xs
        xma = xm if use_noise else xa
        chained_state(fid, pcode, ppb, ya, x)
        metrics_init(acc, x, eps_rel, eps_abs)
        st = 0
        r = 0
        t_end = n_steps * h
        completed = True
        for k in range(n_steps + 1):
            t = k * h
            if _out_of_bounds(ya, bound):
                st = 1
            elif physical and abs(ya[2]) >= _HALF_PI - margin:
                st = 2
            if st != 0:
                t_end = t
                completed = False
                if record and k == 0 and n_out > 0:
                    # a run stopped at t = 0 (its IC is already past the bound or the chart's
                    # edge) keeps its initial state as its one row; inputs are not evaluated
                    chained_state(fid, pcode, ppb, ya, x)
                    for i in range(3):
                        u[i] = np.nan
                        d[i] = np.nan
                    aux[:] = np.nan
                    f[:] = np.nan
                    _record(out, b, r, t, x, u, d, aux, n_aux, physical, ya, f)
                    r += 1
                break
            if k % _RESYNC == 0:
                exact_time_factors(om, nf, t, tf0)
            evaluate_now = (not sampled) or (k % hold == 0)
            if evaluate_now:
                if use_noise:
                    gaussian_noise(seeds[b], k, nstd, noise)
                if physical:
                    chained_state(fid, pcode, ppb, ya, x)
                if use_noise:
                    for i in range(6):
                        xm[i] = xa[i] + noise[i]
                discrete_update(ccode, t, xma, za, cpb, k == 0)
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
                    held = sampled
                evaluate(fid, pcode, ppb, bias[b], ccode, cpb, tb, itb, ntb, vmx, fmx, clip_v,
                         (k + coef[sg]) * h, tfs, ys, noise, use_noise, held, u, dz, aux, d, f,
                         xs, xms, zs, k1, work)
                if sg == 0:  # ys = ya here, so xs is the chained state at t
                    th = theta_arg(fid, pcode, ppb, ya, xs)  # max |th| -> max |theta| at the end
                    if record and (k % out_every == 0 or k == n_steps):
                        _record(out, b, r, t, xs, u, d, aux, n_aux, physical, ya, f)
                        r += 1
                    metrics_sample(acc, k, t, h, xs, u, aux, n_surf, has_w, f, physical, th,
                                   eps_abs)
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
        acc[ACC.max_theta] = theta_from_arg(fid, acc[ACC.max_theta])
        metrics_final(acc, h, n_surf, has_w, physical, completed, metrics[b])
        status[b] = st
        n_rows[b] = r
        t_event[b] = t_end


@njit(cache=True)
def evaluate_single(fid, pcode, pp, bias, ccode, cp, n_aux, n_work, terms, nterm, omega, nfreq,
                    vmax, fmax, t, ya):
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
    chained_state(fid, pcode, pp, ya, x)
    evaluate(fid, pcode, pp, bias, ccode, cp, terms, iterm, nterm, vmax, fmax, True, t, tf, ya,
             np.zeros(6), False, False, u, dz, aux, d, f, x, x, ya[6:], dya,
             np.full(n_work, np.nan))
    return dya, u, aux, d, f, x
