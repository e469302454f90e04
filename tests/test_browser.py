"""The reproduction report in a real browser: Playwright driving Debian's chromium (issue 5).

Checks: zero console errors, zero network requests (every request is logged; only the page's
own file:// URL and data: URLs are allowed; any other is aborted and fails the test),
every figure a non-empty SVG, the verdict table's rows, sorting by a column header, the print
layout, and a screenshot (into a tmp path: no test writes tracked files; the README's
docs/img/report.png comes from ``python tools/screenshot.py``, from the command's real output).

Never runs ``playwright install``: it uses /usr/bin/chromium (``.ci/run`` installs it).
"""

from __future__ import annotations

import os
from dataclasses import replace

import numpy as np
import pytest
from playwright import sync_api
from reports_store import reproduction_specs, simulate_into, sweep_specs

import reports
from nhstab.store import Store
from reports import reproduction as R

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--no-first-run", "--disable-default-apps",
        "--disable-sync", "--disable-extensions"]

pytestmark = pytest.mark.skipif(not os.path.exists(CHROMIUM),
                                reason=f"{CHROMIUM} is missing (apt-get install -y chromium)")


@pytest.fixture(scope="module")
def page_file(tmp_path_factory):
    st = Store(tmp_path_factory.mktemp("store"))
    ids = simulate_into(st, reproduction_specs())
    runs = st.load_runs(where="run_id IN (" + ", ".join(f"'{r}'" for r in ids) + ")")
    table = R.reproduction_table(runs)
    out = reports.build_reproduction_report(st, table, ids, command="nhstab reproduce",
                                            out_path=tmp_path_factory.mktemp("out") / "r.html")
    return out, table


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        yield b
        b.close()


def _column(page, table_id: str, key: str) -> list[str]:
    return page.eval_on_selector(
        f"#{table_id}",
        """(t, key) => {
             const col = [...t.tHead.rows[0].cells].findIndex(th => th.dataset.key === key);
             return [...t.tBodies[0].rows].map(r => r.cells[col].dataset.value);
           }""", key)


def _sorted_ok(values: list[str], descending: bool) -> bool:
    nums = [float(v) for v in values if v != ""]
    empties = [v for v in values if v == ""]
    if values[len(nums):] != empties:  # empties (not settled, missing) last
        return False
    return nums == sorted(nums, reverse=descending)


def _open(browser, path, ready: str | None = "div.paged[data-ready]"):
    """A page loaded offline: (context, page, console errors, blocked requests, requests).

    Every request passes the route (file:// too): only the page itself and data: URLs may
    load; any other is aborted and recorded. ``ready``: a selector to wait for after load.
    """
    url = path.resolve().as_uri()
    ctx = browser.new_context(viewport={"width": 1280, "height": 900}, offline=True)
    page = ctx.new_page()
    errors, requests, foreign = [], [], []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("request", lambda r: requests.append(r.url))

    def route(r):
        if r.request.url == url or r.request.url.startswith("data:"):
            r.continue_()
        else:
            foreign.append(r.request.url)
            r.abort()

    ctx.route("**/*", route)
    page.goto(url, wait_until="load")
    if ready:
        page.wait_for_selector(ready, state="attached", timeout=20_000)
    return ctx, page, errors, foreign, requests


def test_reproduction_report_in_chromium(page_file, browser, tmp_path):
    path, table = page_file
    url = path.resolve().as_uri()
    ctx, page, errors, foreign, requests = _open(browser, path, ready=None)
    page.wait_for_timeout(200)  # late requests (favicon, fonts) would show up here

    assert errors == []
    assert foreign == [], f"requests outside the page: {foreign}"
    assert [u for u in requests if not u.startswith("data:")] == [url]

    # every figure is a non-empty SVG with drawn paths and a real size
    figs = page.eval_on_selector_all(
        "figure.fig svg",
        "els => els.map(s => [s.querySelectorAll('path').length,"
        " s.getBoundingClientRect().width, s.getBoundingClientRect().height])")
    assert len(figs) == 9  # one per case, asmcbf_fl_1's chattering v2, thesis fig. 5.13
    for n_paths, w, h in figs:
        assert n_paths > 20 and w > 300 and h > 100

    # the verdict table has one row per table row, in the table's order, with its verdicts
    rows = page.eval_on_selector(
        "#verdict-table",
        "t => [...t.tBodies[0].rows].map(r => [...r.cells].map(c => c.textContent.trim()))")
    keys = page.eval_on_selector(
        "#verdict-table", "t => [...t.tHead.rows[0].cells].map(th => th.dataset.key)")
    assert len(rows) == len(table) == 54
    for shown, (_, expected) in zip(rows, table.iterrows(), strict=True):
        cells = dict(zip(keys, shown, strict=True))
        assert (cells["case"], cells["controller"], cells["fidelity"], cells["verdict"]) == (
            expected["case"], expected["controller"], expected["fidelity"], expected["verdict"])

    # clicking a header sorts by it (numeric, empties last), clicking again reverses
    before = _column(page, "verdict-table", "settling_s")
    assert not _sorted_ok(before, False), "the unsorted column should not already be sorted"
    header = page.locator('#verdict-table th[data-key="settling_s"]')
    header.click()
    asc = _column(page, "verdict-table", "settling_s")
    assert sorted(asc) == sorted(before) and _sorted_ok(asc, False)
    assert header.get_attribute("aria-sort") == "ascending"
    header.click()
    desc = _column(page, "verdict-table", "settling_s")
    assert _sorted_ok(desc, True) and desc != asc
    assert header.get_attribute("aria-sort") == "descending"
    # text columns sort too (case names, alphabetically)
    page.locator('#verdict-table th[data-key="controller"]').click()
    ctrl = _column(page, "verdict-table", "controller")
    assert ctrl == sorted(ctrl, key=str.lower)

    page.screenshot(path=str(tmp_path / "report.png"), full_page=False)
    assert (tmp_path / "report.png").stat().st_size > 10_000

    # print layout: no navigation, tables not clipped
    page.emulate_media(media="print")
    assert not page.locator("nav").is_visible()
    assert page.eval_on_selector(".table-wrap", "e => getComputedStyle(e).overflowX") == "visible"
    page.emulate_media(media="screen")
    assert errors == [] and foreign == []
    ctx.close()


# --------------------------------------------------------------------------------------------
# A grouped sweep report (issue 16): figures per group, sorting, pagination, the filter
# --------------------------------------------------------------------------------------------
N_GROUPED = 40
PAGE = 10


@pytest.fixture(scope="module")
def grouped(tmp_path_factory):
    st = Store(tmp_path_factory.mktemp("grouped-store"))
    ids = simulate_into(st, sweep_specs(N_GROUPED, seed=5), sweep_id="g")
    st.write_sweep_manifest("g", ids, {"command": "test"})
    out_dir = tmp_path_factory.mktemp("grouped-out")
    page = reports.build_report(st, ids, title="grouped <b>sweep</b>", command="c",
                                out_path=out_dir / "g.html", sweep_id="g",
                                options={"page_size": PAGE, "roa_axes": ["ic_x", "ic_theta"]})
    half = len(ids) // 2
    # selections named as a user names them (SQL conditions): the names are no headers
    cmp = reports.build_compare_report(st, [("ic_seed < 100 AND sweep_id = 'g' (first half)",
                                             ids[:half]),
                                            ("ic_seed >= 100 AND sweep_id = 'g' (second half)",
                                             ids[half:])], title="halves",
                                       command="c", out_path=out_dir / "c.html",
                                       options={"page_size": PAGE})
    return st, ids, page, cmp




def _page_rows(page, table_id="runs-table"):
    return page.eval_on_selector(
        f"#{table_id}",
        "t => [...t.tBodies[0].rows].map(r => [...r.cells].map(c =>"
        " [c.dataset.value, c.textContent.trim()]))")


def test_grouped_sweep_report_in_chromium(grouped, browser, tmp_path):
    from reports.tables import format_value

    st, ids, path, _ = grouped
    runs = st.load_runs().set_index("run_id", drop=False)
    ctx, page, errors, foreign, _ = _open(browser, path)
    assert page.title() == "grouped <b>sweep</b>"  # escaped text, not markup

    # each group on its own: ECDF, success rate, ROA with one panel per group, bands
    figs = page.eval_on_selector_all(
        "#groups figure.fig svg",
        "els => els.map(s => [s.querySelectorAll('path').length,"
        " s.querySelectorAll('g[id$=\"-axes_1\"], g[id$=\"-axes_2\"], g[id$=\"-axes_3\"]')"
        ".length, s.getBoundingClientRect().width])")
    assert len(figs) == 4
    assert all(n > 20 and w > 300 for n, _, w in figs)
    assert figs[2][1] == 2  # region of attraction: a panel for thesis and one for chained
    comp = page.eval_on_selector(
        "#comparison-table", "t => [...t.tBodies[0].rows].map(r => r.cells[0].textContent)")
    assert comp == ["thesis", "chained"]

    # the comparison table sorts
    page.locator('#comparison-table th[data-key="success_rate"]').click()
    vals = page.eval_on_selector(
        "#comparison-table",
        "t => { const i = [...t.tHead.rows[0].cells].findIndex(h => h.dataset.key ==="
        " 'success_rate'); return [...t.tBodies[0].rows].map(r => +r.cells[i].dataset.value) }")
    assert vals == sorted(vals)

    # the per-run table is collapsed, and pages through every run
    assert page.eval_on_selector("details.runs", "d => d.open") is False
    page.locator("details.runs > summary").click()
    keys = page.eval_on_selector(
        "#runs-table", "t => [...t.tHead.rows[0].cells].map(th => th.dataset.key)")
    info = page.locator("div.paged .page-info")
    assert info.text_content() == f"page 1 of {N_GROUPED // PAGE} ({N_GROUPED} of {N_GROUPED} runs)"
    seen = []
    for k in range(N_GROUPED // PAGE):
        rows = _page_rows(page)
        assert len(rows) == PAGE
        seen += [dict(zip(keys, r, strict=True)) for r in rows]
        if k < N_GROUPED // PAGE - 1:
            page.locator("div.paged button.next").click()
    assert page.locator("div.paged button.next").is_disabled()
    assert [c["run_id"][1] for c in seen] == ids  # the sweep's order, each run once
    # every cell shows the stored value (4 digits) and keeps it exactly in data-value
    for c in seen:
        rec = runs.loc[c["run_id"][1]]
        for key, (value, text) in c.items():
            v = rec[key]
            if key == "settling_s" and not bool(rec["settled"]):
                assert (value, text) == ("", "not settled")
                continue
            assert text == format_value(key, v), (key, text, v)
            if isinstance(v, float) and np.isfinite(v):
                assert float(value) == v

    # sorting works across pages: ascending settling times, the unsettled last
    page.locator('#runs-table th[data-key="settling_s"]').click()
    settled = sorted(float(runs.loc[r, "settling_s"]) for r in ids if runs.loc[r, "settled"])
    first = [float(v) for v, _ in (r[keys.index("settling_s")] for r in _page_rows(page))]
    assert first == settled[:PAGE]
    page.locator('#runs-table th[data-key="settling_s"]').click()
    first = [float(v) for v, _ in (r[keys.index("settling_s")] for r in _page_rows(page))]
    assert first == sorted(settled, reverse=True)[:PAGE]

    # the filter keeps the rows that contain its text
    n_ns = sum(not bool(runs.loc[r, "settled"]) for r in ids)
    page.locator("div.paged input.filter").fill("not settled")
    assert info.text_content().endswith(f"({n_ns} of {N_GROUPED} runs)")
    rows = _page_rows(page)
    assert len(rows) == min(n_ns, PAGE)
    assert all(r[keys.index("settling_s")][1] == "not settled" for r in rows)
    page.locator("div.paged input.filter").fill("")
    assert info.text_content().startswith("page 1 of")

    page.screenshot(path=str(tmp_path / "grouped.png"), full_page=True)
    assert (tmp_path / "grouped.png").stat().st_size > 10_000
    assert errors == [] and foreign == []
    ctx.close()


#: run ids that read as numbers: 16 hex digits can be all digits, or digits around one "e"
NUMBER_LIKE_IDS = ("89001e0656215850", "1234567890123456", "0000000000000e01")


def test_run_ids_that_look_like_numbers_stay_text(grouped, browser, tmp_path):
    """A run id is text in every cell and sort, whatever its digits (the paged table once
    showed "89001e0656215850" as Infinity: its script parsed every number-like text)."""
    import base64
    import gzip
    import re

    _, ids, path, _ = grouped
    html = path.read_text(encoding="utf-8")
    m = re.search(r"data:application/gzip;base64,([A-Za-z0-9+/=]+)", html)
    csv = gzip.decompress(base64.b64decode(m.group(1))).decode()
    for old, new in zip(ids, NUMBER_LIKE_IDS, strict=False):
        assert csv.count(old) == 1
        csv = csv.replace(old, new)
    planted = base64.b64encode(gzip.compress(csv.encode(), mtime=0)).decode()
    out = tmp_path / "planted.html"
    out.write_text(html.replace(m.group(1), planted), encoding="utf-8")
    ctx, page, errors, foreign, _ = _open(browser, out)
    page.locator("details.runs > summary").click()
    shown = lambda: page.eval_on_selector(  # noqa: E731
        "#runs-table", "t => [...t.tBodies[0].rows].map(r => [...r.cells].filter((c, i) =>"
        " t.tHead.rows[0].cells[i].dataset.key === 'run_id').map(c => c.textContent)[0])")
    assert shown()[:3] == list(NUMBER_LIKE_IDS)
    page.locator('#runs-table th[data-key="run_id"]').click()  # text order, not by value
    every = sorted([*NUMBER_LIKE_IDS, *ids[3:]])
    assert shown() == every[:PAGE]
    assert errors == [] and foreign == []
    ctx.close()


def test_compare_report_in_chromium(grouped, browser):
    _, _, _, path = grouped
    ctx, page, errors, foreign, _ = _open(browser, path)
    page.wait_for_function("document.querySelectorAll('div.paged[data-ready]').length === 2")
    groups = page.eval_on_selector_all("#difference-table tbody tr td:first-child",
                                       "cs => [...new Set(cs.map(c => c.textContent))]")
    assert len(groups) == 2  # thesis, chained
    # at 1280 px one side above the other (a comparison table needs ~1000 px, issue 25); on a
    # wider screen the two sides stand next to each other
    a = page.locator(".side").nth(0).bounding_box()
    b = page.locator(".side").nth(1).bounding_box()
    assert a["y"] + a["height"] <= b["y"] and abs(a["x"] - b["x"]) < 1
    page.set_viewport_size({"width": 1700, "height": 900})
    a = page.locator(".side").nth(0).bounding_box()
    b = page.locator(".side").nth(1).bounding_box()
    assert a["x"] + a["width"] <= b["x"] and abs(a["y"] - b["y"]) < 1
    assert page.locator(".side figure.fig svg").count() == 8
    assert errors == [] and foreign == []
    ctx.close()


#: the per-run data tables: many columns by design, they scroll inside their frame (the key
#: columns first); every other table fits the page at 1280 px
#: tables of data that scroll inside their frame by design: a row per run, or (the robustness
#: report's "margin-<family>" tables) a column per level of the grid
DATA_TABLES = ("runs-table", "summary-table", "verdict-table", "margin-")


@pytest.fixture(scope="module")
def every_kind(page_file, grouped, tmp_path_factory):
    """A page of each report kind: reproduction, sweep, side by side, a few runs, robustness."""
    from test_robustness_report import planted_study

    from reports.robustness_report import render

    st, ids, sweep, cmp = grouped
    out = tmp_path_factory.mktemp("kinds")
    few = reports.build_report(st, ids[:3], title="few", command="c", out_path=out / "f.html")
    rob = render(planted_study(), out / "rob", command="nhstab robustness")
    # two laws at physical fidelity (docs/reports.md's example): the widest comparison table,
    # with the force columns and an outcome column of its own
    phys = [replace(s, fidelity="physical", law=law, adaptation=None if law == "sigma_process"
                    else s.adaptation) for s in sweep_specs(8, seed=3)
            for law in ("sigma_process", s.law)]
    phys_ids = simulate_into(Store(out / "phys"), phys, trajectories=False, sweep_id="p")
    physical = reports.build_report(Store(out / "phys"), phys_ids, title="physical",
                                    command="c", out_path=out / "p.html")
    return {"reproduction": page_file[0], "sweep": sweep, "compare": cmp, "few": few,
            "robustness": rob, "sweep-physical": physical}


@pytest.mark.parametrize("kind", ["reproduction", "sweep", "compare", "few", "robustness",
                                  "sweep-physical"])
def test_no_report_overflows_at_1280_px(every_kind, browser, kind):
    """Issue 25: at 1280 px tables were cut on the right (the comparison table's "max |θ|
    median", the side-by-side tables), figures used two thirds of the width with small text,
    and captions showed literal backticks."""
    ctx, page, errors, foreign, _ = _open(browser, every_kind[kind], ready=None)
    got = page.evaluate(r"""() => {
      const cut = [];
      for (const w of document.querySelectorAll('.table-wrap')) {
        const t = w.querySelector('table');
        if (w.scrollWidth > w.clientWidth + 1) cut.push(t ? t.id : w.className);
      }
      const figs = [...document.querySelectorAll('figure.fig svg')].map(s => {
        const vb = s.viewBox.baseVal, r = s.getBoundingClientRect();
        return [r.width / s.closest('figure').getBoundingClientRect().width, r.width / vb.width];
      });
      const caps = [...document.querySelectorAll('figcaption')].map(c => c.textContent);
      const split = [];  // a header's |θ|, |v₂| on two lines
      for (const th of document.querySelectorAll('th')) {
        const node = th.firstChild;
        for (const m of node && node.nodeType === 3 ? node.data.matchAll(/\|[^|\s]+\|/g) : []) {
          const r = document.createRange();
          r.setStart(node, m.index);
          r.setEnd(node, m.index + m[0].length);
          if (r.getClientRects().length > 1) split.push(node.data);
        }
      }
      return {page: document.documentElement.scrollWidth, cut, figs, caps, split};
    }""")
    ctx.close()
    assert got["page"] <= 1280
    assert [t for t in got["cut"] if not t.startswith(DATA_TABLES)] == []
    assert got["figs"] and all(share > 0.95 for share, _ in got["figs"]), got["figs"]
    # 7 pt legend text (reports/_plot.py) at >= 1.6 px per pt: >= 11 px on the screen
    assert all(px_per_pt >= 1.6 for _, px_per_pt in got["figs"]), got["figs"]
    assert not [c for c in got["caps"] if "`" in c]
    assert got["split"] == []
