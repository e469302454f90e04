"""Metrics of a closed-loop run (technical notes §6), accumulated sample by sample.

Every metric is one :class:`Metric` declaration: nhstab's own in :data:`BUILTIN`, a plug-in's
under the entry-point group ``nhstab.metrics``. The metric vector :data:`OUT`, the parts
:data:`PARTS` a caller selects by, :data:`METRIC_NAMES` (the run table's metric columns: the
built-in ones, then the plug-ins'), the reports' headers and summary columns derive from them.
The running accumulator is the layout :data:`ACC` (:mod:`nhstab.layout`); the compiled
functions read the slots by name.

Definitions (notes §6): settling time = first time after which the state stays in the band
max(eps_rel ||x(0)||_inf, eps_abs) to the end of the horizon (per component and for the
norm); surface settling likewise with the band eps_abs; IAE/ISE/ITAE of ||x||_inf, energy and
fuel of (v1, v2) and of w, by the trapezoidal rule; peaks; chattering as total variation of the
inputs; sign changes of the surfaces; final norm; max |theta|; peak forces, force energy and
fuel at ``physical``; t_end, the time of the last sample.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import cache

import numpy as np
from numba import njit

from ._numba_pipeline import select
from .layout import layout, names

__all__ = [  # noqa: F822 - METRIC_NAMES is the module's __getattr__ (plug-ins load on use)
    "Metric", "BUILTIN", "BUILTIN_NAMES", "METRIC_NAMES", "N_METRICS", "OUT", "ACC", "PARTS",
    "PART", "ALL_PARTS", "ACC_IN_X", "ACC_IN_U", "ACC_IN_F", "GROUP", "GROUP_STATISTICS",
    "plugin_metrics", "plugin_key", "declared", "metric_names", "kernel_binding",
    "plugin_references", "metric_parts", "metrics_init", "metrics_surfaces", "metrics_sample",
    "metrics_final", "metrics_from_samples"]


#: the statistics a metric may declare over a group's runs (``Metric.group``): the comparison
#: table's median and its worst run
GROUP_STATISTICS = ("median", "max")


@dataclass(frozen=True)
class Metric:
    """One metric, declared once: everything else (the metric vector :data:`OUT`, the parts
    :data:`PARTS`, :data:`METRIC_NAMES`, the run table's columns, the reports' headers and
    summary columns) is derived from the declarations (:func:`declared`).

    A built-in metric names the ``part`` of the accumulator whose per-step work computes it
    (:func:`metrics_sample`, :func:`metrics_final`). A plug-in metric (registered under the
    entry-point group ``nhstab.metrics``, docs/plugins.md) brings its own compiled functions,
    written for one run and wrapped in the chunk loop by the kernel generator
    (:func:`kernel_binding`): ``init(acc, x0)``, ``sample(acc, k, t, h, x, u, aux)`` (sample
    k at time t, spacing h; x the chained state, u = (v1, v2, w), aux the law's internals),
    ``final(acc, h, completed) -> float``, on its own ``n_acc`` accumulator slots, and its
    plain-numpy ``reference(t, X, U, AUX) -> float`` from the samples (the adaptive path uses
    it; tests compare it with the compiled value).
    """

    name: str
    #: the reports' header (without the unit)
    label: str
    #: "" for a quantity of the chained coordinates, which have no physical unit
    unit: str = ""
    part: str = ""
    #: shown in the reports' summary tables (per run)
    summary: bool = False
    #: statistics over a group's runs in the sweep report's comparison table (each one of
    #: :data:`GROUP_STATISTICS`)
    group: tuple[str, ...] = ()
    n_acc: int = 0
    init: Callable | None = None
    sample: Callable | None = None
    final: Callable | None = None
    reference: Callable | None = None

    @property
    def header(self) -> str:
        """The column header: the label and, if any, the unit."""
        return f"{self.label} ({self.unit})" if self.unit else self.label

    def group_header(self, stat: str) -> str:
        """The comparison table's header of a statistic over a group (max: the worst run)."""
        word = {"max": "worst"}.get(stat, stat)
        return f"{self.label} {word} ({self.unit})" if self.unit else f"{self.label} {word}"


def _each(part: str, names_: Iterable[str], label: str, unit: str = "") -> tuple[Metric, ...]:
    return tuple(Metric(n, label.format(n.rpartition("_")[2]), unit, part) for n in names_)


#: nhstab's own metrics (technical notes §6; docs/simulator.md, "Metrics"), in the order of
#: the metric vector; each part's metrics consecutive
BUILTIN: tuple[Metric, ...] = (
    Metric("settling_s", "settling", "s", "settling", summary=True),
    Metric("settled", "settled", "", "settling"),
    *_each("settling_components", (f"settling_x{i}" for i in range(1, 7)), "{} settles", "s"),
    *_each("surface_settling", (f"surface_settling_s{i}" for i in range(1, 4)), "{} settles",
           "s"),
    Metric("surface_settling_s", "surfaces settle", "s", "surface_settling", summary=True),
    Metric("iae", "IAE", "", "errors"),
    Metric("ise", "ISE", "", "errors"),
    Metric("itae", "ITAE", "", "errors"),
    Metric("energy", "input energy", "", "effort", summary=True),
    Metric("fuel", "input fuel", "", "effort"),
    Metric("energy_w", "energy of w", "", "effort"),
    Metric("fuel_w", "fuel of w", "", "effort"),
    Metric("peak_v1", "peak |v₁|", "", "peaks", summary=True, group=("median",)),
    Metric("peak_v2", "peak |v₂|", "", "peaks", summary=True, group=("median",)),
    Metric("peak_w", "peak |w|", "", "peaks"),
    Metric("chattering_tv_v1", "TV(v₁)", "", "chattering"),
    Metric("chattering_tv_v2", "TV(v₂)", "", "chattering", summary=True, group=("median",)),
    Metric("chattering_tv_w", "TV(w)", "", "chattering"),
    *_each("sign_changes", (f"sign_changes_s{i}" for i in range(1, 4)), "sign changes of {}"),
    Metric("final_norm", "final ‖x‖∞", "", "final_norm", summary=True),
    Metric("max_abs_theta_deg", "max |θ|", "deg", "theta", summary=True,
           group=("median", "max")),
    Metric("peak_force_x", "peak |f_x|", "N", "forces"),
    Metric("peak_force_y", "peak |f_y|", "N", "forces"),
    Metric("peak_force", "peak force", "N", "forces", summary=True, group=("median", "max")),
    Metric("force_energy", "force energy", "N²·s", "forces", summary=True),
    Metric("force_fuel", "force fuel", "N·s", "forces"),
    Metric("t_end", "end time", "s", "t_end"),
)

#: the metric vector of the compiled kernel (its built-in part; the plug-in metrics follow)
OUT = layout("Metrics", (m.name for m in BUILTIN))
#: the built-in metrics' names (what the golden outputs hold)
BUILTIN_NAMES = names(OUT)
N_METRICS = len(OUT)

#: the accumulator: ``out_*`` = index of the last sample outside the band (-1: none), the
#: running integrals, sums and peaks, ``prev_*`` = the previous sample's integrands, and
#: ``s*`` = the sample's surface values (:func:`metrics_surfaces`); ``in_*`` = the sample
#: itself, where the batch-major loop gathers it (:data:`ACC_IN_X`)
ACC = layout("Accumulator", (
    "band", "out_norm", "out_x1", "out_x2", "out_x3", "out_x4", "out_x5", "out_x6",
    "out_s1", "out_s2", "out_s3",
    "iae", "ise", "itae", "energy", "fuel", "energy_w", "fuel_w",
    "peak_v1", "peak_v2", "peak_w", "tv_v1", "tv_v2", "tv_w",
    "sc_s1", "sc_s2", "sc_s3", "last_norm", "max_theta", "peak_fx", "peak_fy",
    "force_energy", "force_fuel", "k_last",
    "prev_v1", "prev_v2", "prev_s1", "prev_s2", "prev_s3",
    "prev_norm", "prev_tn", "prev_e", "prev_fu", "prev_w", "prev_fe", "prev_ff", "t_last",
    "s1", "s2", "s3",
    "in_x1", "in_x2", "in_x3", "in_x4", "in_x5", "in_x6", "in_v1", "in_v2", "in_w", "in_f1",
    "in_f2", "in_theta",
))
N_ACC = len(ACC)
#: the first ``in_*`` slot of x, of u = (v1, v2, w) and of f, each block consecutive (6, 3
#: and 2 slots): the batch-major loop copies the sample there and hands
#: :func:`metrics_sample` views of them, so that its loop over a chunk reads and writes rows
#: at constant distances only (the arena's other blocks sit at distances known at run time
#: only, and LLVM would need an overlap check per pair of rows: docs/simulator.md,
#: "Batch-major loop")
ACC_IN_X, ACC_IN_U, ACC_IN_F = ACC.in_x1, ACC.in_v1, ACC.in_f1
if (ACC.in_x6 - ACC_IN_X, ACC.in_w - ACC_IN_U, ACC.in_f2 - ACC_IN_F) != (5, 2, 1):
    raise ImportError("nhstab.metrics: ACC's in_x*, in_v1..in_w, in_f* must be consecutive")

#: the parts of the accumulator a caller can select metrics by: each part's per-step work
#: computes exactly these metrics (``nhstab.simulate(..., metrics=...)``; a kernel compiled for
#: a selection skips the other parts at every step). ``t_end`` and the sample count every
#: settling time needs are always kept.
PARTS = tuple((p, tuple(m.name for m in BUILTIN if m.part == p))
              for p in dict.fromkeys(m.part for m in BUILTIN))
PART = layout("MetricParts", (name for name, _ in PARTS))
#: every part computed: the default kernel's selection
ALL_PARTS = (True,) * len(PART)
_PART_OF = {m: i for i, (_, ms) in enumerate(PARTS) for m in ms}

#: the entry-point group of plug-in metrics (docs/plugins.md, "A metric of your own")
GROUP = "nhstab.metrics"
_HOOKS = ("init", "sample", "final")


@cache
def plugin_metrics() -> tuple[Metric, ...]:
    """The installed plug-in metrics, by name (their kernel slots and columns follow the
    built-in ones in this order).

    Raises
    ------
    nhstab.registry.PluginError
        A registered metric that cannot be used; the message names it and the problem.
    """
    from .registry import PluginError, load_plugin, plugins

    out = {}
    for p in sorted({p.name: p for p in plugins("metric").values()}.values(),
                    key=lambda p: p.name):
        m = load_plugin(p)
        if not isinstance(m, Metric):
            raise PluginError(f"{p.label}: is not a nhstab.metrics.Metric")
        if m.name != p.name or not m.name.isidentifier() or m.name in OUT._fields:
            raise PluginError(f"{p.label}: its name {m.name!r} must be the entry point's, a"
                              " Python identifier, and not a built-in metric's")
        if not (isinstance(m.group, tuple) and set(m.group) <= set(GROUP_STATISTICS)):
            raise PluginError(f"{p.label}: group = {m.group!r} must be a tuple of "
                              f"{', '.join(map(repr, GROUP_STATISTICS))}")
        if not (isinstance(m.n_acc, int) and m.n_acc >= 1):
            raise PluginError(f"{p.label}: n_acc = {m.n_acc!r} must be an int >= 1")
        for role in _HOOKS:
            if not hasattr(getattr(m, role), "py_func"):
                raise PluginError(f"{p.label}: {role} must be a numba.njit function")
        if not callable(m.reference):
            raise PluginError(f"{p.label}: reference must be a function of the samples")
        out[m.name] = m
    return tuple(out.values())


@cache
def plugin_key() -> str:
    """The installed plug-in metrics' names, versions and source hashes ("" without any):
    part of every kernel's cache key, since they are bound into every kernel."""
    from .registry import plugin_provenance

    return ";".join(f"metric {m.name} {plugin_provenance('metric', m.name)}"
                    for m in plugin_metrics())


def declared() -> tuple[Metric, ...]:
    """Every metric a run reports: the built-in ones, then the installed plug-ins'."""
    return BUILTIN + plugin_metrics()


def metric_names() -> tuple[str, ...]:
    """:data:`METRIC_NAMES`: the built-in metrics in their slots' order (:data:`OUT`), then
    the plug-ins' (their slots follow)."""
    return BUILTIN_NAMES + tuple(m.name for m in plugin_metrics())


def __getattr__(name: str):
    # METRIC_NAMES includes the plug-in metrics, which load on first use (PEP 562)
    if name == "METRIC_NAMES":
        return metric_names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def metric_parts(selection=None) -> tuple[tuple[bool, ...], tuple[str, ...]]:
    """(which parts of :data:`PARTS` to compute, then one flag per plug-in metric; the metric
    names in :data:`METRIC_NAMES` order) for a selection of metric names; ``None`` means all.

    Raises
    ------
    ValueError
        An empty selection or an unknown name, naming it.
    """
    known = metric_names()
    if selection is None:
        return (True,) * (len(PART) + len(plugin_metrics())), known
    chosen = (selection,) if isinstance(selection, str) else tuple(selection)
    unknown = [m for m in chosen if m not in known]
    if unknown or not chosen:
        raise ValueError(f"metrics: unknown metric {unknown[0]!r} (known: "
                         f"{', '.join(known)})" if unknown else
                         "metrics: the selection is empty (None computes every metric)")
    plug = [m.name for m in plugin_metrics()]
    want = {_PART_OF.get(m, len(PART) + plug.index(m) if m in plug else 0) for m in chosen}
    want |= {PART.t_end}
    return (tuple(i in want for i in range(len(PART) + len(plug))),
            tuple(m for m in known if m in chosen))


def kernel_binding(parts: tuple[bool, ...] | None = None) -> str:
    """The generated kernel's ``# bound: plugin_metrics`` text (:mod:`nhstab.kernels`).

    Without plug-in metrics, the template's line. With them, ``metrics_init``,
    ``metrics_sample`` and ``metrics_final`` become wrappers that call the built-in ones and
    then each selected plug-in metric's function on its own slots ``acc[N_ACC + ...]`` (its
    value at ``out[N_METRICS + j]``; NaN when not selected), and ``N_ACC`` grows by their
    slots: the kernel's loops take it from there, unchanged.
    """
    plug = plugin_metrics()
    if not plug:
        return "_PLUGIN_METRICS = ()"
    # a selection made without the plug-ins (built-in parts only) computes them
    on = tuple(parts[len(PART):]) if parts is not None and len(parts) > len(PART) else ()
    on = on or (True,) * len(plug)
    # the plug-in's slots as a view at a constant distance from the column (a numba slice
    # clamps its bounds at run time, and the batch-major metric loop would not vectorize)
    lines = [f"_PLUGIN_METRICS = {tuple(m.name for m in plug)!r}",
             "from nhstab._numba_pipeline import rows as _rows"]
    init, sample, final = [], [], []
    o = N_ACC
    for j, (m, want) in enumerate(zip(plug, on, strict=True)):
        for role in _HOOKS:
            fn = getattr(m, role).py_func
            lines.append(f"from {fn.__module__} import {fn.__name__} as _m{j}_{role}")
        s = f"_rows(acc, {o}, {m.n_acc})"
        o += m.n_acc
        init.append(f"    _m{j}_init({s}, x0)" if want else "    pass")
        sample.append(f"    _m{j}_sample({s}, k, t, h, x, u, aux)" if want else "    pass")
        final.append(f"    out[{N_METRICS + j}] = _m{j}_final({s}, h, completed)" if want
                     else f"    out[{N_METRICS + j}] = np.nan")
    sig = "acc, k, t, h, x, u, aux, n_surf, has_w, f, physical, theta, eps_abs, want"
    lines += [
        "_builtin_init, _builtin_sample, _builtin_final = (metrics_init, metrics_sample,"
        " metrics_final)",
        f"N_ACC = {o}",
        "", "",
        "@njit(cache=True)",
        "def metrics_init(acc, x0, eps_rel, eps_abs):",
        "    _builtin_init(acc, x0, eps_rel, eps_abs)", *init,
        "", "",
        '@njit(cache=True, inline="always")',
        f"def metrics_sample({sig}):",
        f"    _builtin_sample({sig})", *sample,
        "", "",
        "@njit(cache=True)",
        "def metrics_final(acc, h, n_surf, has_w, physical, completed, out):",
        "    _builtin_final(acc, h, n_surf, has_w, physical, completed, out)", *final,
    ]
    return "\n".join(lines)


def plugin_references(t, X, U, AUX) -> np.ndarray:
    """The plug-in metrics' values from one run's samples, by their numpy references (the
    adaptive path, which has no compiled accumulator)."""
    return np.array([float(m.reference(t, X, U, AUX)) for m in plugin_metrics()])


# slots read in loops: tuples of indices, so no slot's position relative to another is assumed
_OUT_SETTLING_X = tuple(getattr(OUT, f"settling_x{i}") for i in range(1, 7))
_OUT_SURFACE = tuple(getattr(OUT, f"surface_settling_s{i}") for i in range(1, 4))
_OUT_SIGN = tuple(getattr(OUT, f"sign_changes_s{i}") for i in range(1, 4))
_OUT_FORCE = (OUT.peak_force_x, OUT.peak_force_y, OUT.peak_force, OUT.force_energy,
              OUT.force_fuel)
_ACC_OUT_X = tuple(getattr(ACC, f"out_x{i}") for i in range(1, 7))
_ACC_OUT_S = tuple(getattr(ACC, f"out_s{i}") for i in range(1, 4))
_ACC_SC = tuple(getattr(ACC, f"sc_s{i}") for i in range(1, 4))
_ACC_OUTSIDE = (ACC.out_norm, *_ACC_OUT_X, *_ACC_OUT_S)


@njit(cache=True)
def metrics_init(acc, x0, eps_rel, eps_abs):
    acc[:] = 0.0
    nrm = 0.0
    for i in range(6):
        nrm = max(nrm, abs(x0[i]))
    acc[ACC.band] = max(eps_rel * nrm, eps_abs)
    for i in _ACC_OUTSIDE:
        acc[i] = -1.0
    acc[ACC.k_last] = -1.0


@njit(cache=True, inline="always")
def metrics_surfaces(acc, aux, surf):
    """Put the sample's surface values ``aux[surf[j]]`` into the accumulator's ``s*`` slots,
    before :func:`metrics_sample` (``surf`` padded with 0, a valid index of ``aux``; slots past
    the law's surfaces are masked there).

    A loop of its own in the batch-major kernel: ``surf`` is only known at run time, so a read
    ``aux[surf[j]]`` in the metric loop could be any row of the chunk's arena, and LLVM would
    need a run-time overlap check against every accumulator row written there (too many: the
    loop stays scalar). Read from the ``s*`` rows, the metric loop's addresses are at constant
    distances from its accumulator column (with the ``in_*`` rows, :data:`ACC_IN_X`).
    """
    acc[ACC.s1] = aux[surf[0]]
    acc[ACC.s2] = aux[surf[1]]
    acc[ACC.s3] = aux[surf[2]]


@njit(cache=True, inline="always")
def metrics_sample(acc, k, t, h, x, u, aux, n_surf, has_w, f, physical, theta, eps_abs, want):
    """Add sample k (time t, spacing h) to the accumulator (trapezoidal integrals).

    The law's surfaces are the accumulator's ``s*`` slots (:func:`metrics_surfaces`), the
    first ``n_surf`` of them; ``aux`` (the law's internals) is for the plug-in metrics.
    ``want`` is one flag per part of :data:`PARTS` (:func:`metric_parts`); the generated
    kernel passes a constant, so the compiler drops the parts it does not compute.

    Branch-free, so that the batch-major kernel's loop over a chunk's runs vectorizes
    (docs/simulator.md, "Batch-major loop"): every input and every slot is loaded first, every
    new value computed, and each update is a :func:`~nhstab._numba_pipeline.select` between
    computed values (a conditional expression would be a branch: LLVM sinks the work into it).
    The values are those of the updates written as branches, bit for bit: a select keeps the
    old value where the branch did not update it. ``want``, ``n_surf``, ``has_w``,
    ``physical`` and ``k > 0`` are the same for every run of a call.
    """
    # the sample
    x0, x1, x2, x3, x4, x5 = abs(x[0]), abs(x[1]), abs(x[2]), abs(x[3]), abs(x[4]), abs(x[5])
    v1 = u[0]
    v2 = u[1]
    w = select(has_w, u[2], 0.0)
    q1 = n_surf > 0
    q2 = n_surf > 1
    q3 = n_surf > 2
    s0 = select(q1, acc[ACC.s1], 0.0)
    s1 = select(q2, acc[ACC.s2], 0.0)
    s2 = select(q3, acc[ACC.s3], 0.0)
    fa = abs(f[0])
    fb = abs(f[1])
    f0 = select(physical, fa, 0.0)
    f1 = select(physical, fb, 0.0)
    fe = select(physical, fa * fa + fb * fb, 0.0)
    ff = select(physical, fa + fb, 0.0)
    nrm = max(max(max(x0, x1), max(x2, x3)), max(x4, x5))
    e = v1 * v1 + v2 * v2
    fu = abs(v1) + abs(v2)
    tn = t * nrm
    aw = abs(w)
    kf = float(k)
    # the trapezoid 0.5 h (g_{k-1} + g_k), from the second sample on
    on = k > 0
    hh = 0.5 * h
    # the accumulator as it was
    band = acc[ACC.band]
    p_nrm = acc[ACC.prev_norm]
    p_w = acc[ACC.prev_w]
    if want[PART.settling_components]:
        o1, o2, o3 = acc[ACC.out_x1], acc[ACC.out_x2], acc[ACC.out_x3]
        o4, o5, o6 = acc[ACC.out_x4], acc[ACC.out_x5], acc[ACC.out_x6]
        acc[ACC.out_x1] = select(x0 > band, kf, o1)
        acc[ACC.out_x2] = select(x1 > band, kf, o2)
        acc[ACC.out_x3] = select(x2 > band, kf, o3)
        acc[ACC.out_x4] = select(x3 > band, kf, o4)
        acc[ACC.out_x5] = select(x4 > band, kf, o5)
        acc[ACC.out_x6] = select(x5 > band, kf, o6)
    if want[PART.settling]:
        o1 = acc[ACC.out_norm]
        acc[ACC.out_norm] = select(nrm > band, kf, o1)
    if want[PART.surface_settling]:
        o1, o2, o3 = acc[ACC.out_s1], acc[ACC.out_s2], acc[ACC.out_s3]
        acc[ACC.out_s1] = select(q1 & (abs(s0) > eps_abs), kf, o1)
        acc[ACC.out_s2] = select(q2 & (abs(s1) > eps_abs), kf, o2)
        acc[ACC.out_s3] = select(q3 & (abs(s2) > eps_abs), kf, o3)
    if want[PART.errors]:
        a, b, c, p_tn = acc[ACC.iae], acc[ACC.ise], acc[ACC.itae], acc[ACC.prev_tn]
        acc[ACC.iae] = select(on, a + hh * (p_nrm + nrm), a)
        acc[ACC.ise] = select(on, b + hh * (p_nrm * p_nrm + nrm * nrm), b)
        acc[ACC.itae] = select(on, c + hh * (p_tn + tn), c)
        acc[ACC.prev_norm] = nrm
        acc[ACC.prev_tn] = tn
    if want[PART.effort]:
        a, b, c, d = acc[ACC.energy], acc[ACC.fuel], acc[ACC.energy_w], acc[ACC.fuel_w]
        p_e, p_fu = acc[ACC.prev_e], acc[ACC.prev_fu]
        acc[ACC.energy] = select(on, a + hh * (p_e + e), a)
        acc[ACC.fuel] = select(on, b + hh * (p_fu + fu), b)
        acc[ACC.energy_w] = select(on, c + hh * (p_w * p_w + w * w), c)
        acc[ACC.fuel_w] = select(on, d + hh * (abs(p_w) + aw), d)
        acc[ACC.prev_e] = e
        acc[ACC.prev_fu] = fu
    if want[PART.forces]:
        a, b, p_fe, p_ff = (acc[ACC.force_energy], acc[ACC.force_fuel], acc[ACC.prev_fe],
                            acc[ACC.prev_ff])
        c, d = acc[ACC.peak_fx], acc[ACC.peak_fy]
        acc[ACC.force_energy] = select(on, a + hh * (p_fe + fe), a)
        acc[ACC.force_fuel] = select(on, b + hh * (p_ff + ff), b)
        acc[ACC.prev_fe] = fe
        acc[ACC.prev_ff] = ff
        # 0 off ``physical``, as the peaks start
        acc[ACC.peak_fx] = max(c, f0)
        acc[ACC.peak_fy] = max(d, f1)
    if want[PART.chattering]:
        a, b, c = acc[ACC.tv_v1], acc[ACC.tv_v2], acc[ACC.tv_w]
        p_v1, p_v2 = acc[ACC.prev_v1], acc[ACC.prev_v2]
        acc[ACC.tv_v1] = select(on, a + abs(v1 - p_v1), a)
        acc[ACC.tv_v2] = select(on, b + abs(v2 - p_v2), b)
        acc[ACC.tv_w] = select(on, c + abs(w - p_w), c)
        acc[ACC.prev_v1] = v1
        acc[ACC.prev_v2] = v2
    if want[PART.effort] or want[PART.chattering]:
        acc[ACC.prev_w] = w
    if want[PART.sign_changes]:
        a, b, c = acc[ACC.sc_s1], acc[ACC.sc_s2], acc[ACC.sc_s3]
        p1, p2, p3 = acc[ACC.prev_s1], acc[ACC.prev_s2], acc[ACC.prev_s3]
        acc[ACC.sc_s1] = select(on & q1 & (s0 * p1 < 0.0), a + 1.0, a)
        acc[ACC.sc_s2] = select(on & q2 & (s1 * p2 < 0.0), b + 1.0, b)
        acc[ACC.sc_s3] = select(on & q3 & (s2 * p3 < 0.0), c + 1.0, c)
        # the last nonzero surface value
        acc[ACC.prev_s1] = select(q1 & (s0 != 0.0), s0, p1)
        acc[ACC.prev_s2] = select(q2 & (s1 != 0.0), s1, p2)
        acc[ACC.prev_s3] = select(q3 & (s2 != 0.0), s2, p3)
    if want[PART.peaks]:
        a, b, c = acc[ACC.peak_v1], acc[ACC.peak_v2], acc[ACC.peak_w]
        acc[ACC.peak_v1] = max(a, abs(v1))
        acc[ACC.peak_v2] = max(b, abs(v2))
        acc[ACC.peak_w] = max(c, aw)
    if want[PART.final_norm]:
        acc[ACC.last_norm] = nrm
    if want[PART.theta]:
        a = acc[ACC.max_theta]
        acc[ACC.max_theta] = max(a, abs(theta))
    acc[ACC.k_last] = kf
    acc[ACC.t_last] = t


@njit(cache=True)
def _settle(last_out, k_last, h, completed):
    if not completed or k_last < 0 or last_out >= k_last:
        return np.inf
    return (last_out + 1.0) * h


@njit(cache=True)
def metrics_final(acc, h, n_surf, has_w, physical, completed, out):
    """Turn the accumulator into the metric vector :data:`OUT`."""
    k_last = acc[ACC.k_last]
    out[OUT.settling_s] = _settle(acc[ACC.out_norm], k_last, h, completed)
    out[OUT.settled] = 1.0 if math.isfinite(out[OUT.settling_s]) else 0.0
    for i in range(6):
        out[_OUT_SETTLING_X[i]] = _settle(acc[_ACC_OUT_X[i]], k_last, h, completed)
    worst = 0.0 if n_surf > 0 else np.nan
    for j in range(3):
        if j < n_surf:
            out[_OUT_SURFACE[j]] = _settle(acc[_ACC_OUT_S[j]], k_last, h, completed)
            worst = max(worst, out[_OUT_SURFACE[j]])
        else:
            out[_OUT_SURFACE[j]] = np.nan
    out[OUT.surface_settling_s] = worst
    out[OUT.iae] = acc[ACC.iae]
    out[OUT.ise] = acc[ACC.ise]
    out[OUT.itae] = acc[ACC.itae]
    out[OUT.energy] = acc[ACC.energy]
    out[OUT.fuel] = acc[ACC.fuel]
    out[OUT.energy_w] = acc[ACC.energy_w] if has_w else np.nan
    out[OUT.fuel_w] = acc[ACC.fuel_w] if has_w else np.nan
    out[OUT.peak_v1] = acc[ACC.peak_v1]
    out[OUT.peak_v2] = acc[ACC.peak_v2]
    out[OUT.peak_w] = acc[ACC.peak_w] if has_w else np.nan
    out[OUT.chattering_tv_v1] = acc[ACC.tv_v1]
    out[OUT.chattering_tv_v2] = acc[ACC.tv_v2]
    out[OUT.chattering_tv_w] = acc[ACC.tv_w] if has_w else np.nan
    for j in range(3):
        out[_OUT_SIGN[j]] = acc[_ACC_SC[j]] if j < n_surf else np.nan
    out[OUT.final_norm] = acc[ACC.last_norm] if k_last >= 0 else np.nan
    out[OUT.max_abs_theta_deg] = math.degrees(acc[ACC.max_theta]) if k_last >= 0 else np.nan
    if physical:
        out[OUT.peak_force_x] = acc[ACC.peak_fx]
        out[OUT.peak_force_y] = acc[ACC.peak_fy]
        out[OUT.peak_force] = max(acc[ACC.peak_fx], acc[ACC.peak_fy])
        out[OUT.force_energy] = acc[ACC.force_energy]
        out[OUT.force_fuel] = acc[ACC.force_fuel]
    else:
        for j in _OUT_FORCE:
            out[j] = np.nan
    out[OUT.t_end] = acc[ACC.t_last] if k_last >= 0 else np.nan


@njit(cache=True)
def metrics_from_samples(t, X, U, AUX, F, TH, n_surf, surf, has_w, physical, completed,
                         eps_rel, eps_abs):
    """Metrics of one sampled trajectory on a uniform grid (used by the adaptive path)."""
    acc = np.zeros(N_ACC)
    out = np.empty(N_METRICS)
    n = t.shape[0]
    h = t[1] - t[0] if n > 1 else 0.0
    metrics_init(acc, X[0], eps_rel, eps_abs)
    for k in range(n):
        metrics_surfaces(acc, AUX[k], surf)
        metrics_sample(acc, k, t[k], h, X[k], U[k], AUX[k], n_surf, has_w, F[k], physical,
                       TH[k], eps_abs, ALL_PARTS)
    metrics_final(acc, h, n_surf, has_w, physical, completed, out)
    return out
