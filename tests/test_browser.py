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

import pytest
from playwright import sync_api
from reports_store import reproduction_specs, simulate_into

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


def test_reproduction_report_in_chromium(page_file, browser, tmp_path):
    path, table = page_file
    url = path.resolve().as_uri()
    ctx = browser.new_context(viewport={"width": 1280, "height": 900}, offline=True)
    page = ctx.new_page()
    errors, requests, foreign = [], [], []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))

    page.on("request", lambda r: requests.append(r.url))

    def route(r):  # every request passes here (file:// too): only the page itself may load
        if r.request.url == url or r.request.url.startswith("data:"):
            r.continue_()
        else:
            foreign.append(r.request.url)
            r.abort()

    ctx.route("**/*", route)
    page.goto(url, wait_until="load")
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
