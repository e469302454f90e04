"""The config columns of a run record (docs/cli.md, "The runs columns"): derived from its
:class:`~runner.experiment.Experiment`, a section the runs of a batch share made once."""

from __future__ import annotations

import contextlib
import json
from typing import Any

import numpy as np

from nhstab.store import experiment_hashes
from nhstab.vocabulary import IC_NAMES

from ._memo import Memo
from .experiment import ConfigError, Experiment, Realized, normalize_experiment, realize
from .sections import INPUT_KEYS

__all__ = ["config_columns", "RecordColumns"]


def _column_value(value: Any) -> Any:
    return json.dumps(value) if isinstance(value, list | dict) else value


def config_columns(experiment: Any, ic: np.ndarray | None = None,
                   realized: Realized | None = None) -> dict:
    """The flattened config columns of a run record (docs/cli.md, "The runs columns"): the
    ``plant_<name>`` ones hold the true plant (``realized``, else :func:`realize`'s), the
    ``ic_<name>`` ones ``ic``. A channel's name is lower-cased: SQL names are case-insensitive,
    so the PPR's ``F_x`` and the free link's ``f_x`` are one column."""
    return RecordColumns().columns(normalize_experiment(experiment), ic, realized)


class RecordColumns:
    """:func:`config_columns` and the ``config`` JSON text of a batch's runs, those of a section
    object several runs share made once; ``memo``: a :func:`nhstab.store.run_ids` memo of the
    same experiments (each run's ``experiment_hash`` follows from it)."""

    def __init__(self, memo: dict | None = None) -> None:
        self.ids_memo = {} if memo is None else memo
        self._memo = Memo()

    def config_json(self, exp: Experiment) -> str:
        """``json.dumps(exp.config, sort_keys=True)``, each section object written once."""
        return "{" + ", ".join(f'"{key}": ' + self._memo.once(  # the keys are identifiers
            "json", (value,), lambda v=value: json.dumps(v, sort_keys=True))
            for key, value in sorted(exp.config.items())) + "}"

    def columns(self, exp: Experiment, ic: np.ndarray | None = None,
                realized: Realized | None = None) -> dict:
        """:func:`config_columns` of one run."""
        cols: dict[str, Any] = {"experiment_hash": experiment_hashes([exp.config],
                                                                     self.ids_memo)[0]}
        ps, cs = exp.plant, exp.controller
        cols.update(self._memo.once(("head", exp.fidelity), (ps, cs), lambda: _head_columns(exp)))
        real = realized
        if real is None:
            with contextlib.suppress(ConfigError):  # cannot be realized: the config's values
                real = realize(exp)
        plant_sec, belief_sec = (ps, ps) if real is None else (real.plant, real.belief)
        cols.update(self._memo.once("plant", (plant_sec, belief_sec), lambda: {
            f"{prefix}_{k}": _column_value(v) for prefix, section in (
                ("plant", plant_sec), ("belief", belief_sec))
            for k, v in section.items() if k != "_target_"}))
        unc = exp.uncertainty or {}
        cols.update(uncertainty_kind=unc.get("kind", "none"),
                    uncertainty_delta=unc.get("delta", 0.0), uncertainty_seed=unc.get("seed"),
                    uncertainty_perturb=_column_value(unc["perturb"]) if unc else None)
        if real is not None and real.input_gain is not None:
            cols.update({f"uncertainty_gain_{name.lower()}": g
                         for name, g in zip(exp.channels, real.input_gain, strict=True)})
        cols.update(ic_kind=exp.ic["kind"], ic_mapping=exp.ic["mapping"],
                    seed=exp.ic.get("seed"))
        if ic is not None:
            cols.update({f"ic_{name}": v
                         for name, v in zip(IC_NAMES, np.asarray(ic, float).tolist(), strict=True)})
        cols.update(self._memo.once(("tail", exp.fidelity), (
            exp.disturbance, exp.sim, exp.metrics, ps), lambda: _tail_columns(exp)))
        return cols


def _head_columns(exp: Experiment) -> dict:
    """The class names, the fidelity and the gains of a run's columns (:func:`config_columns`)."""
    cols: dict[str, Any] = {"plant": exp.plant_cls.name, "controller": exp.controller_cls.name,
                            "fidelity": exp.fidelity,
                            "adaptation": exp.controller.get("adaptation")}
    for k, v in exp.controller.items():
        if k == "switch" and isinstance(v, dict):
            cols["switch_kind"], cols["switch_width"] = v.get("kind"), v.get("width")
        elif k not in ("_target_", "adaptation"):
            cols[k] = _column_value(v)
    return cols


def _tail_columns(exp: Experiment) -> dict:
    """The disturbance, sim and metrics columns of a run (:func:`config_columns`)."""
    dist = exp.disturbance
    cols: dict[str, Any] = {"disturbance_terms": len(dist["terms"]),
                            "disturbance_bias": dist["bias"],
                            "disturbance_scale": float(dist.get("scale", 1.0))}
    cols.update({f"sim_{k}": _column_value(v) for k, v in exp.sim.items()})
    for key in INPUT_KEYS:  # one number per channel, so that a query selects by one
        cols.update({f"sim_{key}_{name.lower()}": v
                     for name, v in zip(exp.channels, exp.sim[key], strict=True)})
    cols.update({f"metrics_{k}": v for k, v in exp.metrics.items()})
    return cols
