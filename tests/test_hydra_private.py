"""runner/_hydra.py holds every use of Hydra's private API: each is checked against the
installed Hydra, and a Hydra release the module was not reviewed for fails here, loudly."""

from __future__ import annotations

import inspect

import hydra
from hydra.experimental.callback import Callback

from runner import _hydra


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(p) for p in text.split(".")[:3] if p.isdigit())


def test_installed_hydra_is_one_the_private_module_was_reviewed_for():
    lo, hi = _hydra.TESTED
    assert lo <= _version(hydra.__version__) <= hi, (
        f"hydra-core {hydra.__version__} is outside {lo}..{hi}, the releases runner/_hydra.py "
        "was reviewed against: compare its functions with this Hydra's private API "
        "(hydra._internal.utils._run_hydra, get_args_parser, Override._convert_value, the "
        "launcher logger names), then widen runner._hydra.TESTED and pyproject.toml's range")


def test_the_private_names_exist_with_the_signatures_used():
    from hydra._internal.hydra import Hydra
    from hydra._internal.utils import (
        _run_hydra,
        create_automatic_config_search_path,
        detect_calling_file_or_module_from_task_function,
        detect_task_name,
    )
    from hydra.core.override_parser.types import Override

    def params(fn):
        return list(inspect.signature(fn).parameters)

    assert params(create_automatic_config_search_path)[:3] == [
        "calling_file", "calling_module", "config_path"]
    assert params(detect_calling_file_or_module_from_task_function) == ["task_function"]
    assert params(detect_task_name) == ["calling_file", "calling_module"]
    assert {"task_name", "config_search_path"} <= set(params(Hydra.create_main_hydra2))
    assert {"config_name", "task_function", "overrides"} <= set(params(Hydra.run))
    # run_once mirrors these steps of _run_hydra (and _run_app: hydra.run for RUN mode)
    src = inspect.getsource(_run_hydra)
    for step in ("detect_calling_file_or_module_from_task_function(", "detect_task_name(",
                 "create_automatic_config_search_path(", "create_main_hydra2(",
                 'provider="command-line"', "hydra.get_mode(", "_run_app("):
        assert step in src, f"hydra._internal.utils._run_hydra no longer does {step}"
    from hydra._internal.utils import _run_app

    assert "hydra.run(" in inspect.getsource(_run_app)
    assert params(Override._convert_value) == ["value"]
    args = _hydra.args_parser().parse_args(["-m", "--config-dir", "d", "--config-name", "c",
                                            "a=1"])
    assert (args.multirun, args.config_dir, args.config_name, args.overrides) == (
        True, "d", "c", ["a=1"])
    for flag in ("help", "hydra_help", "info", "cfg", "shell_completion",
                 "experimental_rerun", "config_path"):  # what runner.app reads
        assert hasattr(args, flag), flag

def test_quoted_values_are_unquoted_and_logger_names_are_hydras():
    import importlib

    from hydra.core.override_parser.overrides_parser import OverridesParser

    (ov,) = OverridesParser.create().parse_overrides(["a='x,y',3"])
    assert [_hydra.convert_value(v) for v in ov.sweep_iterator()] == ["x,y", 3]
    importlib.import_module(_hydra.LAUNCHER_LOGGERS[0])  # the basic launcher's module


def test_launch_local_mirrors_the_basic_launcher_and_its_composition_steps():
    """launch_local is BasicLauncher.launch with the job's config from JobConfigs, which
    applies value overrides with Hydra's own step of the composition: both are checked
    against the installed Hydra's source and signatures."""
    from hydra._internal.config_loader_impl import ConfigLoaderImpl, get_overrides_dirname
    from hydra._internal.core_plugins.basic_launcher import BasicLauncher

    src = inspect.getsource(BasicLauncher.launch)
    for step in ("setup_globals()", "configure_log(self.config.hydra.hydra_logging",
                 "load_sweep_config(", "sweep_config.hydra.job.id = idx",
                 "sweep_config.hydra.job.num = idx", 'job_dir_key="hydra.sweep.dir"',
                 'job_subdir_key="hydra.sweep.subdir"', 'log.info(f"\\t#{idx} : {lst}")'):
        assert step in src, f"BasicLauncher.launch no longer does {step}"
    impl = inspect.getsource(ConfigLoaderImpl._load_configuration_impl)
    for step in ("_apply_overrides_to_config(config_overrides, cfg)",
                 "cfg.hydra.overrides.task.append(override.input_line)",
                 "cfg.hydra.job.override_dirname = get_overrides_dirname("):
        assert step in impl, f"Hydra's composition no longer does {step}"
    assert list(inspect.signature(ConfigLoaderImpl._apply_overrides_to_config).parameters) \
        == ["overrides", "cfg"]
    assert list(inspect.signature(get_overrides_dirname).parameters) == [
        "overrides", "exclude_keys", "item_sep", "kv_sep"]
    assert _hydra.is_basic_launcher(BasicLauncher())
    assert not _hydra.is_basic_launcher(type("Sub", (BasicLauncher,), {})())


def test_callbacks_are_those_hydras_multirun_makes_and_calls():
    """runner.app calls the batched sweeper itself (one composition of the first job) and its
    hydra.callbacks as Hydra.multirun does: the same class, made from the config, called
    with the same keywords around the sweep."""
    from hydra._internal.hydra import Hydra
    from omegaconf import OmegaConf

    src = inspect.getsource(Hydra.multirun)
    for step in ("Callbacks(cfg)", "on_multirun_start(config=cfg, config_name=config_name)",
                 "instantiate_sweeper(", "on_multirun_end(config=cfg, config_name=config_name)"):
        assert step in src, f"Hydra.multirun no longer does {step}"
    assert issubclass(_Seen, Callback)
    _Seen.seen.clear()
    cfg = OmegaConf.create({"hydra": {"callbacks": {"s": {"_target_": f"{__name__}._Seen"}}}})
    cb = _hydra.callbacks(cfg)
    cb.on_multirun_start(config=cfg, config_name="config")
    cb.on_multirun_end(config=cfg, config_name="config")
    assert _Seen.seen == [("start", "config"), ("end", "config")]


class _Seen(Callback):
    """A hydra.callbacks entry recording the calls."""

    seen: list = []

    def on_multirun_start(self, config, **kwargs):
        self.seen.append(("start", kwargs["config_name"]))

    def on_multirun_end(self, config, **kwargs):
        self.seen.append(("end", kwargs["config_name"]))
