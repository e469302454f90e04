"""``nhstab reproduce``: the thesis's seven simulations at every fidelity, claims vs measurements.

Runs every thesis case (technical notes §4; the ``case`` config group) at each fidelity from
both IC mappings (notes §1; :func:`plan`), asmcbf_fl_1 also with ``adaptation=oracle`` (thesis
fig. 5.13), and the added law ``sigma_process`` from each case's IC without disturbance (a
stabilizer, not a disturbance-rejection design: docs/laws/sigma_process.md), through the runner
and the store; then writes ``reproduction.csv``, ``reproduction.md`` and ``report.html`` into
``--out`` (the verdicts: :mod:`reports.reproduction`). With ``thesis`` among the fidelities it
also judges the thesis's robustness words by a robustness study (:func:`_robustness`). Which
overrides make a row ``no claim`` and what ``--step-check`` adds: docs/reports.md, "No claim",
and docs/cli.md.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from nhstab.vocabulary import FIDELITIES

from ._common import (
    StudyResult,
    comma_list,
    command_errors,
    command_line,
    record_sweep,
    study_sweep_id,
)
from .cases import ADDED_FIDELITIES, ADDED_LAW, CASES, ORACLE_CASE

__all__ = ["add_parser", "plan", "reproduce", "ReproduceResult", "CASES", "FIDELITIES"]

#: beside the report in ``--out``: its sections as last drawn, reused while unchanged
FIGURE_CACHE = ".figures"
#: the top-level config keys a case preset sets: overriding one leaves the thesis's simulation
CASE_KEYS = ("ic", "plant", "controller", "gains", "disturbance")
#: keys reproduce sets itself (``--fidelity``, ``--store``; both IC mappings are run)
OWN_KEYS = ("case", "store", "hydra", "fidelity", "ic.mapping")


def plan(fidelities=FIDELITIES, horizon: float = 20.0, extra=()) -> list[list[str]]:
    """The Hydra overrides of every reproduction job.

    Per case: the thesis law at ``thesis`` and ``chained`` from the positional IC and from the
    chart IC (``ic.mapping=chart``), at ``physical`` (chart; its only meaning), the oracle
    estimator beside each for :data:`ORACLE_CASE`, and the added law at
    :data:`ADDED_FIDELITIES` from the fidelity's default mapping. :func:`reproduce` drops the
    chart jobs of a case whose two mappings give the same chained state.
    """
    base = [f"sim.horizon={horizon}", *extra]
    jobs = []
    for case in CASES:
        variants = [[]] + ([["controller.adaptation=oracle"]] if case == ORACLE_CASE else [])
        # physical: from the chart IC only, its only meaning
        jobs += [[f"case={case}", f"fidelity={fid}",
                  *(["ic.mapping=chart"] if chart and fid != "physical" else []), *v, *base]
                 for v in variants for chart in (False, True) for fid in fidelities
                 if chart or fid != "physical"]
        jobs += [[f"case={case}", f"controller={ADDED_LAW}", "disturbance=none",
                  f"fidelity={fid}", *base] for fid in ADDED_FIDELITIES if fid in fidelities]
    return jobs


def _override_key(ov: str) -> str:
    return ov.split("=", 1)[0].lstrip("+~")


def _changing(overrides: Sequence[str], keys: Sequence[str]) -> str:
    """``the override(s) A, B change(s)`` for the overrides of ``keys`` (or of their top-level
    key), "" if none is."""
    changed = [ov for ov in overrides if _override_key(ov) in keys
               or _override_key(ov).split(".")[0] in keys]
    many = len(changed) > 1
    return (f"the override{'s' if many else ''} {', '.join(changed)} change{'' if many else 's'}"
            if changed else "")


def _no_claim_reason(exp: dict, meta: dict, extra: Sequence[str]) -> str:
    """Why a job's row must not carry the thesis's claim ("" if it may)."""
    from ..execute import metadata_columns

    if changed := _changing(extra, CASE_KEYS):
        return f"{changed} what the case preset sets"
    claimed = metadata_columns(meta)["claimed_settling_s"]
    horizon = float(exp["sim"]["horizon"])
    if claimed is not None and horizon < float(claimed):
        return f"horizon {horizon:g} s is shorter than the claimed {float(claimed):g} s"
    return ""


#: the overrides of :func:`plan` that are set on a copy of a composed config instead of
#: composing again: ``fidelity`` (its group's options set only the top-level ``fidelity``
#: value), the IC mapping and the adaptation; tests/test_reproduce.py checks that every job
#: comes out as its own composition would
PLAIN_KEYS = ("fidelity", "ic.mapping", "controller.adaptation")


def _compose_jobs(jobs: list[list[str]]) -> list[tuple[dict, dict]]:
    """Every job's (experiment, metadata), as :func:`runner.compose.experiment_from_config`
    of its own composition would give, composing once per distinct combination of the other
    overrides (14 compositions for the 54 jobs of a full reproduction instead of 54; one costs
    ~0.1-0.2 s of Hydra): the :data:`PLAIN_KEYS` values are set on a copy of the composed,
    typed config (so OmegaConf checks them as Hydra would) before it is resolved."""
    import copy

    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from ..compose import compose_job, experiment_from_container

    composed: dict[tuple[str, ...], tuple] = {}
    out = []
    for ov in jobs:
        # Hydra applies value overrides after merging every config group, in command-line
        # order, so deferring the PLAIN_KEYS ones keeps Hydra's result
        is_plain = [_override_key(o) in PLAIN_KEYS and not o.startswith(("+", "~")) for o in ov]
        key = tuple(o for o, p in zip(ov, is_plain, strict=True) if not p)
        plain = [o.split("=", 1) for o, p in zip(ov, is_plain, strict=True) if p]
        if key not in composed:
            cfg = compose_job(list(key))
            body = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])
            OmegaConf.set_struct(body, True)  # as composed: no new keys without "+"
            composed[key] = (body, OmegaConf.to_container(cfg.hydra.runtime.choices, resolve=False))
        body, choices = composed[key]
        if plain:
            body = copy.deepcopy(body)
            for k, v in plain:
                try:
                    OmegaConf.update(body, k, v, merge=True)
                except OmegaConfBaseException as exc:  # as Hydra says it, naming the override
                    raise HydraException(f"Could not override '{k}' ({k}={v}): {exc}") from None
        container = OmegaConf.to_container(body, resolve=True, throw_on_missing=True)
        out.append(experiment_from_container(container, choices, ov))
    return out


def _merge_same_ic(prepared: list, metas: list[dict]) -> tuple[list[int], set[int]]:
    """Drop the chart jobs at ``thesis``/``chained`` whose chained state equals the positional
    one (same case, law and adaptation) and mark those positional jobs as standing for both.

    Returns the kept indices and the set of kept indices that stand for both mappings."""
    from ..execute import metadata_columns

    roles = [(metadata_columns(meta)["case"], str(e["controller"].get("_target_", "")),
              str(e["controller"].get("adaptation", "")), e["fidelity"], e["ic"]["mapping"])
             for e, meta in zip((p.experiment for p in prepared), metas, strict=True)]
    at = {r: i for i, r in enumerate(roles)}
    drop, both = set(), set()
    for i, (case, law, adapt, fid, mapping) in enumerate(roles):
        chart = mapping == "chart" and fid != "physical"
        j = at.get((case, law, adapt, fid, "positional")) if chart else None
        if j is None:
            continue
        a, b = (np.asarray(prepared[k].x0, dtype=float) for k in (i, j))
        # equal up to rounding of the chart's arithmetic (notes §2/§3)
        if a.shape == b.shape and np.all(np.abs(a - b) <= 1e-12 * max(1.0, np.max(np.abs(b)))):
            drop.add(i)
            both.add(j)
    return [i for i in range(len(roles)) if i not in drop], both


@dataclass
class ReproduceResult(StudyResult):
    """A finished reproduction (:class:`runner.studies._common.StudyResult`,
    ``kind="reproduce"``): ``table`` is the verdict table, ``summary`` its lines, ``paths``
    ``csv``, ``md`` and ``html``; ``failed`` counts the runs of status ``failed``; ``claims``
    the judged robustness statements (None when not judged), ``robustness`` their lines and
    ``study`` the robustness study behind them
    (:class:`runner.studies.robustness.RobustnessResult`, or None)."""

    failed: int = 0
    claims: pd.DataFrame | None = None
    robustness: list[str] | None = None
    study: StudyResult | None = None


def _run(store, jobs, sweep_id: str, command: str, rerun: bool, extra: Sequence[str]):
    """Compose and validate every job (bad input, e.g. a non-positive step or an unknown key,
    stops reproduce before anything runs or is written, naming the key and value), merge the
    same-IC jobs, run what is not stored, record the sweep; the rows, one per job. Two jobs may
    be one stored run (e.g. the σ-process from the origin for asmc_fl_2 and asmcbf_fl_1, both
    free link with no disturbance): each row then carries its own job's case, claim and
    disturbance label, not those recorded by the run's first writer."""
    from reports.reproduction import NO_CLAIM_REASON, SAME_IC

    from ..compose import hydra_context
    from ..execute import metadata_columns, run_and_store
    from ..experiment import prepare

    with hydra_context():
        pairs = _compose_jobs(jobs)
    prepared = [prepare(exp) for exp, _ in pairs]
    keep, both = _merge_same_ic(prepared, [meta for _, meta in pairs])
    experiments = [pairs[i][0] for i in keep]
    metas = [pairs[i][1] for i in keep]
    reasons = [_no_claim_reason(e, m, extra) for e, m in zip(experiments, metas, strict=True)]
    out = run_and_store(store, experiments, metas, sweep_id=sweep_id, rerun=rerun)
    record_sweep(store, StudyResult("reproduce", sweep_id, list(out.run_ids), len(out.ran),
                                    len(out.stored)), command=command, n_jobs=len(experiments))
    runs = store.load_runs(run_ids=list(dict.fromkeys(out.run_ids))).set_index("run_id")
    rows = runs.loc[list(out.run_ids)].reset_index()
    for col in ("case", "claimed_settling_s", "claimed_surface_s", "trivial_ic", "disturbance"):
        rows[col] = [metadata_columns(m)[col] for m in metas]
    rows[NO_CLAIM_REASON] = reasons
    rows.loc[[i in both for i in keep], "ic_mapping"] = SAME_IC
    return out, rows


def reproduce(store_root: str, out_dir: str, *, fidelities=FIDELITIES, horizon: float = 20.0,
              overrides=(), step_check: bool = False, rerun: bool = False,
              command: str = "nhstab reproduce", robustness_draws: int | None = None
              ) -> ReproduceResult:
    """Run (or find stored) every reproduction run and write the table and the report.

    ``robustness_draws``: N of the judged robustness words (:func:`_robustness`; default the
    study's 200, 0 judges none); returns a :class:`ReproduceResult`.
    """
    import reports
    from nhstab.store import Store
    from reports.reproduction import ROW_KEY, reproduction_table, summary_lines
    from reports.reproduction_files import write_table

    t0 = time.perf_counter()
    store = Store(store_root)
    sweep_id = study_sweep_id("reproduce")
    out, runs = _run(store, plan(fidelities, horizon, overrides), sweep_id, command, rerun,
                     overrides)
    ids = list(dict.fromkeys(out.run_ids))
    table = reproduction_table(runs)
    if step_check:
        dts = set(runs["sim_dt"].astype(float))
        if len(dts) != 1:
            raise ValueError(f"--step-check needs one sim.dt across the runs, got {sorted(dts)}")
        half = dts.pop() / 2
        half_ov = [*overrides, f"sim.dt={half!r}"]
        _, runs2 = _run(store, plan(fidelities, horizon, half_ov), sweep_id + "-half-dt",
                        command + " (half step)", rerun, half_ov)
        # settling_s_half_dt, verdict_half_dt and delta_settling_s (half step minus full
        # step; empty where either run did not settle)
        h = reproduction_table(runs2).set_index(list(ROW_KEY))[["settling_s", "verdict"]]
        table = table.join(h.add_suffix("_half_dt"), on=list(ROW_KEY))
        table["delta_settling_s"] = table["settling_s_half_dt"] - table["settling_s"]
        table.attrs["dt_half"] = half
    claims, words, study = _robustness(store, fidelities, horizon, overrides, rerun, command,
                                       robustness_draws)
    out_path = Path(out_dir)
    csv_path, md_path = write_table(table, out_path, claims)  # creates out_path
    html = reports.build_reproduction_report(store, table, ids, command=command,
                                             out_path=out_path / "report.html", claims=claims,
                                             figure_cache=out_path / FIGURE_CACHE)
    return ReproduceResult(
        "reproduce", sweep_id, ids, len(out.ran), len(out.stored), time.perf_counter() - t0,
        table, summary_lines(table), paths={"csv": csv_path, "md": md_path, "html": html},
        failed=int((runs["status"] == "failed").sum()), claims=claims, robustness=words,
        study=study)


def _robustness(store, fidelities, horizon: float, overrides: Sequence[str], rerun: bool,
                command: str, draws: int | None):
    """The thesis's robustness words judged (docs/robustness.md): a robustness study
    (:func:`runner.studies.robustness.run_study`) of each case's own law, the input-gain family with
    ``draws`` draws per level and the disturbance family over the study's α grid and random
    ICs, stored like every run (a second reproduce finds them); judged once per thesis
    statement at ``thesis`` fidelity (:func:`reports.reproduction.robustness_claims`).

    Returns (claims or None, their summary lines, the study or None): not judged without
    ``thesis`` among ``fidelities``, with ``draws`` 0, or when an override changes the case (its
    lines say why)."""
    from reports.reproduction import robustness_claims, robustness_lines
    from reports.robustness import DISTURBANCE, INPUT_GAIN

    from . import robustness as study

    draws = study.DRAWS if draws is None else draws
    if not draws or "thesis" not in fidelities:
        return None, [], None
    if changed := _changing(overrides, (*CASE_KEYS, *study.OWN_KEYS)):
        return None, [f"thesis robustness words: not judged ({changed} what the case preset"
                      " or the study sets)."], None
    res = study.run_study(store, study.Options(
        laws=(study.OWN_LAW,), families=(INPUT_GAIN, DISTURBANCE), fidelities=("thesis",),
        draws=draws, horizon=horizon, overrides=tuple(overrides), rerun=rerun),
        command=f"{command} (robustness words)")
    claims = robustness_claims(res.runs[res.runs["fidelity"] == "thesis"])
    return claims, robustness_lines(claims), res


def add_parser(sub, parents) -> None:
    """The ``reproduce`` subcommand of ``nhstab`` (runner/cli.py)."""
    p = sub.add_parser(
        "reproduce", parents=parents,
        help="re-run the thesis's simulations at every fidelity; write the claims-vs-"
             "measurements table and the HTML report",
        description=__doc__.split("\n\n")[0].replace("``", ""))
    p.add_argument("--out", default="./reproduction", metavar="DIR",
                   help="where reproduction.csv, reproduction.md and report.html go "
                        "(default ./reproduction)")
    p.add_argument("--fidelity", default=",".join(FIDELITIES), metavar="LIST",
                   help="comma-separated subset of thesis,chained,physical (default all)")
    p.add_argument("--horizon", type=float, default=20.0, metavar="S",
                   help="simulated time of every run in seconds (default 20)")
    p.add_argument("--step-check", action="store_true",
                   help="re-run at half the integrator step and add the change in settling time")
    p.add_argument("--rerun", action="store_true", help="run again even the runs already stored")
    p.add_argument("--robustness-draws", type=int, default=None, metavar="N",
                   help="input-gain draws per level behind the judged robustness words "
                        "(default 200, the robustness study's; 0: do not judge them)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                   help="Hydra overrides passed to every run, e.g. sim.dt=0.0005")
    p.set_defaults(func=cmd_reproduce)


def cmd_reproduce(args: argparse.Namespace) -> int:
    from reports.reproduction import ROBUSTNESS_CSV

    from ..cli import CommandError
    from ..interrupts import deferred_interrupts

    fids = comma_list(args.fidelity, "fidelity")
    if not fids or not set(fids) <= set(FIDELITIES):
        raise CommandError(f"--fidelity {args.fidelity!r}: expected a comma-separated subset "
                           f"of {', '.join(FIDELITIES)}")
    if not (math.isfinite(args.horizon) and args.horizon > 0):
        raise CommandError(f"--horizon {args.horizon!r}: expected a number of seconds > 0")
    if args.robustness_draws is not None and args.robustness_draws < 0:
        raise CommandError(f"--robustness-draws {args.robustness_draws!r}: expected an integer"
                           " >= 0")
    for ov in args.overrides:
        if "=" not in ov or _changing([ov], OWN_KEYS):
            raise CommandError(f"override {ov!r}: expected KEY=VALUE for a run setting "
                               f"({', '.join(OWN_KEYS)} are set by reproduce itself)")
    # Ctrl-C: stop in run_and_store, not inside Hydra
    with command_errors("reproduce", args.store), deferred_interrupts():
        res = reproduce(args.store, args.out, fidelities=fids, horizon=args.horizon,
                        overrides=args.overrides, step_check=args.step_check,
                        rerun=args.rerun, command=command_line("reproduce"),
                        robustness_draws=args.robustness_draws)
    print(f"reproduce: {len(res.table)} rows ({res.ran} run, {res.skipped} already stored) "
          f"in {res.seconds:.1f} s; store {args.store}")
    for line in [*res.summary, *res.robustness]:  # the report's wording
        print(f"  - {line}")
    if (st := res.study) is not None:
        print(f"robustness words: {st.n_runs} runs ({st.ran} run, {st.skipped} already stored)"
              f" in {st.seconds:.1f} s")
    csv = res.paths["csv"]
    words = [] if res.claims is None else [csv.with_name(ROBUSTNESS_CSV)]
    print("table:  " + "\n        ".join(str(p) for p in [csv, *words, res.paths["md"]])
          + f"\nreport: {res.paths['html']}")
    if res.failed:
        print(f"reproduce: {res.failed} run(s) failed; see the table's status column",
              file=sys.stderr)
        return 1
    return 0
