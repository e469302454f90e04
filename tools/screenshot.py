"""Screenshot the report ``nhstab reproduce`` writes, for the README (docs/img/report.png).

Usage: ``python tools/screenshot.py [--store DIR] [--out DIR]`` (defaults ``./results``,
``./reproduction``). Runs ``nhstab reproduce`` (stored runs are found, not re-run), opens its
``report.html`` in headless chromium (/usr/bin/chromium through Playwright; never
``playwright install``) at 1280 × 1200 px, and writes the top of the page to
docs/img/report.png and, beside it, docs/img/report.table-sha256: the sha256 of the table it
shows (``reports.reproduction_files.table_digest``). tests/test_reproduce.py checks that digest
against the table the command produces now.
"""

from __future__ import annotations

import io
import sys

import _reproduce

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--no-first-run", "--disable-default-apps",
        "--disable-sync", "--disable-extensions"]
PNG = _reproduce.ROOT / "docs" / "img" / "report.png"
DIGEST = _reproduce.ROOT / "docs" / "img" / "report.table-sha256"
WIDTH, HEIGHT = 1280, 1200


def screenshot(html_path, until: str | None = None) -> bytes:
    """PNG of the top WIDTH × HEIGHT px of a page (with ``until``, a CSS selector: from its top
    to the end of that element), quantized to 64 colours (small in git)."""
    from PIL import Image  # pillow comes with matplotlib
    from playwright import sync_api

    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        try:
            ctx = browser.new_context(viewport={"width": WIDTH, "height": HEIGHT},
                                      offline=True)
            page = ctx.new_page()
            page.goto(html_path.resolve().as_uri(), wait_until="load")
            box = page.locator(until).bounding_box() if until else None
            png = page.screenshot(full_page=box is not None, clip=box and {
                "x": 0, "y": 0, "width": WIDTH, "height": box["y"] + box["height"]})
        finally:
            browser.close()
    # octree keeps a colour a few pixels use (median cut merged the pink "left domain"
    # markers into the orange "not settled" ones)
    img = Image.open(io.BytesIO(png)).convert("RGB").quantize(
        colors=64, method=Image.Quantize.FASTOCTREE, dither=Image.NONE)
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def main(argv: list[str]) -> None:
    store, out = _reproduce.args(argv, __doc__.split("\n\n")[0])
    _reproduce.run_reproduce(store, out)

    import pandas as pd

    from reports.reproduction_files import table_digest

    out_dir = _reproduce.ROOT / out
    png = screenshot(out_dir / "report.html")
    PNG.parent.mkdir(parents=True, exist_ok=True)
    PNG.write_bytes(png)
    DIGEST.write_text(table_digest(pd.read_csv(out_dir / "reproduction.csv")) + "\n",
                      encoding="utf-8")
    print(f"{PNG.relative_to(_reproduce.ROOT)} ({len(png)} bytes) and"
          f" {DIGEST.relative_to(_reproduce.ROOT)}: written")


if __name__ == "__main__":
    main(sys.argv[1:])
