"""``nhstab tune``: gain tuning with Optuna at batch speed (docs/tuning.md).

A *study* searches a law's gains (``controller.*`` keys) for an experiment composed like any
``nhstab-run`` job, optionally over a set of ICs (``tune.over``, e.g. ``ic.seed: range(100)``
with ``ic=random_box``: the 100-IC box). It uses Optuna's ask/tell interface: every *ask-batch*
of ``tune.batch`` trials x ICs is one call of :func:`runner.execute.run_and_store`, which runs
the new runs in compatible batches of the compiled kernel and stores every run like any other
(identical trials are one run id, run once). The objectives are metrics aggregated over the
ICs (``max`` = worst case, ``mean``, ``median`` or a quantile ``q90``); constraints
(``settled``, ``METRIC <= VALUE``, ``METRIC >= VALUE``) are Optuna constraints
(``Trial.set_constraint``, the successor of ``constraints_func`` since Optuna 5.0), never a
penalty added to an objective. TPE for one objective, NSGA-II (one generation per batch) for
several; seeded.

The study lives with the store: ``<store>/tune/<study>/journal.log`` (Optuna's journal
storage; ``tune.storage`` may name an RDB URL instead, e.g. PostgreSQL on a cluster), and the
study table ``<store>/tune/<study>/trials/*.parquet`` (one file per batch: trial -> run ids,
params, objective and constraint values) that ``nhstab query`` reads beside ``runs``. A killed
``nhstab tune`` resumes where it stopped (the trials it had asked are evaluated again; their
stored runs are found, not re-run); several processes share one study. Outputs: the best gains
(one objective) or the Pareto set as ``gains/<name>.yaml`` files that ``nhstab-run --config-dir
OUT ... gains=<name>`` accepts as they are, and an HTML report (:mod:`reports.tune`).

The package, by concern: :mod:`._spec` (the settings, a trial's experiments, the objectives
and constraints), :mod:`._journal` (the journal and the study table), :mod:`._loop` (ask, run,
tell), :mod:`._outputs` (gains files, the shown runs, the report); the command line is here.
"""

from __future__ import annotations

import argparse
import sys

from ._journal import ORPHAN_AFTER_S, journal_backend, study_dir, trial_table
from ._loop import _best_text, run_study
from ._outputs import len_over, write_outputs
from ._spec import (
    AGGREGATES,
    SETTINGS,
    TuneError,
    TuneSpec,
    aggregate,
    compose_bases,
    evaluate,
    load_spec,
    preset_names,
    trial_experiments,
)

__all__ = ["TuneSpec", "TuneError", "load_spec", "run_study", "aggregate", "add_parser",
           "study_dir", "trial_table", "SETTINGS", "AGGREGATES", "compose_bases",
           "trial_experiments", "evaluate", "len_over", "preset_names", "journal_backend",
           "ORPHAN_AFTER_S"]


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------
def add_parser(sub, parents) -> None:
    """The ``tune`` subcommand of ``nhstab`` (runner/cli.py)."""
    p = sub.add_parser(
        "tune", parents=parents,
        help="tune a law's gains with Optuna (batched trials, stored runs, resumable study)",
        description="Tune a law's gains with Optuna: every ask-batch of trials is one batched "
                    "simulation; every run is stored; the study lives with the store and "
                    "resumes (docs/tuning.md). Presets: " + ", ".join(preset_names()) + ".")
    p.add_argument("preset", metavar="PRESET", help="a study in conf/tune/ (e.g. "
                   "asmc_fl_1_surface_fixed) or a YAML file of the same form")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                   help="tune.<setting>=VALUE changes the study (tune.trials=200, "
                        "tune.params.controller.k1=interval(0.1,20)); anything else is a Hydra "
                        "override of the experiment (sim.horizon=20)")
    p.add_argument("--out", metavar="DIR", help="where gains/<name>.yaml and report.html go "
                   "(default ./tune/<study>)")
    p.add_argument("--no-report", action="store_true", help="write the gains files only")
    p.set_defaults(func=cmd_tune)


def cmd_tune(args: argparse.Namespace) -> int:
    from ...interrupts import deferred_interrupts
    from .._common import command_errors

    try:
        import optuna  # noqa: F401
    except ModuleNotFoundError:
        print("nhstab: error: nhstab tune needs Optuna: pip install 'nhstab[tune]'",
              file=sys.stderr)
        return 1
    command = " ".join(["nhstab", *sys.argv[1:]]) if sys.argv[1:2] == ["tune"] else \
        "nhstab tune " + " ".join([args.preset, *args.overrides])
    with command_errors("tune", args.store, own=(TuneError,), resume=(
            "the study is kept (every finished batch is stored and told); run the same "
            "command again to resume it")):
        spec = load_spec(args.preset, args.overrides)
        with deferred_interrupts():
            res = run_study(args.store, spec)
            out = None if args.no_report else write_outputs(
                args.store, spec, res, args.out or f"./tune/{spec.name}", command)
    study = res["study"]
    b = res["batches"]
    if b:
        n_t = sum(x["trials"] for x in b)
        optuna_s = sum(x["ask_s"] + x["tell_s"] for x in b)
        ask_s, tell_s = sum(x["ask_s"] for x in b), sum(x["tell_s"] for x in b)
        js = res["journal"]
        print(f"tune: time: runs (simulate + store) {sum(x['seconds'] for x in b):.2f} s, "
              f"Optuna ask + tell {optuna_s:.2f} s ({1000 * optuna_s / n_t:.1f} ms per trial: "
              f"ask {1000 * ask_s / n_t:.1f}, tell {1000 * tell_s / n_t:.1f}; the journal "
              f"{1000 * (js.write_s + js.sync_s) / n_t:.1f} of it, {js.writes} writes and "
              f"{js.syncs} fsyncs in {js.write_s + js.sync_s:.2f} s), nhstab's own "
              f"{sum(x['own_s'] for x in b):.2f} s (experiments, evaluation, study table), "
              f"whole study loop {res['loop_s']:.2f} s for {n_t} trial(s)")
    print(f"tune: study {spec.name}: {len(study.trials)} trial(s) in the study, "
          f"{sum(b['runs'] for b in res['batches'])} run(s) this call "
          f"({sum(b['ran'] for b in res['batches'])} ran) in {res['seconds']:.1f} s; "
          f"{_best_text(study, spec)}; store {args.store}")
    if out is not None:
        if not out["best"]:
            print("tune: no trial met the constraints: no gains file written")
        for number, path in out["gains"]:
            print(f"gains:  {path} (trial {number})")
        print(f"report: {out['report']}")
    return 0
