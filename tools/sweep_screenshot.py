"""The sweep report example of docs/reports.md, from the command's real output.

Usage: ``python tools/sweep_screenshot.py [--store DIR] [--check]`` (default store
``./results``).

Runs docs/reports.md's 400-run example, two laws from the same 200 random initial conditions
at ``physical`` fidelity (:data:`COMMAND`; runs already stored are found, not re-run), from a
scratch directory with the store, a fixed sweep id and the page's path added. Then, from the
sweep's stored runs and the page it wrote:

* docs/reports.md between ``<!-- sweep-example:start -->`` and ``…:end -->``: the command and
  what its comparison table says (``reports.comparison.comparison_frame``);
* docs/img/sweep_report.png: the page in headless chromium at 1280 px, from its top to the
  end of the figures by group (as tools/screenshot.py, /usr/bin/chromium through Playwright);
* docs/img/sweep_report.table-sha256: the sha256 of the comparison table it shows, at the 4
  significant digits the page shows (last bits differ between CPUs).

``--check`` writes nothing tracked: it exits 1 when the docs' block or the screenshot's digest
differ from what the command gives now (tests/test_reports.py runs it).
"""

from __future__ import annotations

import argparse
import hashlib
import shlex
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import _reproduce
from readme_table import replace_block

DOC = _reproduce.ROOT / "docs" / "reports.md"
MARKERS = ("<!-- sweep-example:start -->", "<!-- sweep-example:end -->")
PNG = _reproduce.ROOT / "docs" / "img" / "sweep_report.png"
DIGEST = PNG.with_suffix(".table-sha256")
SWEEP = "two-laws-200-ics"
COMMAND = ["nhstab-run", "-m", "controller=sigma_process,backstepping", "fidelity=physical",
           "ic=random_box", "ic.seed=range(200)", "report.enabled=true",
           "+report.options.roa_axes=[ic_x,ic_theta]"]


def run_example(store: Path, page: Path) -> None:
    """The example command with the store, sweep id and page added, from a scratch directory
    (Hydra's output goes there, not into the repository). Exits on failure."""
    cmd = [str(Path(sys.executable).parent / COMMAND[0]), *COMMAND[1:],
           f"store.root={store}", f"sweep.id={SWEEP}", f"report.output={page}"]
    with tempfile.TemporaryDirectory() as scratch:
        proc = subprocess.run(cmd, cwd=scratch, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-2000:] + proc.stderr[-4000:])
        raise SystemExit(f"sweep_screenshot: the example exited with {proc.returncode};"
                         " nothing was written")


def comparison(store: Path):
    """The sweep's comparison table, grouped as its page groups it."""
    from nhstab.store import Store
    from reports.comparison import comparison_frame, group_keys

    st = Store(store)
    runs = st.load_runs(run_ids=list(st.sweep_run_ids(SWEEP)))
    return comparison_frame(runs, group_keys(runs))


def digest(frame) -> str:
    return hashlib.sha256(frame.to_csv(index=False, float_format="%.4g").encode()).hexdigest()


def block(frame) -> str:
    """The docs' paragraph: the command as a user types it, and what its table says."""
    def pct(v: float) -> str:
        return f"{100 * v:.1f}"

    groups = []
    for _, r in frame.iterrows():
        text = f"{r['group']}: {r['settled']} of {r['n']} settled"
        if r["left domain"]:
            text += f" and {r['left domain']} left the chart's domain"
        text += f", 95 % interval {pct(r['ci_low'])}–{pct(r['ci_high'])} %"
        if r["settled"]:
            text += (f", settling median {r['settling_median']:.3g} s,"
                     f" p95 {r['settling_p95']:.3g} s")
        groups.append(text)
    line = shlex.join(COMMAND)
    cut = line.index(" ic=random_box")
    words = (f"gives a comparison table of {len(frame)} rows ({'; '.join(groups)}), two"
             " settling-time ECDFs, and two panels of the runs settled within the horizon by"
             " initial condition, in which each law's 200 ICs stand on their own"
             " ([screenshot](img/sweep_report.png), written with this paragraph by"
             " `python tools/sweep_screenshot.py`).")
    return (f"\n    {line[:cut]} \\\n        {line[cut + 1:]}\n\n"
            + "\n".join(textwrap.wrap(  # "95 %" and the command on one line
                words.replace(" %", "\0%").replace("python tools", "python\0tools"), 100,
                break_on_hyphens=False)).replace("\0", " ") + "\n")


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--store", default="./results", help="results store (default ./results)")
    p.add_argument("--check", action="store_true",
                   help="write nothing tracked; exit 1 if the docs or the digest differ")
    a = p.parse_args(argv)
    store = Path(a.store).resolve()
    with tempfile.TemporaryDirectory() as out:
        page = Path(out) / "sweep_report.html"
        run_example(store, page)
        frame = comparison(store)
        body, sha = block(frame), digest(frame)
        if a.check:
            shown = DOC.read_text(encoding="utf-8").split(MARKERS[0], 1)[1]
            stale = [what for what, ok in (
                (f"{DOC.name}'s example",
                 shown.split(MARKERS[1], 1)[0].removeprefix("\n") == body),
                (f"{PNG.name}'s table",
                 DIGEST.exists() and DIGEST.read_text().split()[0] == sha)) if not ok]
            if stale:
                print(body, f"sweep_screenshot: {' and '.join(stale)}: not what the example"
                      " gives now; run python tools/sweep_screenshot.py")
                return 1
            print("sweep_screenshot: docs/reports.md and the screenshot's table match")
            return 0
        from screenshot import screenshot

        png = screenshot(page, until="#groups")
    PNG.write_bytes(png)
    DIGEST.write_text(sha + "\n", encoding="utf-8")
    replace_block(DOC, MARKERS, body)
    print(f"{PNG.relative_to(_reproduce.ROOT)} ({len(png)} bytes), {DIGEST.name} and"
          f" {DOC.name}: written")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
