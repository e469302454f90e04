"""The report of a tuning study (``nhstab tune``, runner/studies/tune/; docs/tuning.md): one
self-contained HTML page from the study table and stored trajectories. It never re-simulates
and never imports Optuna: the runner passes Optuna's parameter importances in as numbers."""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from html import escape
from pathlib import Path

import numpy as np
import pandas as pd

from . import _plot as P
from . import figures
from .page import Figures, Section, env, load_runs, render_provenance, run_trajectory, write_page
from .tables import frame_table

__all__ = ["build_tune_report", "importance_figure"]

_FEASIBLE, _INFEASIBLE, _BEST = "#1f77b4", "#bbbbbb", "#d62728"


def _trials_frame(table: pd.DataFrame) -> pd.DataFrame:
    """One row per trial (the study table has one per trial x IC): trial, state, feasible,
    the objective values, the parameter and constraint columns, the number of runs."""
    if table.empty:
        return pd.DataFrame(columns=["trial", "state", "feasible", "runs"])
    keep = [c for c in table.columns if c.startswith(("value_", "param_", "constraint_"))]
    g = table.groupby("trial", sort=True)
    return g[["state", "feasible", *keep]].first().assign(runs=g.size()).reset_index()


def _points(ax, d: pd.DataFrame, x, y, groups: dict, gid: str, size: float = 14) -> None:
    """The trials ``d`` as one scatter collection ``gid`` (``best`` red, feasible blue,
    infeasible grey); their ``title`` goes to ``groups[gid]`` (:func:`_with_titles`)."""
    colors = [_BEST if b else (_FEASIBLE if f else _INFEASIBLE)
              for b, f in zip(d["best"], d["feasible"], strict=True)]
    ax.scatter(x, y, s=size, c=colors, linewidths=0).set_gid(gid)
    groups[gid] = list(d["title"])


def _with_titles(svg: str, groups: Mapping[str, Sequence[str]]) -> str:
    """Give each marker of the scatter collections ``groups`` (gid -> one title per point, in
    order) an SVG ``<title>`` child: a browser shows it when the pointer rests on the point.
    Matplotlib writes one ``<use>`` per marker inside the collection's ``<g id=gid>``; only
    that group's markers get titles."""
    for gid, titles in groups.items():
        start = svg.find(f'<g id="{gid}">')
        if start < 0 or not titles:
            continue
        depth, end = 0, len(svg)
        for tok in re.finditer(r"<g\b|</g>", svg[start:]):  # the group's own closing tag
            depth += 1 if tok.group(0) == "<g" else -1
            if depth == 0:
                end = start + tok.end()
                break
        it = iter(titles)
        svg = svg[:start] + re.sub(
            r"<use\b[^>]*/>", lambda u, it=it: u.group(0)[:-2].rstrip()
            + f"><title>{escape(next(it))}</title></use>", svg[start:end],
            count=len(titles)) + svg[end:]
    return svg


def _title_of(row, objectives: Sequence[str], params: Sequence[str]) -> str:
    vals = ", ".join(f"{o} {row[f'value_{o}']:.4g}" for o in objectives)
    ps = ", ".join(f"{p[6:]} {row[p]:.4g}" if isinstance(row[p], float) else f"{p[6:]} {row[p]}"
                   for p in params)
    feas = "feasible" if row["feasible"] else "infeasible"
    return f"trial {int(row['trial'])} ({feas}): {vals}; {ps}"


def _history_figure(done: pd.DataFrame, objectives: Sequence[str]) -> str:
    """Each objective of the completed trials against the trial number (feasible blue,
    infeasible grey, best red) and, for one objective, the best feasible value so far."""
    with P.style():
        fig, axs = P.grid_figure(len(objectives), 1, height=0.6 + 1.9 * len(objectives))
        groups = {}
        for i, (ax, o) in enumerate(zip(axs, objectives, strict=True)):
            d = done[np.isfinite(done[f"value_{o}"].astype(float))]
            _points(ax, d, d["trial"], d[f"value_{o}"].astype(float), groups, f"hist{i}")
            if len(objectives) == 1:
                feas = done[done["feasible"].astype(bool)].sort_values("trial")
                if len(feas):
                    run = np.minimum.accumulate(feas[f"value_{o}"].astype(float).to_numpy())
                    ax.step(feas["trial"], run, where="post", color=_BEST, lw=1.0,
                            label="best feasible so far")
                    ax.legend(loc="upper right")
            ax.set_ylabel(o)
            n_inf = len(done) - len(d)
            P.axes_title(ax, f"{P.panel_letter(i)} {o}" + (
                f" ({n_inf} trial(s) with inf not drawn)" if n_inf else ""))
        axs[-1].set_xlabel("trial")
        return _with_titles(P.to_svg(fig), groups)


def _pareto_figure(done: pd.DataFrame, objectives: Sequence[str]) -> str:
    """The objectives of the completed trials pairwise (2 objectives: one panel; 3: three),
    feasible trials blue, infeasible grey, the Pareto set red; hover a point for its trial."""
    pairs = [(a, b) for i, a in enumerate(objectives) for b in objectives[i + 1:]]
    with P.style():
        fig, axs = P.panel_grid(len(pairs), height=3.0 if len(pairs) > 1 else 3.6)
        groups = {}
        for i, (ax, (a, b)) in enumerate(zip(axs, pairs, strict=True)):
            x, y = done[f"value_{a}"].astype(float), done[f"value_{b}"].astype(float)
            ok = np.isfinite(x) & np.isfinite(y)
            d = done[ok].sort_values("best", kind="stable")  # the Pareto set drawn on top
            _points(ax, d, d[f"value_{a}"], d[f"value_{b}"], groups, f"pareto{i}", size=16)
            ax.set(xlabel=a, ylabel=b)
            P.axes_title(ax, f"{P.panel_letter(i)} {b} vs {a}")
        return _with_titles(P.to_svg(fig), groups)


def importance_figure(importances: Mapping[str, Mapping[str, float]]) -> str:
    """Optuna's parameter importances, one panel per objective (horizontal bars)."""
    with P.style():
        fig, axs = P.grid_figure(1, len(importances),
                                 height=0.9 + 0.3 * max(map(len, importances.values())))
        for i, (ax, (o, imp)) in enumerate(zip(axs, importances.items(), strict=True)):
            names = list(imp)[::-1]
            ax.barh(range(len(names)), [imp[k] for k in names], color=_FEASIBLE)
            ax.set_yticks(range(len(names)), names)  # every bar named (not the 4-tick locator)
            ax.set(xlim=(0, 1), xlabel="importance (sums to 1)")
            P.axes_title(ax, f"{P.panel_letter(i)} {o}")
        return P.to_svg(fig)


def _trial_table(rows: pd.DataFrame, keys: Sequence[str]):
    """Cells of trials, headed by objective and parameter names (no ``value_``/``param_``);
    None for no trial."""
    return frame_table(rows, keys, labels=[k.removeprefix("value_").removeprefix("param_")
                                           for k in keys]) if len(rows) else None


def build_tune_report(store, table: pd.DataFrame, *, objectives: Sequence[str],
                      params: Sequence[str], best: Sequence[int], gains: Mapping[int, str],
                      importances: Mapping[str, Mapping[str, float]],
                      shown: Sequence[tuple[str, str]], title: str, command: str,
                      settings: Sequence[tuple[str, str]], out_path: str | Path) -> Path:
    """Write the study's HTML report to ``out_path``. ``table``: the study table (``value_`` +
    ``objectives``, ``params`` its ``param_*`` columns); ``best``: the best or Pareto trials;
    ``gains``: trial -> gains file; ``importances``: objective -> {parameter: importance};
    ``shown``: (label, run id) of the trajectories drawn; ``settings``: (name, text) rows."""
    trials = _trials_frame(table)
    done = trials[trials["state"] == "COMPLETE"]  # with what the figures' points show
    done = done.assign(best=done["trial"].isin(list(best)),
                       title=[_title_of(r, objectives, params) for _, r in done.iterrows()])
    figs, sections = Figures(), []

    def section(sid: str, title: str, note: str, svg: str | None, caption: str,
                skipped: str = "") -> None:
        """The section ``sid`` of the figure ``svg``, or of the line ``skipped`` if None."""
        sections.append(Section(sid, title, note=note, skipped=[] if svg else [skipped],
                                figures=[figs.make(svg, caption)] if svg else []))

    if len(trials):
        section("history", "Optimization history", "Each objective per trial; blue feasible, "
                "grey infeasible (a constraint not met), red the best trial or the Pareto set. "
                "Rest the pointer on a point for its trial.", _history_figure(done, objectives),
                "Objectives against the trial number")
    if len(objectives) > 1 and len(trials):
        section("pareto", "Pareto front", "Objectives pairwise; red: the feasible Pareto set (no "
                "feasible trial is better in every objective). Rest the pointer on a point for "
                "its trial and gains.", _pareto_figure(done, objectives),
                "Pareto front, objectives pairwise")
    imp = {o: v for o, v in importances.items() if v}
    section("importance", "Parameter importances",
            "Optuna's own (optuna.importance.get_param_importances, its default evaluator) on "
            "the completed trials, per objective.", importance_figure(imp) if imp else None,
            "Parameter importances", "Not available: fewer than two tuned parameters or "
            "completed trials with finite objective values.")
    trajs = [(label, t) for label, rid in shown if (t := run_trajectory(store, rid)) is not None]
    channels = [c for c in ("norm_inf", "x5", "v1", "v2", "force_x", "force_y")
                if c == "norm_inf" or any(P.has_channel(t, c) for _, t in trajs)]
    section("trajectories", "Trajectories of the best trials", "Each shown trial at the IC "
            "where its first objective is worst, beside the experiment's own gains (the "
            "thesis's, for a thesis case) from the same IC; read from the store.",
            figures.overlay_figure(trajs, channels) if trajs else None,
            "Best trials beside the experiment's own gains",
            "No trajectory stored for the shown trials (no feasible trial).")
    values = [f"value_{o}" for o in objectives]
    best_rows = trials[trials["trial"].isin(list(best))].copy()
    best_rows["gains"] = [Path(gains.get(int(t), "")).name for t in best_rows["trial"]]
    top = done.sort_values([values[0], "trial"]).head(20) if len(done) else done
    constraints = [c for c in trials.columns if c.startswith("constraint_")]
    ids = list(dict.fromkeys(table["run_id"]))[:2000] if len(table) else [r for _, r in shown]
    html = env().get_template("tune.html.j2").render(
        title=title, settings=settings, sections=sections, multi=len(objectives) > 1,
        n={"trials": len(trials), "complete": len(done),
           "feasible": int(trials["feasible"].astype(bool).sum())},
        best=_trial_table(best_rows, ["trial", *values, *params, "gains"]),
        top=_trial_table(top, ["trial", "feasible", *values, *params, *constraints, "runs"]),
        provenance=render_provenance(command, load_runs(store, ids) if ids else pd.DataFrame(),
                                     grouped=True))
    return write_page(out_path, html)
