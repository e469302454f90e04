"""The pieces of the compiled simulation kernel: model, disturbance, time factors, noise.

The loop itself (:func:`run_batch`, :func:`evaluate`, :func:`evaluate_single`) and the pieces
that call the plant's compiled functions are in :mod:`nhstab.kernel_loop`, a template compiled
once per law and plant class (:mod:`nhstab.kernels`): it
integrates a batch of runs (ranges of runs in parallel threads), the model state (chained state
at ``thesis``/``chained`` fidelity, joint coordinates at ``physical``) together with the
controller's own state, with fixed-step Euler, Heun or RK4 (technical notes §7). The controller
is evaluated at every stage (``continuous``) or held over a sampling period (``sampled``, a
digital controller). Metrics (technical notes §6, :mod:`nhstab.metrics`) are accumulated at
every integrator step; the output is decimated separately. The same per-stage evaluation
serves the adaptive ``solve_ivp`` path, so each formula is written once.

Time factors: the sines and cosines of omega t that the disturbance terms and a law's basis need
(:func:`time_basis`) are computed once per stage time and shared. The fixed-step loop evaluates
them exactly (``math.sin``/``math.cos``) every :data:`RESYNC` steps and advances them in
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
from numba import njit, types

from .layout import layout, names, pack
from .vocabulary import SIMULATION_STATUSES

FIDELITY_CODES = {"thesis": 0, "chained": 1, "physical": 2}
METHOD_CODES = {"euler": 0, "heun": 1, "rk4": 2}
#: the kernel's status codes by name (declared once in nhstab.vocabulary)
STATUS_NAMES = SIMULATION_STATUSES

#: channel layout of the output array: x1..x6, v1, v2, w, d1..d3, then internals and, at
#: ``physical``, the plant's state and forces
CH = layout("BaseChannels", ("x1", "x2", "x3", "x4", "x5", "x6", "v1", "v2", "w",
                             "d1", "d2", "d3"))
BASE_CHANNELS = names(CH)
_CH_X = (CH.x1, CH.x2, CH.x3, CH.x4, CH.x5, CH.x6)
_CH_U = (CH.v1, CH.v2, CH.w)
_CH_D = (CH.d1, CH.d2, CH.d3)
_N_BASE = len(CH)

#: the columns of the kernel's disturbance-term table (:func:`time_basis`) and of its integer
#: copy (:func:`int_terms`)
TERM = layout("KernelTerm", ("channel", "coef", "state", "power", "freq", "alpha", "beta"))
ITERM = layout("KernelTermInt", ("channel", "state", "power", "freq"))


HALF_PI = 0.5 * math.pi
#: steps between exact evaluations of the time factors (angle addition in between)
RESYNC = 64
#: the most runs a batch-major chunk holds (``run_chunk``: the width of its arena; its state,
#: stage derivatives and accumulators, ~200 rows of 8 bytes per run, stay in the L2 cache)
CHUNK = 128


# --------------------------------------------------------------------------------------------
# Model pieces that do not depend on the plant (the plant's are bound per kernel:
# nhstab/kernel_loop.py, chained_state, physical_forces, model_derivative)
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def int_terms(terms, nterm, iterm):
    """The integer columns (channel, state, power, j) of the kernel's term table."""
    for j in range(nterm):
        iterm[j, ITERM.channel] = int(terms[j, TERM.channel])
        iterm[j, ITERM.state] = int(terms[j, TERM.state])
        iterm[j, ITERM.power] = int(terms[j, TERM.power])
        iterm[j, ITERM.freq] = int(terms[j, TERM.freq])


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
        val = terms[j, TERM.coef]
        fj = iterm[j, ITERM.freq]
        if fj >= 0:
            val *= terms[j, TERM.alpha] * tf[2 * fj] + terms[j, TERM.beta] * tf[2 * fj + 1]
        si = iterm[j, ITERM.state]
        if si >= 0:
            xs = x[si]
            for _ in range(iterm[j, ITERM.power]):
                val *= xs
        ch = iterm[j, ITERM.channel]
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
    out = np.zeros((len(table), len(TERM)))
    for i, (ch, coef, st, pw, kind, om, ph) in enumerate(table):
        row = dict(channel=ch, coef=coef, state=st, power=pw)
        if kind == 2.0:  # const
            row.update(freq=-1.0, alpha=0.0, beta=0.0)
        else:
            if om not in freqs:
                freqs.append(float(om))
            cp, sp = (1.0, 0.0) if ph == 0.0 else (math.cos(ph), math.sin(ph))
            alpha, beta = (cp, sp) if kind == 0.0 else (-sp, cp)
            row.update(freq=freqs.index(om), alpha=alpha, beta=beta)
        out[i] = pack(TERM, row)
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
def clip(v, lim):
    if math.isfinite(lim) and not math.isnan(v):
        if v > lim:
            return lim
        if v < -lim:
            return -lim
    return v


@njit(cache=True, inline="always")
def chained_derivative(fid, bias, y, u, d, dy):
    """dy/dt of the chained form at ``thesis`` (w applied, bias b) or ``chained`` (notes §1)."""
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
# The batch loop
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def out_of_bounds(ya, bound):
    for i in range(ya.shape[0]):
        if not abs(ya[i]) <= bound:  # true for NaN too
            return True
    return False


@njit(cache=True, inline="always")
def _record(out, b, r, t, x, u, d, aux, n_aux, physical, y, f):
    """Row r of run b: the channels :data:`BASE_CHANNELS` (:data:`CH`), then the law's
    internals, then at ``physical`` the plant's state and its two forces. ``out`` is
    channel-major, ``out[channel, run, row]``, so that each channel of a batch is one
    contiguous block that becomes a stored column without a gather (nhstab.trajectories)."""
    for i in range(6):
        out[_CH_X[i], b, r] = x[i]
    for i in range(3):
        out[_CH_U[i], b, r] = u[i]
        out[_CH_D[i], b, r] = d[i]
    for i in range(n_aux):
        out[_N_BASE + i, b, r] = aux[i]
    if physical:
        for i in range(6):
            out[_N_BASE + n_aux + i, b, r] = y[i]
        for i in range(2):
            out[_N_BASE + n_aux + 6 + i, b, r] = f[i]


@njit(cache=True, error_model="numpy")  # as the kernels' run_batch, which call it
def record_row(out, b, r, t, x, u, d, aux, n_aux, physical, y, f):
    """:func:`_record` as a call: one compile shared by every kernel (its argument types are
    the same in all), instead of its IR inlined into each (docs/benchmarks.md, "Kernel
    compile time"). It runs once per recorded row, not per stage."""
    _record(out, b, r, t, x, u, d, aux, n_aux, physical, y, f)


# --------------------------------------------------------------------------------------------
# Pieces of both loops that do not depend on the law or the plant
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def chained_inputs(fid, ierr, u):
    """The chained inputs as the actuators deliver them (``thesis``: v1, v2, w; ``chained``:
    v1, v2, w not being applied): ``gain * u + bias`` per channel, ``ierr`` holding the gains
    (row 0) and biases (row 1), or no rows for the nominal inputs (untouched, bit for bit). A
    law without w commands 0 on it (notes §1), so at ``thesis`` a bias on w acts alone. (A
    loop of three with a test, not a loop of 2 or 3: a trip count known when compiling is
    unrolled, and an inner loop left in a loop over the runs keeps that loop from
    vectorizing.)"""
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
def input_errors(gain, ibias):
    """The input-channel errors as the loops read them: rows (gains, biases), or no rows when
    every gain is 1 and every bias 0 (the nominal path, bit for bit)."""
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


@njit(cache=True, inline="always")
def tableau(method):
    """(stages, coef, weights) of the explicit method ``method`` (:data:`METHOD_CODES`), whose
    stage s uses ``y + h * coef[s] * k_{s-1}``: Euler, Heun, classic RK4 (notes §7)."""
    if method == 0:
        return 1, np.array([0.0]), np.array([1.0])
    if method == 1:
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


@njit(cache=True, inline="always")
def left_domain(physical, ai, y, margin):
    """Whether the arm reached the chart's edge |angle| >= pi/2 - margin (``physical``; the
    angle is joint ``ai`` of the plant's state, and a plant without a passive joint angle,
    ``angle_index`` None, passed as -1, has no edge)."""
    return physical and ai >= 0 and abs(y[max(ai, 0)]) >= HALF_PI - margin


@njit(cache=True, inline="always")
def theta_arg(fid, ai, y, x):
    """What the loops maximize for max |theta|: the joint angle ``y[ai]`` at ``physical`` (for
    a plant whose q holds it, ``ai`` >= 0), else x3. theta is the plant part's
    ``theta_from_arg`` of its maximum modulus (the plant's ``angle`` is monotone in x3), so a
    loop takes one arctangent per run instead of one per step."""
    if fid == 2 and ai >= 0:
        return y[ai]
    return x[2]


# --------------------------------------------------------------------------------------------
# The parts of the batch-major loop (docs/simulator.md, "Compile once per part")
# --------------------------------------------------------------------------------------------
#: what a part reads of the loop's arena (``off``, an int64 vector): the first row of each
#: block and the blocks' sizes, by name. ``p``/``n_p``, ``src`` and ``dst`` are the chart's
#: parameters, source state and destination, set by the loop before each call of it
SLOT = layout("PartSlot", (
    "tf", "n_tf", "x", "z", "nz", "cp", "n_cp", "u", "dz", "aux", "n_aux", "work", "n_work",
    "ierr", "nierr", "clip_v", "p", "n_p", "src", "dst", "ys", "xm", "use_noise", "d", "f",
    "k1", "bias", "act", "first", "macc", "pd", "n_pd", "pc", "n_pc"))
#: what a part reads of the loop's float vector (``fv``): the input limits
FV = layout("PartFloat", ("vmax0", "vmax1", "vmax2", "fmax0", "fmax1"))
_A2 = types.float64[:, ::1]
#: the signature of every part: ``part(fid, t, arena, off, fv, n)`` over the first ``n``
#: columns (runs) of the arena, compiled once per law or plant and called by the loop
#: through numba's first-class function type
PART_SIG = types.none(types.int64, types.float64, _A2, types.int64[::1], types.float64[::1],
                      types.int64)
