"""``hydra/sweeper=per_job``: one Hydra job per run, composed once.

Hydra's basic sweeper composes every job twice (``validate_batch_is_legal``, then the
launcher); ``nhstab-run -m`` has validated every job when it planned the sweep, so this
sweeper only expands the overrides (:class:`runner.expand.Expander`: the basic sweeper's
syntax and order) and hands them to the launcher. With Hydra's basic launcher each job's
config comes from :class:`runner.expand.JobConfigs` (one composition per combination of
config-group choices, not ~90 ms of composing per job).
"""

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional  # noqa: UP035 - OmegaConf structured configs

from hydra.core.config_store import ConfigStore
from hydra.core.plugins import Plugins
from hydra.errors import HydraException
from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf


@dataclass
class PerJobSweeperConf:
    _target_: str = "hydra_plugins.nhstab_batched_sweeper.per_job_sweeper.PerJobSweeper"
    #: jobs handed to the launcher at a time (null: all of them)
    max_batch_size: Optional[int] = None  # noqa: UP045
    params: Optional[Dict[str, str]] = None  # noqa: UP006, UP045


ConfigStore.instance().store(group="hydra/sweeper", name="per_job", node=PerJobSweeperConf,
                             provider="nhstab")


class PerJobSweeper(Sweeper):
    """See the module docstring."""

    def __init__(self, max_batch_size: int | None = None,
                 params: dict[str, str] | None = None) -> None:
        super().__init__()
        if max_batch_size is not None and int(max_batch_size) < 1:
            raise HydraException(
                f"hydra.sweeper.max_batch_size = {max_batch_size!r}: expected an integer >= 1 "
                "or null")
        self.max_batch_size = None if max_batch_size is None else int(max_batch_size)
        self.params = dict(params or {})
        self.hydra_context: HydraContext | None = None
        self.config: DictConfig | None = None
        self.launcher = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction,
              config: DictConfig) -> None:
        self.hydra_context, self.config = hydra_context, config
        self.launcher = Plugins.instance().instantiate_launcher(
            hydra_context=hydra_context, task_function=task_function, config=config)

    def sweep(self, arguments: list[str]) -> Any:
        from runner.expand import Expander, launch_jobs
        from runner.sweep import jobs_left

        expander = Expander(self.hydra_context.config_loader, None)
        jobs = expander.job_overrides(arguments, [f"{k}={v}" for k, v in self.params.items()])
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
