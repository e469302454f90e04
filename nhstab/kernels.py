"""Compiled kernels: a law's and a plant's parts and the loop, each compiled once, cached on disk.

A kernel of a law (a :class:`~nhstab.controllers.Controller` subclass whose module defines a
compiled ``law`` and, for a law with discrete state, ``update``) and a plant class (a
:class:`~nhstab.plants.Plant` subclass declaring its compiled functions,
:class:`~nhstab.plants.PlantFunctions`) is made of separately compiled parts
(:func:`kernel_parts`, docs/simulator.md, "Compile once per part"):

- the batch-major loop (:mod:`nhstab.chunk_loop`), one for every law and plant, per set of
  run-time paths (:class:`Features`: the integration method, sampled control with its actuator
  delay line, measurement noise) and of metric parts (``parts``,
  :func:`nhstab.metrics.metric_parts`; a caller that selects metrics gets a loop computing only
  theirs). A path a batch does not use is pruned by numba's dead-branch pruning before type
  inference. The nominal set (:data:`NOMINAL`: RK4, continuous, no noise, every metric) is the
  one every ``nhstab reproduce`` batch uses. The input-channel errors and a controller belief
  are always compiled in: a robustness study runs them in the same batches as its nominal runs;
- the law's part (:mod:`nhstab.law_part`), per law and set of its constants;
- the plant's part (:mod:`nhstab.plant_part`), per plant class.

The loop takes the parts as arguments of numba's first-class function type, so numba's cache
of the loop serves every law and plant, and a new law compiles its part only. Each part is a
template written with its bindings into ``<numba cache>/nhstab_kernels/parts/<key>/`` and
imported; numba compiles it on first use and caches it beside (``cache=True``). The per-pair
kernel of :mod:`nhstab.kernel_loop` (the run-by-run loop, the adaptive path) is generated the
same way per (law, plant) when a batch needs it.

Why generated files: numba's cache checks a cached function against its own source file only
(not the functions it calls in other files), and cannot cache ``exec``-generated code. A key
is a hash of the part's template, of nhstab's kernel sources
(:func:`nhstab._provenance.kernel_source_hash`) and, for a plug-in law or plant, of its name
and version and every source file of its package, and, for the loop, of every installed
plug-in metric (the loop binds them), so editing or installing any of them makes a new file,
hence a fresh compile.

:func:`compile_kernels` compiles the parts a set of (law, plant) pairs needs that are not
cached, each once, in parallel processes when there are several, reporting progress through
a callback (the runner prints it).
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
           "DEFAULT_PART_CPU_S", "WORKER_START_S", "KernelError", "Features", "NOMINAL",
           "features_for", "Kernel", "Part", "kernel_parts", "compile_part", "clear_caches",
           "PART_FUNCTIONS"]

_TEMPLATE = Path(__file__).with_name("kernel_loop.py")
_LOOP_TEMPLATE = Path(__file__).with_name("chunk_loop.py")
_LAW_TEMPLATE = Path(__file__).with_name("law_part.py")
_PLANT_TEMPLATE = Path(__file__).with_name("plant_part.py")
_MARK = "# END-OF-HEADER"
#: the compiled functions of a law's and a plant's parts (:data:`nhstab.kernel.PART_SIG`
#: each), in the order the loop takes them, then the plant's angle index and whether the law
#: has discrete state: the loop's first arguments (:func:`nhstab.chunk_loop.run_chunk`)
PART_FUNCTIONS = {"law": ("law_chunk", "update_chunk"),
                  "plant": ("chart_chunk", "forces_chunk", "derivative_chunk",
                            "theta_final_chunk")}
_N_PARTS = sum(len(names) for names in PART_FUNCTIONS.values())
_N_HEAD = _N_PARTS + 2
#: CPU seconds a part's cold compile is expected to take, by kind, on a machine that has recorded
#: none of that kind yet (afterwards each compile records its own: :func:`recorded_costs`):
#: the loop, a law's part, a plant's part: the means of a cold ``nhstab reproduce`` and a cold
#: ``nhstab-run`` on the 2-core reference machine at load 1.6 (loop 20.4 and 17.7 s, law's
#: parts 1.9-3.1 s, plant's 2.7-3.2 s: ``python benchmarks/bench_announce.py``, which prints
#: them; docs/simulator.md, "The compile announcement"); the per-pair kernel of the run-by-run
#: loop, 25 s, as measured when it was the only kernel (20.9-29.6 s at load 7-10)
DEFAULT_PART_CPU_S = {"loop": 19.0, "law": 2.5, "plant": 3.0, "pair": 25.0}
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
    return _key(_TEMPLATE, cls, plant or _default_plant(), metrics=True)


def _cache_root() -> Path:
    base = os.environ.get("NUMBA_CACHE_DIR")
    if not base:  # pragma: no cover - nhstab/__init__ sets it
        base = os.path.join(os.path.expanduser("~"), ".cache", "nhstab", "numba")
    return Path(base) / "nhstab_kernels"


def _generate(template: Path, bound: dict[str, str]) -> str:
    """``template``'s text with every ``# bound: <role>`` line of its header replaced."""
    text = template.read_text()
    head, sep, body = text.partition(_MARK)
    if not sep:  # pragma: no cover - the templates always have it
        raise RuntimeError(f"{template}: no {_MARK} line")
    lines = []
    for line in head.splitlines():
        code, tag, role = line.partition("  # bound: ")
        if tag:
            line = bound[role.strip()]
        lines.append(line)
    return "\n".join(lines) + "\n" + sep + body


def _plant_bindings(plant: type) -> dict[str, str]:
    from .plants import PlantFunctions

    out = {}
    for role in PlantFunctions.ROLES:
        fn = getattr(plant.functions, role).py_func
        out[role] = f"from {fn.__module__} import {fn.__name__} as _{role}"
    out["angle_index"] = f"_ANGLE = {-1 if plant.angle_index is None else plant.angle_index}"
    return out


def _law_bindings(module: str, has_update: bool, constants: tuple) -> dict[str, str]:
    return {"law": f"from {module} import law as _law",
            "update": (f"from {module} import update as _update" if has_update
                       else "from nhstab.kernels import no_update as _update"),
            "law_constants": f"_LAW_CONSTANTS = {constants!r}"}


def _path_bindings(parts: tuple[bool, ...] | None, features: Features) -> dict[str, str]:
    from .metrics import ALL_PARTS, kernel_binding

    out = {"metric_parts": f"_WANT = {tuple(parts or ALL_PARTS)!r}",
           "plugin_metrics": kernel_binding(parts)}
    for role in Features._fields[:3]:
        out[role] = f"_{role.upper()} = {getattr(features, role)!r}"
    return out


def _source(module: str, has_update: bool, plant: type | None = None,
            parts: tuple[bool, ...] | None = None, features: Features = NOMINAL) -> str:
    """The per-pair kernel's text (:mod:`nhstab.kernel_loop`)."""
    plant = plant or _default_plant()
    bound = {**_law_bindings(module, has_update, features.constants),
             **_path_bindings(parts, features),
             "plant_part": f"import {_plant_part(plant).stem} as _plant",
             "angle_index": _plant_bindings(plant)["angle_index"],
             "has_update": f"_HAS_UPDATE = {has_update!r}"}
    return _generate(_TEMPLATE, bound)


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


def _import(path: Path, stem: str, text: str) -> ModuleType:
    """Write ``text`` to ``path`` (unless it holds it already) and import it as ``stem``."""
    if not path.exists() or path.read_text() != text:
        _write_atomic(path, text)
    spec = importlib.util.spec_from_file_location(stem, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[stem] = mod
    spec.loader.exec_module(mod)
    return mod


@cache
def _load(cls: type, plant: type, parts: tuple[bool, ...] | None = None,
          features: Features = NOMINAL) -> ModuleType:
    module, has_update = check_law(cls)
    check_plant(plant)
    _plant_part(plant).module()  # the per-pair kernel imports it
    path, stem = _paths(cls, plant, parts, features)
    return _import(path, stem, _source(module, has_update, plant, parts, features))


# --------------------------------------------------------------------------------------------
# The parts of the batch-major loop, each compiled once (docs/simulator.md, "Compile once per
# part"): the loop per set of paths, a law's part per law (and constants), a plant's per plant
# --------------------------------------------------------------------------------------------
class Part(NamedTuple):
    """One separately compiled part: its kind (``loop``, ``law``, ``plant``), the name its
    compile cost is recorded under, its generated file and module name, and what to bind."""

    kind: str
    label: str
    path: Path
    stem: str
    bound: tuple[tuple[str, str], ...]
    #: how to rebuild it in a compile worker: (kind, picklable arguments)
    spec: tuple

    def source(self) -> str:
        """The generated file's text."""
        if self.kind == "pair":
            law, plant, parts, feats = self.spec[1:]
            module, has_update = check_law(_by_name(*law))
            return _source(module, has_update, _by_name(*plant), parts, Features(*feats))
        template = {"loop": _LOOP_TEMPLATE, "law": _LAW_TEMPLATE, "plant": _PLANT_TEMPLATE}
        return _generate(template[self.kind], dict(self.bound))

    def module(self) -> ModuleType:
        return _import_part(self)

    @property
    def marker(self) -> Path:
        return self.path.with_suffix(".compiled")

    def is_compiled(self) -> bool:
        return self.marker.exists()


@cache
def _import_part(part: Part) -> ModuleType:
    return _import(part.path, part.stem, part.source())


def _key(template: Path, *classes: type, metrics: bool = False) -> str:
    """Hash of a part's template, nhstab's kernel sources, the classes' sources and, with
    ``metrics``, the installed plug-in metrics (bound into the loops:
    :func:`nhstab.metrics.kernel_binding`)."""
    h = hashlib.sha256()
    h.update(kernel_source_hash().encode())
    h.update(template.read_bytes())
    for part in classes:
        h.update(f"{part.__module__}:{part.__qualname__}".encode())
        plugin = plugin_of(part)
        if plugin is not None:
            h.update(f"{plugin.dist} {plugin.version}".encode())
        for path in law_source_files(part):
            h.update(str(path.name).encode())
            h.update(path.read_bytes())
    if metrics:
        h.update(plugin_key().encode())
    return h.hexdigest()[:16]


def _part(kind: str, name: str, key: str, variant: str, bound: dict, spec: tuple) -> Part:
    stem = f"nhstab_{kind}_{name}_{key}{variant}".replace("-", "_").replace(" ", "_")
    label = kind if kind == "loop" else f"{kind}-{name}"
    return Part(kind, label + variant, _cache_root() / "parts" / key / f"{stem}.py", stem,
                tuple(sorted(bound.items())), spec)


@cache
def _loop_part(parts: tuple[bool, ...] | None, features: Features) -> Part:
    paths = features._replace(constants=())
    return _part("loop", "chunk", _key(_LOOP_TEMPLATE, metrics=True), _variant(parts, paths),
                 _path_bindings(parts, paths), ("loop", parts, tuple(paths)))


@cache
def _law_part(cls: type, constants: tuple = ()) -> Part:
    module, has_update = check_law(cls)
    return _part("law", getattr(cls, "name", cls.__name__), _key(_LAW_TEMPLATE, cls),
                 _variant(None, NOMINAL._replace(constants=constants)),
                 _law_bindings(module, has_update, constants),
                 ("law", (cls.__module__, cls.__qualname__), constants))


@cache
def _plant_part(plant: type) -> Part:
    check_plant(plant)
    return _part("plant", getattr(plant, "name", plant.__name__), _key(_PLANT_TEMPLATE, plant),
                 "", _plant_bindings(plant), ("plant", (plant.__module__, plant.__qualname__)))


def kernel_parts(cls: type, plant: type | None = None, parts: tuple[bool, ...] | None = None,
                 features: Features | None = None) -> tuple[Part, ...]:
    """The separately compiled parts the kernel of law ``cls`` and plant ``plant`` is made of:
    the loop of its paths and metric parts, the law's part, the plant's part (and, when
    :data:`LOOP` is ``run_batch``, the per-pair kernel)."""
    plant = plant or _default_plant()
    feats = Features(*(features or NOMINAL))
    parts = _full_is_none(parts)
    out = (_loop_part(parts, feats), _law_part(cls, feats.constants), _plant_part(plant))
    if LOOP == "run_batch":
        path, stem = _paths(cls, plant, parts, feats)
        out += (Part("pair", "pair-" + _label(cls, plant) + _variant(parts, feats), path, stem, (),
                     ("pair", (cls.__module__, cls.__qualname__),
                      (plant.__module__, plant.__qualname__), parts, tuple(feats))),)
    return out


def _loop_signature(args: tuple) -> tuple:
    """The batch-major loop's numba signature for these arguments (after the parts)."""
    import numba
    from numba import types

    from .kernel import PART_SIG

    fn = types.FunctionType(PART_SIG)
    return ((fn,) * _N_PARTS + (types.int64, types.boolean)
            + tuple(numba.typeof(a) for a in args))


def _loop_parameters(loop) -> tuple[str, ...]:
    """The loop's arguments after the parts' (:data:`PART_FUNCTIONS`), in order."""
    return tuple(inspect.signature(loop.py_func).parameters)[_N_HEAD:]


def _fingerprint(args: tuple) -> tuple:
    """What of the arguments decides their numba types (:func:`_loop_signature`), cheaply."""
    return tuple((a.dtype.str, a.ndim, a.flags.c_contiguous, a.flags.f_contiguous,
                  a.flags.aligned, a.flags.writeable)
                 if isinstance(a, np.ndarray) else type(a) for a in args)


class Kernel:
    """The kernel of a law and a plant class: the batch-major loop of its paths with the law's
    and the plant's parts (:meth:`run_chunk`), and the per-pair module (``run_batch``,
    ``evaluate_single``, ``theta_of``, generated on first use of one of them)."""

    def __init__(self, cls: type, plant: type, parts: tuple[bool, ...] | None,
                 features: Features):
        _, has_update = check_law(cls)
        self._pair_args = (cls, plant, parts, features)
        loop, law, plant_part = (p.module() for p in kernel_parts(cls, plant, parts,
                                                                  features)[:3])
        self.loop = loop.run_chunk
        mods = {"law": law, "plant": plant_part}
        self._head = (*(getattr(mods[kind], name) for kind, names in PART_FUNCTIONS.items()
                        for name in names),
                      -1 if plant.angle_index is None else plant.angle_index, has_update)
        self._entries: dict[tuple, Callable] = {}
        #: the loop's arguments after the parts, in order (:func:`batch_args`)
        self.parameters = _loop_parameters(self.loop)

    def entry(self, args: tuple) -> Callable:
        """The compiled loop for these arguments (compiled, or loaded from numba's cache, on
        the first call with their types)."""
        fp = _fingerprint(args)
        fn = self._entries.get(fp)
        if fn is None:
            sig = _loop_signature(args)
            self.loop.compile(sig)
            fn = self._entries[fp] = self.loop.overloads[sig].entry_point
        return fn

    def run_chunk(self, *args) -> None:
        """The runs ``lo`` to ``hi - 1`` of the batch (``args``: :func:`batch_args`, then
        ``lo``, ``hi``) through the batch-major loop."""
        self.entry(args)(*self._head, *args)

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(_load(*self._pair_args), name)


@cache
def _kernel(cls: type, plant: type, parts: tuple[bool, ...] | None,
            features: Features) -> Kernel:
    return Kernel(cls, plant, parts, features)


def kernel(cls: type, plant: type | None = None, parts: tuple[bool, ...] | None = None,
           features: Features | None = None) -> Kernel:
    """The kernel of law class ``cls`` and plant class ``plant`` (default
    :class:`~nhstab.FreeLink`) computing the metric ``parts`` (default all) with the run-time
    paths ``features`` (default :data:`NOMINAL`): ``run_chunk``, and ``run_batch``,
    ``evaluate_single``, ``theta_of`` of the per-pair module."""
    return _kernel(cls, plant or _default_plant(), _full_is_none(parts),
                   Features(*(features or NOMINAL)))


def clear_caches() -> None:
    """Forget the kernels and parts made in this process (after the installed plug-ins
    changed: their keys change with them)."""
    for fn in (kernel_key, _load, _loop_part, _law_part, _plant_part, _import_part, _kernel):
        fn.cache_clear()


def _full_is_none(parts: tuple[bool, ...] | None) -> tuple[bool, ...] | None:
    return None if parts is None or all(parts) else tuple(bool(p) for p in parts)


def is_compiled(cls: type, plant: type | None = None, parts: tuple[bool, ...] | None = None,
                features: Features | None = None) -> bool:
    """Whether every part of the kernel is in the on-disk cache already (a start loads, not
    compiles)."""
    return all(p.is_compiled() for p in kernel_parts(cls, plant, parts, features))


def batch_args(mod: Kernel, **kw) -> tuple:
    """The positional arguments of the loop (:data:`LOOP`; ``run_batch`` and ``run_chunk`` take
    the same) in order, from keywords (one place)."""
    return tuple(kw[n] for n in mod.parameters)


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


def _compile(part: Part) -> None:
    """Compile (or load from numba's cache) what ``part`` holds."""
    from .kernel import PART_SIG

    if part.kind == "pair":
        mod = _load(_by_name(*part.spec[1]), _by_name(*part.spec[2]), part.spec[3],
                    Features(*part.spec[4]))
        empty = _empty_batch()
        mod.run_batch(*(empty[n] for n in inspect.signature(mod.run_batch.py_func).parameters))
        return
    mod = part.module()
    if part.kind == "loop":
        empty = _empty_batch()
        mod.run_chunk.compile(_loop_signature(tuple(
            empty[n] for n in _loop_parameters(mod.run_chunk))))
        return
    for name in PART_FUNCTIONS[part.kind]:
        getattr(mod, name).compile(PART_SIG)


def compile_part(part: Part) -> float:
    """Compile (or load from the cache) one part; the seconds it took. One process at a time
    compiles a part (:func:`_one_compiler`): another that needs it meanwhile (a second test
    worker, a parallel sweep, a local launcher's job) waits, then loads what the first wrote
    to the cache instead of compiling it a second time."""
    t0, c0 = time.perf_counter(), time.process_time()
    with _one_compiler(part.marker.with_suffix(".lock")):
        compiled_here = not part.marker.exists()  # else another process compiled it meanwhile
        try:
            _compile(part)
        except Exception as exc:  # noqa: BLE001 - any numba error: say which part, briefly
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise KernelError(f"{_what(part)}: its kernel part does not compile: {first}"
                              ) from None
        if compiled_here:
            _write_atomic(part.marker, f"{time.perf_counter() - t0:.1f}\n")
            _record_cost(part.label, time.process_time() - c0)
    return time.perf_counter() - t0


def _what(part: Part) -> str:
    if part.kind in PART_FUNCTIONS:
        return f"{part.kind} {part.label.split('-', 1)[1]!r} ({part.spec[1][0]})"
    return part.label


def compile_one(cls: type, plant: type | None = None, parts: tuple[bool, ...] | None = None,
                features: Features | None = None) -> float:
    """Compile (or load from the cache) every part of the kernel of law ``cls`` and plant class
    ``plant`` computing the metric ``parts`` (default all) with the paths ``features`` (default
    :data:`NOMINAL`) that is not compiled yet (:func:`compile_part`); returns the seconds it
    took."""
    t0 = time.perf_counter()
    for part in kernel_parts(cls, plant, parts, features):
        if not part.is_compiled():
            compile_part(part)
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


def part_kind(name: str) -> str:
    """The kind of the part named ``name`` (:attr:`Part.label`): ``loop``, ``law``, ``plant``
    or ``pair``."""
    return name.split("-")[0].split("_")[0]


def kernel_cost(name: str, recorded: dict[str, float]) -> float:
    """CPU seconds part ``name`` is expected to take: its own last compile here, else the mean
    of this machine's recorded compiles of its kind, else :data:`DEFAULT_PART_CPU_S`."""
    if name in recorded:
        return recorded[name]
    kind = part_kind(name)
    same = [v for k, v in recorded.items() if part_kind(k) == kind]
    if same:
        return sum(same) / len(same)
    return DEFAULT_PART_CPU_S.get(kind, DEFAULT_PART_CPU_S["pair"])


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


def _part_of(spec: tuple) -> Part:
    """The part a compile worker rebuilds from :attr:`Part.spec`."""
    kind = spec[0]
    if kind == "loop":
        return _loop_part(spec[1], Features(*spec[2]))
    if kind == "law":
        return _law_part(_by_name(*spec[1]), spec[2])
    if kind == "plant":
        return _plant_part(_by_name(*spec[1]))
    law, plant, parts, feats = spec[1:]
    return kernel_parts(_by_name(*law), _by_name(*plant), parts, Features(*feats))[-1]


def _compile_spec(spec: tuple) -> float:
    return compile_part(_part_of(spec))


def _may_spawn() -> bool:
    """Whether this process may start a pool of compile processes: not inside a worker of a
    process pool (a launcher's job: its siblings share the cores already), whose start method
    a spawned child could not set (loky's, joblib's launcher)."""
    import multiprocessing

    return (multiprocessing.parent_process() is None
            and multiprocessing.get_start_method(allow_none=True) in (
                None, *multiprocessing.get_all_start_methods()))


def compile_kernels(pairs: Iterable[tuple[type, type] | tuple[type, type, Features] | type],
                    progress: Callable[[str], None] | None = None) -> dict[str, float]:
    """Compile the parts of the kernels of these (law class, plant class[, features]) that are
    not cached yet (a bare law class means the default plant, no features :data:`NOMINAL`);
    part name (:attr:`Part.label`) -> seconds.

    Several parts are compiled in parallel processes (one per core, at most one per part);
    ``progress`` receives one line before the compile (what, how long roughly) and one per
    part done.
    """
    todo: dict[Path, Part] = {}
    for spec in dict.fromkeys(
            (p + (NOMINAL,))[:3] if isinstance(p, tuple) else (p, _default_plant(), NOMINAL)
            for p in pairs):
        check_law(spec[0])
        check_plant(spec[1])
        for part in kernel_parts(spec[0], spec[1], features=spec[2]):
            if not part.is_compiled():
                todo.setdefault(part.path, part)
    if not todo:
        return {}
    say = progress or (lambda line: None)
    # the longest first, so that the last worker to finish is not the one that took the loop
    recorded = recorded_costs()
    parts = sorted(todo.values(), key=lambda p: -kernel_cost(p.label, recorded))
    names = [p.label for p in parts]
    workers = min(len(parts), os.cpu_count() or 1) if _may_spawn() else 1
    say(f"compiling the simulation kernel's parts {', '.join(names)} (first use on this"
        f" machine; about {compile_estimate(names, workers):.0f} s on {workers} core(s),"
        " cached afterwards)")
    done: dict[str, float] = {}
    t0 = time.perf_counter()
    if workers == 1:
        for part in parts:
            done[part.label] = compile_part(part)
            say(f"  compiled {part.label} ({len(done)}/{len(parts)}) in"
                f" {done[part.label]:.0f} s")
        return done
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")  # numba's threads do not survive a fork
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futs = {pool.submit(_compile_spec, part.spec): part.label for part in parts}
        from concurrent.futures import as_completed

        for fut in as_completed(futs):
            name = futs[fut]
            done[name] = fut.result()
            say(f"  compiled {name} ({len(done)}/{len(parts)}) after"
                f" {time.perf_counter() - t0:.0f} s")
    return done
