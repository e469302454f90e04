"""Hydra's side of the runner: composing configs and turning Hydra's errors into one line.

:func:`experiment_from_config` is where a composed ``DictConfig`` stops: it becomes a plain
experiment dict plus plain metadata (docs/architecture.md); :mod:`runner.experiment` and
nhstab see plain dicts only.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
from collections.abc import Iterator, Sequence
from typing import Any

from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from nhstab.store import EXPERIMENT_KEYS, OPTIONAL_KEYS, SettingError

from .messages import error_line
from .schema import ConfigError, register

__all__ = [
    "CONFIG_MODULE", "CONFIG_NAME", "experiment_from_config", "experiment_from_container",
    "plain_config", "hydra_context", "compose_job",
    "describe_error", "bad_input", "COMPOSE_ERRORS", "RUNNER_OVERRIDES",
    "quote_value", "PLUGIN_CONFIGS", "plugin_config_packages",
]

#: the package holding the config groups (``runner/conf``), found by Hydra as pkg://runner.conf
CONFIG_MODULE = "runner.conf"
CONFIG_NAME = "config"
#: overrides the entry point adds to every job of a sweep (not shown as the user's overrides)
RUNNER_OVERRIDES = ("sweep.id=", "sweep.dry_run=", "hydra.sweep.dir=")
#: the entry-point group naming an installed plug-in's package of config groups (found by
#: hydra_plugins/nhstab_plugin_configs, docs/plugins.md)
PLUGIN_CONFIGS = "nhstab.configs"
#: what composition raises for bad input
COMPOSE_ERRORS = (HydraException, OmegaConfBaseException, ConfigError, SettingError)


def experiment_from_config(cfg: DictConfig) -> tuple[dict, dict]:
    """A composed config -> (plain experiment dict, plain metadata dict): the experiment holds
    :data:`nhstab.store.EXPERIMENT_KEYS` (and the optional ones), as composed; the metadata
    ``case``, ``store``, ``sweep``, ``report``, ``disturbance`` (the preset's name) and
    ``overrides`` (the job's). An unresolvable interpolation or a missing value raises
    OmegaConf's error."""
    container = plain_config(cfg)
    if "hydra" in cfg:
        hydra_node = OmegaConf.to_container(cfg.hydra, resolve=False)
    else:  # the task function's config: Hydra keeps its node aside
        hydra_node = (OmegaConf.to_container(HydraConfig.get(), resolve=False)
                      if HydraConfig.initialized() else {})
    choices = (hydra_node.get("runtime") or {}).get("choices") or {}
    overrides = (hydra_node.get("overrides") or {}).get("task") or []
    return experiment_from_container(container, choices, overrides)


def experiment_from_container(container: dict, choices: dict, overrides: Sequence[str]
                              ) -> tuple[dict, dict]:
    """:func:`experiment_from_config` on a resolved plain container (no ``hydra`` key), the
    Hydra runtime ``choices`` and the job's override strings: the path of the batched sweeper,
    which applies a sweep's scalar overrides to plain dicts instead of re-composing."""
    experiment = {k: container[k] for k in EXPERIMENT_KEYS + OPTIONAL_KEYS if k in container}
    meta = {key: container.get(key) for key in ("case", "store", "sweep", "report")}
    meta["disturbance"] = choices.get("disturbance")  # the preset's name
    meta["overrides"] = [o for o in overrides if not str(o).startswith(RUNNER_OVERRIDES)]
    return experiment, meta


def plain_config(cfg: DictConfig, resolve: bool = True) -> dict:
    """A composed config without its ``hydra`` node as plain data (resolved: a missing value
    raises)."""
    keys = [k for k in cfg if k != "hydra"]
    return OmegaConf.to_container(OmegaConf.masked_copy(cfg, keys), resolve=resolve,
                                  throw_on_missing=resolve)


@contextlib.contextmanager
def hydra_context() -> Iterator[None]:
    """Hydra initialized on ``runner.conf`` (the compose API); restores the previous state."""
    register()
    GlobalHydra.instance().clear()  # e.g. inside a test that initialized Hydra itself
    with initialize_config_module(config_module=CONFIG_MODULE, version_base="1.3"):
        yield


def compose_job(overrides: Sequence[str], config_name: str = CONFIG_NAME) -> DictConfig:
    """Compose one job's config (with the ``hydra`` node) inside :func:`hydra_context`."""
    return compose(config_name=config_name, overrides=list(overrides), return_hydra_config=True)


_NOISE = (
    "Config search path", "provider=", "reference_type", "object_type",
    "Set the environment variable HYDRA_FULL_ERROR", "full_key:",
)


def _lines(text: str) -> list[str]:
    out: list[str] = []
    items: list[str] | None = None  # the indented lines under a line ending in ':'
    for raw in text.splitlines():
        line = raw.strip()
        if line.startswith("Config search path"):
            break
        if not line or line.startswith(_NOISE):
            continue
        if line.startswith("In '") and "': " in line:  # "In 'config': Could not find ..."
            line = line.split("': ", 1)[1]
        if items is not None and raw.startswith(("\t", "    ")):
            items.append(line)
            continue
        if items is not None:
            out[-1] += " " + ", ".join(items)
        out.append(line)
        items = [] if line.endswith(":") else None
    if items:
        out[-1] += " " + ", ".join(items)
    return out


def describe_error(exc: BaseException) -> str:
    """One paragraph from a composition or validation error and its causes (no traceback)."""
    seen: list[str] = []
    for e in _chain(exc):
        for line in _lines(str(e)):
            line = line.rstrip(".")
            if line and "$VALUE" not in line and not any(line in s for s in seen):
                seen.append(line)
    full_key = next((str(k) for e in _chain(exc) if (k := getattr(e, "full_key", None))), None)
    text = ". ".join(seen) + "."
    if full_key and full_key not in text:
        text += f" (key: {full_key})"
    return text


def plugin_config_packages() -> dict[str, str]:
    """Entry-point name -> package of config groups, of every installed plug-in that declares
    one (:data:`PLUGIN_CONFIGS`)."""
    from importlib import metadata

    return {ep.name: ep.value for ep in metadata.entry_points(group=PLUGIN_CONFIGS)}


_MISSING_OPTION = re.compile(r"Could not (?:find|load) '(?:hydra/)?(\w+)/(\w+)'")
#: a missing launcher -> the extra that installs it
_EXTRAS = {"ray": ("ray", "hydra-ray-launcher"),
           "submitit_slurm": ("cluster", "hydra-submitit-launcher, submitit"),
           "submitit_local": ("cluster", "hydra-submitit-launcher, submitit"),
           "joblib": ("cluster", "hydra-joblib-launcher")}


def _hinted(msg: str) -> str:
    """``msg`` with what makes a missing config option visible: the extra that installs a
    launcher, or the entry point of an installed plug-in law or plant whose config is not found."""
    m = _MISSING_OPTION.search(msg)
    if m is None:
        return msg
    group, name = m.groups()
    if group == "launcher" and name in _EXTRAS:
        extra, dists = _EXTRAS[name]
        return (f"{msg} The {name} launcher comes with the optional extra: pip install "
                f"'nhstab[{extra}]' ({dists}).")
    if group in ("controller", "plant"):
        from nhstab.registry import plugins

        p = plugins(group).get(name)
        if p is not None:  # the plug-in, not the other options, is news
            msg = msg.split(" Available options", 1)[0]
            return (f"{msg} The {p.label} is installed, but no {group}/{name}.yaml is on the "
                    f"search path: list its configs under {PLUGIN_CONFIGS} (docs/plugins.md), "
                    f"or pass --config-dir DIR (DIR/{group}/{name}.yaml).")
    return msg


def bad_input(msg: str, prog: str = "nhstab-run") -> int:
    """Print bad input as one line ``prog: error: msg`` on stderr; return its exit code, 2."""
    print(error_line(prog, _hinted(msg)), file=sys.stderr, flush=True)
    return 2


def _chain(exc: BaseException) -> Iterator[BaseException]:
    """``exc`` and the exceptions it was raised from (``raise ... from None`` ends it)."""
    e: BaseException | None = exc
    while e is not None:
        yield e
        e = e.__cause__ if e.__cause__ is not None else (
            None if e.__suppress_context__ else e.__context__)


_SAFE = re.compile(r"^[A-Za-z0-9_./:+-]*$")


def quote_value(value: str) -> str:
    """A string as a Hydra override value (quoted unless it is plainly safe)."""
    if _SAFE.match(value):
        return value
    return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"


def config_dir_override(config_dir: str | None) -> list[str]:
    """``--config-dir DIR`` as the search-path override the compose API understands."""
    if not config_dir:
        return []
    return [f"hydra.searchpath=[{quote_value('file://' + os.path.abspath(config_dir))}]"]


def plain_meta(value: Any) -> Any:
    """A metadata value as JSON-ready data (for sweep manifests)."""
    if isinstance(value, dict):
        return {str(k): plain_meta(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain_meta(v) for v in value]
    if isinstance(value, float) and value != value:
        return None
    return value


def parse_setting(text: str) -> tuple[str, Any]:
    """One ``KEY=VALUE`` in Hydra's override grammar -> ``(key, value)`` as plain data.

    A sweep value becomes a plain dict (``nhstab tune``'s search ranges, runner/studies/tune/):
    ``interval(a, b)`` -> ``{"kind": "interval", "low": a, "high": b, "log": bool}``
    (``tag(log, interval(a, b))`` sets ``log``), ``range(a, b[, step])`` -> ``{"kind":
    "range", "values": [...]}`` (Hydra's range: ``b`` excluded), ``choice(...)`` or
    ``a,b,c`` -> ``{"kind": "choice", "values": [...]}``; any other value stays as parsed.
    Raises Hydra's HydraException (one of :data:`COMPOSE_ERRORS`) if ``text`` is not one."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import ChoiceSweep, IntervalSweep, RangeSweep

    ov = OverridesParser.create().parse_override(text)
    value = ov.value()
    if isinstance(value, IntervalSweep):
        value = {"kind": "interval", "low": value.start, "high": value.end,
                 "log": "log" in value.tags}
    elif isinstance(value, RangeSweep):
        value = {"kind": "range", "values": list(ov.sweep_iterator()),
                 "log": "log" in value.tags}
    elif isinstance(value, ChoiceSweep):
        value = {"kind": "choice", "values": list(value.list), "log": "log" in value.tags}
    return ov.key_or_group, value


def compose_container(overrides: Sequence[str]) -> tuple[dict, dict]:
    """Compose one job (inside :func:`hydra_context`) -> (resolved plain container without
    ``hydra``, Hydra's runtime choices): what :func:`experiment_from_container` takes after a
    caller set further keys on plain dicts (``nhstab tune``'s trials, runner/studies/tune/)."""
    cfg = compose_job(overrides)
    return plain_config(cfg), OmegaConf.to_container(cfg.hydra.runtime.choices, resolve=False)
