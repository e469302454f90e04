"""``simulate``: the one entry point that integrates a batch of closed loops (technical notes §7).

A single run is a batch of one. The fixed-step methods (``euler``, ``heun``, ``rk4``, default)
run in the compiled kernel (:mod:`nhstab.kernel`); the adaptive methods (``rk45``, ``rk23``,
``dop853``, ``radau``, ``bdf``, ``lsoda``) go through :func:`scipy.integrate.solve_ivp` run by
run, for smooth laws, as an accuracy cross-check (an adaptive solver on a sign() law crawls,
notes §7).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np

from . import buffers, kernel, kernels
from . import metrics as _metrics
from .controllers.base import Controller
from .disturbances import Disturbance
from .models import Model
from .uncertainty import input_channels
from .vocabulary import OUTCOMES

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["simulate", "SimulationResult", "FIXED_METHODS", "ADAPTIVE_METHODS"]

FIXED_METHODS = ("euler", "heun", "rk4")
ADAPTIVE_METHODS = ("rk45", "rk23", "dop853", "radau", "bdf", "lsoda")
CONTROL_MODES = ("continuous", "sampled")


def _freeze(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _freeze_rows(a: np.ndarray) -> np.ndarray:
    """``a`` read-only in its own memory layout: the trajectory array ``(run, row, channel)``
    is a view of the kernel's channel-major buffer (:func:`_channel_major`), which a C-order
    copy would turn back into the gather the store avoids."""
    a = np.asarray(a).view()
    a.setflags(write=False)
    return a


def _channel_major(nb: int, rows: int, n_ch: int) -> np.ndarray:
    """The kernel's output buffer ``(channel, run, row)``, NaN where no row is written; in
    ordinary pages (:mod:`nhstab.buffers`: a fresh huge-page array costs seconds to touch)."""
    return buffers.full((n_ch, nb, rows), np.nan)


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """Immutable result of a batch: rows, channels, per-run status and metrics.

    ``data[b, r, c]`` is channel ``channels[c]`` of run ``b`` at time ``t[r]``; only the first
    ``n_rows[b]`` rows of run ``b`` are valid (a terminated run keeps its trajectory up to the
    event; the remaining rows are NaN). In memory ``data`` is channel-major, as the kernel
    writes it: ``data[:, :, c]`` is one contiguous block (a transposed view, not C-ordered).
    ``metrics`` maps every name of :data:`nhstab.METRIC_NAMES` to an array over runs;
    "not settled" is ``inf`` with ``settled`` False. The arrays are read-only and ``metrics``
    and ``settings`` are read-only mappings.
    """

    t: np.ndarray
    data: np.ndarray
    channels: tuple[str, ...]
    n_rows: np.ndarray
    status: tuple[str, ...]
    message: tuple[str, ...]
    t_end: np.ndarray
    metrics: Mapping[str, np.ndarray]
    model: Model
    controllers: tuple[Controller, ...]
    settings: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key in ("t", "n_rows", "t_end"):
            object.__setattr__(self, key, _freeze(np.asarray(getattr(self, key))))
        object.__setattr__(self, "data", _freeze_rows(self.data))
        metrics = {k: _freeze(np.asarray(v)) for k, v in dict(self.metrics).items()}
        object.__setattr__(self, "metrics", MappingProxyType(metrics))
        object.__setattr__(self, "settings", MappingProxyType(dict(self.settings)))

    # read-only mappings do not pickle: store plain dicts, re-wrap (and re-freeze) on load
    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["metrics"] = dict(self.metrics)
        state["settings"] = dict(self.settings)
        return state

    def __setstate__(self, state: dict) -> None:
        for key, value in state.items():
            object.__setattr__(self, key, value)
        self.__post_init__()

    @property
    def batch_size(self) -> int:
        return len(self.status)

    def channel(self, name: str, run: int = 0) -> np.ndarray:
        """One channel of one run, valid rows only."""
        c = self.channels.index(name)
        return self.data[run, : self.n_rows[run], c]

    def to_frame(self, run: int | None = None) -> pd.DataFrame:
        """The trajectory table (docs/trajectory-schema.md): ``t`` then every channel.

        With ``run=None`` all runs are stacked with a leading ``run`` column (batch index).
        """
        import pandas as pd  # deferred: a single run imports it only if it asks for a frame

        if run is not None:
            n = int(self.n_rows[run])
            df = pd.DataFrame(self.data[run, :n], columns=list(self.channels))
            df.insert(0, "t", self.t[:n])
            return df
        frames = [self.to_frame(b).assign(run=b) for b in range(self.batch_size)]
        df = pd.concat(frames, ignore_index=True)
        return df[["run"] + [c for c in df.columns if c != "run"]]

    def metrics_frame(self) -> pd.DataFrame:
        """One row per run: status, message and every metric."""
        import pandas as pd

        df = pd.DataFrame({k: np.asarray(v) for k, v in self.metrics.items()})
        if "settled" in df:
            df["settled"] = df["settled"].astype(bool)
        df.insert(0, "status", list(self.status))
        df.insert(1, "message", list(self.message))
        return df


def _as_list(obj, n: int | None, what: str) -> list:
    if isinstance(obj, Sequence) and not isinstance(obj, str):
        items = list(obj)
        if n is not None and len(items) != n:
            raise ValueError(f"{what}: got {len(items)} entries for a batch of {n}")
        return items
    return [obj] * (n if n is not None else 1)


def _steps(value: float, dt: float, key: str) -> int:
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{key} must be a finite number > 0, got {value!r}")
    n = round(value / dt)
    if n < 1 or abs(n * dt - value) > 1e-9 * max(1.0, value):
        raise ValueError(f"{key} = {value!r} must be a whole multiple of dt = {dt!r}")
    return int(n)


def simulate(
    model: Model | Sequence[Model],
    controller: Controller | Sequence[Controller],
    x0,
    *,
    horizon: float,
    dt: float,
    method: str = "rk4",
    control: str = "continuous",
    sample_period: float | None = None,
    output_dt: float | None = None,
    disturbance: Disturbance | Sequence[Disturbance] | None = None,
    eps_rel: float = 0.02,
    eps_abs: float = 0.01,
    divergence_bound: float = 1e6,
    v_limit: Sequence[float] | float | None = None,
    force_limit: Sequence[float] | float | None = None,
    noise_std: Sequence[float] | float = 0.0,
    noise_seed: int | Sequence[int] = 0,
    input_gain=None,
    input_bias=None,
    input_delay: int = 0,
    store_trajectory: bool = True,
    rtol: float = 1e-9,
    atol: float = 1e-11,
    metrics: Sequence[str] | None = None,
) -> SimulationResult:
    """Integrate a batch of closed loops.

    Parameters
    ----------
    model, controller, disturbance
        One object for every run, or one per run. A batch shares fidelity, plant class and
        controller class; parameters and gains may differ per run.
    x0
        Model states, shape ``(batch, 6)`` (``(6,)`` is a batch of one): the chained state at
        ``thesis``/``chained`` fidelity, ``(q, dq)`` at ``physical`` (see ``Model.initial_state``).
    horizon, dt
        Simulated time and integrator step (horizon a whole multiple of dt).
    method
        ``rk4`` (default), ``heun``, ``euler`` (fixed step, compiled kernel) or an adaptive
        ``solve_ivp`` method (``rk45``, ...; continuous control, laws without discrete state).
    control, sample_period
        ``continuous`` (law evaluated at every stage) or ``sampled`` (zero-order hold over
        ``sample_period``, a whole multiple of dt; the controller's own state then advances with
        its derivative held too, i.e. a forward-Euler estimator update; recorded internals are
        those of the last sampling instant). At ``physical`` fidelity the held command is the
        pair of forces the input map produced at the sampling instant.
    output_dt
        Spacing of stored rows (a multiple of dt; default dt). Metrics always use every step.
    eps_rel, eps_abs
        Settling band max(eps_rel ||x(0)||_inf, eps_abs) (notes §6); surfaces use eps_abs.
    divergence_bound
        A run whose state is non-finite or exceeds this bound stops with status ``diverged``.
    v_limit, force_limit
        Actuator saturation on (v1, v2, w) and on the physical forces (None = off).
    noise_std, noise_seed
        Gaussian measurement noise on the chained state the controller sees (per component
        std, 0 = off), reproducible from the per-run seed alone; drawn once per evaluation
        instant (held over the RK stages of a step). At ``physical`` fidelity the input map
        also uses the measured angle and rate (chart inverse of the noisy x3, x4).
    input_gain, input_bias
        Input-channel errors (docs/simulator.md, "Input channels"): the inputs the loop applies
        (:func:`nhstab.uncertainty.input_channels`: v1, v2, w at ``thesis``; v1, v2 at
        ``chained``; the plant's two forces at ``physical``) are delivered as
        ``gain * command + bias`` per channel, then saturated (``v_limit``, or ``force_limit``
        at ``physical``). One number, one row of one entry per channel, or one row per run
        (shape ``(batch, n_channels)``); None is gain 1, bias 0: exactly the nominal run. The
        recorded inputs (v1, v2, w, or the forces at ``physical``) are the delivered ones.
    input_delay
        Actuator delay in whole control periods (``control = 'sampled'`` only): the command
        held from a sampling instant reaches the plant ``input_delay`` periods later; until
        the first one arrives the actuators deliver a zero command (their bias).
    store_trajectory
        False keeps metrics only (identical numbers, no rows).
    metrics
        Names of the metrics to compute (default None: all of ``nhstab.METRIC_NAMES``); the
        result's ``metrics`` holds those only. The fixed-step kernel is then compiled for that
        selection (once per law, plant class and selection; cached) and skips the rest of the
        accumulator at every step; the selected values are identical to the full kernel's.
    """
    # ``metrics`` becomes the metric array below: what the caller selected is kept here
    parts, wanted = _metrics.metric_parts(metrics)
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim == 1:
        x0 = x0[None, :]
    if x0.ndim != 2 or x0.shape[1] != 6:
        raise ValueError(f"x0 must have shape (batch, 6), got {x0.shape}")
    nb = x0.shape[0]
    if not np.all(np.isfinite(x0)):
        raise ValueError("x0 must be finite")
    models = _as_list(model, nb, "model")
    ctrls = _as_list(controller, nb, "controller")
    dists = [d if d is not None else Disturbance() for d in _as_list(disturbance, nb,
                                                                     "disturbance")]
    m0, c0 = models[0], ctrls[0]
    for m in models:
        if not isinstance(m, Model):
            raise ValueError(f"model must be a nhstab.Model, got {m!r}")
        if m.fidelity != m0.fidelity or type(m.plant) is not type(m0.plant):
            raise ValueError("a batch must share one fidelity and one plant class")
    for c in ctrls:
        if not isinstance(c, Controller):
            raise ValueError(f"controller must be a nhstab Controller, got {c!r}")
        if c is not c0 and (type(c) is not type(c0) or c.n_state != c0.n_state):
            raise ValueError("a batch must share one controller class and state size")
    dt = float(dt)
    if not math.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
    n_steps = _steps(horizon, dt, "horizon")
    out_every = 1 if output_dt is None else _steps(output_dt, dt, "output_dt")
    if control not in CONTROL_MODES:
        raise ValueError(f"control must be one of {', '.join(CONTROL_MODES)}, got {control!r}")
    hold = 1
    if control == "sampled":
        if sample_period is None:
            raise ValueError("control = 'sampled' needs sample_period")
        hold = _steps(sample_period, dt, "sample_period")
    gain, ibias = _input_errors(input_gain, input_bias, m0, nb)
    delay = _delay(input_delay, control)
    for key, val in (("eps_rel", eps_rel), ("eps_abs", eps_abs),
                     ("divergence_bound", divergence_bound)):
        if not math.isfinite(float(val)) or float(val) <= 0:
            raise ValueError(f"{key} must be a finite number > 0, got {val!r}")

    fid = kernel.FIDELITY_CODES[m0.fidelity]
    plant_cls = type(m0.plant)
    # the plant's parameters as the controller believes them (its chart and input map) and the
    # true ones (the dynamics, the metrics): the same unless a model has a belief (issue 13;
    # nhstab.kernel_loop, "pc"/"pd")
    # (once per distinct plant object: a batch usually shares one; plants are frozen)
    packed: dict = {}
    pd = np.stack([_packed(m.plant, packed) for m in models])
    pc = np.stack([_packed(m.controller_plant, packed) for m in models])
    bias = np.array([d.bias if m0.fidelity == "thesis" else 0.0 for d in dists])
    # per run: the packed gains (the oracle adaptation reads the true bias; it is only applied
    # at thesis fidelity), the initial controller state, the frequencies of the shared time
    # factors (the law's, then the disturbance's) and the disturbance terms as the kernel reads
    # them (kernel.time_basis); computed once per distinct (controller, disturbance) pair, as
    # a batch usually repeats the same objects
    memo: dict = {}
    memo_consts: dict = {}

    def per_pair(c, d):
        key = (id(c), id(d))
        if key not in memo:
            dd = d if m0.fidelity == "thesis" else dataclasses.replace(d, bias=0.0)
            memo[key] = (c.pack(dd), c.initial_state(),
                         kernel.time_basis(c.time_frequencies(), d.pack()))
        return memo[key]

    pairs = [per_pair(c, d) for c, d in zip(ctrls, dists, strict=True)]
    packed = [pr[0] for pr in pairs]
    if len({len(p) for p in packed}) != 1:
        raise ValueError("a batch's controllers must share one parameter layout"
                         " (e.g. the same number of basis frequencies)")
    cp = np.stack(packed).astype(float)
    z0 = np.stack([pr[1] for pr in pairs]).reshape(nb, c0.n_state)
    bases = [pr[2] for pr in pairs]
    nt_max = max(1, max(len(tb) for _, tb in bases))
    nf_max = max(1, max(len(fr) for fr, _ in bases))
    terms = np.zeros((nb, nt_max, 7))
    nterm = np.zeros(nb, dtype=np.int64)
    omega = np.zeros((nb, nf_max))
    nfreq = np.zeros(nb, dtype=np.int64)
    for b, (fr, tb) in enumerate(bases):
        terms[b, : len(tb)] = tb
        nterm[b] = len(tb)
        omega[b, : len(fr)] = fr
        nfreq[b] = len(fr)
    vmax = _limits(v_limit, 3, "v_limit")
    fmax = _limits(force_limit, 2, "force_limit")
    std = np.broadcast_to(np.asarray(noise_std, dtype=float), (6,)).copy()
    if np.any(~np.isfinite(std)) or np.any(std < 0):
        raise ValueError(f"noise_std must be >= 0, got {noise_std!r}")
    seeds = np.broadcast_to(np.asarray(noise_seed, dtype=np.int64), (nb,)).copy()
    seeds &= np.int64(0x7FFFFFFFFFFFFFFF)
    margin = float(m0.plant.domain_margin)

    n_aux = len(c0.internals)
    # where the law's surfaces are among its internals (0 pads the unused entries)
    surf = np.zeros(3, dtype=np.int64)
    surf[:c0.n_surfaces] = [c0.internals.index(s) for s in c0.surfaces]
    channels = kernel.BASE_CHANNELS + c0.internals
    if m0.physical:
        channels = channels + m0.plant.coord_names + m0.plant.force_names
    n_ch = len(channels)
    n_full = n_steps // out_every + 1 + (1 if n_steps % out_every else 0)
    k_rows = np.arange(n_full) * out_every
    k_rows[-1] = min(k_rows[-1], n_steps)
    t_rows = k_rows * dt

    # the run-time paths the batch uses: the kernel is compiled with those only (kernels.Features)
    feats = kernels.features_for(method, control, std)
    if method in FIXED_METHODS:
        n_out = n_full if store_trajectory else 0
        out = _channel_major(nb, n_out, n_ch)
        metrics = np.empty((nb, len(_metrics.metric_names())))
        status = np.zeros(nb, dtype=np.int64)
        n_rows = np.zeros(nb, dtype=np.int64)
        t_event = np.zeros(nb)
        # one kernel per distinct set of the law's constants (its switch kind, ...: kernels.
        # Features.constants), the runs cut into ranges where it changes
        consts = [memo_consts.setdefault(id(c), c.kernel_constants()) for c in ctrls]
        kinds = list(dict.fromkeys(consts))
        mods = [_kernel(type(c0), plant_cls, parts, feats._replace(constants=k)) for k in kinds]
        group = np.array([kinds.index(k) for k in consts])
        mod = mods[0]
        args = kernels.batch_args(
            mod, fid=fid, pc=pc, pd=pd, bias=bias, cp=cp, n_aux=n_aux, n_work=c0.n_work,
            n_surf=c0.n_surfaces, surf=surf, has_w=c0.has_w, terms=terms, nterm=nterm, omega=omega,
            nfreq=nfreq, y0=x0, z0=z0, method=kernel.METHOD_CODES[method],
            sampled=control == "sampled", hold=hold, n_steps=n_steps, h=dt,
            out_every=out_every, n_out=n_out, out=out, noise_std=std, seeds=seeds, vmax=vmax,
            fmax=fmax, gain=gain, ibias=ibias, delay=delay, eps_rel=float(eps_rel),
            eps_abs=float(eps_abs),
            bound=float(divergence_bound), margin=margin, metrics=metrics, status=status,
            n_rows=n_rows, t_event=t_event, lo=0, hi=0,
        )
        _in_threads([(getattr(mods[group[lo]], kernels.LOOP), lo, hi)
                     for lo, hi in _chunks(gain, ibias, CHUNK, group)], args[:-2])
        out = out.transpose(1, 2, 0)  # (run, row, channel), the same memory
    elif method in ADAPTIVE_METHODS:
        if control != "continuous" or c0.discrete or np.any(std > 0):
            raise ValueError(
                f"method {method!r} (adaptive) needs continuous control, no measurement noise"
                " and a law without discrete state"
            )
        out, metrics, status, n_rows, t_event = _adaptive(
            method, fid, m0.plant, pc, pd, bias, c0, surf, cp, terms, nterm, omega, nfreq, vmax,
            fmax, gain, ibias, x0, z0, t_rows, n_ch, n_aux, eps_rel, eps_abs, divergence_bound,
            margin, rtol, atol, features=feats,
        )
        if not store_trajectory:
            out = out[:, :0]
            n_rows = np.zeros(nb, dtype=np.int64)
    else:
        raise ValueError(
            f"method must be one of {', '.join(FIXED_METHODS + ADAPTIVE_METHODS)}, got {method!r}"
        )
    if not store_trajectory:
        n_rows = np.zeros(nb, dtype=np.int64)
        t_rows = t_rows[:0]
    status_names = tuple(kernel.STATUS_NAMES[s] for s in status)
    messages = tuple(
        OUTCOMES[s] + ("" if s == "ok" else f" at t = {te:.4g} s")
        for s, te in zip(status_names, t_event, strict=True)
    )
    metric_dict = {name: _freeze(metrics[:, i].copy()) for i, name in
                   enumerate(_metrics.metric_names()) if name in wanted}
    return SimulationResult(
        t=_freeze(t_rows), data=out, channels=tuple(channels), n_rows=_freeze(n_rows),
        status=status_names, message=messages, t_end=_freeze(t_event), metrics=metric_dict,
        model=m0, controllers=tuple(ctrls),
        settings=dict(horizon=n_steps * dt, dt=dt, method=method, control=control,
                      sample_period=hold * dt if control == "sampled" else None,
                      output_dt=out_every * dt, eps_rel=eps_rel, eps_abs=eps_abs,
                      input_delay=delay),
    )


def n_threads() -> int:
    """Threads a batch runs on: numba's thread count (``NUMBA_NUM_THREADS``, every core by
    default, or what ``numba.set_num_threads`` set)."""
    import numba

    return max(1, int(numba.get_num_threads()))


#: runs a batch-major chunk advances together (``run_chunk``; at most nhstab.kernel.CHUNK)
CHUNK = kernel.CHUNK


def _chunks(gain: np.ndarray, ibias: np.ndarray, size: int,
            group: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Consecutive ranges of at most ``size`` runs, cut where the runs' input-channel errors
    switch between nominal (gain 1, bias 0) and not: a chunk applies them to all its runs or
    none (``run_chunk``); and where ``group`` (a kernel per run) changes."""
    nominal = np.all(gain == 1.0, axis=1) & np.all(ibias == 0.0, axis=1)
    change = nominal[1:] != nominal[:-1]
    if group is not None:
        change |= group[1:] != group[:-1]
    cuts = [0, *(np.flatnonzero(change) + 1).tolist(), len(nominal)]
    out = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        out += [(lo, min(lo + size, b)) for lo in range(a, b, size)]
    return out


def _in_threads(calls: list[tuple], args: tuple) -> None:
    """``fn(*args, lo, hi)`` for each ``(fn, lo, hi)`` (disjoint ranges of runs), in parallel
    threads (the kernel releases the GIL), handed out in order so that chunks that stop early
    leave no thread idle."""
    nt = min(n_threads(), len(calls))
    if nt <= 1:
        for fn, lo, hi in calls:
            fn(*args, lo, hi)
        return
    with ThreadPoolExecutor(max_workers=nt) as pool:
        for fut in [pool.submit(fn, *args, lo, hi) for fn, lo, hi in calls]:
            fut.result()


def _kernel(cls: type, plant: type, parts: tuple[bool, ...] | None = None,
            features: kernels.Features | None = None):
    """The compiled kernel module of a law and plant class (computing the metric ``parts``,
    default all, with the run-time paths ``features``), compiled (and marked cached) on first
    use."""
    if not kernels.is_compiled(cls, plant, parts, features):
        kernels.compile_one(cls, plant, parts, features)
    return kernels.kernel(cls, plant, parts, features)


def _packed(plant, memo: dict) -> np.ndarray:
    """``plant.kernel_params()``, packed once per plant object of a batch."""
    out = memo.get(id(plant))
    if out is None:
        out = memo[id(plant)] = plant.kernel_params()
    return out


def _limits(value, n: int, key: str) -> np.ndarray:
    if value is None:
        return np.full(n, np.inf)
    arr = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
    if np.any(np.isnan(arr)) or np.any(arr <= 0):
        raise ValueError(f"{key} must be > 0 (or null for no limit), got {value!r}")
    return arr


def _input_errors(gain, bias, model: Model, nb: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-run gains and biases of the input channels, shape ``(nb, 3)`` as the kernel reads
    them (the fidelity's channels first; an unused entry has gain 1, bias 0)."""
    names = input_channels(model.fidelity, model.plant)
    out = []
    for key, value, nominal in (("input_gain", gain, 1.0), ("input_bias", bias, 0.0)):
        full = np.full((nb, 3), nominal)
        if value is not None:
            arr = np.asarray(value, dtype=float)
            try:
                arr = np.broadcast_to(arr, (nb, len(names)))
            except ValueError:
                raise ValueError(
                    f"{key} must be one number, {len(names)} ({', '.join(names)} at"
                    f" {model.fidelity} fidelity) or one row of {len(names)} per run of a batch"
                    f" of {nb}, got shape {arr.shape}") from None
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{key} must be finite, got {value!r}")
            full[:, :len(names)] = arr
        out.append(np.ascontiguousarray(full))
    return out[0], out[1]


def _delay(value, control: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ValueError(f"input_delay must be a whole number of control periods >= 0, got"
                         f" {value!r}")
    if value > 0 and control != "sampled":
        raise ValueError(f"input_delay = {value!r} needs control = 'sampled' (a delay counts"
                         f" control periods), got control = {control!r}")
    return int(value)


def _adaptive(method, fid, plant, pc, pd, bias, c0, surf, cp, terms, nterm, omega, nfreq, vmax,
              fmax, gain, ibias, x0, z0, t_rows, n_ch, n_aux, eps_rel, eps_abs, bound, margin,
              rtol, atol, features=None):
    """Run by run through solve_ivp; rows and metrics on the output grid."""
    from scipy.integrate import solve_ivp  # imported here: it costs ~0.5 s of start-up
    nb = x0.shape[0]
    out = _channel_major(nb, len(t_rows), n_ch).transpose(1, 2, 0)  # (run, row, channel)
    metrics = np.empty((nb, len(_metrics.metric_names())))
    status = np.zeros(nb, dtype=np.int64)
    n_rows = np.zeros(nb, dtype=np.int64)
    t_event = np.zeros(nb)
    physical = fid == 2
    mod = _kernel(type(c0), type(plant), features=features)
    edge_at = plant.angle_index
    for b in range(nb):
        ev = (fid, pc[b], pd[b])
        args = (bias[b], cp[b], n_aux, c0.n_work, terms[b], nterm[b], omega[b],
                nfreq[b], vmax, fmax, gain[b], ibias[b])

        def rhs(t, ya, args=args, ev=ev):
            return mod.evaluate_single(*ev, *args, t, ya)[0]

        def edge(t, ya):
            if physical and edge_at is not None:
                return (math.pi / 2 - margin) - abs(ya[edge_at])
            return 1.0

        def blowup(t, ya):
            return bound - np.max(np.abs(ya))

        edge.terminal = True
        blowup.terminal = True
        ya0 = np.concatenate([x0[b], z0[b]])
        sol = solve_ivp(rhs, (t_rows[0], t_rows[-1]), ya0, method=method.upper()
                        if method != "lsoda" else "LSODA", t_eval=t_rows, rtol=rtol,
                        atol=atol, events=(edge, blowup))
        n = sol.t.shape[0]
        st = 0
        if sol.status == 1:
            st = 2 if len(sol.t_events[0]) else 1
        elif sol.status < 0 or not np.all(np.isfinite(sol.y)):
            st = 1
        X = np.empty((n, 6))
        U = np.empty((n, 3))
        AUX = np.zeros((n, max(n_aux, 1)))
        F = np.zeros((n, 2))
        TH = np.empty(n)
        for r in range(n):
            ya = sol.y[:, r]
            _, u, aux, d, f, x = mod.evaluate_single(*ev, *args, sol.t[r], ya)
            X[r], U[r], AUX[r], F[r] = x, u, aux, f
            TH[r] = mod.theta_of(fid, pd[b], ya, x)
            row = np.concatenate([x, u, d, aux[:n_aux]])
            if physical:
                row = np.concatenate([row, ya[:6], f])
            out[b, r] = row
        if n:
            metrics[b, :_metrics.N_METRICS] = _metrics.metrics_from_samples(
                sol.t, X, U, AUX, F, TH, c0.n_surfaces, surf, c0.has_w, physical, st == 0,
                float(eps_rel), float(eps_abs))
            metrics[b, _metrics.N_METRICS:] = _metrics.plugin_references(sol.t, X, U, AUX)
        else:  # pragma: no cover - solve_ivp always returns t0
            metrics[b] = np.nan
        status[b] = st
        n_rows[b] = n
        events = [te[0] for te in sol.t_events if len(te)]
        # the time of the terminal event itself, not the last output row before it
        t_event[b] = min(events) if sol.status == 1 and events else (sol.t[-1] if n else 0.0)
    return out, metrics, status, n_rows, t_event
