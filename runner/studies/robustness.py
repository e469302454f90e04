"""``nhstab robustness``: how wrong may the model be before a law stops stabilizing?

A robustness study (issue 13; the uncertainty model, the success criterion and the margin are
fixed in docs/robustness.md) runs, for each thesis case (technical notes §4) and each law of
interest (:func:`laws_of_interest`, each with its default gains) three families:

* ``belief`` at ``physical`` fidelity: the true plant's physical parameters are the belief's
  times ``1 + δ·u`` (``uncertainty=random``, ``uncertainty.perturb=[plant]``);
* ``input_gain`` at ``thesis`` and ``physical``: every input channel times ``1 + δ·u``
  (``uncertainty.perturb=[input_gain]``);
* ``disturbance`` at ``thesis``: the thesis disturbances d1..d3 (thesis eq. 5.16, notes §4)
  times α (``disturbance=thesis disturbance.scale=α``), from each case's own IC and the common
  random ICs ``ic=random_box ic.seed=0..K-1`` (:data:`RANDOM_ICS`); the per-run frame's
  ``delta`` holds α and ``ic`` the IC.

A run succeeds by criterion v2 (:func:`reports.robustness.succeeds`; its settling band made
absolute). The δ grid (toward 1, where the factors 1 + δu stay in (0, 2)) uses common random
numbers: draw ``i`` of every level is ``uncertainty.seed = seed + i``
(:func:`nhstab.uncertainty.unit_vector`), so only δ changes between levels. The nominal runs
(δ = 0) run first; a row whose nominal run does not succeed, or that is trivial, is not run at
δ > 0. Every run goes through :func:`runner.sweep.plan_sweep` and
:func:`runner.execute.run_and_store`, so a killed study resumes where it stopped and a
repeated one runs nothing.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import pandas as pd

from ._common import (
    Progress,
    StudyResult,
    comma_list,
    command_errors,
    command_line,
    progress_printer,
    record_sweep,
    study_sweep_id,
)
from .cases import ADDED_LAW, CASES

__all__ = ["DELTAS", "ALPHAS", "DRAWS", "Options", "Row",
           "RobustnessResult", "laws_of_interest", "plan", "run_study",
           "write_outputs", "add_parser", "FRAME_COLUMNS", "RANDOM_ICS"]


def _family_fidelities() -> dict[str, tuple[str, ...]]:
    """The families of a study in the report's order (docs/robustness.md), each with where it
    is measured. Imported on use: ``nhstab query`` must load neither scipy nor matplotlib
    (tests/test_imports.py)."""
    from reports.robustness import BELIEF, DISTURBANCE, INPUT_GAIN

    return {BELIEF: ("physical",), INPUT_GAIN: ("thesis", "physical"), DISTURBANCE: ("thesis",)}


DELTAS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9)
ALPHAS = (0.0, 0.1, 0.2, 0.5, 1.0, 2.0, 4.0)
#: the common random ICs of the disturbance family: ``ic=random_box ic.seed=0..K-1``
RANDOM_ICS = 10
#: the default number of common random draws per level
DRAWS = 200
#: the law name that stands for each case's own law (``--laws own,sigma_process``)
OWN_LAW = "own"
#: keys the study sets itself: an override of them is refused
OWN_KEYS = ("case", "controller", "fidelity", "uncertainty", "belief", "store", "hydra",
            "sim.store_trajectory", "metrics")

#: the peak inputs a study reads back per run and keeps in its per-run frame
_PEAKS = ("peak_v1", "peak_v2", "peak_w", "peak_force")
#: columns of the per-run frame, in order (``delta`` holds α in the disturbance family)
FRAME_COLUMNS = ("run_id", "family", "case", "law", "fidelity", "ic", "delta", "seed", "valid",
                 "reason", "success", "status", "settling_s", "trivial", *_PEAKS)


@dataclass(frozen=True)
class Options:
    """What a study runs. ``laws``: law names (conf/controller options or plug-in entry-point
    names; ``own``: each case's own law) or None for :func:`laws_of_interest`;
    ``overrides``: Hydra overrides for every run (e.g. ``sim.dt=0.0005``); ``seed``: the
    first draw's uncertainty seed."""

    cases: tuple[str, ...] = CASES
    laws: tuple[str, ...] | None = None
    #: None: every family
    families: tuple[str, ...] | None = None
    #: None: each family at every fidelity it is defined at; else only
    #: these (e.g. ``("thesis",)``: what ``nhstab reproduce`` judges the thesis's words at)
    fidelities: tuple[str, ...] | None = None
    deltas: tuple[float, ...] = DELTAS
    alphas: tuple[float, ...] = ALPHAS
    draws: int = DRAWS
    seed: int = 0
    horizon: float = 20.0
    #: K: the disturbance family also runs from ``ic=random_box ic.seed=0..K-1`` (0: only
    #: from each case's own IC)
    random_ics: int = RANDOM_ICS
    overrides: tuple[str, ...] = ()
    rerun: bool = False
    #: runs per call of run_and_store (one progress step, one claim, a few segments)
    chunk: int = 4000

    def check(self, *, flags: bool = False) -> Options:
        """Raise :class:`~runner.schema.ConfigError` naming the option and value: ``draws = 0``,
        or with ``flags`` as the command's option ``--draws 0``."""
        from reports.robustness import DISTURBANCE

        from ..schema import ConfigError

        def bad(name: str, value, words: str) -> ConfigError:
            label = f"--{name.replace('_', '-')} " if flags else f"{name} = "
            return ConfigError(f"{label}{value!r}: {words}")

        if not self.cases or not set(self.cases) <= set(CASES):
            raise bad("cases", list(self.cases),
                      f"expected a non-empty subset of {', '.join(CASES)}")
        where = _family_fidelities()
        if self.families is None:
            object.__setattr__(self, "families", tuple(where))
        if not self.families or not set(self.families) <= set(where):
            raise bad("families", list(self.families),
                      f"expected a non-empty subset of {', '.join(where)}")
        if self.fidelities is not None:
            known = {f for fam in self.families for f in where[fam]}
            if not self.fidelities or not set(self.fidelities) <= known:
                raise bad("fidelities", list(self.fidelities), "expected a non-empty subset of "
                          f"{', '.join(sorted(known))} (the fidelities of the chosen families)")
        for name in ("deltas", "alphas"):
            grid = getattr(self, name)
            if not grid or any(not (math.isfinite(v) and v >= 0) for v in grid) \
                    or len(set(grid)) != len(grid):
                raise bad(name, list(grid), "expected distinct finite numbers >= 0")
        if DISTURBANCE in self.families and 0.0 not in self.alphas:
            raise bad("alphas", list(self.alphas), "the grid needs 0 (no disturbance), the "
                      "family's first level")
        if 0.0 not in self.deltas or any(d >= 1 for d in self.deltas):
            raise bad("deltas", list(self.deltas), "the grid needs the nominal level 0 and "
                      "levels below 1 (uncertainty.delta)")
        for name, low in (("draws", 1), ("seed", 0), ("random_ics", 0), ("chunk", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise bad(name, v, f"expected an integer >= {low}")
        if not (math.isfinite(self.horizon) and self.horizon > 0):
            raise bad("horizon", self.horizon, "expected seconds > 0")
        for ov in self.overrides:
            key = ov.split("=", 1)[0].lstrip("+~")
            if "=" not in ov or any(key == k or key.startswith(k + ".") for k in OWN_KEYS):
                raise ConfigError(f"override {ov!r}: expected KEY=VALUE for a run setting "
                                  f"({', '.join(OWN_KEYS)} are set by the study)")
        return self


@dataclass
class Row:
    """One table row of a study: its nominal experiment (plain, not normalized) and what
    tells its draws apart."""

    family: str
    case: str
    law: str
    fidelity: str
    experiment: dict
    meta: dict
    trivial: bool = False
    #: the IC: each case's own (:data:`reports.robustness.OWN_IC`) or ``random_box:<seed>``
    ic: str = "own"


def laws_of_interest(case_law: str) -> tuple[str, ...]:
    """The case's own law, :data:`ADDED_LAW` and every registered plug-in law (by its
    entry-point name), without repeats."""
    from nhstab.registry import plugins

    named = sorted({p.name for p in plugins("controller").values()})
    return tuple(dict.fromkeys([case_law, ADDED_LAW, *named]))


def _is_trivial(exp: dict) -> bool:
    """The IC is the origin and nothing moves the state: no disturbance term or bias (after
    its scale) and no measurement noise (docs/robustness.md, "trivial")."""
    from ..experiment import normalize_experiment
    from ..sections import ic_values

    n = normalize_experiment(exp)
    dist = n.disturbance
    moved = (dist["terms"] or dist["bias"]) and dist.get("scale", 1.0) != 0
    return bool(not ic_values(n.ic).any() and not moved and not any(n.sim["noise_std"]))


def plan(options: Options, store_root: str | Path) -> tuple[list[Row], list[str]]:
    """The rows of a study (nominal experiments: one composition per case, at most one more per
    other law and for the thesis disturbances; the rest are plain edits) and
    the notes on what was left out (a law that cannot run a case's plant, with its reason).
    Bad options or overrides raise ConfigError or hydra.errors.HydraException, naming them."""
    from hydra.core.global_hydra import GlobalHydra

    from nhstab.controllers.base import Controller
    from nhstab.registry import plugins
    from reports.robustness import ABSOLUTE_EPS_REL, DISTURBANCE, OWN_IC, ULTIMATE_BOUND

    from ..compose import compose_job, experiment_from_config, hydra_context
    from ..experiment import prepare
    from ..schema import ConfigError, check_component

    options.check()
    # criterion v2's success (docs/robustness.md): the settling band made absolute, ε_u
    base = [f"sim.horizon={options.horizon}", "sim.store_trajectory=false",
            f"metrics.eps_rel={ABSOLUTE_EPS_REL!r}", f"metrics.eps_abs={ULTIMATE_BOUND!r}",
            f"store.root={store_root}", *options.overrides]
    rows: list[Row] = []
    notes: list[str] = []
    plug = plugins("controller")

    def composed(overrides: list[str]) -> tuple[dict, dict]:
        return experiment_from_config(compose_job([*overrides, *base]))

    with hydra_context():
        # fidelities and plug-in laws are plain edits of a case's composition (a fidelity
        # option sets only `fidelity`); the thesis disturbances' section and a law's section
        # without a case-specific gains file (conf/gains/<case>_<law>.yaml) do not depend on
        # the case, so each is composed once per study (tests/test_robustness_study.py checks
        # the ids against compositions of each run)
        owns = {case: composed([f"case={case}"]) for case in options.cases}
        thesis_dist = next((e["disturbance"] for e, m in owns.values()
                            if m["disturbance"] == "thesis"), None)
        if thesis_dist is None and DISTURBANCE in options.families:
            thesis_dist = composed([f"case={options.cases[0]}",
                                    "disturbance=thesis"])[0]["disturbance"]
        random_ic = None
        if DISTURBANCE in options.families and options.random_ics:
            random_ic = composed(["ic=random_box"])[0]["ic"]  # no case: it sets ic.values
        gain_files = set(GlobalHydra.instance().config_loader().get_group_options("gains"))
        law_sections: dict[str, dict] = {}
        where = {fam: [f for f in fids if options.fidelities is None or f in options.fidelities]
                 for fam, fids in _family_fidelities().items()}
        for case in options.cases:
            own, own_meta = owns[case]
            case_law = check_component("controller", own["controller"], Controller)[0].name
            laws = dict.fromkeys(case_law if law == OWN_LAW else law
                                 for law in (options.laws or laws_of_interest(case_law)))
            for law in laws:
                if law in plug:  # its entry-point name and its declared default gains
                    exp0, meta0 = dict(own, controller={"_target_": law}), own_meta
                elif law == case_law:
                    exp0, meta0 = own, own_meta
                elif f"{case}_{law}" in gain_files:
                    exp0, meta0 = composed([f"case={case}", f"controller={law}"])
                else:
                    if law not in law_sections:
                        law_sections[law] = composed([f"case={case}",
                                                      f"controller={law}"])[0]["controller"]
                    exp0, meta0 = dict(own, controller=law_sections[law]), own_meta
                for family in options.families:
                    for fid in where[family]:
                        exp = dict(exp0, fidelity=fid)
                        meta = dict(meta0, overrides=[f"case={case}", f"controller={law}",
                                                      f"fidelity={fid}", *base])
                        if family == DISTURBANCE:
                            exp["disturbance"] = thesis_dist
                            meta["disturbance"] = "thesis"
                        try:
                            prepare(exp)
                        except ConfigError as exc:
                            if law == case_law and not options.overrides:
                                raise
                            notes.append(f"{case} {law} at {fid}: left out ({exc})")
                            continue
                        trivial = family != DISTURBANCE and _is_trivial(exp)
                        rows.append(Row(family, case, law, fid, exp, meta, trivial, OWN_IC))
                        if family == DISTURBANCE:  # and from the common random ICs
                            rows += [Row(family, case, law, fid,
                                         dict(exp, ic=dict(random_ic, seed=k)), meta, False,
                                         f"random_box:{k}") for k in range(options.random_ics)]
    return rows, notes


def _draw(row: Row, level: float, seed: int | None) -> dict:
    """The experiment of one run of ``row``: at ``level`` δ (α for the disturbance family),
    draw ``seed`` (None: the nominal run)."""
    from reports.robustness import BELIEF, DISTURBANCE, INPUT_GAIN

    exp = dict(row.experiment)  # shallow: nothing downstream mutates an experiment
    if row.family == DISTURBANCE:
        exp["disturbance"] = dict(exp["disturbance"], scale=float(level))
    elif seed is not None and level > 0:
        exp["uncertainty"] = {"kind": "random", "delta": float(level), "seed": int(seed),
                              "perturb": [{BELIEF: "plant", INPUT_GAIN: "input_gain"}[row.family]]}
    return exp


@dataclass
class RobustnessResult(StudyResult):
    """A finished study (:class:`runner.studies._common.StudyResult`, ``kind="robustness"``;
    ``table``: :func:`reports.robustness.per_level_table`) with the per-run frame
    (:data:`FRAME_COLUMNS`), the rows not run above δ = 0 and why (``gated``) and the stored
    provenance columns of each distinct run (what the report's provenance block counts,
    :func:`reports.page.provenance_groups`), read with the outcomes."""

    runs: pd.DataFrame | None = None
    gated: list[str] = field(default_factory=list)
    provenance: pd.DataFrame | None = None


def _execute(store, rows: list[Row], options: Options, progress, result: RobustnessResult,
             keys: list[tuple]) -> tuple[list[str], dict, pd.DataFrame]:
    """Plan (:func:`runner.sweep.plan_sweep`) and run (or find stored) one stage's runs
    ``(row, level, seed)``, counted into ``result``: the run id of every job, and
    :func:`_outcomes`."""
    from ..execute import run_and_store
    from ..interrupts import Interrupted
    from ..sweep import Job, plan_sweep

    if not keys:  # e.g. a disturbance-only study has no draws: nothing to plan
        return [], {}, pd.DataFrame(columns=["run_id"])
    metas = [dict(rows[r].meta, store=dict(rows[r].meta["store"], rerun=options.rerun))
             for r, _, _ in keys]
    jobs = [Job(_draw(rows[r], level, seed), m, [])
            for (r, level, seed), m in zip(keys, metas, strict=True)]
    p = plan_sweep(jobs, result.sweep_id)
    result.run_ids += p.distinct
    result.skipped += len(p.skipped)
    first = {rid: i for i, rid in reversed(list(enumerate(p.run_ids)))}  # each id's first job
    pending = [first[rid] for rid in p.todo]
    done = len(result.run_ids) - len(pending)  # every earlier stage's runs, and those stored
    for lo in range(0, len(pending), options.chunk):
        part = pending[lo:lo + options.chunk]
        try:
            # as the planner normalized them (a shared section checked, hashed and built
            # once; run_and_store takes them as they are)
            out = run_and_store(store, [p.experiments[i] for i in part],
                                [metas[i] for i in part],
                                sweep_id=result.sweep_id, rerun=options.rerun)
        except Interrupted:
            raise Interrupted(store, list(dict.fromkeys(result.run_ids))) from None
        result.ran += len(out.ran)
        done += len(part)
        if progress is not None:
            progress(done, len(result.run_ids))
    return p.run_ids, *_outcomes(store, p.run_ids, options.horizon)


def run_study(store, options: Options = Options(), *, progress: Progress | None = None,
              command: str = "nhstab robustness") -> RobustnessResult:
    """Run (or find stored) every run of a study into ``store`` (a :class:`nhstab.store.Store`
    or its root) and return its frame and table; bad ``options`` raise ConfigError naming them.
    ``progress(stored, planned so far)`` is called after each chunk (the draws are planned once
    the nominal runs are known). Ctrl-C raises :class:`runner.interrupts.Interrupted` (every
    stored run is whole; the same call resumes)."""
    from nhstab.store import Store
    from reports.robustness import DISTURBANCE, per_level_table

    from ..sweep import remove_leftovers

    t0 = time.perf_counter()
    store = store if isinstance(store, Store) else Store(store)
    rows, notes = plan(options, store.root)
    result = RobustnessResult("robustness", study_sweep_id("robustness"), notes=notes)
    stage = partial(_execute, store, rows, options, progress, result)
    # stage 1: the nominal runs (δ = 0) and the deterministic disturbance levels
    keys1 = [(r, float(level), None) for r, row in enumerate(rows)
             for level in (options.alphas if row.family == DISTURBANCE else (0.0,))]
    ids1, status, prov1 = stage(keys1)
    # stage 2: the draws of the rows whose nominal run succeeds and that are not trivial
    keys2 = []
    nominal = {k[0]: rid for k, rid in zip(keys1, ids1, strict=True) if k[1] == 0.0}
    for r, row in enumerate(rows):
        if row.family == DISTURBANCE:
            continue
        label = f"{row.family} {row.case} {row.law} {row.fidelity} {row.ic}"
        if row.trivial:
            result.gated.append(f"{label}: trivial")
        elif not status[nominal[r]]["success"]:
            result.gated.append(f"{label}: fails nominally")
        else:
            keys2 += [(r, float(level), options.seed + i) for level in options.deltas
                      if level != 0 for i in range(options.draws)]
    ids2, status2, prov2 = stage(keys2)
    status.update(status2)
    prov = pd.concat([prov1, prov2], ignore_index=True).drop_duplicates("run_id")
    # the per-run frame: each run's row, level, seed and outcome
    result.runs = pd.DataFrame([
        {"run_id": rid, "family": rows[r].family, "case": rows[r].case, "law": rows[r].law,
         "fidelity": rows[r].fidelity, "ic": rows[r].ic, "delta": level, "seed": seed,
         "trivial": rows[r].trivial, **status[rid]}
        for (r, level, seed), rid in zip(keys1 + keys2, ids1 + ids2, strict=True)],
        columns=list(FRAME_COLUMNS))
    result.run_ids = list(dict.fromkeys(result.run_ids))
    result.table = per_level_table(result.runs)
    result.provenance = prov.reset_index(drop=True)
    record_sweep(store, result, command=command, n_jobs=len(keys1) + len(keys2),
                 options={k: list(v) if isinstance(v, tuple) else v
                          for k, v in options.__dict__.items()})
    remove_leftovers(store, "nhstab robustness")
    result.seconds = time.perf_counter() - t0
    return result


#: the stored columns a study reads back per run (docs/robustness.md, "success": status and
#: settled; the settling time, a rejected draw's reason, the peak inputs)
OUTCOME_COLUMNS = ("run_id", "status", "settled", "settling_s", "message", *_PEAKS)


def _outcomes(store, ids: Sequence[str], horizon: float) -> tuple[dict[str, dict], pd.DataFrame]:
    """Per run id: status, success (docs/robustness.md, criterion v2:
    :func:`reports.robustness.succeeds`), settling time,
    the rejection reason and the peak inputs, from the store (one read of
    :data:`OUTCOME_COLUMNS` and the provenance columns); and those stored rows."""
    from nhstab.store import StoreFault
    from reports.robustness import succeeds
    from reports.robustness_report import PROVENANCE_COLUMNS

    want = list(dict.fromkeys(ids))
    df = store.load_runs(run_ids=want, columns=OUTCOME_COLUMNS,
                         column_pattern="^(" + "|".join(PROVENANCE_COLUMNS) + ")$")
    out = {}
    for r in df.assign(run_id=df["run_id"].astype(str), status=df["status"].astype(str),
                       settled=df["settled"].fillna(False).astype(bool)).to_dict("records"):
        st = r["status"]
        out[r["run_id"]] = {
            "status": st, "success": succeeds(st, r["settled"], r["settling_s"], horizon),
            "settling_s": r["settling_s"], "valid": st != "rejected",
            "reason": r["message"] if st == "rejected" else None,
            **{k: r[k] for k in _PEAKS}}
    missing = [r for r in want if r not in out]
    if missing:  # another process holds them, or they could not be stored
        raise StoreFault(f"robustness: {len(missing)} run(s) of the study are not stored "
                         f"(e.g. {missing[0]}); run the same command again")
    return out, df.drop(columns=[c for c in OUTCOME_COLUMNS if c != "run_id"])


def write_outputs(result: RobustnessResult, out_dir: str | Path, *, command: str
                  ) -> dict[str, Path]:
    """``robustness.csv`` (the per-level table), ``robustness_runs.csv`` (the per-run frame)
    and the HTML report (:func:`reports.robustness_report.render`) in ``out_dir``; its
    figures are kept in ``out_dir/.figures`` and reused while what they draw is unchanged."""
    from reports.robustness_report import render

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": out / "robustness.csv", "runs": out / "robustness_runs.csv"}
    result.table.to_csv(paths["csv"], index=False)
    result.runs.to_csv(paths["runs"], index=False)
    paths["html"] = render(result.runs, out, command=command, provenance=result.provenance,
                           figure_cache=out / ".figures")
    return paths


# --------------------------------------------------------------------------------------------
# the `nhstab robustness` subcommand (runner/cli.py)
# --------------------------------------------------------------------------------------------
def add_parser(sub, parents) -> None:
    """The ``robustness`` subcommand of ``nhstab`` (runner/cli.py)."""
    p = sub.add_parser(
        "robustness", parents=parents,
        help="success rate vs model and input errors per thesis case and law, with the "
             "robustness margin; write robustness.csv and the HTML report",
        description=__doc__.split("\n\n")[0].replace("``", ""))
    p.add_argument("--out", default="./robustness", metavar="DIR",
                   help="where robustness.csv, robustness_runs.csv and robustness.html go "
                        "(default ./robustness)")
    p.add_argument("--cases", default=",".join(CASES), metavar="LIST",
                   help="comma-separated thesis cases (default all seven)")
    p.add_argument("--laws", default=None, metavar="LIST",
                   help="comma-separated laws; 'own' is each case's own law (default: own, "
                        "sigma_process and every registered plug-in law)")
    p.add_argument("--families", default=None, metavar="LIST",
                   help="comma-separated subset of belief,input_gain,disturbance (default all)")
    p.add_argument("--deltas", default=",".join(f"{d:g}" for d in DELTAS), metavar="LIST",
                   help=f"the δ grid, with 0 (default {','.join(f'{d:g}' for d in DELTAS)})")
    p.add_argument("--alphas", default=",".join(f"{a:g}" for a in ALPHAS), metavar="LIST",
                   help=f"the disturbance scales α (default {','.join(f'{a:g}' for a in ALPHAS)})")
    p.add_argument("--random-ics", type=int, default=RANDOM_ICS, metavar="K",
                   help="the disturbance family also runs from the common random ICs ic=random_box"
                        f" ic.seed=0..K-1 (default {RANDOM_ICS}; 0: each case's own IC only)")
    p.add_argument("--draws", type=int, default=DRAWS, metavar="N",
                   help=f"common random draws per level (default {DRAWS})")
    p.add_argument("--seed", type=int, default=0, metavar="S",
                   help="uncertainty seed of the first draw (draw i uses S + i; default 0)")
    p.add_argument("--horizon", type=float, default=20.0, metavar="S",
                   help="simulated time of every run in seconds (default 20, as reproduce)")
    p.add_argument("--chunk", type=int, default=Options.chunk, metavar="N",
                   help=f"runs stored per step (default {Options.chunk}); a killed study "
                        "loses at most the step it was in")
    p.add_argument("--rerun", action="store_true", help="run again even the runs already stored")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                   help="Hydra overrides passed to every run, e.g. sim.dt=0.0005")
    p.set_defaults(func=cmd_robustness)


def cmd_robustness(args: argparse.Namespace) -> int:
    from reports.robustness import min_draws

    from ..interrupts import deferred_interrupts

    names = {n: comma_list(getattr(args, n), n) for n in ("cases", "laws", "families")}
    grids = {n: comma_list(getattr(args, n), n, float) for n in ("deltas", "alphas")}
    options = Options(**names, **grids, draws=args.draws, seed=args.seed, horizon=args.horizon,
                      random_ics=args.random_ics, overrides=tuple(args.overrides),
                      rerun=args.rerun, chunk=args.chunk)
    command = command_line("robustness")
    with command_errors("robustness", args.store):
        options.check(flags=True)
    # Ctrl-C: stop in run_and_store, not inside Hydra
    with command_errors("robustness"), deferred_interrupts():
        res = run_study(args.store, options, progress=progress_printer("robustness"),
                        command=command)
    paths = write_outputs(res, args.out, command=command)
    rejected = int((~res.runs["valid"].astype(bool)).sum())
    print(f"robustness: {len(res.table)} rows, {res.n_runs} distinct runs ({res.ran} run, "
          f"{res.skipped} already stored), {rejected} rejected draw(s), in "
          f"{res.seconds:.1f} s; store {args.store}")
    if res.gated:
        print(f"  not run above δ = 0 ({len(res.gated)} rows): " + "; ".join(res.gated))
    for note in res.notes:
        print(f"  {note}")
    if options.draws < min_draws():
        print(f"  note: with --draws {options.draws} < {min_draws()} no level's lower bound "
              "can reach 0.95, so every margin above 'fails nominally'/'trivial' is 0")
    cens = res.table[res.table["margin_censored"].astype(bool)]
    if len(cens):
        print(f"  {len(cens)} of {len(res.table)} margins are at the top of their grid (a lower"
              " bound, '≥ δmax' in the table: margin_censored)")
    print(f"table:  {paths['csv']}\n        {paths['runs']}\nreport: {paths['html']}")
    return 0
