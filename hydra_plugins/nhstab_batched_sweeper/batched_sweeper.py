"""``hydra/sweeper=batched``: Hydra sweeps at the speed of the batched simulator (issue 6).

Hydra's basic sweeper composes every job twice and launches one task per job (~0.25 s per
job). This sweeper takes the same sweep syntax, expands it once with
:class:`runner.expand.Expander` (each distinct combination of config-group choices composed
once, the swept scalar values set on plain copies), plans it with :mod:`runner.sweep` and
hands chunks of plain experiments to :func:`runner.execute.run_and_store`, which simulates
compatible runs as vectorized batches, one store segment per batch. Its own ``executor``
dispatches the chunks — ``local`` (this process, or ``workers`` local processes) or
``submitit`` (local or SLURM) — so ``hydra/launcher`` does not apply to it.
``hydra/sweeper=per_job`` (:class:`PerJobSweeper`) launches one Hydra job per run instead.
"""

import os
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional  # noqa: UP035 - OmegaConf structured configs

from hydra.core.config_store import ConfigStore
from hydra.core.plugins import Plugins
from hydra.errors import HydraException
from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, RunMode, TaskFunction
from omegaconf import DictConfig, OmegaConf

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
    #: most MiB one batch's trajectories may take (null: 512, at most 1/8 of the RAM); a
    #: larger batch is split, and the log says so
    memory_budget_mb: Optional[float] = None  # noqa: UP045
    #: local | submitit
    executor: str = "local"
    #: local worker processes (1 = run the batches in this process, using every core)
    workers: int = 1
    submitit: SubmititConf = field(default_factory=SubmititConf)
    params: Optional[Dict[str, str]] = None  # noqa: UP006, UP045


@dataclass
class PerJobSweeperConf:
    _target_: str = "hydra_plugins.nhstab_batched_sweeper.batched_sweeper.PerJobSweeper"
    #: jobs handed to the launcher at a time (null: all of them)
    max_batch_size: Optional[int] = None  # noqa: UP045
    params: Optional[Dict[str, str]] = None  # noqa: UP006, UP045


ConfigStore.instance().store(group="hydra/sweeper", name="batched", node=BatchedSweeperConf,
                             provider="nhstab")
ConfigStore.instance().store(group="hydra/sweeper", name="per_job", node=PerJobSweeperConf,
                             provider="nhstab")


class _NhstabSweeper(Sweeper):
    """What both sweepers share: ``max_batch_size`` checked (``nullable``: null means all
    jobs), ``params`` (``hydra.sweeper.params``) as override strings, Hydra's context and
    config kept by :meth:`setup`."""

    def __init__(self, max_batch_size: int | None, params: dict[str, str] | None,
                 nullable: bool) -> None:
        super().__init__()
        if not (max_batch_size is None and nullable) and int(max_batch_size) < 1:
            raise HydraException(f"hydra.sweeper.max_batch_size = {max_batch_size!r}: expected "
                                 "an integer >= 1" + (" or null" if nullable else ""))
        self.max_batch_size = None if max_batch_size is None else int(max_batch_size)
        self.params = [f"{k}={v}" for k, v in (params or {}).items()]
        self.hydra_context: HydraContext | None = None
        self.config: DictConfig | None = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction,
              config: DictConfig) -> None:
        self.hydra_context, self.config = hydra_context, config


class PerJobSweeper(_NhstabSweeper):
    """``hydra/sweeper=per_job``: one Hydra job per run, composed once.

    Hydra's basic sweeper composes every job twice (``validate_batch_is_legal``, then the
    launcher); ``nhstab-run -m`` has validated every job when it planned the sweep, so this
    sweeper only expands the overrides (:class:`runner.expand.Expander`: the basic sweeper's
    syntax and order) and hands them to the launcher. With Hydra's basic launcher each job's
    config comes from :class:`runner.expand.JobConfigs` (one composition per combination of
    config-group choices, not ~90 ms of composing per job).
    """

    def __init__(self, max_batch_size: int | None = None,
                 params: dict[str, str] | None = None) -> None:
        super().__init__(max_batch_size, params, nullable=True)
        self.launcher = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction,
              config: DictConfig) -> None:
        super().setup(hydra_context=hydra_context, task_function=task_function, config=config)
        self.launcher = Plugins.instance().instantiate_launcher(
            hydra_context=hydra_context, task_function=task_function, config=config)

    def sweep(self, arguments: list[str]) -> Any:
        from runner.expand import Expander, launch_jobs
        from runner.sweep import jobs_left

        expander = Expander(self.hydra_context.config_loader, None)
        jobs = expander.job_overrides(arguments, self.params)
        sweep_dir = Path(self.config.hydra.sweep.dir)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(self.config, sweep_dir / "multirun.yaml")  # as the basic sweeper does
        size = self.max_batch_size or max(1, len(jobs))
        returns = []
        launch = launch_jobs(self.launcher, self.hydra_context.config_loader, self.config)
        left = jobs_left(len(jobs))  # a resume: only those, each under its own job number
        for lo in range(0, len(left), size):
            numbers = left[lo:lo + size]
            results = launch([jobs[i] for i in numbers], numbers)
            for r in results:
                _ = r.return_value  # re-raises what a job raised (nhstab's never raise)
            returns.append(results)
        return returns


class BatchedSweeper(_NhstabSweeper):
    """``hydra/sweeper=batched``: see the module docstring."""

    def __init__(self, max_batch_size: int = 2000, executor: str = "local", workers: int = 1,
                 submitit: DictConfig | None = None, params: dict[str, str] | None = None,
                 memory_budget_mb: float | None = None) -> None:
        if executor not in EXECUTORS:
            raise HydraException(
                f"hydra.sweeper.executor = {executor!r}: expected one of {', '.join(EXECUTORS)}")
        super().__init__(max_batch_size, params, nullable=False)
        if int(workers) < 1:
            raise HydraException(f"hydra.sweeper.workers = {workers!r}: expected >= 1")
        from runner.execute import memory_budget
        from runner.schema import ConfigError

        try:
            memory_budget(memory_budget_mb)
        except ConfigError as exc:
            raise HydraException(str(exc)) from None
        self.memory_budget_mb = memory_budget_mb
        self.executor = executor
        self.workers = int(workers)
        self.submitit = submitit

    def sweep(self, arguments: list[str]) -> Any:
        """Hydra's entry (``nhstab-run -m`` calls :meth:`plan_and_run` itself unless
        ``hydra.mode`` is set): bad input is one line and exit code 2 before anything runs."""
        from runner.compose import COMPOSE_ERRORS, bad_input, describe_error

        try:
            return self.plan_and_run(arguments)
        except COMPOSE_ERRORS as exc:
            raise SystemExit(bad_input(describe_error(exc))) from None

    def plan_and_run(self, arguments: Sequence[str], *, expander=None,
                     sweep_id: str | None = None, dry_run: bool = False,
                     t0: float | None = None, command: str | None = None) -> list:
        """Expand (with ``expander`` if given), plan and run the sweep of ``arguments`` (the
        job overrides); ``sweep_id`` and ``dry_run`` as ``nhstab-run`` chose them (else from
        the jobs' ``sweep`` settings); ``command`` for the manifest. Raises what the expander
        and planner raise for bad input."""
        from runner.expand import Expander
        from runner.sweep import plan_sweep

        t0 = time.perf_counter() if t0 is None else t0
        if expander is None:  # Hydra's entry: an expander on Hydra's config loader
            loader = self.hydra_context.config_loader

            def compose(overrides: list[str]) -> DictConfig:
                return loader.load_configuration(config_name=self.config.hydra.job.config_name,
                                                 overrides=overrides, run_mode=RunMode.RUN)

            expander = Expander(loader, compose)
        jobs, first = expander.expand(arguments, self.params)
        sweep_cfg = jobs[0].meta.get("sweep") or {}
        plan = plan_sweep(jobs, sweep_id or sweep_cfg.get("id"),
                          dry_run=dry_run or bool(sweep_cfg.get("dry_run")), t0=t0)
        plan.announce()
        if plan.dry_run:
            return []
        plan.write_manifest({
            "command": command or " ".join(["nhstab-run", *sys.argv[1:]]),
            "overrides": list(arguments), "n_jobs": len(jobs), "sweeper": "batched",
            "executor": self.executor, "hydra_sweep_dir": str(first.hydra.sweep.dir),
        })
        todo = set(plan.todo)
        # compatible runs together, so that each chunk is few simulate calls
        pending = sorted((i for i, r in enumerate(plan.run_ids) if r in todo),
                         key=lambda i: _compat_key(jobs[i].experiment))
        if pending:
            self._dispatch(plan, [j.meta for j in jobs], pending,
                           any(j.meta["store"].get("rerun") for j in jobs))
        return []

    def _dispatch(self, plan, metas: list[dict], pending: list[int], rerun: bool) -> None:
        """Run the jobs ``pending`` in chunks of at most ``max_batch_size``, each with the
        experiment as the planner identified it (not normalized again)."""
        from tqdm import tqdm

        size = self.max_batch_size
        chunks = [pending[i:i + size] for i in range(0, len(pending), size)]
        bar = tqdm(total=len(pending), unit="run", desc="batched sweep", dynamic_ncols=True,
                   file=sys.stderr, disable=not sys.stderr.isatty())
        try:
            if self.executor == "local" and self.workers == 1:
                # one call, so that a batch's kernel runs while the one before is written
                # (runner.execute._run_groups), with the planner's ids and memo (not identified
                # again); workers and submitit jobs identify their chunk themselves
                run_chunk(str(plan.store.root), [plan.experiments[i] for i in pending],
                          [metas[i] for i in pending], plan.sweep_id, rerun, size,
                          self.memory_budget_mb, progress=bar.update,
                          identified=([plan.run_ids[i] for i in pending], plan.ids_memo))
            else:  # each chunk's run_chunk arguments
                work = [(str(plan.store.root), [plan.experiments[i] for i in ch],
                         [metas[i] for i in ch], plan.sweep_id, rerun, size,
                         self.memory_budget_mb) for ch in chunks]
                (self._submitit if self.executor == "submitit" else self._pool)(work, bar)
        finally:
            bar.close()

    def _pool(self, work: list[tuple], bar) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from runner.interrupts import interruptible

        threads = max(1, (os.cpu_count() or 1) // self.workers)
        with ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init, initargs=(threads,)) as pool:
            futs = {pool.submit(_worker_chunk, *args): len(args[1]) for args in work}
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

    def _submitit(self, work: list[tuple], bar) -> None:
        try:
            import submitit
            from submitit.helpers import as_completed
        except ImportError:
            raise HydraException("hydra.sweeper.executor=submitit needs submitit, which comes "
                                 "with the optional extra: pip install 'nhstab[cluster]'") from None

        conf = OmegaConf.to_container(self.submitit, resolve=True)  # the sweeper's node
        ex = submitit.AutoExecutor(folder=str(conf.pop("folder")), cluster=conf.pop("cluster"))
        ex.update_parameters(**{k: v for k, v in conf.items() if v not in (None, {})})
        with ex.batch():  # one array job (on SLURM: one sbatch), a task per chunk
            jobs = [ex.submit(run_chunk, *args) for args in work]
        sizes = {job.job_id: len(args[1]) for job, args in zip(jobs, work, strict=True)}
        if jobs:  # an array task's id is <array>_<task>
            print(f"batched sweep: {len(jobs)} chunk(s) submitted as one array job "
                  f"{str(jobs[0].job_id).split('_')[0]} (submitit, {ex.cluster})", flush=True)
        for job in as_completed(jobs, poll_frequency=2):  # as each task ends, in any order
            try:
                job.result()
            except Exception as exc:  # noqa: BLE001 - the summary reports its runs as missing
                print(f"batched sweep: submitit job {job.job_id} failed: {exc}", flush=True)
            bar.update(sizes[job.job_id])


def _compat_key(exp: dict) -> tuple:
    ctrl = exp.get("controller") or {}
    plant = exp.get("plant") or {}
    return (str(exp.get("fidelity")), str(plant.get("_target_")), str(ctrl.get("_target_")),
            repr(ctrl.get("frequencies")))


def _worker_init(threads: int) -> None:
    os.environ.setdefault("NUMBA_NUM_THREADS", str(threads))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # idle workers: see _worker_chunk


def _worker_chunk(*args) -> None:
    """:func:`run_chunk` in a local worker process. Ctrl-C interrupts the chunk it is running
    (not raised: the parent is interrupted itself) and is ignored while the worker waits for
    work, where it would print a traceback."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        run_chunk(*args)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_chunk(store_root: str, experiments: list[dict], metas: list[dict], sweep_id: str,
              rerun: bool, max_batch: int, memory_budget_mb: float | None = None, *,
              identified: tuple[list[str], dict] | None = None, progress=None) -> None:
    """Run one chunk of a batched sweep into the store (in this process, a local worker or a
    submitit job): the runner's own execution path, so ids, dedupe, claims and failure
    isolation are exactly the per-job path's (``identified``: the planner's ids of the
    chunk and their memo, in the planning process; ``progress(n)`` after each batch written;
    :func:`runner.execute.run_and_store`)."""
    from runner.execute import run_and_store
    from runner.stores import open_store

    settings = dict(metas[0]["store"], root=store_root) if metas else {"root": store_root}
    run_and_store(open_store(settings), experiments, metas, sweep_id=sweep_id, rerun=rerun,
                  max_batch=max_batch, memory_budget_mb=memory_budget_mb, identified=identified,
                  progress=progress)
