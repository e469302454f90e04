"""``hydra/sweeper=batched``: Hydra sweeps at the speed of the batched simulator (issue 6).

Hydra's basic sweeper composes every job twice (once to validate the batch, once in the
launcher) and then launches one task per job: ~0.25 s of overhead per job before anything is
simulated. This sweeper accepts the same sweep syntax (``a=1,2,3``, ``range(...)``,
``choice(...)``, globs over config groups, ``hydra.sweeper.params``) and

1. expands it once (Hydra's own override parser, so the syntax and the order of jobs are the
   basic sweeper's);
2. composes each distinct combination of *config-group* choices (and the sweep's single-valued
   overrides) once, with Hydra's config loader: full validation, specializing configs and
   interpolations resolved;
3. applies the remaining swept *scalar* overrides (``controller.k1=0.5,1,2``,
   ``ic.seed=range(10000)``) to plain copies of that composed config — falling back to a
   per-job OmegaConf update only when another value interpolates a swept key;
4. hands the plain experiments to :func:`runner.execute.run_and_store`, which computes each
   run's id exactly as the per-job path does, skips runs already stored, claims the rest and
   simulates compatible runs as vectorized batches, one store segment per batch.

Batches are dispatched by this sweeper's own ``executor`` setting — ``local`` (this process,
or ``workers`` local processes) or ``submitit`` (``submitit.cluster: local`` or ``slurm``) —
so ``hydra/launcher`` does not apply to it.
"""

import copy
import itertools
import logging
import os
import re
import signal
import sys
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional  # noqa: UP035 - OmegaConf structured configs

from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from hydra.errors import HydraException
from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, RunMode, TaskFunction
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)

EXECUTORS = ("local", "submitit")


@dataclass
class SubmititConf:
    """Where and how submitit runs the batches (``cluster``: local, slurm, or null = auto)."""

    cluster: Optional[str] = "local"  # noqa: UP045
    folder: str = "${hydra.sweep.dir}/.submitit"
    timeout_min: int = 60
    cpus_per_task: Optional[int] = None  # noqa: UP045
    mem_gb: Optional[float] = None  # noqa: UP045
    slurm_partition: Optional[str] = None  # noqa: UP045
    slurm_additional_parameters: Dict[str, Any] = field(default_factory=dict)  # noqa: UP006
    #: shell lines each SLURM job runs before its task (activate an environment, export
    #: NHSTAB_HOST per job; docs/cluster.md): submitit's ``setup``
    slurm_setup: Optional[List[str]] = None  # noqa: UP006, UP045


@dataclass
class BatchedSweeperConf:
    _target_: str = "hydra_plugins.nhstab_batched_sweeper.batched_sweeper.BatchedSweeper"
    #: most runs in one simulate call and one store segment
    max_batch_size: int = 2000
    #: local | submitit
    executor: str = "local"
    #: local worker processes (1 = run the batches in this process, using every core)
    workers: int = 1
    submitit: SubmititConf = field(default_factory=SubmititConf)
    params: Optional[Dict[str, str]] = None  # noqa: UP006, UP045


ConfigStore.instance().store(group="hydra/sweeper", name="batched", node=BatchedSweeperConf,
                             provider="nhstab")

_INTERP = re.compile(r"\$\{([^${}]+)\}")


def _groups(loader, parent: str = "") -> set[str]:
    out: set[str] = set()
    for g in loader.list_groups(parent):
        full = f"{parent}/{g}" if parent else g
        out.add(full)
        out |= _groups(loader, full)
    return out


def _interpolated_keys(node: Any, acc: set[str]) -> set[str]:
    if isinstance(node, dict):
        for v in node.values():
            _interpolated_keys(v, acc)
    elif isinstance(node, list):
        for v in node:
            _interpolated_keys(v, acc)
    elif isinstance(node, str):
        acc.update(m.strip() for m in _INTERP.findall(node))
    return acc


def _set_path(container: dict, key: str, value: Any) -> None:
    """Set a dotted key in a plain dict, copying each dict on the path first (the rest stays
    shared between the jobs of one composition: nothing downstream mutates an experiment).
    Missing levels are created; the experiment's own validation rejects them, naming them."""
    node = container
    parts = key.split(".")
    for p in parts[:-1]:
        nxt = node.get(p)
        nxt = dict(nxt) if isinstance(nxt, dict) else {}
        node[p] = nxt
        node = nxt
    node[parts[-1]] = value


def _depends(key: str, referenced: set[str]) -> bool:
    return any(r == key or r.startswith(key + ".") or key.startswith(r + ".")
               for r in referenced)


@dataclass
class _Axis:
    key: str
    compose: bool          # applied at composition (group choice or single-valued override)
    strings: list[str]     # override strings key=value
    values: list[Any]      # typed values (for scalar axes)
    add: bool = False      # +key / ++key: the key may be new


class BatchedSweeper(Sweeper):
    """See the module docstring."""

    def __init__(self, max_batch_size: int = 2000, executor: str = "local", workers: int = 1,
                 submitit: Any = None, params: dict[str, str] | None = None) -> None:
        super().__init__()
        if executor not in EXECUTORS:
            raise HydraException(
                f"hydra.sweeper.executor = {executor!r}: expected one of {', '.join(EXECUTORS)}")
        if int(max_batch_size) < 1:
            raise HydraException(
                f"hydra.sweeper.max_batch_size = {max_batch_size!r}: expected an integer >= 1")
        if int(workers) < 1:
            raise HydraException(f"hydra.sweeper.workers = {workers!r}: expected >= 1")
        self.max_batch_size = int(max_batch_size)
        self.executor = executor
        self.workers = int(workers)
        self.submitit = submitit
        self.params = dict(params or {})
        self.hydra_context: HydraContext | None = None
        self.config: DictConfig | None = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction,
              config: DictConfig) -> None:
        self.hydra_context = hydra_context
        self.config = config

    # ---------------------------------------------------------------------------------------
    def _axes(self, arguments: Sequence[str]) -> list[_Axis]:
        loader = self.hydra_context.config_loader
        parser = OverridesParser.create(config_loader=loader)
        params = [f"{k}={v}" for k, v in self.params.items()]
        parsed: OrderedDict[str, Override] = OrderedDict()
        for ov in parser.parse_overrides(params + list(arguments)):
            parsed[ov.get_key_element()] = ov  # a later key replaces an earlier one
        groups = _groups(loader)
        axes = []
        for key, ov in parsed.items():
            is_group = ov.key_or_group in groups or ov.is_hydra_override()
            if ov.is_sweep_override():
                if not ov.is_discrete_sweep():
                    raise HydraException(
                        f"{key}: the batched sweeper enumerates choice, range and glob sweeps"
                        f" only, not {ov.value_type.name}")
                if ov.is_delete():
                    raise HydraException(f"{key}: a deletion cannot be swept")
                strings = [f"{key}={v}" for v in ov.sweep_string_iterator()]
                values = [Override._convert_value(v) for v in ov.sweep_iterator()]
                axes.append(_Axis(ov.key_or_group, is_group, strings, values,
                                  ov.is_add() or ov.is_force_add()))
            else:
                axes.append(_Axis(key, True, [f"{key}={ov.get_value_element_as_str()}"], [None]))
        return axes

    def _compose(self, overrides: list[str]) -> DictConfig:
        loader = self.hydra_context.config_loader
        return loader.load_configuration(
            config_name=self.config.hydra.job.config_name, overrides=overrides,
            run_mode=RunMode.RUN)

    @staticmethod
    def _check_values(cfg: DictConfig, axes: list[_Axis]) -> None:
        """Every distinct value of every swept scalar key, set on the composed (typed,
        struct) config: unknown keys and wrong types stop the sweep before any job runs, with
        Hydra's own message naming the key and value, as the per-job path does."""
        from omegaconf.errors import OmegaConfBaseException

        probe = copy.deepcopy(cfg)
        for ax in axes:
            for value, text in zip(ax.values, ax.strings, strict=True):
                try:
                    OmegaConf.update(probe, ax.key, value, merge=True, force_add=ax.add)
                except OmegaConfBaseException as exc:
                    raise HydraException(f"{text}: {exc}") from None

    def _expand(self, arguments: Sequence[str]) -> "tuple[list[dict], list[dict], DictConfig]":
        """Every job as (plain experiment, metadata), in the basic sweeper's order."""
        from runner.compose import experiment_from_container

        axes = self._axes(arguments)
        comp_axes = [i for i, a in enumerate(axes) if a.compose]
        scal_axes = [i for i, a in enumerate(axes) if not a.compose]
        composed: dict[tuple, tuple] = {}
        experiments, metas = [], []
        first_cfg = None
        for combo in itertools.product(*(range(len(a.strings)) for a in axes)):
            ckey = tuple(combo[i] for i in comp_axes)
            if ckey not in composed:
                cfg = self._compose([axes[i].strings[combo[i]] for i in comp_axes])
                keys = [k for k in cfg if k != "hydra"]
                raw = OmegaConf.to_container(OmegaConf.masked_copy(cfg, keys), resolve=False)
                referenced = _interpolated_keys(raw, set())
                self._check_values(cfg, [axes[i] for i in scal_axes])
                slow = any(_depends(axes[i].key, referenced) for i in scal_axes)
                plain = None if slow else OmegaConf.to_container(
                    OmegaConf.masked_copy(cfg, keys), resolve=True, throw_on_missing=True)
                choices = OmegaConf.to_container(cfg.hydra.runtime.choices, resolve=False)
                composed[ckey] = (cfg, plain, choices)
                first_cfg = first_cfg or cfg
            cfg, plain, choices = composed[ckey]
            if plain is not None:
                container = dict(plain)  # copy on write: only the dicts on a swept path
                for i in scal_axes:
                    _set_path(container, axes[i].key, copy.deepcopy(axes[i].values[combo[i]]))
            else:  # a swept key is interpolated elsewhere: let OmegaConf resolve per job
                job = copy.deepcopy(cfg)
                for i in scal_axes:
                    OmegaConf.update(job, axes[i].key, axes[i].values[combo[i]], merge=False,
                                     force_add=True)
                keys = [k for k in job if k != "hydra"]
                container = OmegaConf.to_container(OmegaConf.masked_copy(job, keys),
                                                   resolve=True, throw_on_missing=True)
            job_overrides = [axes[i].strings[combo[i]] for i in range(len(axes))]
            exp, meta = experiment_from_container(container, choices, job_overrides)
            experiments.append(exp)
            metas.append(meta)
        if first_cfg is None:  # no overrides at all: one job, the primary config
            first_cfg = self._compose([])
            exp, meta = experiment_from_container(
                OmegaConf.to_container(OmegaConf.masked_copy(
                    first_cfg, [k for k in first_cfg if k != "hydra"]), resolve=True),
                OmegaConf.to_container(first_cfg.hydra.runtime.choices), [])
            experiments, metas = [exp], [meta]
        return experiments, metas, first_cfg

    # ---------------------------------------------------------------------------------------
    def sweep(self, arguments: list[str]) -> Any:
        """Expand, identify, dedupe and run the sweep (see the module docstring).

        Bad input (an unknown key, a wrong type, a bad group option) is reported as one
        paragraph naming the key and value and ends the command with exit code 2 before
        anything is run or written, exactly as on the per-job path.
        """
        from runner.app import _bad_input
        from runner.compose import COMPOSE_ERRORS, describe_error

        try:
            return self._sweep(arguments)
        except COMPOSE_ERRORS as exc:
            raise SystemExit(_bad_input(describe_error(exc))) from None

    def _sweep(self, arguments: list[str]) -> Any:
        from nhstab.store import FINAL_STATUSES, Store
        from runner.execute import check_store_root
        from runner.experiment import ConfigError, experiment_id

        t0 = time.perf_counter()
        experiments, metas, first = self._expand(arguments)
        roots = {os.path.abspath(str(m["store"]["root"])) for m in metas}
        if len(roots) > 1:
            raise HydraException("store.root differs between the jobs of one sweep ("
                                 + ", ".join(sorted(roots)) + "); a sweep writes one store")
        check_store_root(metas[0]["store"]["root"])
        store = Store.from_settings(metas[0]["store"])
        sweep_cfg = metas[0].get("sweep") or {}
        sweep_id = sweep_cfg.get("id") or time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        rerun = bool(metas[0]["store"].get("rerun"))
        ids = []
        for i, (exp, meta) in enumerate(zip(experiments, metas, strict=True)):
            try:  # a structural error (unknown key, wrong type) refuses the sweep, as per job
                ids.append(experiment_id(exp))
            except ConfigError as exc:
                raise HydraException(
                    f"{exc} [job {i}: {' '.join(meta['overrides']) or 'no overrides'}]"
                ) from None
        distinct = list(dict.fromkeys(ids))
        before = store.stored_status(distinct)
        stored = [r for r in distinct if before.get(r) in FINAL_STATUSES and not rerun]
        todo = len(distinct) - len(stored)
        print(f"batched sweep {sweep_id}: {len(experiments)} job(s), {len(distinct)} distinct "
              f"run(s); {len(stored)} already stored (skipped), {todo} to run "
              f"(expanded and identified in {time.perf_counter() - t0:.2f} s)", flush=True)
        if sweep_cfg.get("dry_run"):
            print(f"dry run: nothing was run ({len(distinct)} runs in the sweep, {len(stored)} "
                  f"stored, {todo} would run)", flush=True)
            return []
        meta = {
            "command": " ".join(["nhstab-run", *sys.argv[1:]]),
            "overrides": list(arguments), "n_jobs": len(experiments), "sweeper": "batched",
            "executor": self.executor, "hydra_sweep_dir": str(first.hydra.sweep.dir),
            "state": "running",
        }
        store.write_sweep_manifest(sweep_id, distinct, meta)
        skip = set(stored)
        pending = [i for i, r in enumerate(ids) if r not in skip]
        # keep compatible runs together so each chunk is few simulate calls
        pending.sort(key=lambda i: _compat_key(experiments[i]))
        chunks = [pending[i:i + self.max_batch_size]
                  for i in range(0, len(pending), self.max_batch_size)]
        work = [([experiments[i] for i in ch], [metas[i] for i in ch]) for ch in chunks]
        if work:
            self._dispatch(store, work, sweep_id, rerun, first)
        return []

    def _dispatch(self, store, work, sweep_id: str, rerun: bool, first: DictConfig) -> None:
        total = sum(len(w[0]) for w in work)
        bar = _bar(total)
        try:
            if self.executor == "submitit":
                self._submitit(store, work, sweep_id, rerun, first, bar)
            elif self.workers > 1:
                self._pool(store, work, sweep_id, rerun, bar)
            else:
                for exps, metas in work:
                    run_chunk(str(store.root), exps, metas, sweep_id, rerun,
                              self.max_batch_size)
                    bar.update(len(exps))
        finally:
            bar.close()

    def _pool(self, store, work, sweep_id, rerun, bar) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from runner.execute import interruptible

        threads = max(1, (os.cpu_count() or 1) // self.workers)
        with ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init, initargs=(threads,)) as pool:
            futs = {pool.submit(_worker_chunk, str(store.root), exps, metas, sweep_id, rerun,
                                self.max_batch_size): len(exps) for exps, metas in work}
            try:
                with interruptible():  # this process only waits
                    for fut in as_completed(futs):
                        fut.result()
                        bar.update(futs[fut])
            except KeyboardInterrupt:
                # Ctrl-C reached the workers too (one process group): the chunks they were
                # running stop inside run_and_store, claims released; the queued ones never
                # start, and the pool is joined before the entry point reports what is stored
                pool.shutdown(wait=True, cancel_futures=True)
                raise

    def _submitit(self, store, work, sweep_id, rerun, first, bar) -> None:
        import submitit

        sub = self.submitit if self.submitit is not None else SubmititConf()
        if isinstance(sub, DictConfig):
            conf = OmegaConf.to_container(sub, resolve=True)
        elif isinstance(sub, SubmititConf):
            conf = dict(sub.__dict__)
        else:
            conf = dict(sub)
        folder = str(conf.pop("folder"))
        if "${" in folder:
            folder = os.path.join(str(self.config.hydra.sweep.dir), ".submitit")
        ex = submitit.AutoExecutor(folder=folder, cluster=conf.pop("cluster"))
        extra = conf.pop("slurm_additional_parameters") or {}
        params = {k: v for k, v in conf.items() if v is not None}
        if extra:
            params["slurm_additional_parameters"] = extra
        ex.update_parameters(**params)
        jobs = [ex.submit(run_chunk, str(store.root), exps, metas, sweep_id, rerun,
                          self.max_batch_size) for exps, metas in work]
        for job, (exps, _) in zip(jobs, work, strict=True):
            try:
                job.result()
            except Exception as exc:  # noqa: BLE001 - the summary reports its runs as missing
                print(f"batched sweep: submitit job {job.job_id} failed: {exc}", flush=True)
            bar.update(len(exps))


def _compat_key(exp: dict) -> tuple:
    ctrl = exp.get("controller") or {}
    plant = exp.get("plant") or {}
    return (str(exp.get("fidelity")), str(plant.get("_target_")), str(ctrl.get("_target_")),
            repr(ctrl.get("frequencies")))


def _worker_init(threads: int) -> None:
    os.environ.setdefault("NUMBA_NUM_THREADS", str(threads))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # idle workers: see _worker_chunk


def _worker_chunk(*args) -> dict:
    """:func:`run_chunk` in a local worker process. Ctrl-C interrupts the chunk it is running
    (returned as ``interrupted``, not raised: the parent is interrupted itself) and is
    ignored while the worker waits for work, where it would print a traceback."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return run_chunk(*args)
    except KeyboardInterrupt:
        return {"interrupted": True}
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_chunk(store_root: str, experiments: list[dict], metas: list[dict], sweep_id: str,
              rerun: bool, max_batch: int) -> dict:
    """Run one chunk of a batched sweep into the store (in this process, a local worker or a
    submitit job): the runner's own execution path, so ids, dedupe, claims and failure
    isolation are exactly the per-job path's."""
    from nhstab.store import Store
    from runner.execute import run_and_store

    settings = dict(metas[0]["store"], root=store_root) if metas else {"root": store_root}
    out = run_and_store(Store.from_settings(settings), experiments, metas, sweep_id=sweep_id,
                        rerun=rerun, max_batch=max_batch)
    return {"ran": len(out.ran), "stored": len(out.stored), "busy": len(out.busy)}


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _bar(total: int):
    if not sys.stderr.isatty():
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="run", desc="batched sweep", dynamic_ncols=True,
                file=sys.stderr)
