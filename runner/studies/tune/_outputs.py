"""What a tuning study writes: the best gains (or the Pareto set) as ``gains/<name>.yaml``,
the runs the report shows, and the report (:mod:`runner.studies.tune`)."""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ._loop import _runs_of, best_trials, trial_table
from ._spec import Base, TuneSpec, _set, trial_experiments


def _yaml_value(v: Any) -> str:
    return json.dumps(v) if not isinstance(v, float) else repr(v)


def write_gains(out_dir: Path, spec: TuneSpec, base: Base, trial) -> Path:
    """``OUT/gains/<study>.yaml`` (a Pareto member's ``<study>_t<number>.yaml``): the trial's
    whole controller section, so that ``gains=<name>`` alone gives its law whatever the case's
    own gains file says; header comments say where it came from and how to run it."""
    from reports.page import write_page

    name = spec.name if len(spec.objectives) == 1 else f"{spec.name}_t{trial.number}"
    ctrl = trial_experiments([base], trial.params)[0][0]["controller"]
    overrides = " ".join(spec.experiment)
    over = " ".join(f"'{k}={v}'" for k, v in spec.over_text)
    vals = ", ".join(f"{o} {v:.6g}" for o, v in zip(spec.objectives, trial.values, strict=True))
    lines = [
        "# @package controller",
        f"# Tuned by `nhstab tune` (study {spec.name}, trial {trial.number}): {vals}",
        f"# ({spec.aggregate} over {len_over(spec)} run(s); constraints: "
        f"{', '.join(c.text for c in spec.constraints) or 'none'}).",
        f"# Run it: nhstab-run {'-m ' if spec.over else ''}--config-dir {out_dir} {overrides} "
        f"gains={name}{(' ' + over) if over else ''}",
    ]
    for k, v in ctrl.items():
        if isinstance(v, dict):
            lines += [f"{k}:", *(f"  {kk}: {_yaml_value(vv)}" for kk, vv in v.items())]
        elif k != "_target_":
            lines.append(f"{k}: {_yaml_value(v)}")
    return write_page(out_dir / "gains" / f"{name}.yaml", "\n".join(lines) + "\n")


def len_over(spec: TuneSpec) -> int:
    """The number of runs per trial (the product of the ``over`` value counts)."""
    return math.prod(len(v) for _, v in spec.over)


def importances(study, spec: TuneSpec) -> dict[str, dict[str, float]]:
    """Optuna's parameter importances per objective (its default evaluator), on the completed
    trials; an objective it cannot rate (too few trials, one parameter value) is left out."""
    import optuna

    if len(spec.params) < 2:
        return {}
    out = {}
    done = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    with warnings.catch_warnings():  # only here, not for the rest of the process
        # PED-ANOVA says it rates importance for low values: what minimized objectives are
        warnings.filterwarnings("ignore", message="PedAnovaImportanceEvaluator computes",
                                category=UserWarning)
        for i, o in enumerate(spec.objectives):
            if sum(math.isfinite(t.values[i]) for t in done) < 2:
                continue
            try:
                imp = optuna.importance.get_param_importances(
                    study, target=lambda t, i=i: t.values[i] if math.isfinite(t.values[i])
                    else math.nan)
            except (ValueError, RuntimeError, ZeroDivisionError):
                continue
            out[o] = {k: float(v) for k, v in imp.items() if math.isfinite(v)}
    return out


def shown_runs(store, spec: TuneSpec, table, bases: Sequence[Base], best: list, sweep_id: str
               ) -> list[tuple[str, str]]:
    """(label, run id) of the runs the report draws: up to four best trials, each at the IC
    where its first objective is worst, beside the experiment's own gains there; runs stored
    without trajectories (``sim.store_trajectory=false``) are run again with them."""
    from ...execute import run_and_store

    if not best:
        return []
    exps, metas, labels = [], [], []
    for t in best[:4]:
        rows = table[table["trial"] == t.number]
        runs = _runs_of(store, rows["run_id"].tolist()).reindex(rows["run_id"])
        first = runs[spec.objectives[0]].to_numpy(dtype=float)
        worst = int(np.argmax(np.where(np.isfinite(first), first, np.inf)))
        ic = f" (IC {worst})" if len(bases) > 1 else ""
        for params, label in ((t.params, f"trial {t.number}"), ({}, "experiment's own gains")):
            e, m = trial_experiments([bases[worst]], params)
            exps.append(_set(e[0], {"sim.store_trajectory": True}))
            metas += m
            labels.append(label + ic)
    out = run_and_store(store, exps, metas, sweep_id=sweep_id + "-shown")
    shown: dict[str, str] = {}  # a trial with the experiment's own gains: its run once
    for label, rid in zip(labels, out.run_ids, strict=True):
        shown.setdefault(rid, label)
    return [(label, rid) for rid, label in shown.items()]


def write_outputs(spec: TuneSpec, res: dict, out_dir: str | Path, command: str,
                  report: bool = True) -> dict:
    """Gains files of the best trial or the Pareto set, and (``report``) the HTML report."""
    import reports.tune

    out = Path(out_dir)
    store, study, bases = res["store"], res["study"], res["bases"]
    best = best_trials(study, spec)
    gains = [(t.number, write_gains(out, spec, bases[0], t)) for t in best]
    if not report:
        return {"best": best, "gains": gains, "report": None}
    table = trial_table(store.root, spec.name)
    shown = shown_runs(store, spec, table, bases, best, res["sweep_id"])
    html = reports.tune.build_tune_report(
        store, table, objectives=list(spec.objectives), params=[p.column for p in spec.params],
        best=[t.number for t in best], gains={n: str(p) for n, p in gains},
        importances=importances(study, spec), shown=shown, title=f"Tuning study {spec.name}",
        command=command, settings=_settings_rows(spec), out_path=out / "report.html")
    return {"best": best, "gains": gains, "report": html}


def _settings_rows(spec: TuneSpec) -> list[tuple[str, str]]:
    sampler = spec.sampler_name()
    return [
        ("experiment", " ".join(spec.experiment) or "(nhstab-run's defaults)"),
        ("runs per trial", f"{len_over(spec)}" + (
            f" ({', '.join(f'{k}={v}' for k, v in spec.over_text)})" if spec.over else "")),
        ("search space", "; ".join(
            f"{p.key}: " + (f"{'log ' if p.log else ''}interval({p.low:g}, {p.high:g})"
                            if p.kind == "interval" else f"{p.kind}{list(p.values)}")
            for p in spec.params)),
        ("objectives", ", ".join(f"minimize {spec.aggregate} {o}" for o in spec.objectives)),
        ("constraints", ", ".join(c.text for c in spec.constraints) or "none"),
        ("sampler", f"{sampler} (seed {spec.seed}"
         + (f", population {max(spec.batch, 2)}" if sampler == "nsgaii" else "") + ")"),
        ("budget", f"{spec.trials} trials in ask-batches of {spec.batch}"),
    ]


