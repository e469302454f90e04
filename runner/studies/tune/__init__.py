"""``nhstab tune``: gain tuning with Optuna at batch speed (docs/tuning.md: what a study is,
where it lives, how it resumes). Every ask-batch of ``tune.batch`` trials x ICs is one call of
:func:`runner.execute.run_and_store`; constraints are Optuna's (``Trial.set_constraint``),
never a penalty on an objective.

The package, by concern: :mod:`._spec` (the settings, a trial's experiments, the objectives
and constraints), :mod:`._loop` (the journal and the study table; ask, run, tell),
:mod:`._outputs` (gains files, the shown runs, the report); the command line is here.
"""

from __future__ import annotations

import argparse
import sys

from ._loop import ORPHAN_AFTER_S, best_text, journal_backend, run_study, trial_table
from ._outputs import len_over, write_outputs
from ._spec import (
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
           "trial_table", "compose_bases", "trial_experiments", "evaluate", "len_over",
           "preset_names", "journal_backend", "ORPHAN_AFTER_S"]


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
    from .._common import command_errors, command_line

    try:  # imported, not only found: a broken install says the same
        import optuna  # noqa: F401
    except ModuleNotFoundError:
        print("nhstab: error: nhstab tune needs Optuna: pip install 'nhstab[tune]'",
              file=sys.stderr)
        return 1
    command = command_line("tune", sys.argv if sys.argv[1:2] == ["tune"] else
                           ["nhstab", "tune", args.preset, *args.overrides])
    with command_errors("tune", args.store, own=(TuneError,), resume=(
            "the study is kept (every finished batch is stored and told); run the same "
            "command again to resume it")):
        spec = load_spec(args.preset, args.overrides)
        with deferred_interrupts():
            res = run_study(args.store, spec)
            out = write_outputs(spec, res, args.out or f"./tune/{spec.name}", command,
                                report=not args.no_report)
    tot = {k: sum(b[k] for b in res["batches"])
           for k in ("trials", "runs", "ran", "seconds", "ask_s", "tell_s", "own_s")}
    if n_t := tot["trials"]:
        optuna_s = tot["ask_s"] + tot["tell_s"]
        js = res["journal"]
        print(f"tune: time: runs (simulate + store) {tot['seconds']:.2f} s, "
              f"Optuna ask + tell {optuna_s:.2f} s ({1000 * optuna_s / n_t:.1f} ms per trial: "
              f"ask {1000 * tot['ask_s'] / n_t:.1f}, tell {1000 * tot['tell_s'] / n_t:.1f}; "
              f"the journal {1000 * (js.write_s + js.sync_s) / n_t:.1f} of it, {js.writes} "
              f"writes and {js.syncs} fsyncs in {js.write_s + js.sync_s:.2f} s), nhstab's own "
              f"{tot['own_s']:.2f} s (experiments, evaluation, study table), "
              f"whole study loop {res['loop_s']:.2f} s for {n_t} trial(s)")
    print(f"tune: study {spec.name}: {len(res['study'].trials)} trial(s) in the study, "
          f"{tot['runs']} run(s) this call ({tot['ran']} ran) in {res['seconds']:.1f} s; "
          f"{best_text(res['study'], spec)}; store {args.store}")
    if not out["best"]:
        print("tune: no trial met the constraints: no gains file written")
    for number, path in out["gains"]:
        print(f"gains:  {path} (trial {number})")
    if out["report"] is not None:
        print(f"report: {out['report']}")
    return 0
