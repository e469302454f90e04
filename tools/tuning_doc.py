"""Write docs/tuning.md's study figures from what ``nhstab tune`` produces.

Usage: ``python tools/tuning_doc.py [--store DIR] [--check]``. Runs, in ``DIR`` (default: a
temporary directory; a store that already holds them finds them and runs nothing again):

* ``nhstab tune asmc_fl_1_surface_fixed`` and ``nhstab tune asmc_fl_1_surface_free`` (the
  presets as shipped: TPE, 512 trials in batches of 64, seed 0, one run per trial);
* ``nhstab-run case=asmc_fl_1 sim.horizon=20``: the thesis's gains on the studies' experiment;
* ``nhstab tune sigma_process_box_<plant> tune.trials=32`` for the free link and the PPR, and
  the law's default gains over the same 100 ICs (one batched sweep per plant);

then reads the study tables (``<store>/tune/<study>/trials/*.parquet``) joined to the ``runs``
view and replaces the text of docs/tuning.md between ``<!-- tuning-asmc_fl_1:start -->`` and
``…:end -->`` (and ``tuning-sigma_process``): the tables and the figures of the text under
them. With ``--check`` it writes
nothing and exits 1 when the page differs from what the studies give (tests/test_tuning_doc.py,
``slow``). The doc shows the command's output, never hand-typed numbers.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "tuning.md"
MARKERS = ("<!-- tuning-asmc_fl_1:start -->", "<!-- tuning-asmc_fl_1:end -->")
SIGMA_MARKERS = ("<!-- tuning-sigma_process:start -->", "<!-- tuning-sigma_process:end -->")
PRESETS = ROOT / "runner" / "conf" / "tune"
STUDIES = ("asmc_fl_1_surface_fixed", "asmc_fl_1_surface_free")
#: the studies' experiment (their presets' ``experiment``), run with the thesis's gains
THESIS_RUN = ["case=asmc_fl_1", "sim.horizon=20"]
#: the claim judged (notes §4: asmc_fl_1 settles in < 7 s) and the input budget of the last
#: column (the thesis gains' peak |v2| is about 41)
CLAIM_S = 7.0
V2_BUDGET = 50.0
#: the sigma_process studies: plant -> preset, at this budget (trials; the presets say 96)
SIGMA = {"free_link": "sigma_process_box_free_link", "ppr": "sigma_process_box_ppr"}
SIGMA_TRIALS = 32
#: the studies' experiment (their presets' ``experiment`` and ``over``), default gains
SIGMA_DEFAULT = ["-m", "hydra/sweeper=batched", "controller=sigma_process", "fidelity=physical",
                 "disturbance=none", "ic=random_box", "ic.seed=range(100)", "sim.horizon=25",
                 "sim.store_trajectory=false"]
SIGMA_OBJECTIVES = ("max_abs_theta_deg", "settling_s", "peak_force")
THETA_LIMIT = 70.0


def _cli(module: str, *args: str) -> None:
    subprocess.run([sys.executable, "-c", f"from {module} import main; main()", *args],
                   cwd=ROOT, check=True, stdout=subprocess.DEVNULL)


def run_studies(store: Path, sigma: bool = True) -> None:
    for study in STUDIES:
        _cli("runner.cli", "tune", str(PRESETS / f"{study}.yaml"), "--store", str(store),
             "--out", str(store / "out" / study), "--no-report")
    _cli("runner.app", *THESIS_RUN, f"store.root={store}", f"hydra.run.dir={store}/run-out")
    if not sigma:
        return
    for plant, study in SIGMA.items():
        _cli("runner.cli", "tune", str(PRESETS / f"{study}.yaml"), f"tune.trials={SIGMA_TRIALS}",
             "--store", str(store), "--out", str(store / "out" / study), "--no-report")
        _cli("runner.app", *SIGMA_DEFAULT, f"plant={plant}", f"store.root={store}",
             f"hydra.sweep.dir={store}/sweep-{plant}")


def _trials(store: Path, study: str):
    import pandas as pd

    files = sorted((store / "tune" / study / "trials").glob("*.parquet"))
    return pd.concat([pd.read_parquet(f) for f in files]).drop_duplicates(["trial", "ic"],
                                                                            keep="last")


def sigma_figures(store: Path) -> dict:
    """Per plant: the default gains' 100 runs, the study's trials joined to their runs."""
    from nhstab.store import Store

    runs = Store(store).query(
        "SELECT run_id, plant, controller, sim_horizon, settled, settling_s, "
        "max_abs_theta_deg, peak_force FROM runs WHERE controller = 'sigma_process'")
    out = {}
    for plant, study in SIGMA.items():
        t = _trials(store, study).merge(runs, on="run_id", how="left")
        mine = runs[(runs["plant"] == plant) & (runs["sim_horizon"] == 25.0)]
        default = mine[~mine["run_id"].isin(t["run_id"])]
        if len(default) != 100:
            raise SystemExit(f"{store}: expected 100 default-gain runs on {plant}, found "
                             f"{len(default)}")
        out[plant] = {"trials": t, "default": default}
    return out


def _pareto(feasible) -> list[int]:
    """Trials of ``feasible`` (one row per trial, the aggregated objectives) no other
    feasible trial dominates (<= in every objective, < in one)."""
    cols = [f"value_{o}" for o in SIGMA_OBJECTIVES]
    v = feasible[cols].to_numpy()
    keep = []
    for i in range(len(v)):
        dominated = ((v <= v[i]).all(axis=1) & (v < v[i]).any(axis=1)).any()
        if not dominated:
            keep.append(int(feasible["trial"].iloc[i]))
    return sorted(keep)


def _stats(r) -> str:
    worst = r["settling_s"].max()
    return (f"{int(r['settled'].sum())} | {int((r['max_abs_theta_deg'] <= THETA_LIMIT).sum())} | "
            f"{r['max_abs_theta_deg'].median():.1f} / {r['max_abs_theta_deg'].max():.1f} | "
            f"{'inf' if worst == float('inf') else f'{worst:.2f}'} | "
            f"{r['peak_force'].median():.1f} / {r['peak_force'].max():.0f}")


def render_sigma(f: dict) -> str:
    names = {"free_link": "free link", "ppr": "PPR"}
    lines = ["| plant | gains | settled | \\|θ\\| <= 70° | max \\|θ\\| median / worst (°) "
             "| settling worst (s) | peak force median / worst (N) |",
             "|---|---|---:|---:|---:|---:|---:|"]
    text = []
    for plant, got in f.items():
        t = got["trials"]
        lines.append(f"| {names[plant]} | default | {_stats(got['default'])} |")
        per_trial = t.groupby("trial").agg(
            feasible=("feasible", "all"), **{f"value_{o}": (f"value_{o}", "first")
                                             for o in SIGMA_OBJECTIVES}).reset_index()
        feas = per_trial[per_trial["feasible"]]
        front = _pareto(feas)
        for trial in front:
            r = t[t["trial"] == trial]
            g = r.iloc[0]
            gains = ", ".join(f"{k} {_g(g[f'param_{k}'])}" for k in ("lam", "k", "c", "kp", "kd"))
            lines.append(f"| {names[plant]} | **trial {trial}** (Pareto set) {gains} | "
                         f"{_stats(r)} |")
        cmin = t[t["trial"].isin(feas["trial"])]["param_c"].min()
        text.append(f"{names[plant]}: {len(feas)} of {per_trial.shape[0]} trials feasible (all "
                    f"100 runs settle), {len(front)} in the Pareto set"
                    + (f", every feasible trial with c >= {_g(cmin)}" if len(feas) else ""))
    return "\n".join(lines) + "\n\n" + "; ".join(text) + ".\n"


def figures(store: Path) -> dict:
    """Everything the block shows, from the store."""
    import pandas as pd

    from nhstab.store import Store

    s = Store(store)
    runs = s.query("SELECT run_id, \"case\", sim_horizon, k1, k2, k3, k4, k5, c1, c2, settling_s, "
                   "peak_v1, peak_v2, peak_w FROM runs")
    thesis = runs[(runs["case"] == "asmc_fl_1") & (runs["sim_horizon"] == 20.0)]
    out: dict = {}
    for study in STUDIES:
        files = sorted((store / "tune" / study / "trials").glob("*.parquet"))
        t = pd.concat([pd.read_parquet(f) for f in files]).drop_duplicates("trial", keep="last")
        t = t.merge(runs, on="run_id", how="left")
        out[study] = t
        thesis = thesis[~thesis["run_id"].isin(t["run_id"])]
    if len(thesis) != 1:
        raise SystemExit(f"{store}: expected one run of the thesis gains, found {len(thesis)}")
    out["thesis"] = thesis.iloc[0]
    return out


def _g(x: float) -> str:
    """Three significant digits, as the page prints gains and peaks."""
    return f"{x:.3g}"


def _gains(r, free: bool) -> str:
    k = ", ".join(_g(r[f"k{i}"]) for i in range(1, 6))
    return f"k = ({k})" + (f", c1 = {_g(r['c1'])}, c2 = {_g(r['c2'])}" if free else
                           ", c1 = c2 = 3" if r.name == "thesis" else "")


def render(f: dict) -> str:
    th = f["thesis"]
    th.name = "thesis"
    lines = ["| study | best settling (s) | its gains | peak \\|v1\\| | peak \\|v2\\| "
             f"| peak \\|w\\| | fastest with peak \\|v2\\| <= {V2_BUDGET:g} |",
             "|---|---:|---|---:|---:|---:|---:|",
             f"| thesis gains | {th['settling_s']:.3f} | {_gains(th, False)} | "
             f"{_g(th['peak_v1'])} | {_g(th['peak_v2'])} | {_g(th['peak_w'])} | — |"]
    facts = {}
    for study, label in zip(STUDIES, ("surface fixed (c1 = c2 = 3)", "surface free"),
                            strict=True):
        t = f[study]
        feas = t[t["feasible"]].sort_values(["settling_s", "trial"])
        best = feas.iloc[0]
        budget = feas[feas["peak_v2"] <= V2_BUDGET]
        lines.append(f"| {label} | **{best['settling_s']:.3f}** (trial {int(best['trial'])}) | "
                     f"{_gains(best, study.endswith('free'))} | {_g(best['peak_v1'])} | "
                     f"{_g(best['peak_v2'])} | {_g(best['peak_w'])} | "
                     f"{budget['settling_s'].min():.3f} |")
        facts[study] = {"trials": len(t), "feasible": len(feas), "best": best,
                        "under": feas[feas["settling_s"] < CLAIM_S],
                        "under_75": feas[feas["settling_s"] < 7.5],
                        "ties": int((feas["settling_s"] == best["settling_s"]).sum()),
                        "budget_best": budget["settling_s"].min()}
    fx, fr = facts[STUDIES[0]], facts[STUDIES[1]]
    b = fx["best"]
    lines += ["", f"- **With the thesis's surface**: {len(fx['under'])} of {fx['feasible']} "
              f"feasible trials (of {fx['trials']}) settle under {CLAIM_S:g} s; the best, "
              f"{b['settling_s']:.3f} s, has a peak |v2| of {_g(b['peak_v2'])} "
              f"({b['peak_v2'] / th['peak_v2']:.1f}x the thesis's) and |w| of "
              f"{_g(b['peak_w'])}"
              + (f"; every feasible trial under 7.5 s needs |v2| >= "
                 f"{_g(fx['under_75']['peak_v2'].min())}" if len(fx["under_75"]) else "")
              + f"; {fx['ties']} trial(s) share the best settling time."]
    b = fr["best"]
    line = (f"- **With the surface free**: {len(fr['under'])} of {fr['feasible']} feasible "
            f"trials (of {fr['trials']}) settle under {CLAIM_S:g} s; the best, "
            f"{b['settling_s']:.3f} s, costs a peak |v2| of {_g(b['peak_v2'])} "
            f"({b['peak_v2'] / th['peak_v2']:.1f}x the thesis's)")
    if len(fr["under"]):
        c = fr["under"].sort_values(["peak_v2", "trial"]).iloc[0]
        line += (f"; the cheapest under {CLAIM_S:g} s settles in {c['settling_s']:.3f} s with "
                 f"peak |v2| {_g(c['peak_v2'])} and |w| {_g(c['peak_w'])} (trial "
                 f"{int(c['trial'])}: {_gains(c, True)}), {c['peak_v2'] / th['peak_v2']:.2f}x "
                 f"and {c['peak_w'] / th['peak_w']:.2f}x the thesis's peaks")
    line += (f". Keeping |v2| <= {V2_BUDGET:g}, the best is {fr['budget_best']:.3f} s.")
    lines.append(line)
    return "\n".join(lines) + "\n"


def replace_block(text: str, body: str, markers: tuple[str, str] = MARKERS) -> str:
    start, end = markers
    if text.count(start) != 1 or text.count(end) != 1:
        raise SystemExit(f"{DOC}: expected one {start} and one {end}")
    head, rest = text.split(start)
    _, tail = rest.split(end)
    return f"{head}{start}\n{body}{end}{tail}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", type=Path, help="the store the studies run in (default: temp)")
    ap.add_argument("--check", action="store_true",
                    help="write nothing; exit 1 when docs/tuning.md differs")
    ap.add_argument("--no-sigma", action="store_true",
                    help="the asmc_fl_1 studies only (the sigma_process ones take longest)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="nhstab-tuning-doc-") as d:
        store = args.store or Path(d) / "store"
        run_studies(store, sigma=not args.no_sigma)
        body = render(figures(store))
        sigma = None if args.no_sigma else render_sigma(sigma_figures(store))
    text = DOC.read_text(encoding="utf-8")
    new = replace_block(text, body)
    if sigma is not None:
        new = replace_block(new, sigma, SIGMA_MARKERS)
    if args.check:
        if new != text:
            print(f"{DOC}: its study figures differ from what the studies give now; run "
                  "python tools/tuning_doc.py", file=sys.stderr)
            return 1
        print(f"{DOC}: the study figures are what the studies give")
        return 0
    DOC.write_text(new, encoding="utf-8")
    print(f"{DOC}: study figures written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
