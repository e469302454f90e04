"""Write the super-twisting vs ``asmc`` comparison into docs/laws/super_twisting.md.

Usage: ``python tools/sta_table.py [--store DIR] [--check] [--page PATH]`` (default store
``./results``, page docs/laws/super_twisting.md).

Runs (or finds stored: the store deduplicates) two sweeps of the example plug-in law
``super_twisting`` (examples/nhstab-supertwisting, which must be installed) against the thesis's
``asmc`` with ``nhstab-run -m``: every thesis ASMC case (asmc_fl_1..3: the case's IC, ``asmc``
with the case's gains, super-twisting with its config's gains, no disturbance, 20 s as
``nhstab reproduce``) at every fidelity (each fidelity's default IC mapping: positional at
``thesis`` and ``chained``, chart at ``physical``; notes §1), once with the law evaluated at
every RK4 stage (``continuous``, the thesis's setting) and once held over 1 ms
(``sim.control=sampled``, a digital controller: where chattering shows). Then reads the stored
runs of the two sweeps and replaces the page's text between ``<!-- sta-comparison:start -->``
and ``<!-- sta-comparison:end -->`` with the tables and a summary computed from them.

``--check`` writes nothing: it exits 1, printing a diff, when the page's block differs from
what the stored runs give now (tests/test_plugins_doc.py runs it). The block carries no date or
source hash, so it drifts only when the numbers do.
"""

from __future__ import annotations

import argparse
import difflib
import math
import subprocess
import sys
import tempfile
from importlib import metadata
from pathlib import Path

import _reproduce
from readme_table import replace_block

PAGE = _reproduce.ROOT / "docs" / "laws" / "super_twisting.md"
MARKERS = ("<!-- sta-comparison:start -->", "<!-- sta-comparison:end -->")
EXAMPLE = _reproduce.ROOT / "examples" / "nhstab-supertwisting"
LAW, REFERENCE = "super_twisting", "asmc"
CASES = ("asmc_fl_1", "asmc_fl_2", "asmc_fl_3")
FIDELITIES = ("thesis", "chained", "physical")
HORIZON = 20.0  # s, as nhstab reproduce
SAMPLE_PERIOD = 0.001  # s, the digital controller of docs/laws/asmc.md's chattering note
#: sweep id -> (what the table calls the control mode, extra overrides)
SWEEPS = {
    "sta-vs-asmc-continuous": ("law evaluated at every RK4 stage (continuous)", ()),
    "sta-vs-asmc-sampled": (f"law held over T_s = {SAMPLE_PERIOD * 1e3:g} ms (sampled)",
                            ("sim.control=sampled", f"sim.sample_period={SAMPLE_PERIOD}")),
}
COLUMNS = ("case", "fidelity", "ic_mapping", "controller", "settling_s", "surface_settling_s1",
           "surface_settling_s2", "chattering_tv_v2", "peak_v1", "peak_v2", "peak_w",
           "peak_force", "final_norm")


def sweep_command(sweep_id: str, store: Path) -> list[str]:
    """The ``nhstab-run -m`` command of one comparison sweep (absolute paths)."""
    _, extra = SWEEPS[sweep_id]
    return [str(Path(sys.executable).parent / "nhstab-run"),
            "--config-dir", str(EXAMPLE / "conf"), "-m",
            "case=" + ",".join(CASES), f"controller={REFERENCE},{LAW}",
            "fidelity=" + ",".join(FIDELITIES), f"sim.horizon={HORIZON:g}", *extra,
            "hydra/sweeper=batched",
            f"sweep.id={sweep_id}", f"store.root={store}"]


def run_sweeps(store: Path) -> None:
    """Run both sweeps (stored runs are skipped) from a scratch directory (Hydra's multirun/
    output goes there, not into the repository). Exits on failure."""
    with tempfile.TemporaryDirectory() as scratch:
        for sweep_id in SWEEPS:
            cmd = sweep_command(sweep_id, store)
            proc = subprocess.run(cmd, cwd=scratch, capture_output=True, text=True)
            if proc.returncode != 0:
                sys.stderr.write(proc.stdout[-2000:] + proc.stderr[-4000:])
                raise SystemExit(f"sta_table: sweep {sweep_id} exited with {proc.returncode};"
                                 " nothing was written")


def load(store: Path, sweep_id: str):
    """The stored runs of one sweep, ordered by case, fidelity, law."""
    from nhstab.store import Store

    st = Store(store)
    ids = set(st.sweep_run_ids(sweep_id))
    runs = st.load_runs()
    runs = runs[runs["run_id"].isin(ids)].drop_duplicates("run_id", keep="last")
    if len(runs) != len(ids) or set(runs["status"]) != {"ok"}:
        raise SystemExit(f"sta_table: sweep {sweep_id}: {len(runs)} of {len(ids)} runs stored,"
                         f" statuses {sorted(set(runs['status']))}; expected all ok")
    order = {v: i for i, v in enumerate((*CASES, *FIDELITIES, REFERENCE, LAW))}
    return runs.sort_values(["case", "fidelity", "controller"],
                            key=lambda c: c.map(order)).reset_index(drop=True)


def _pairs(runs):
    """(asmc row, super-twisting row) per (case, fidelity), cases that start at the origin
    left out (they never move: every metric is 0)."""
    out = []
    for (case, fid), g in runs.groupby(["case", "fidelity"], sort=False):
        if bool(g["trivial_ic"].iloc[0]):
            continue
        ref = g[g["controller"] == REFERENCE].iloc[0]
        law = g[g["controller"] == LAW].iloc[0]
        out.append((case, fid, ref, law))
    return out


def _range(values) -> str:
    lo, hi = min(values), max(values)
    return f"{lo:.3g}" if f"{lo:.3g}" == f"{hi:.3g}" else f"{lo:.3g}–{hi:.3g}"


def summary(runs) -> list[str]:
    """What the table shows, computed from it (the cases that move; no hand-typed number)."""
    pairs = _pairs(runs)
    lines = []
    settled = [(c, f, r, s) for c, f, r, s in pairs if r["settled"] or s["settled"]]
    for c, f, r, s in settled:
        lines.append(f"{c} at {f}: asmc settles at {r['settling_s']:.4g} s, super-twisting at"
                     f" {s['settling_s']:.4g} s." if r["settled"] and s["settled"] else
                     f"{c} at {f}: only {'asmc' if r['settled'] else 'super-twisting'} settles.")
    for fid in FIDELITIES:
        at = [(r, s) for c, f, r, s in pairs if f == fid]
        if not at or any(r["settled"] or s["settled"] for r, s in at):
            continue
        s1_only = all(math.isfinite(x["surface_settling_s1"])
                      and not math.isfinite(x["surface_settling_s2"]) for pair in at for x in pair)
        lines.append(f"At {fid} neither law settles in any case that moves"
                     + (": s1 reaches 0 under both, s2 under neither (without the virtual"
                        " input w nothing holds x5 + x6; notes §1)." if s1_only else "."))
    tv = [r["chattering_tv_v2"] / s["chattering_tv_v2"] for c, f, r, s in pairs
          if s["chattering_tv_v2"] > 0]
    lines.append(f"TV(v2) of asmc / super-twisting: {_range(tv)}.")
    pv = [s["peak_v2"] / r["peak_v2"] for c, f, r, s in pairs if r["peak_v2"] > 0]
    lines.append(f"peak |v2| of super-twisting / asmc: {_range(pv)}.")
    pf = [s["peak_force"] / r["peak_force"] for c, f, r, s in pairs
          if f == "physical" and r["peak_force"] > 0]
    if pf:
        lines.append(f"peak force (physical) of super-twisting / asmc: {_range(pf)}.")
    return lines


def block(store: Path) -> str:
    """The page's generated block from the stored runs of both sweeps."""
    from reports.reproduction_files import to_markdown

    parts = [f"Written by `python tools/sta_table.py` from the stored runs of the sweeps"
             f" {', '.join(f'`{s}`' for s in SWEEPS)} ({len(CASES)} cases × {len(FIDELITIES)}"
             f" fidelities × 2 laws each, {HORIZON:g} s, RK4 at h = 1 ms). Ratios leave out"
             f" the cases that start at the origin.\n"]
    for sweep_id, (mode, _) in SWEEPS.items():
        runs = load(store, sweep_id)
        parts.append(f"\n**{mode}** (sweep `{sweep_id}`):\n\n")
        parts.extend(f"- {line}\n" for line in summary(runs))
        parts.append("\n" + to_markdown(runs, list(COLUMNS)))
    return "".join(parts)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--store", default="./results", help="results store (default ./results)")
    p.add_argument("--check", action="store_true",
                   help="write nothing; exit 1 if the page differs from the stored runs")
    p.add_argument("--page", default=str(PAGE), help=f"the page (default {PAGE.name})")
    a = p.parse_args(argv)
    page = Path(a.page)
    eps = {e.name for e in metadata.entry_points(group="nhstab.controllers")}
    if LAW not in eps:
        raise SystemExit(f"sta_table: the example plug-in law {LAW!r} is not installed"
                         f" (pip install -e {EXAMPLE.relative_to(_reproduce.ROOT)})")
    store = Path(a.store).resolve()
    run_sweeps(store)
    body = block(store)
    if a.check:
        text = page.read_text(encoding="utf-8")
        start, end = MARKERS
        shown = text.split(start, 1)[1].split(end, 1)[0].removeprefix("\n")
        if shown != body:
            sys.stdout.writelines(difflib.unified_diff(
                shown.splitlines(True), body.splitlines(True), f"{page.name} (page)",
                f"{page.name} (stored runs)"))
            print(f"sta_table: {page} differs from the stored runs;"
                  " run python tools/sta_table.py")
            return 1
        print(f"sta_table: {page.name} matches the stored runs")
        return 0
    replace_block(page, MARKERS, body)
    print(f"{page}: updated from the stored runs")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
