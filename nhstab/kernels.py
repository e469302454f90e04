"""Specialized compiled kernels: the closed loop compiled once per law and plant, cached on disk.

:mod:`nhstab.kernel_loop` is a template. For a law (a :class:`~nhstab.controllers.Controller`
subclass whose module defines a compiled ``law`` and, for a law with discrete state,
``update``) and a plant class (a :class:`~nhstab.plants.Plant` subclass declaring its
compiled functions, :class:`~nhstab.plants.PlantFunctions`), :func:`kernel` writes the template
with the law and the plant's chart, inverse chart, input map, dynamics and angle bound into
``<numba cache>/nhstab_kernels/<key>/`` and imports it; numba compiles it on first use and
caches it beside (``cache=True``). Law and plant are called directly and inlined: no dispatch on
a law or plant code runs per step, and only the (law, plant) pairs a run needs are compiled.
A caller that selects metrics (``nhstab.simulate(..., metrics=...)``) gets a variant of the
pair's kernel computing only their parts of the accumulator (``parts``,
:func:`nhstab.metrics.metric_parts`), a file of its own beside the full kernel; the default,
every metric, is the one kernel a sweep or ``nhstab reproduce`` compiles per pair.
Likewise the run-time paths a batch uses (:class:`Features`: the integration method, sampled
control with its actuator delay line, measurement noise) are constants of the kernel's header:
a path a batch does not use is pruned by numba's dead-branch pruning before type inference, so
it is never typed or lowered. The nominal set (:data:`NOMINAL`: RK4, continuous, no noise) is
the one every ``nhstab reproduce`` batch uses. The input-channel errors and a controller
belief are always compiled in: a robustness study runs them in the same batches as its nominal
runs, so keying them would compile a second kernel per pair.

Why a generated file per pair: numba's cache checks a cached function against its own source
file only (not the functions it calls in other files), and cannot cache ``exec``-generated
code. The key is a hash of the template, of nhstab's kernel sources
(:func:`nhstab._provenance.kernel_source_hash`) and, for a plug-in law or plant, of its
name and version and every source file of its package, and of every installed plug-in metric
(they are bound into every kernel), so editing or installing any of them makes a new file,
hence a fresh compile.

:func:`compile_kernels` compiles the kernels a set of (law, plant) pairs needs, in parallel
processes when there are several, reporting progress through a callback (the runner prints it).
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from functools import cache
from pathlib import Path
from types import ModuleType
from typing import NamedTuple

import numpy as np
from numba import njit

from ._checks import KernelError, check_law, check_plant, law_module
from ._provenance import kernel_source_hash
from .metrics import plugin_key
from .registry import plugin_of

__all__ = ["LOOP", "kernel", "kernel_key", "compile_kernels", "is_compiled", "no_update",
           "law_source_files", "compile_estimate", "kernel_cost", "recorded_costs",
           "DEFAULT_KERNEL_CPU_S", "WORKER_START_S", "KernelError", "Features", "NOMINAL",
           "features_for"]

_TEMPLATE = Path(__file__).with_name("kernel_loop.py")
_MARK = "# END-OF-HEADER"
#: CPU seconds one kernel's cold compile is expected to take on a machine that has recorded
#: none yet (afterwards each compile records its own: :func:`recorded_costs`): the mean of the
#: five kernels of a cold ``nhstab reproduce`` on the 2-core reference machine, 20.9-29.6 s each
#: at load 7-10 (``python benchmarks/bench_announce.py --scenarios reproduce``, which prints
#: the figure; docs/simulator.md, "The compile announcement")
DEFAULT_KERNEL_CPU_S = 25.0
#: CPU seconds a compile worker process takes to start, before its first compile (spawn,
#: import numba and nhstab): ``python -c "import nhstab, nhstab.kernels, nhstab.plants,
#: nhstab.controllers"`` took 0.72-0.75 s of CPU (user + system, GNU time, three runs)
WORKER_START_S = 0.75
#: the kernel's loop the fixed-step methods run: ``run_batch`` (run by run, each run's whole
#: horizon in registers) or ``run_chunk`` (batch-major: the step loop outside, a chunk of runs
#: per pass; the same numbers bit for bit). ``run_chunk`` is the default: with the law's and
#: the metric sample's loops vectorized it is the faster one on target 1 and backstepping and
#: level at physical fidelity (docs/simulator.md, "Batch-major loop"); only this one is
#: compiled ahead.
LOOP = "run_chunk"


class Features(NamedTuple):
    """The run-time paths a kernel is compiled with; the others are pruned before typing
    (docs/simulator.md, "Specialized kernels"). Part of the kernel's file name and cache."""

    #: the fixed-step method, :data:`nhstab.kernel.METHOD_CODES` (0 Euler, 1 Heun, 2 RK4)
    method: int = 2
    #: sampled control (zero-order hold) and its actuator delay line
    sampled: bool = False
    #: measurement noise on the chained state the controller sees
    noise: bool = False
    #: the law's module globals bound as constants ((name, value) pairs, the controller's
    #: :meth:`~nhstab.controllers.Controller.kernel_constants`: its switch kind, its loop
    #: bounds), so that LLVM drops the other switch kinds and unrolls the loops
    #: (docs/simulator.md, "Where run_chunk's time goes"); none: read at run time
    constants: tuple = ()


#: the paths of every ``nhstab reproduce`` and robustness batch (and of most sweeps): no
#: file-name suffix
NOMINAL = Features()


def features_for(method: str = "rk4", control: str = "continuous",
                 noise_std=0.0, controller=None) -> Features:
    """The :class:`Features` a batch with these ``simulate`` settings (and the constants of
    ``controller``, if given) uses (an adaptive method evaluates through the RK4 kernel's
    ``evaluate_single``)."""
    from .kernel import METHOD_CODES

    return Features(method=METHOD_CODES.get(method, NOMINAL.method),
                    sampled=control == "sampled",
                    noise=bool(np.any(np.asarray(noise_std, dtype=float) > 0)),
                    constants=() if controller is None else controller.kernel_constants())


@njit(cache=True, inline="always")
def no_update(t, x, z, p, first):
    """The discrete update of a law without discrete state: nothing."""
    return None


def law_source_files(cls: type) -> list[Path]:
    """The source files of the law's (or plant's) package (its module alone for a top-level
    module); none for nhstab's own classes, which
    :func:`~nhstab._provenance.kernel_source_hash` covers."""
    mod = law_module(cls)
    if mod.__name__.startswith("nhstab."):
        return []
    path = Path(inspect.getfile(mod)).resolve()
    top = sys.modules.get(mod.__name__.split(".")[0])
    if top is not None and getattr(top, "__path__", None):
        root = Path(list(top.__path__)[0]).resolve()
        return sorted(root.rglob("*.py"))
    return [path]


def _default_plant() -> type:
    from .plants import FreeLink

    return FreeLink


@cache
def kernel_key(cls: type, plant: type | None = None) -> str:
    """Hash of everything the kernel of law ``cls`` and plant class ``plant`` (default
    :class:`~nhstab.FreeLink`) is compiled from (16 hex digits)."""
    plant = plant or _default_plant()
    h = hashlib.sha256()
    h.update(kernel_source_hash().encode())
    h.update(_TEMPLATE.read_bytes())
    for part in (cls, plant):
        h.update(f"{part.__module__}:{part.__qualname__}".encode())
        plugin = plugin_of(part)
        if plugin is not None:
            h.update(f"{plugin.dist} {plugin.version}".encode())
        for path in law_source_files(part):
            h.update(str(path.name).encode())
            h.update(path.read_bytes())
    h.update(plugin_key().encode())  # bound into every kernel (metrics.kernel_binding)
    return h.hexdigest()[:16]


def _cache_root() -> Path:
    base = os.environ.get("NUMBA_CACHE_DIR")
    if not base:  # pragma: no cover - nhstab/__init__ sets it
        base = os.path.join(os.path.expanduser("~"), ".cache", "nhstab", "numba")
    return Path(base) / "nhstab_kernels"


def _bindings(module: str, has_update: bool, plant: type | None = None,
              parts: tuple[bool, ...] | None = None,
              features: Features = NOMINAL) -> dict[str, str]:
    """The header line of every ``# bound: <role>`` of the template, for a law, a plant, the
    metric parts computed (default all) and the run-time paths compiled in."""
    from .metrics import ALL_PARTS, kernel_binding
    from .plants import PlantFunctions

    plant = plant or _default_plant()
    out = {"law": f"from {module} import law as _law",
           "update": (f"from {module} import update as _update" if has_update
                      else "from nhstab.kernels import no_update as _update")}
    for role in PlantFunctions.ROLES:
        fn = getattr(plant.functions, role).py_func
        out[role] = f"from {fn.__module__} import {fn.__name__} as _{role}"
    out["angle_index"] = f"_ANGLE = {-1 if plant.angle_index is None else plant.angle_index}"
    out["metric_parts"] = f"_WANT = {tuple(parts or ALL_PARTS)!r}"
    out["plugin_metrics"] = kernel_binding(parts)
    out["has_update"] = f"_HAS_UPDATE = {has_update!r}"
    out["law_constants"] = f"_LAW_CONSTANTS = {features.constants!r}"
    for role in Features._fields[:3]:
        out[role] = f"_{role.upper()} = {getattr(features, role)!r}"
    return out


def _source(module: str, has_update: bool, plant: type | None = None,
            parts: tuple[bool, ...] | None = None, features: Features = NOMINAL) -> str:
    text = _TEMPLATE.read_text()
    head, sep, body = text.partition(_MARK)
    if not sep:  # pragma: no cover - the template always has it
        raise RuntimeError(f"{_TEMPLATE}: no {_MARK} line")
    bound = _bindings(module, has_update, plant, parts, features)
    lines = []
    for line in head.splitlines():
        code, tag, role = line.partition("  # bound: ")
        if tag:
            line = bound[role.strip()]
        lines.append(line)
    return "\n".join(lines) + "\n" + sep + body


def _variant(parts: tuple[bool, ...] | None, features: Features = NOMINAL) -> str:
    """The file-name suffix of a metric selection and a feature set: none for every metric
    and :data:`NOMINAL`, else the parts' bit mask (``_m`` + hex), the features (``_f`` +
    method code and one digit per flag) and the law's constants (``_k`` + their hash)."""
    out = ""
    if parts is not None and not all(parts):
        out += f"_m{sum(1 << i for i, on in enumerate(parts) if on):x}"
    if features[:3] != NOMINAL[:3]:
        out += "_f" + "".join(str(int(v)) for v in features[:3])
    if features.constants:
        out += "_k" + hashlib.sha256(repr(features.constants).encode()).hexdigest()[:8]
    return out


def _paths(cls: type, plant: type | None = None, parts: tuple[bool, ...] | None = None,
           features: Features = NOMINAL) -> tuple[Path, str]:
    plant = plant or _default_plant()
    key = kernel_key(cls, plant)
    stem = (f"nhstab_kernel_{_label(cls, plant)}_{key}{_variant(parts, features)}"
            .replace("-", "_").replace(" ", "_"))
    return _cache_root() / key / f"{stem}.py", stem


def _label(cls: type, plant: type | None = None) -> str:
    plant = plant or _default_plant()
    return f"{getattr(cls, 'name', cls.__name__)}-{getattr(plant, 'name', plant.__name__)}"


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


@cache
def _load(cls: type, plant: type, parts: tuple[bool, ...] | None = None,
          features: Features = NOMINAL) -> ModuleType:
    module, has_update = check_law(cls)
    check_plant(plant)
    path, stem = _paths(cls, plant, parts, features)
    text = _source(module, has_update, plant, parts, features)
    if not path.exists() or path.read_text() != text:
        _write_atomic(path, text)
    spec = importlib.util.spec_from_file_location(stem, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[stem] = mod
    spec.loader.exec_module(mod)
    return mod


def kernel(cls: type, plant: type | None = None, parts: tuple[bool, ...] | None = None,
           features: Features | None = None) -> ModuleType:
    """The specialized kernel module of law class ``cls`` and plant class ``plant`` (default
    :class:`~nhstab.FreeLink`) computing the metric ``parts`` (default all) with the run-time
    paths ``features`` (default :data:`NOMINAL`): ``run_batch``, ``evaluate_single``,
    ``theta_of``."""
    return _load(cls, plant or _default_plant(), _full_is_none(parts),
                 Features(*(features or NOMINAL)))


def _full_is_none(parts: tuple[bool, ...] | None) -> tuple[bool, ...] | None:
    return None if parts is None or all(parts) else tuple(bool(p) for p in parts)


def _marker(cls: type, plant: type | None = None, parts: tuple[bool, ...] | None = None,
            features: Features | None = None) -> Path:
    return _paths(cls, plant, _full_is_none(parts),
                  Features(*(features or NOMINAL)))[0].with_suffix(".compiled")


def is_compiled(cls: type, plant: type | None = None, parts: tuple[bool, ...] | None = None,
                features: Features | None = None) -> bool:
    """Whether the kernel is in the on-disk cache already (a start loads, not compiles)."""
    return _marker(cls, plant, parts, features).exists()


def batch_args(mod: ModuleType, **kw) -> tuple:
    """The positional arguments of the loop (:data:`LOOP`; ``run_batch`` and ``run_chunk`` take
    the same) in order, from keywords (one place)."""
    names = inspect.signature(getattr(mod, LOOP).py_func).parameters
    return tuple(kw[n] for n in names)


def _empty_batch() -> dict:
    """A batch of zero runs with exactly the argument types :func:`nhstab.simulate` passes."""
    i = np.int64
    return dict(
        fid=0, pc=np.zeros((0, 1)), pd=np.zeros((0, 1)), bias=np.zeros(0),
        cp=np.zeros((0, 1)), n_aux=0, n_work=1, n_surf=0, surf=np.zeros(3, i), has_w=True,
        terms=np.zeros((0, 1, 7)), nterm=np.zeros(0, i),
        omega=np.zeros((0, 1)), nfreq=np.zeros(0, i), y0=np.zeros((0, 6)), z0=np.zeros((0, 0)),
        method=2, sampled=False, hold=1, n_steps=1, h=0.001, out_every=1, n_out=0,
        out=np.zeros((1, 0, 0)), noise_std=np.zeros(6), seeds=np.zeros(0, i),
        vmax=np.zeros(3), fmax=np.zeros(2), gain=np.zeros((0, 3)), ibias=np.zeros((0, 3)),
        delay=0, eps_rel=0.02, eps_abs=0.01, bound=1e6,
        margin=0.01, metrics=np.zeros((0, 1)), status=np.zeros(0, i), n_rows=np.zeros(0, i),
        t_event=np.zeros(0), lo=0, hi=0,
    )


def compile_one(cls: type, plant: type | None = None, parts: tuple[bool, ...] | None = None,
                features: Features | None = None) -> float:
    """Compile (or load from the cache) the kernel of law ``cls`` and plant class ``plant``
    computing the metric ``parts`` (default all) with the paths ``features`` (default
    :data:`NOMINAL`); returns the seconds it took.

    One process at a time compiles a kernel (:func:`_one_compiler`): another that needs it
    meanwhile (a second test worker, a parallel sweep, a local launcher's job) waits, then
    loads what the first wrote to the cache instead of compiling it a second time."""
    plant = plant or _default_plant()
    t0, c0 = time.perf_counter(), time.process_time()
    mod = kernel(cls, plant, parts, features)
    marker = _marker(cls, plant, parts, features)
    with _one_compiler(marker.with_suffix(".lock")):
        compiled_here = not marker.exists()  # else another process compiled it meanwhile
        try:
            getattr(mod, LOOP)(*batch_args(mod, **_empty_batch()))
        except Exception as exc:  # noqa: BLE001 - any numba error: say which law, briefly
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise KernelError(f"law {getattr(cls, 'name', cls.__name__)!r} ({cls.__module__})"
                              f" on plant {getattr(plant, 'name', plant.__name__)!r}"
                              f" ({plant.__module__}): its kernel does not compile: {first}"
                              ) from None
        if compiled_here:
            _write_atomic(marker, f"{time.perf_counter() - t0:.1f}\n")
            feats = Features(*(features or NOMINAL))
            _record_cost(_label(cls, plant) + _variant(_full_is_none(parts), feats),
                         time.process_time() - c0)
    return time.perf_counter() - t0


@contextmanager
def _one_compiler(path: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created if absent) while inside. The operating
    system releases it when its holder exits, so a killed compile leaves no lock held. Where
    ``flock`` is missing or does not exclude (Windows, some network file systems), every
    process compiles as without the lock: the cost of a duplicate compile, never a wrong
    kernel (numba writes its cache files atomically)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:  # pragma: no cover - a file system without locks
            pass
        yield
    finally:
        os.close(fd)  # releases the lock


def _costs_dir() -> Path:
    return _cache_root() / "compile_costs"


def _record_cost(name: str, cpu_s: float) -> None:
    """Keep what the compile of kernel ``name`` cost on this machine, for the next estimate."""
    _write_atomic(_costs_dir() / f"{name}.cpu_s", f"{cpu_s:.2f}\n")


def recorded_costs() -> dict[str, float]:
    """Kernel name (``law-plant`` and its variant suffix) -> CPU seconds its latest compile took
    on this machine (``<numba cache>/nhstab_kernels/compile_costs/``; a compile of a law's
    edited source replaces its figure)."""
    out = {}
    for path in sorted(_costs_dir().glob("*.cpu_s")):
        try:
            out[path.stem] = float(path.read_text())
        except (OSError, ValueError):  # a file being replaced, or not ours
            continue
    return out


def kernel_cost(name: str, recorded: dict[str, float]) -> float:
    """CPU seconds kernel ``name`` is expected to take: its own last compile here, else the mean
    of this machine's recorded compiles, else :data:`DEFAULT_KERNEL_CPU_S`."""
    if name in recorded:
        return recorded[name]
    if recorded:
        return sum(recorded.values()) / len(recorded)
    return DEFAULT_KERNEL_CPU_S


def compile_estimate(names: Sequence[str], workers: int, load: float | None = None,
                     cores: int | None = None) -> float:
    """Seconds (wall) that compiling kernels ``names`` in ``workers`` processes should take, as
    announced before a compile: each kernel's expected CPU (:func:`kernel_cost`) handed in
    order to the first free worker (as :func:`compile_kernels`' pool does), each worker
    starting after :data:`WORKER_START_S` when there are several, and the whole stretched by
    ``load / cores`` when the machine has more runnable processes than cores (``load``: the
    1-minute load average, ``os.getloadavg``; docs/simulator.md, "The compile announcement")."""
    recorded = recorded_costs()
    finish = [WORKER_START_S if workers > 1 else 0.0] * workers
    for name in names:
        i = finish.index(min(finish))
        finish[i] += kernel_cost(name, recorded)
    cores = cores or os.cpu_count() or 1
    load = os.getloadavg()[0] if load is None else load
    return max(finish) * max(1.0, load / cores)


def _by_name(module: str, qualname: str) -> type:
    obj = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def _compile_by_name(law: tuple[str, str], plant: tuple[str, str],
                     features: tuple = NOMINAL) -> float:
    return compile_one(_by_name(*law), _by_name(*plant), features=Features(*features))


def compile_kernels(pairs: Iterable[tuple[type, type] | tuple[type, type, Features] | type],
                    progress: Callable[[str], None] | None = None) -> dict[str, float]:
    """Compile the kernels of these (law class, plant class[, features]) that are not cached
    yet (a bare law class means the default plant, no features :data:`NOMINAL`); ``law-plant``
    label (and the features' suffix) -> seconds.

    Several are compiled in parallel processes (one per core, at most one per kernel);
    ``progress`` receives one line before the compile (what, how long roughly) and one per
    kernel done.
    """
    todo = []
    for spec in dict.fromkeys(
            (p + (NOMINAL,))[:3] if isinstance(p, tuple) else (p, _default_plant(), NOMINAL)
            for p in pairs):
        check_law(spec[0])
        check_plant(spec[1])
        if not is_compiled(spec[0], spec[1], features=spec[2]):
            todo.append(spec)
    if not todo:
        return {}
    say = progress or (lambda line: None)
    names = [_label(law, plant) + _variant(None, feats) for law, plant, feats in todo]
    workers = min(len(todo), os.cpu_count() or 1)
    say(f"compiling the simulation kernel of {', '.join(names)} (first use on this machine;"
        f" about {compile_estimate(names, workers):.0f} s on {workers} core(s), cached"
        " afterwards)")
    done: dict[str, float] = {}
    t0 = time.perf_counter()
    if workers == 1:
        for (law, plant, feats), name in zip(todo, names, strict=True):
            done[name] = compile_one(law, plant, features=feats)
            say(f"  compiled {name} ({len(done)}/{len(todo)}) in {done[name]:.0f} s")
        return done
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")  # numba's threads do not survive a fork
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futs = {pool.submit(_compile_by_name, (law.__module__, law.__qualname__),
                            (plant.__module__, plant.__qualname__), tuple(feats)): n
                for (law, plant, feats), n in zip(todo, names, strict=True)}
        from concurrent.futures import as_completed

        for fut in as_completed(futs):
            name = futs[fut]
            done[name] = fut.result()
            say(f"  compiled {name} ({len(done)}/{len(todo)}) after"
                f" {time.perf_counter() - t0:.0f} s")
    return done
