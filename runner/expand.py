"""Expanding a ``-m`` sweep into jobs (docs/architecture.md, "Sweeps"): the one place that
reads a sweep's overrides (:class:`Expander`), and each job's config as Hydra's basic launcher
composes it on the per-job path (:class:`JobConfigs`)."""

from __future__ import annotations

import copy
import itertools
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf, open_dict
from omegaconf.errors import OmegaConfBaseException

from ._hydra import apply_value_overrides, convert_value, overrides_dirname
from .compose import experiment_from_container, plain_config
from .sweep import Job

__all__ = ["Expander", "JobConfigs", "launch_jobs", "group_names", "set_path", "depends",
           "is_value_override"]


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


def _set_task(job: DictConfig, parsed: Sequence[Override]) -> None:
    """``hydra.overrides.task`` and ``hydra.job.override_dirname`` of a job with the overrides
    ``parsed``, as Hydra sets them."""
    task = [o for o in parsed if not o.is_hydra_override()]
    with open_dict(job.hydra):
        job.hydra.overrides.task = [o.input_line for o in task]
        job.hydra.job.override_dirname = overrides_dirname(task, job)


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
    return (not ov.is_hydra_override() and ov.package is None
            and (isinstance(ov.value(), dict) or ov.key_or_group not in groups))


@dataclass
class _Axis:
    key: str
    compose: bool          # applied at composition (group choice or single-valued override)
    strings: list[str]     # override strings key=value
    values: list[Any]      # typed values (for scalar axes)
    add: bool = False      # +key / ++key: the key may be new
    value: bool = False    # a value override (is_value_override), not a group choice
    hydra: bool = False    # a hydra.* override: Hydra's, not the job's (not in its meta)


class Expander:
    """Expand a sweep's overrides into plain jobs: parsed with Hydra's own parser (the basic
    sweeper's syntax and job order), each distinct combination of config-group choices composed
    once, the swept scalar values set on plain copies, each distinct value checked once on the
    typed config. ``loader``: Hydra's config loader; ``compose(overrides)`` composes one config
    with its ``hydra`` node (None when only :meth:`job_overrides` is needed). A composition is
    kept by its overrides, so :meth:`first_config` and :meth:`expand` of one sweep compose its
    first combination once."""

    def __init__(self, loader, compose: Callable[[list[str]], DictConfig] | None):
        self.loader, self.compose = loader, compose
        self.parser = OverridesParser.create(config_loader=loader)
        self._composed: dict[tuple[str, ...], DictConfig] = {}

    def _compose(self, overrides: list[str]) -> DictConfig:
        key = tuple(overrides)
        if key not in self._composed:
            self._composed[key] = self.compose(overrides)
        return self._composed[key]

    def axes(self, arguments: Sequence[str], params: Sequence[str] = ()) -> list[_Axis]:
        """One axis per key: ``params`` (``hydra.sweeper.params``) first, then ``arguments``,
        a later key replacing an earlier one (the basic sweeper's ``split_arguments``)."""
        parsed = {ov.get_key_element(): ov  # a key set again keeps its first place
                  for ov in self.parser.parse_overrides([*params, *arguments])}
        groups = group_names(self.loader, {ov.key_or_group for ov in parsed.values()})
        axes = []
        for key, ov in parsed.items():
            value = is_value_override(ov, groups)  # a sweep's value is a sweep, never a dict
            if not ov.is_sweep_override():
                axes.append(_Axis(key, True, [f"{key}={ov.get_value_element_as_str()}"], [None],
                                  value=value, hydra=ov.is_hydra_override()))
                continue
            if ov.is_hydra_override():  # Hydra's own message (ConfigLoaderImpl)
                raise HydraException("Sweeping over Hydra's configuration is not "
                                     f"supported : '{ov.input_line}'")
            if not ov.is_discrete_sweep():
                raise HydraException(f"{key}: a sweep enumerates choice, range and glob sweeps "
                                     f"only, not {ov.value_type.name}")
            if ov.is_delete():
                raise HydraException(f"{key}: a deletion cannot be swept")
            strings = [f"{key}={v}" for v in ov.sweep_string_iterator()]
            if not strings:
                raise HydraException(f"{ov.input_line}: the sweep selects no value")
            axes.append(_Axis(ov.key_or_group, ov.key_or_group in groups, strings,
                              [convert_value(v) for v in ov.sweep_iterator()],
                              ov.is_add() or ov.is_force_add(), value))
        return axes

    def job_overrides(self, arguments: Sequence[str], params: Sequence[str] = ()
                      ) -> list[list[str]]:
        """Every job's overrides, in the basic sweeper's order, without composing."""
        return [list(c) for c in itertools.product(*(a.strings
                                                     for a in self.axes(arguments, params)))]

    def _sweep(self, arguments: Sequence[str], params: Sequence[str]
               ) -> tuple[list[_Axis], list[int], list[int], DictConfig]:
        """The axes, the indices of those applied at composition and of the others (set on
        plain copies), and the first combination's config; the primary config's own
        ``hydra.sweeper.params`` are read from it when ``params`` is empty."""
        axes = self.axes(arguments, params)
        # a swept value key that is, contains or lies inside another value override's key
        # (a.b={x:1},{x:2} a.b.y=3): Hydra applies value overrides in command-line order, so
        # such a sweep's jobs are each composed by Hydra in full
        keys = {a.key for a in axes if a.value}
        whole = any(depends(a.key, keys - {a.key}) for a in axes if a.value and not a.compose)
        comp = [i for i, a in enumerate(axes) if a.compose or whole]
        scal = [i for i, a in enumerate(axes) if not (a.compose or whole)]
        cfg = self._compose([axes[i].strings[0] for i in comp])
        swept = cfg.hydra.sweeper.get("params") or {}
        if swept and not params:  # the config's own sweep: expand again with it
            return self._sweep(arguments, [f"{k}={v}" for k, v in swept.items()])
        return axes, comp, scal, cfg

    def first_config(self, arguments: Sequence[str]) -> DictConfig:
        """The sweep's first job's config as Hydra composes it, composing only what
        :meth:`expand` composes for it (kept for it); the first swept values are applied to a
        copy with Hydra's own function."""
        axes, _, scal, cfg = self._sweep(arguments, ())
        scalar = [axes[i].strings[0] for i in scal]
        if not scalar:
            return cfg
        job = copy.deepcopy(cfg)
        apply_value_overrides(job, self.parser.parse_overrides(scalar))
        _set_task(job, self.parser.parse_overrides([a.strings[0] for a in axes]))
        return job

    @staticmethod
    def _check_values(cfg: DictConfig, axes: list[_Axis]) -> None:
        """Every distinct value of every swept scalar key, set on the composed (typed,
        struct) config: unknown keys and wrong types stop the sweep before any job runs, with
        OmegaConf's own message naming the key and value."""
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
        axes, comp, scal, first = self._sweep(arguments, params)
        composed: dict[tuple, tuple] = {}
        jobs: list[Job] = []
        for combo in itertools.product(*(range(len(a.strings)) for a in axes)):
            ckey = tuple(combo[i] for i in comp)
            if ckey not in composed:
                cfg = self._compose([axes[i].strings[combo[i]] for i in comp])
                referenced = _interpolated_keys(plain_config(cfg, resolve=False), set())
                self._check_values(cfg, [axes[i] for i in scal])
                # a dict value is merged into the composed node (Hydra's merge=True)
                slow = any(depends(axes[i].key, referenced)
                           or any(isinstance(v, dict) for v in axes[i].values) for i in scal)
                choices = OmegaConf.to_container(cfg.hydra.runtime.choices, resolve=False)
                composed[ckey] = (cfg, None if slow else plain_config(cfg), choices)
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
                container = plain_config(job)
            overrides = [a.strings[c] for a, c in zip(axes, combo, strict=True)]
            # the job's own overrides (Hydra's hydra.overrides.task): not the hydra.* ones
            task = [o for o, a in zip(overrides, axes, strict=True) if not a.hydra]
            exp, meta = experiment_from_container(container, choices, task)
            jobs.append(Job(exp, meta, overrides))
        return jobs, first


class JobConfigs:
    """Each job's config exactly as Hydra's basic launcher composes it
    (``loader.load_sweep_config(master, overrides)``, ``master`` the sweep's primary config),
    in Hydra's two steps (``ConfigLoaderImpl``): the defaults list, which only config-group and
    ``hydra.*`` overrides change, once per distinct tuple of them; then on a copy for each job
    the value overrides in order, by Hydra's own function (interpolations resolve against the
    job's values). A value override the copy refuses is composed again by Hydra itself, which
    then says what is wrong (or composes a group only its search path knows right)."""

    def __init__(self, loader, master: DictConfig):
        self.loader, self.master = loader, master
        self.parser = OverridesParser.create(config_loader=loader)
        self.groups: set[str] = set()  # of the keys parsed so far (group_names)
        self.bases: dict[tuple[str, ...], DictConfig] = {}
        self._parsed: dict[str, Override] = {}

    def _parse(self, overrides: Sequence[str]) -> list[Override]:
        new = [o for o in dict.fromkeys(overrides) if o not in self._parsed]
        if new:
            parsed = self.parser.parse_overrides(new)
            self._parsed.update(zip(new, parsed, strict=True))
            self.groups |= group_names(self.loader, {o.key_or_group for o in parsed})
        return [self._parsed[o] for o in overrides]

    def __call__(self, overrides: Sequence[str]) -> DictConfig:
        parsed = self._parse(overrides)
        values = [o for o in parsed if is_value_override(o, self.groups)]
        key = tuple(o.input_line for o in parsed if not is_value_override(o, self.groups))
        base = self.bases.get(key)
        if base is None:
            base = self.bases[key] = self.loader.load_sweep_config(self.master, list(key))
        cfg = copy.deepcopy(base)
        if values:
            try:
                apply_value_overrides(cfg, values)
            except (HydraException, OmegaConfBaseException):
                return self.loader.load_sweep_config(self.master, list(overrides))
            _set_task(cfg, parsed)
        # the sweep's resolved values (${now:...}) for every job, as load_sweep_config copies
        OmegaConf.copy_cache(from_config=self.master, to_config=cfg)
        return cfg


def launch_jobs(launcher, loader, master: DictConfig
                ) -> Callable[[Sequence[Sequence[str]], Sequence[int]], list]:
    """``launch(job_overrides, job_numbers)`` on ``launcher``: Hydra's basic launcher's in
    this process (one launch), each job composed by :class:`JobConfigs` (once per combination
    of groups); any other launcher's own ``launch`` (it may compose its jobs elsewhere), once
    per run of consecutive job numbers (its ``initial_job_idx`` numbers the rest)."""
    from ._hydra import is_basic_launcher, launch_local

    if not is_basic_launcher(launcher):
        def launch(jobs: Sequence[Sequence[str]], numbers: Sequence[int]) -> list:
            out = []  # one launch per run of consecutive numbers (numbers[i] - i is constant)
            for _, run in itertools.groupby(range(len(numbers)), lambda i: numbers[i] - i):
                idx = list(run)
                out += launcher.launch(jobs[idx[0]:idx[-1] + 1], initial_job_idx=numbers[idx[0]])
            return out

        return launch
    configs = JobConfigs(loader, master)
    return lambda jobs, numbers: launch_local(launcher, jobs, list(numbers), configs)
