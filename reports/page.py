"""The page API every report uses: the template environment, a page's figures and sections,
the provenance block, and what a report reads of a run (its row, trajectory, config).

A report is one file: inline SVG figures, inline CSS, a tiny inline script, and nothing else:
no request to the network or to any other file. Templates are Jinja2 with autoescape on, so
config values and run names are escaped. Reports read the store (``Store.load_runs``,
``Store.load_trajectory``) and never simulate.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import jinja2
import pandas as pd
from markupsafe import Markup

import nhstab

from ._plot import norm_inf
from .figures import ARMS
from .tables import RUN_PROVENANCE, Table, frame_table

__all__ = ["RUN_PROVENANCE", "env", "write_page", "Section", "Figures", "inline_svg",
           "render_provenance", "provenance_groups", "load_runs", "run_trajectory",
           "settling_band", "link_length"]

@lru_cache(maxsize=1)
def env() -> jinja2.Environment:
    return jinja2.Environment(
        loader=jinja2.PackageLoader("reports", "templates"),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
    )


def write_page(out_path: str | Path, html: str) -> Path:
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    tmp.write_text(html, encoding="utf-8")
    tmp.replace(out)
    return out


def load_runs(store, run_ids: Sequence[str]) -> pd.DataFrame:
    """Rows of ``store.load_runs`` for ``run_ids``, in that order; unknown ids are an error."""
    run_ids = list(dict.fromkeys(str(r) for r in run_ids))
    if not run_ids:
        raise ValueError("no runs selected (the selection is empty)")
    runs = store.load_runs(run_ids=run_ids)
    runs = runs.drop_duplicates("run_id", keep="last").set_index("run_id", drop=False)
    missing = [r for r in run_ids if r not in runs.index]
    if missing:
        raise ValueError(f"run id(s) not in the store: {', '.join(missing[:10])}"
                         + (f" and {len(missing) - 10} more" if len(missing) > 10 else ""))
    return runs.loc[run_ids].reset_index(drop=True)


def run_trajectory(store, run_id: str) -> pd.DataFrame | None:
    try:
        traj = store.load_trajectory(run_id)
    except (KeyError, LookupError, FileNotFoundError):
        return None
    if traj is None or len(traj) == 0 or "t" not in traj.columns:
        return None
    return traj.sort_values("t", kind="stable").reset_index(drop=True)


def settling_band(row, traj: pd.DataFrame) -> float:
    """max(eps_rel·‖x(0)‖∞, eps_abs), the run's settling band, with eps_rel and eps_abs from its
    stored config (notes §6; the simulator's defaults 0.02 and 0.01 when the record has
    neither)."""
    x0 = float(norm_inf(traj.iloc[:1])[0]) if len(traj) else 0.0
    return max(_stored(row, "metrics", "eps_rel", 0.02) * x0,
               _stored(row, "metrics", "eps_abs", 0.01))


def _stored(row, section: str, key: str, default: float) -> float:
    """``key`` of the stored config's ``section`` (the record's ``config``, a dict or its JSON
    text), else the record's ``<section>_<key>``; ``default`` when neither is a finite number."""
    cfg = row.get("config")
    if isinstance(cfg, str):
        try:
            cfg = json.loads(cfg)
        except ValueError:
            cfg = None
    sec = cfg.get(section) if isinstance(cfg, dict) else None
    for v in (sec.get(key) if isinstance(sec, dict) else None, row.get(f"{section}_{key}")):
        try:
            f = float(v)
        except (TypeError, ValueError):
            continue
        if math.isfinite(f):
            return f
    return default


def link_length(row) -> tuple[float, str]:
    """Drawn passive-link length: 2d (free link) or l3 (PPR), from the run's config."""
    plant = "free_link" if str(row.get("plant")) == "free_link" else "ppr"
    cls, _, (name, factor) = ARMS[plant]
    v, note = _stored(row, "plant", name, math.nan), ""
    if math.isnan(v):  # the plant's default
        v = getattr(getattr(nhstab, cls)(), name)
        note = " (illustrative default; not in the record)"
    shown = f"{factor}{name}" if factor != 1 else name
    return factor * v, f"link length {shown} = {factor * v:.3g} m{note}"


def provenance_groups(runs: pd.DataFrame) -> Table:
    """Each distinct stored provenance (version, source hash, git SHA, dirty flag) of the
    runs with its run count, most runs first (the per-run ids are in the runs table)."""
    cols = [c for c in RUN_PROVENANCE if c in runs.columns and c != "experiment_hash"]
    if not cols:
        df = pd.DataFrame({"runs": [len(runs)]})
    else:
        keyed = runs[cols].astype(object).where(runs[cols].notna(), "—").astype(str)
        df = (keyed.groupby(cols, sort=True, dropna=False).size().rename("runs")
              .reset_index().sort_values("runs", ascending=False, kind="stable"))
    return frame_table(df.reset_index(drop=True), [*cols, "runs"])


def render_provenance(command: str, runs: pd.DataFrame, *, sweep_id: str | None = None,
                      extra: Sequence[str] = (), grouped: bool = False) -> dict[str, Any]:
    """The provenance block's template context: package version, source hash, git SHA, the
    ``command`` that made the report, the ``sweep_id`` the runs come from, and each run's id
    and stored provenance, with the ``extra`` columns beside it (e.g. case, fidelity); or, when
    ``grouped``, each distinct stored provenance once with its run count
    (:func:`provenance_groups`)."""
    sha, dirty = nhstab.git_revision()  # HEAD of the checkout holding nhstab
    if sha and dirty:
        sha += "+dirty"
    out = {
        "nhstab_version": nhstab.__version__,
        "source_hash": nhstab.source_hash(),
        "git_sha": sha or "unknown (not a git checkout)",
        "command": command,
        "sweep_id": sweep_id,
        "n_runs": len(runs),
    }
    if grouped:
        return {**out, "runs": provenance_groups(runs),
                "caption": "Code that produced the runs: each distinct stored provenance and"
                " its number of runs",
                "note": "The code the runs were stored with, each distinct version, source hash"
                " and git SHA once with its number of runs (each run's id is in the runs table"
                " and its download):"}
    cols = [c for c in dict.fromkeys([*extra, *RUN_PROVENANCE]) if c in runs.columns]
    return {**out, "runs": frame_table(runs, ["run_id", *cols]),
            "caption": "Stored runs and their provenance",
            "note": "Each run's id and the code that produced it, as stored with the run:"}


_ROOT_SVG = re.compile(r"<svg\b[^>]*>")


def inline_svg(svg: str, prefix: str, *, label: str = "") -> Markup:
    """A standalone matplotlib SVG made safe to inline in an HTML page.

    Drops the XML prolog, DOCTYPE, metadata, comments and namespace declarations (the HTML
    parser knows SVG; the namespace URIs would be the page's only ``http://`` strings), drops
    the global ``<style>`` (the page's CSS scopes it to figures), prefixes every element id with
    ``prefix`` so several figures never share one, and keeps the size and ``viewBox`` (the
    page's CSS shows it at the width of its column). ``prefix`` is unique per figure on the
    page (``[A-Za-z][A-Za-z0-9-]*``); ``label`` is the figure's accessible name (escaped).
    """
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9-]*", prefix):
        raise ValueError(f"inline_svg: bad id prefix {prefix!r}")
    root = _ROOT_SVG.search(svg)
    if root is None:
        raise ValueError("inline_svg: not an SVG document")
    s = svg[root.end():]
    s = re.sub(r"(<metadata>.*?</metadata>|<!--.*?-->|<style[^>]*>.*?</style>)\s*", "", s,
               flags=re.S)
    s = re.sub(r"<defs>\s*</defs>\s*", "", s)
    attrs = "".join(f' {m.group(1)}="{m.group(2)}"' for m in re.finditer(
        r'\s(width|height|viewBox)="([^"]+)"', root.group(0)))
    s = f'<svg{attrs} role="img" aria-label="{Markup.escape(label)}">' + s
    s = re.sub(r'\bid="([^"]+)"', rf'id="{prefix}-\1"', s)  # prefix: nothing to escape
    s = re.sub(r'((?:xlink:)?href)="#([^"]+)"', rf'\1="#{prefix}-\2"', s)
    s = re.sub(r"url\(#([^)]+)\)", rf"url(#{prefix}-\1)", s)
    return Markup(s.strip())


@dataclass
class Section:
    id: str
    title: str
    note: str = ""
    figures: list[dict] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)


@dataclass
class Figures:
    """Numbers figure ids across a page and inlines their SVG."""

    n: int = 0

    def make(self, svg: str, caption: str, thesis: str | None = None) -> dict:
        self.n += 1
        fid = f"fig{self.n}"
        return {"id": fid, "svg": inline_svg(svg, fid, label=caption), "caption": caption,
                "thesis": thesis}

    def add(self, section: Section, svg: str, caption: str, thesis: str | None = None) -> None:
        """:meth:`make` the figure and append it to ``section``."""
        section.figures.append(self.make(svg, caption, thesis))
