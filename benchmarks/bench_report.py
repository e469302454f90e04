"""Sweep-report benchmark (issue 16): a 10,000-run sweep's report, against its references.

    python benchmarks/bench_report.py --store DIR --sweep ID [--repeat 3] [--json r.json]

Targets (docs/reports.md, "Speed"): the HTML at most 3 MB; ``nhstab report --sweep ID`` at most
1.5x the time of the ``nhstab query`` that reads the same runs plus the figures' own drawing;
the page open in headless chromium (Debian's /usr/bin/chromium through Playwright) in at most
3 s, "open" meaning the load event *and* the per-run table filled from its embedded download.

Measured side by side in one run of this script, interleaved per repeat (this VM's speed drifts
up to 2x within an hour, and other processes load it): each repeat times

1. ``nhstab query "SELECT * FROM runs WHERE sweep_id = 'ID'" --format csv -o FILE`` (a process,
   like the report),
1b. ``nhstab query`` of the quantiles the report's bands read from the trajectories (the issue's
   reference reads the runs only; this one also reads what the report reads beyond them),
2. the figures' own drawing: the report's figure functions on their precomputed inputs
   (comparison rows, group labels, DuckDB bands), in this process,
3. ``nhstab report --sweep ID -o FILE`` (a process),
4. opening the page in chromium (a fresh browser context per repeat).

The store is any store holding the sweep; docs/reports.md says how the measured one was made.
Every timing is printed with the share of the CPUs other processes used meanwhile. Nothing is
asserted: this is not a test.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import LoadMonitor, header, stats, table, write_json

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
CHROMIUM = "/usr/bin/chromium"


def _proc(cmd: list[str]) -> None:
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)


def _figures(store, sweep: str):
    """A function that draws the report's figures of the sweep from precomputed inputs."""
    import reports
    from reports import comparison as C
    from reports import sweep_figures as S
    from reports._groups import auto_roa, grouped
    from reports.sweep_report import ReportOptions

    ids = reports.select_runs(store, sweep=sweep)
    runs = store.load_runs(f"sweep_id = '{sweep}'").set_index("run_id").loc[ids].reset_index()
    g = grouped(runs, ReportOptions())
    bands = C.trajectory_bands(store, runs, g.labels)
    axes = auto_roa(runs)
    settling = g.settling()

    def draw() -> int:
        svgs = [S.settling_ecdf(settling), S.success_interval_figure(g.frame)]
        if axes:
            svgs.append(S.roa_panels(runs, g.labels, *axes, order=g.order))
        if not bands.empty:
            svgs.append(S.band_figure(bands, order=g.order))
        return sum(len(s) for s in svgs)

    return draw, len(runs), len(g.frame)


def _open_in_chromium(browser, path: Path) -> dict:
    ctx = browser.new_context(viewport={"width": 1280, "height": 900}, offline=True)
    page = ctx.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    t0 = time.perf_counter()
    page.goto(path.resolve().as_uri(), wait_until="load")
    t_load = time.perf_counter() - t0
    page.wait_for_selector("div.paged[data-ready]", state="attached", timeout=60_000)
    t_ready = time.perf_counter() - t0
    ctx.close()
    return {"load_s": t_load, "ready_s": t_ready, "errors": errors}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--sweep", required=True)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json")
    a = ap.parse_args(argv)

    from playwright import sync_api

    from nhstab.store import Store

    header("sweep report (issue 16)")
    store = Store(a.store)
    draw, n_runs, n_groups = _figures(store, a.sweep)
    tmp = Path(tempfile.mkdtemp(prefix="bench_report_"))
    page = tmp / "report.html"
    q = [str(BIN / "nhstab"), "query", f"SELECT * FROM runs WHERE sweep_id = '{a.sweep}'",
         "--format", "csv", "-o", str(tmp / "runs.csv"), "--store", a.store]
    # the same quantiles the report's bands read, as one query (grouped by the law here)
    qb = [str(BIN / "nhstab"), "query",
          "SELECT r.controller, least(floor(tr.t / (10.0 / 600)), 599) AS bin, count(*),"
          " quantile_cont(greatest(abs(x1), abs(x2), abs(x3), abs(x4), abs(x5), abs(x6)),"
          " [0.1, 0.5, 0.9]), quantile_cont(tr.v1, [0.1, 0.5, 0.9]),"
          " quantile_cont(tr.v2, [0.1, 0.5, 0.9]) FROM trajectories tr JOIN runs r"
          f" ON tr.run_id = r.run_id WHERE r.sweep_id = '{a.sweep}' GROUP BY 1, 2",
          "--format", "csv", "-o", str(tmp / "bands.csv"), "--store", a.store]
    r = [str(BIN / "nhstab"), "report", "--sweep", a.sweep, "-o", str(page), "--store", a.store]
    res = {k: ([], []) for k in ("query", "query_bands", "figures", "report", "open_load",
                                 "open_ready")}
    errors = []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                                    args=["--no-sandbox", "--disable-gpu"])
        for _ in range(a.repeat):
            for name, fn in (("query", lambda: _proc(q)), ("query_bands", lambda: _proc(qb)),
                             ("figures", draw),
                             ("report", lambda: _proc(r))):
                with LoadMonitor() as mon:
                    fn()
                res[name][0].append(mon.result["wall_s"])
                res[name][1].append(mon.result)
            with LoadMonitor() as mon:
                o = _open_in_chromium(browser, page)
            errors += o["errors"]
            for k in ("load", "ready"):
                res[f"open_{k}"][0].append(o[f"{k}_s"])
                res[f"open_{k}"][1].append(mon.result)
        browser.close()
    out = {k: stats(*v) for k, v in res.items()}
    size = page.stat().st_size
    ref = [qs + fs for qs, fs in zip(res["query"][0], res["figures"][0], strict=True)]
    ratios = [rep / rf for rep, rf in zip(res["report"][0], ref, strict=True)]
    ref2 = [x + b for x, b in zip(ref, res["query_bands"][0], strict=True)]
    ratios2 = [rep / rf for rep, rf in zip(res["report"][0], ref2, strict=True)]
    rows = [{"measure": k, "best_s": v["min_s"], "median_s": v["median_s"],
             "others_max": f"{v.get('others_max', float('nan')):.0%}"} for k, v in out.items()]
    print(f"# {n_runs} runs in {n_groups} groups; HTML {size / 1e6:.2f} MB"
          f" ({size} bytes); chromium page errors: {errors or 'none'}")
    table(rows, ["measure", "best_s", "median_s", "others_max"])
    print(f"# report / (query + figures), per repeat: {', '.join(f'{x:.2f}' for x in ratios)}"
          f" (target <= 1.5)")
    print(f"# report / (query + bands query + figures): {', '.join(f'{x:.2f}' for x in ratios2)}")
    write_json(a.json, {"runs": n_runs, "groups": n_groups, "html_bytes": size,
                        "ratio_report_over_query_plus_figures": ratios,
                        "ratio_report_over_query_bands_plus_figures": ratios2, "timings": out,
                        "page_errors": errors, "command": " ".join([sys.executable, *sys.argv])})
    os.remove(page)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
