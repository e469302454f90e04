"""Sweep planning: the one place where a ``-m`` sweep is expanded, identified, deduplicated
against the store, recorded in its manifest and summed up (docs/architecture.md, "Sweeps").

Both ``-m`` paths use it: ``nhstab-run -m`` with any Hydra launcher (:mod:`runner.app`) and
``hydra/sweeper=batched`` (:mod:`hydra_plugins.nhstab_batched_sweeper`). So the job count
line, the dry run, the one-store rule, the sweep id, the manifest and the closing summary
(including the wait for runs that another live process is running) are written once.

Expansion (:class:`Expander`) uses Hydra's own override parser, so the sweep syntax and the
order of jobs are the basic sweeper's; it composes each distinct combination of config-group
choices (and the sweep's single-valued overrides) once and applies the swept scalar values to
plain copies of it, checking every distinct value once on the composed, typed config. A job is
therefore not composed here at all: on the batched path nobody does; on the per-job path with
Hydra's local basic launcher :class:`JobConfigs` gives each job the config Hydra's launcher
would compose, composing once per distinct combination of config-group choices and applying
the job's value overrides to a copy; other launchers (joblib, submitit, ray) compose each job
in their workers, as Hydra does.
"""

from __future__ import annotations

import copy
import datetime as _dt
import itertools
import os
import re
import secrets
import sys
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf

from nhstab.store import FINAL_STATUSES, STATUSES, QueryError, Store, run_ids
from nhstab.vocabulary import REJECTED

from ._hydra import apply_value_overrides, convert_value, overrides_dirname
from .compose import experiment_from_container
from .experiment import (
    Experiment,
    experiment_id,
    experiment_ids,
    normalize_many,
)
from .schema import ConfigError, check_warn_trajectory_bytes, open_store

__all__ = ["new_sweep_id", "Expander", "JobConfigs", "Job", "Plan", "plan_sweep", "launch_jobs",
           "sweep_summary", "say_trajectories", "set_jobs_left", "jobs_left", "wait_for_busy",
           "finish_sweep", "remove_leftovers", "SUMMARY_KEYS"]

#: the counts of a sweep's summary: every record status, then the runs it did not run itself
SUMMARY_KEYS = (*STATUSES, "skipped", "missing")


def new_sweep_id() -> str:
    """A new sweep id: UTC time to the second and 6 random hex digits,
    ``20261216T093500Z-1a2b3c`` (sortable by start, unique across concurrent sweeps)."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ") + "-" + secrets.token_hex(3)


# --------------------------------------------------------------------------------------------
# Expansion
# --------------------------------------------------------------------------------------------
@dataclass
class Job:
    """One job of a sweep: its plain experiment and metadata (:mod:`runner.compose`) and its
    override strings, in the basic sweeper's form ``key=value``."""

    experiment: dict
    meta: dict
    overrides: list[str]


_INTERP = re.compile(r"\$\{([^${}]+)\}")


def group_names(loader, keys: set[str]) -> set[str]:
    """Those of ``keys`` that name a config group (``a/b`` for a nested one): the loader
    lists only the parents of these keys (listing every group took ~20 repository scans,
    0.5-1 s of a sweep's start)."""
    out = set()
    for parent in {k.rpartition("/")[0] for k in keys}:
        out |= {f"{parent}/{g}" if parent else g for g in loader.list_groups(parent)}
    return out & keys


def _interpolated_keys(node: Any, acc: set[str]) -> set[str]:
    if isinstance(node, dict | list):
        for v in node.values() if isinstance(node, dict) else node:
            _interpolated_keys(v, acc)
    elif isinstance(node, str):
        acc.update(m.strip() for m in _INTERP.findall(node))
    return acc


def set_path(container: dict, key: str, value: Any) -> None:
    """Set a dotted key in a plain dict, copying each dict on the path first (the rest stays
    shared between the jobs of one composition: nothing downstream mutates an experiment).
    Missing levels are created; the experiment's own validation rejects them, naming them."""
    node = container
    *parents, last = key.split(".")
    for p in parents:  # node[p] is set on the parent, then node becomes the copy
        node[p] = node = dict(node[p]) if isinstance(node.get(p), dict) else {}
    node[last] = value


def depends(key: str, referenced: set[str]) -> bool:
    """Whether ``key`` is, contains or lies inside one of the ``referenced`` keys."""
    return any(r == key or r.startswith(key + ".") or key.startswith(r + ".")
               for r in referenced)


def is_value_override(ov: Override, groups: set[str]) -> bool:
    """Whether Hydra applies ``ov`` to the composed config after its defaults list (its
    ``Overrides`` split: not a config group, or a dict value) rather than choosing configs."""
    if ov.is_hydra_override() or ov.package is not None:
        return False
    return isinstance(ov.value(), dict) or ov.key_or_group not in groups


@dataclass
class _Axis:
    key: str
    compose: bool          # applied at composition (group choice or single-valued override)
    strings: list[str]     # override strings key=value
    values: list[Any]      # typed values (for scalar axes)
    add: bool = False      # +key / ++key: the key may be new
    value: bool = False    # a value override (is_value_override), not a group choice
    hydra: bool = False    # a hydra.* override: Hydra's, not the job's (not in its meta)


def _plain(cfg: DictConfig) -> dict:
    keys = [k for k in cfg if k != "hydra"]
    return OmegaConf.to_container(OmegaConf.masked_copy(cfg, keys), resolve=True,
                                  throw_on_missing=True)


class Expander:
    """Expand a sweep's overrides into plain jobs (see the module docstring).

    Parameters
    ----------
    loader
        Hydra's config loader (for the override parser and the list of config groups).
    compose
        ``compose(overrides) -> DictConfig``: one composition with the ``hydra`` node (None
        when only :meth:`job_overrides` is needed).

    A composition is kept by its overrides, so :meth:`first_config` and :meth:`expand` of one
    sweep compose its first combination once (``nhstab-run -m`` reads the first job's config
    to choose the sweeper, store and report, then expands the sweep with the same expander).
    """

    def __init__(self, loader, compose: Callable[[list[str]], DictConfig] | None):
        self.loader, self.compose = loader, compose
        self.compositions = 0
        self._composed: dict[tuple[str, ...], DictConfig] = {}

    def _compose(self, overrides: list[str]) -> DictConfig:
        key = tuple(overrides)
        cfg = self._composed.get(key)
        if cfg is None:
            self.compositions += 1
            cfg = self._composed[key] = self.compose(overrides)
        return cfg

    def axes(self, arguments: Sequence[str], params: Sequence[str] = ()) -> list[_Axis]:
        """One axis per key: ``params`` (``hydra.sweeper.params``) first, then ``arguments``,
        a later key replacing an earlier one (the basic sweeper's ``split_arguments``)."""
        parser = OverridesParser.create(config_loader=self.loader)
        parsed: OrderedDict[str, Override] = OrderedDict()
        for ov in parser.parse_overrides(list(params) + list(arguments)):
            parsed[ov.get_key_element()] = ov
        groups = group_names(self.loader, {ov.key_or_group for ov in parsed.values()})
        axes = []
        for key, ov in parsed.items():
            is_group = ov.key_or_group in groups or ov.is_hydra_override()
            value = not is_group and ov.package is None
            if ov.is_sweep_override():
                if ov.is_hydra_override():  # Hydra's own message (ConfigLoaderImpl)
                    raise HydraException("Sweeping over Hydra's configuration is not "
                                         f"supported : '{ov.input_line}'")
                if not ov.is_discrete_sweep():
                    raise HydraException(
                        f"{key}: a sweep enumerates choice, range and glob sweeps only, not "
                        f"{ov.value_type.name}")
                if ov.is_delete():
                    raise HydraException(f"{key}: a deletion cannot be swept")
                strings = [f"{key}={v}" for v in ov.sweep_string_iterator()]
                values = [convert_value(v) for v in ov.sweep_iterator()]
                axes.append(_Axis(ov.key_or_group, is_group, strings, values,
                                  ov.is_add() or ov.is_force_add(), value))
            else:
                axes.append(_Axis(key, True, [f"{key}={ov.get_value_element_as_str()}"], [None],
                                  value=is_value_override(ov, groups),
                                  hydra=ov.is_hydra_override()))
        return axes

    @staticmethod
    def _order_matters(axes: list[_Axis]) -> bool:
        """Whether a swept value key is, contains or lies inside another value override's key
        (``a.b={x:1},{x:2} a.b.y=3``): Hydra applies value overrides in command-line order, so
        such a sweep's jobs are each composed by Hydra in full."""
        keys = [a.key for a in axes if a.value]
        return any(depends(a.key, set(keys) - {a.key}) for a in axes
                   if a.value and not a.compose)

    def job_overrides(self, arguments: Sequence[str], params: Sequence[str] = ()
                      ) -> list[list[str]]:
        """Every job's overrides, in the basic sweeper's order, without composing."""
        return [list(c) for c in itertools.product(*(a.strings
                                                     for a in self.axes(arguments, params)))]

    def first_overrides(self, arguments: Sequence[str], params: Sequence[str] = ()
                        ) -> list[str]:
        """The overrides of the sweep's first job."""
        return [a.strings[0] for a in self.axes(arguments, params)]

    def first_config(self, arguments: Sequence[str], params: Sequence[str] = ()
                     ) -> DictConfig:
        """The sweep's first job's config (Hydra's composition of :meth:`first_overrides`),
        composing only what :meth:`expand` composes for it: the first combination of the
        composition overrides, kept for :meth:`expand`, and the first swept values applied to
        a copy with Hydra's own function, its ``hydra.overrides.task`` and
        ``hydra.job.override_dirname`` set as Hydra sets them (:class:`JobConfigs`). A primary
        config that sets ``hydra.sweeper.params`` is read with them, as :meth:`expand` does."""
        axes = self.axes(arguments, params)
        whole = self._order_matters(axes)
        cfg = self._compose([a.strings[0] for a in axes if a.compose or whole])
        swept = cfg.hydra.sweeper.get("params") or {}
        if swept and not params:
            return self.first_config(arguments, [f"{k}={v}" for k, v in swept.items()])
        scalar = [a.strings[0] for a in axes if not (a.compose or whole)]
        if not scalar:
            return cfg
        from omegaconf import open_dict

        parser = OverridesParser.create(config_loader=self.loader)
        job = copy.deepcopy(cfg)
        apply_value_overrides(job, parser.parse_overrides(scalar))
        task = [o for o in parser.parse_overrides([a.strings[0] for a in axes])
                if not o.is_hydra_override()]
        with open_dict(job.hydra):
            job.hydra.overrides.task = [o.input_line for o in task]
            job.hydra.job.override_dirname = overrides_dirname(task, job)
        return job

    @staticmethod
    def _check_values(cfg: DictConfig, axes: list[_Axis]) -> None:
        """Every distinct value of every swept scalar key, set on the composed (typed,
        struct) config: unknown keys and wrong types stop the sweep before any job runs, with
        OmegaConf's own message naming the key and value."""
        from omegaconf.errors import OmegaConfBaseException

        probe = copy.deepcopy(cfg)
        for ax in axes:
            seen = set()
            for value, text in zip(ax.values, ax.strings, strict=True):
                # OmegaConf accepts or refuses a number by its type alone (an int node takes
                # any int, a float node any int or float): one value per type is checked, and
                # nhstab's own validation (runner/experiment.py) checks every job's value
                kind = type(value) if type(value) in (int, float, bool) else None
                if kind is not None and kind in seen:
                    continue
                seen.add(kind)
                try:
                    OmegaConf.update(probe, ax.key, value, merge=True, force_add=ax.add)
                except OmegaConfBaseException as exc:
                    raise HydraException(f"{text}: {exc}") from None

    def expand(self, arguments: Sequence[str], params: Sequence[str] = ()
               ) -> tuple[list[Job], DictConfig]:
        """Every job, in the basic sweeper's order, and the first composed config. When the
        primary config sets ``hydra.sweeper.params``, they are read from it and expanded
        too (``params`` given here take their place)."""
        axes = self.axes(arguments, params)
        whole = self._order_matters(axes)
        comp = [i for i, a in enumerate(axes) if a.compose or whole]
        scal = [i for i, a in enumerate(axes) if not (a.compose or whole)]
        composed: dict[tuple, tuple] = {}
        jobs: list[Job] = []
        first: DictConfig | None = None
        for combo in itertools.product(*(range(len(a.strings)) for a in axes)):
            ckey = tuple(combo[i] for i in comp)
            if ckey not in composed:
                cfg = self._compose([axes[i].strings[combo[i]] for i in comp])
                if first is None and not params:
                    swept = cfg.hydra.sweeper.get("params") or {}
                    if swept:  # the config's own sweep: expand again with it
                        return self.expand(arguments, [f"{k}={v}" for k, v in swept.items()])
                keys = [k for k in cfg if k != "hydra"]
                raw = OmegaConf.to_container(OmegaConf.masked_copy(cfg, keys), resolve=False)
                referenced = _interpolated_keys(raw, set())
                self._check_values(cfg, [axes[i] for i in scal])
                # a dict value is merged into the composed node (Hydra's merge=True)
                slow = any(depends(axes[i].key, referenced)
                           or any(isinstance(v, dict) for v in axes[i].values) for i in scal)
                choices = OmegaConf.to_container(cfg.hydra.runtime.choices, resolve=False)
                composed[ckey] = (cfg, None if slow else _plain(cfg), choices)
                first = first if first is not None else cfg
            cfg, plain, choices = composed[ckey]
            if plain is not None:
                container = dict(plain)  # copy on write: only the dicts on a swept path
                for i in scal:
                    set_path(container, axes[i].key, copy.deepcopy(axes[i].values[combo[i]]))
            else:  # a swept key is interpolated elsewhere, or a dict: OmegaConf, per job
                job = copy.deepcopy(cfg)
                for i in scal:
                    OmegaConf.update(job, axes[i].key, axes[i].values[combo[i]], merge=True,
                                     force_add=True)
                container = _plain(job)
            overrides = [axes[i].strings[combo[i]] for i in range(len(axes))]
            # the job's own overrides (Hydra's hydra.overrides.task): not the hydra.* ones
            exp, meta = experiment_from_container(
                container, choices, [o for o, a in zip(overrides, axes, strict=True)
                                     if not a.hydra])
            jobs.append(Job(exp, meta, overrides))
        if first is None:  # no overrides at all: one job, the primary config
            first = self._compose([])
            swept = first.hydra.sweeper.get("params") or {}
            if swept and not params:
                return self.expand(arguments, [f"{k}={v}" for k, v in swept.items()])
            exp, meta = experiment_from_container(
                _plain(first), OmegaConf.to_container(first.hydra.runtime.choices), [])
            jobs = [Job(exp, meta, [])]
        return jobs, first


class JobConfigs:
    """Each job's config exactly as Hydra's basic launcher composes it
    (``config_loader.load_sweep_config(master, overrides)``), composing once per distinct
    combination of composition overrides.

    Hydra composes a job in two steps: the defaults list, which only config-group overrides
    (``group=option``, ``+group=option``, ``~group``) and ``hydra.*`` overrides change, then the
    value overrides applied in order to the struct config (``ConfigLoaderImpl``). So the first
    step is done once per distinct tuple of composition overrides and the second on a copy for
    each job (:func:`runner._hydra.apply_value_overrides`, Hydra's own function), and the
    ``hydra`` fields that depend on every override (``overrides.task``,
    ``job.override_dirname``) are set as Hydra sets them. Interpolations stay unresolved in
    the copy and resolve against the job's values, as in Hydra's config. A value override that
    the copy refuses is composed again by Hydra itself, which then says what is wrong (or, for
    a key that only Hydra's search path knows to be a group, composes it right).

    Parameters
    ----------
    loader
        The Hydra context's config loader.
    master
        The sweep's primary config (the sweeper's and launcher's ``config``).
    """

    def __init__(self, loader, master: DictConfig):
        self.loader, self.master = loader, master
        self.parser = OverridesParser.create(config_loader=loader)
        self.groups: set[str] = set()  # of the keys parsed so far (group_names)
        self.bases: dict[tuple[str, ...], DictConfig] = {}
        self._parsed: dict[str, Override] = {}

    def _is_value(self, ov: Override) -> bool:
        return is_value_override(ov, self.groups)

    def _parse(self, overrides: Sequence[str]) -> list[Override]:
        new = [o for o in dict.fromkeys(overrides) if o not in self._parsed]
        if new:
            parsed = self.parser.parse_overrides(new)
            self._parsed.update(zip(new, parsed, strict=True))
            self.groups |= group_names(self.loader, {o.key_or_group for o in parsed})
        return [self._parsed[o] for o in overrides]

    def __call__(self, overrides: Sequence[str]) -> DictConfig:
        parsed = self._parse(overrides)
        values = [o for o in parsed if self._is_value(o)]
        key = tuple(o.input_line for o in parsed if not self._is_value(o))
        base = self.bases.get(key)
        if base is None:
            base = self.bases[key] = self.loader.load_sweep_config(self.master, list(key))
        cfg = copy.deepcopy(base)
        if values:
            from omegaconf import open_dict
            from omegaconf.errors import OmegaConfBaseException

            try:
                apply_value_overrides(cfg, values)
            except (HydraException, OmegaConfBaseException):
                return self.loader.load_sweep_config(self.master, list(overrides))
            task = [o for o in parsed if not o.is_hydra_override()]
            with open_dict(cfg.hydra):
                cfg.hydra.overrides.task = [o.input_line for o in task]
                cfg.hydra.job.override_dirname = overrides_dirname(task, cfg)
        # the sweep's resolved values (${now:...}) for every job, as load_sweep_config copies
        OmegaConf.copy_cache(from_config=self.master, to_config=cfg)
        return cfg


# --------------------------------------------------------------------------------------------
# Identify and dedupe
# --------------------------------------------------------------------------------------------
@dataclass
class Plan:
    """A sweep identified against its store: every job's run id, the distinct runs, those
    already stored (skipped) and those to run."""

    sweep_id: str
    store: Store
    run_ids: list[str]
    distinct: list[str]
    skipped: list[str]
    retried: list[str]
    todo: list[str]
    seconds: float = 0.0
    dry_run: bool = False
    jobs: list[Job] = field(default_factory=list, repr=False)
    #: each job's experiment as identified (:func:`runner.experiment.normalize_many`: the
    #: sections the jobs share are shared): what run_and_store takes without checking again
    experiments: list[dict] = field(default_factory=list, repr=False)
    #: the :func:`nhstab.store.run_ids` memo of :attr:`experiments` (their sections' JSON):
    #: run_and_store in this process takes it with the ids (``identified``) instead of
    #: identifying the experiments again
    ids_memo: dict = field(default_factory=dict, repr=False)
    #: ``store.warn_trajectory_bytes`` (checked): :meth:`trajectory_lines` warns past it
    warn_trajectory_bytes: float | None = None

    def count_line(self) -> str:
        """The line a sweep starts with (and all a dry run says besides :meth:`dry_line`)."""
        dup = len(self.run_ids) - len(self.distinct)
        return (f"sweep {self.sweep_id}: {len(self.run_ids)} job(s), {len(self.distinct)} "
                "distinct run(s)" + (f" ({dup} job(s) repeat another's experiment)" if dup else "")
                + f"; {len(self.skipped)} already stored (skipped), {len(self.todo)} to run"
                + (f" ({len(self.retried)} failed before, retried)" if self.retried else "")
                + (f"; store {self.store.root}" if not self.dry_run else "")
                + f" (planned in {self.seconds:.2f} s)")

    def trajectory_bytes(self) -> tuple[int, int]:
        """``(runs, bytes)``: the runs to run that store a trajectory and the bytes of their
        values the store will write before compression, each run at most its full output
        grid (a run that stops early writes fewer): rows x columns x bytes per value
        (:func:`nhstab.trajectories.stored_bytes`; ``sim.trajectory_dtype``)."""
        from nhstab.trajectories import output_columns, output_rows, stored_bytes

        todo = set(self.todo)
        n = total = 0
        seen: set[str] = set()
        for rid, exp in zip(self.run_ids, self.experiments, strict=True):
            if rid not in todo or rid in seen or type(exp) is not Experiment:
                continue
            seen.add(rid)
            sim = exp["sim"]
            if not sim["store_trajectory"]:
                continue
            rows = output_rows(horizon=sim["horizon"], dt=sim["dt"], output_dt=sim["output_dt"])
            cols = output_columns(exp.plant_cls, exp.controller_cls, exp["fidelity"])
            n += 1
            total += stored_bytes(rows, cols, exp.trajectory_dtype)
        return n, total

    def trajectory_lines(self) -> list[tuple[str, bool]]:
        """``(line, is_warning)``: what the sweep is about to write as trajectories, and a
        warning past ``store.warn_trajectory_bytes`` (null: never)."""
        limit = self.warn_trajectory_bytes
        n, total = self.trajectory_bytes()
        if not n:
            return []
        lines = [(f"trajectories: {n} run(s) to write, at most {_size(total)} of "
                  "values before compression (sim.store_trajectory=false stores metrics only; "
                  "sim.trajectory_dtype=float32 halves the channels' bytes)", False)]
        if limit is not None and total > limit:
            lines.append((f"warning: this sweep's trajectories ({_size(total)} before "
                          f"compression) exceed store.warn_trajectory_bytes = {limit:g}; set "
                          "sim.store_trajectory=false or sim.trajectory_dtype=float32 to write "
                          "less, or raise store.warn_trajectory_bytes", True))
        return lines

    @staticmethod
    def nothing_line() -> str:
        """What a sweep says instead of running when every run is stored."""
        return "nothing to run: every run of the sweep is already stored"

    def dry_line(self) -> str:
        return (f"dry run: nothing was run ({len(self.distinct)} runs in the sweep, "
                f"{len(self.skipped)} stored, {len(self.todo)} would run)")

    def write_manifest(self, meta: Mapping, state: str = "running"):
        from .compose import plain_meta

        return self.store.write_sweep_manifest(self.sweep_id, list(self.distinct),
                                               plain_meta(dict(meta, state=state)))


def _size(n: int) -> str:
    """Bytes in decimal units, three significant digits (1.23 GB)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n} bytes"


#: the indices of a per-job sweep's jobs still to run, set by ``nhstab-run -m`` from its plan
#: before Hydra starts the sweep in the same process (:func:`jobs_left`); None: all of them
_JOBS_LEFT: tuple[int, list[int]] | None = None


def set_jobs_left(plan: Plan | None) -> None:
    """Record which jobs of ``plan`` are left to run (those whose run is in ``plan.todo``)
    for the per-job sweeper that Hydra starts next in this process; None forgets it."""
    global _JOBS_LEFT
    if plan is None:
        _JOBS_LEFT = None
        return
    todo = set(plan.todo)
    _JOBS_LEFT = (len(plan.run_ids), [i for i, rid in enumerate(plan.run_ids) if rid in todo])


def jobs_left(n_jobs: int) -> list[int]:
    """The indices of the jobs to launch of a per-job sweep of ``n_jobs`` jobs: those
    :func:`set_jobs_left` recorded (a resume launches only the jobs left, each with its own
    job number), or all of them when nothing was recorded or the count differs (the sweep
    was expanded otherwise)."""
    if _JOBS_LEFT is None or _JOBS_LEFT[0] != n_jobs:
        return list(range(n_jobs))
    return list(_JOBS_LEFT[1])


def launch_jobs(launcher, loader, master: DictConfig
                ) -> Callable[[Sequence[Sequence[str]], Sequence[int]], list]:
    """``launch(job_overrides, job_numbers)`` on ``launcher``: Hydra's basic launcher's in
    this process (one launch), each job composed by :class:`JobConfigs` (once per combination
    of groups); any other launcher's own ``launch`` (it may compose its jobs elsewhere), once
    per run of consecutive job numbers (its ``initial_job_idx`` numbers the rest)."""
    from ._hydra import is_basic_launcher, launch_local

    if not is_basic_launcher(launcher):
        def launch(jobs: Sequence[Sequence[str]], numbers: Sequence[int]) -> list:
            out, lo = [], 0
            for hi in range(1, len(numbers) + 1):
                if hi == len(numbers) or numbers[hi] != numbers[hi - 1] + 1:
                    out += launcher.launch(jobs[lo:hi], initial_job_idx=numbers[lo])
                    lo = hi
            return out

        return launch
    configs = JobConfigs(loader, master)
    return lambda jobs, numbers: launch_local(launcher, jobs, list(numbers), configs)


def plan_sweep(jobs: Sequence[Job], sweep_id: str | None = None, *, dry_run: bool = False,
               t0: float | None = None) -> Plan:
    """Identify every job, check that they share one store, and dedupe against it.

    Raises
    ------
    ConfigError
        A job whose experiment is structurally bad (naming the job and its overrides), or
        jobs that write different stores, or a store root that is a file.
    """
    t0 = time.perf_counter() if t0 is None else t0
    normalized = normalize_many([job.experiment for job in jobs])
    if any(type(n) is not Experiment for n in normalized):
        for i, job in enumerate(jobs):  # name the first bad job
            try:
                experiment_id(job.experiment)
            except ConfigError as exc:
                raise ConfigError(
                    f"{exc} [job {i}: {' '.join(job.overrides) or 'no overrides'}]") from None
        experiment_ids([job.experiment for job in jobs])  # raises what it finds
    memo: dict = {}
    ids = run_ids([n.config for n in normalized], memo)
    roots = {os.path.abspath(str(j.meta["store"]["root"])) for j in jobs}
    if len(roots) > 1:
        raise ConfigError("store.root differs between the jobs of one sweep ("
                          + ", ".join(sorted(roots)) + "); a sweep writes one store")
    store = open_store(jobs[0].meta["store"])
    warn = check_warn_trajectory_bytes(jobs[0].meta["store"].get("warn_trajectory_bytes"))
    distinct = list(dict.fromkeys(ids))
    rerun = {r for r, j in zip(ids, jobs, strict=True) if j.meta["store"].get("rerun")}
    before = store.stored_status(distinct)
    skipped = [r for r in distinct if before.get(r) in FINAL_STATUSES and r not in rerun]
    retried = [r for r in distinct if before.get(r) == "failed"]
    gone = set(skipped)
    return Plan(sweep_id or new_sweep_id(), store, ids, distinct, skipped, retried,
                [r for r in distinct if r not in gone], time.perf_counter() - t0, dry_run,
                list(jobs), normalized, memo, warn)


# --------------------------------------------------------------------------------------------
# The end of a sweep
# --------------------------------------------------------------------------------------------
def _say(msg: str, *, err: bool = False) -> None:
    print(msg, file=sys.stderr if err else sys.stdout, flush=True)


def _fidelity_note(store: Store, ids: Sequence[str]) -> str:
    """:func:`runner.messages.fidelity_note` of the sweep's stored runs."""
    from .messages import fidelity_note

    if not ids:
        return ""
    try:
        rows = store.query("SELECT DISTINCT fidelity FROM runs WHERE list_contains(?, run_id)",
                           [list(ids)], rows=True)
    except QueryError:  # records written without a fidelity (not by the runner): none to name
        return ""
    return fidelity_note([f for (f,) in rows])


def say_trajectories(plan: Plan, prog: str = "nhstab-run") -> None:
    """Print :meth:`Plan.trajectory_lines` (a warning to stderr, named by ``prog``)."""
    for line, warning in plan.trajectory_lines():
        _say(f"{prog}: {line}" if warning else line, err=warning)


def wait_for_busy(store: Store, missing: list[str], timeout: float | None,
                  prog: str = "nhstab-run") -> None:
    """Wait (at most ``timeout`` s, ``store.wait_timeout``) while other live processes hold
    runs of this sweep; on time-out say which runs, whose claims, and what to do (the runs
    are then missing)."""
    from nhstab.store.claims import describe_holders

    def started(held):
        _say(f"waiting for {len(held)} run(s) of this sweep that another process is running "
             f"({describe_holders(held)})" + (f"; at most {timeout:g} s (store.wait_timeout)"
                                              if timeout is not None else ""))

    _, held = store.wait_for(missing, timeout=timeout, on_wait=started)
    if held:
        hosts = sorted({str(h["host"]) for h in held.values()})
        _say(f"{prog}: gave up waiting after {timeout:g} s (store.wait_timeout) for "
             f"{len(held)} run(s) claimed by other processes: {describe_holders(held)}. If "
             "those jobs are still running, re-run this sweep later to pick their runs up; if "
             "they are dead (scancel, time limit, preemption), free their claims with "
             f"`nhstab runs gc --store {store.root} --release-host "
             f"{hosts[0] if len(hosts) == 1 else 'HOST'}` and re-run", err=True)


def sweep_summary(store: Store, sweep_id: str, run_ids: Sequence[str] | None = None,
                  skipped_before: set[str] | frozenset = frozenset(),
                  status: Mapping[str, str] | None = None) -> dict:
    """Counts of a sweep from the store (:data:`SUMMARY_KEYS`: every status, ``skipped`` =
    stored before or by another process, ``missing``), the failed runs' ``(run_id,
    message)`` and the missing run ids. ``run_ids`` defaults to the sweep manifest's;
    ``status`` is ``store.stored_status(run_ids)`` when the caller has just read it."""
    ids = list(run_ids) if run_ids is not None else store.sweep_run_ids(sweep_id)
    if status is None:
        status = store.stored_status(ids)
    ran = {r for (r,) in store.query("SELECT run_id FROM runs WHERE sweep_id = ?", [sweep_id],
                                     rows=True)}
    counts = dict.fromkeys(SUMMARY_KEYS, 0)
    for rid in ids:
        st = status.get(rid, "missing")
        ours = st in ("missing", "failed") or (rid in ran and rid not in skipped_before)
        counts[st if ours else "skipped"] += 1
    failed = [r for r in ids if status.get(r) == "failed"]
    messages = []
    if failed:
        df = store.load_runs(run_ids=failed[:50])
        msg = dict(zip(df["run_id"].astype(str), df["message"], strict=True))
        messages = [(r, msg.get(r)) for r in failed]
    return {"counts": counts, "failed": messages,
            "missing": [r for r in ids if r not in status]}


def remove_leftovers(store: Store, prog: str) -> int:
    """What every command that ran runs does when it ends: remove the temporary entries and
    stale claims of killed writers (``Store.remove_leftovers``), saying how many; a store
    fault is a warning (the runs are stored), not an error."""
    try:
        removed = store.remove_leftovers()
    except OSError as exc:
        _say(f"{prog}: warning: could not remove temporary leftovers ({exc}); run "
             "`nhstab runs gc` later", err=True)
        return 0
    if removed:
        _say(f"removed {removed} temporary entr{'y' if removed == 1 else 'ies'} left by killed "
             "writers")
    return removed


def finish_sweep(store: Store, sweep_id: str, ids: list[str], meta: Mapping | None,
                 hydra_code: int, wait_timeout: float | None, *,
                 skipped_before=frozenset(), prog: str = "nhstab-run") -> int:
    """The end of every sweep: wait for runs other live processes hold, print the summary,
    rewrite the manifest with the counts, remove temporary leftovers, compact. Returns 1 when
    a run failed or is missing (or ``hydra_code`` is non-zero), else 0."""
    from .compose import plain_meta

    status = store.stored_status(ids)  # once: it reads the store
    missing = [r for r in ids if r not in status]
    if missing:
        wait_for_busy(store, missing, wait_timeout, prog)
    summary = sweep_summary(store, sweep_id, ids, set(skipped_before),
                            None if missing else status)  # else read again: runs may have come
    c = summary["counts"]
    _say(f"sweep {sweep_id}: " + ", ".join(f"{c[s]} {s}" for s in STATUSES
                                            if s != REJECTED or c[s])
         + f", {c['skipped']} skipped (already stored)"
         + (f", {c['missing']} missing (not stored: a job crashed or was killed)"
            if c["missing"] else "") + (";" + note if (note := _fidelity_note(store, ids)) else ""))
    for rid, msg in summary["failed"]:
        _say(f"  failed {rid}: {msg}")
    for rid in summary["missing"][:20]:
        _say(f"  missing {rid}")
    meta = dict(meta or {}, state="finished", counts=c, hydra_exit_code=hydra_code)
    path = store.write_sweep_manifest(sweep_id, list(ids), plain_meta(meta))
    _say(f"sweep manifest: {path}")
    remove_leftovers(store, prog)
    try:
        store.compact()
    except Exception as exc:  # noqa: BLE001 - compaction is an optimization, runs are stored
        _say(f"{prog}: warning: compaction failed ({type(exc).__name__}: {exc}); run "
             "`nhstab compact` later", err=True)
    return 1 if (c["failed"] or c["missing"] or hydra_code) else 0
