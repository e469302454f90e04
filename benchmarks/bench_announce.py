"""Issue 21: the compile time announced before a compile against the compile that follows.

    python benchmarks/bench_announce.py [--scenarios reproduce,plugin] [--rounds 1]
                                        [--json PATH]

Each scenario starts from an empty ``NUMBA_CACHE_DIR`` (so an empty kernel cache and no
recorded compile costs) and runs real commands, their stderr time-stamped line by line:

- ``reproduce``: a cold ``nhstab reproduce`` (``--horizon 0.05 --robustness-draws 0``: the
  full command's kernels, all compiled before its first run, with less simulation after);
- ``plugin``: ``nhstab-run`` of the built-in ``asmc`` on the free link, then of the example
  plug-in's ``super_twisting`` (examples/nhstab-supertwisting) on it: the first use of a new law
  on a machine that has compiled one kernel.

For each command that compiles: the announced seconds (``about N s``) against the wall seconds
from the announcement line to the last ``compiled`` line (the target: within ±30 %), and per
part (the loop, a law's, a plant's) the CPU seconds its estimate assumed (``nhstab.kernels``
before the command) against the CPU seconds it took (recorded by the compile). The 1-minute
load average is printed beside: on a loaded machine the wall time follows the load. Not a
test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

BIN = Path(sys.executable).parent
#: (label, command) of each scenario, run one after the other in one empty cache
SCENARIOS = {
    "reproduce": [("reproduce", [str(BIN / "nhstab"), "reproduce", "--store", "res", "--out",
                                 "rep", "--horizon", "0.05", "--robustness-draws", "0"])],
    "plugin": [(law, [str(BIN / "nhstab-run"), f"controller={law}", "plant=free_link",
                      "sim.horizon=0.05", "store.root=res"])
               for law in ("asmc", "super_twisting")],
}
_ANNOUNCED = re.compile(r"compiling the simulation kernel's parts (.*) \(first use.* about"
                        r" (\d+) s on (\d+) core")


def _costs(cache: Path) -> dict[str, float]:
    """The compile costs recorded in ``cache`` (nhstab.kernels.recorded_costs there)."""
    from nhstab import kernels

    old = os.environ.get("NUMBA_CACHE_DIR")
    os.environ["NUMBA_CACHE_DIR"] = str(cache)
    try:
        return kernels.recorded_costs()
    finally:
        os.environ["NUMBA_CACHE_DIR"] = old


def run(cmd: list[str], cwd: Path, cache: Path) -> dict:
    """Run ``cmd`` with its stderr time-stamped; what it announced and how long it took."""
    from nhstab import kernels

    before = _costs(cache)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    lines = [(time.perf_counter() - t0, line.rstrip()) for line in proc.stderr]
    rc = proc.wait()
    out = {"rc": rc, "wall_s": round(time.perf_counter() - t0, 1), "load_avg_1m": load0}
    said = [(t, _ANNOUNCED.search(line)) for t, line in lines]
    said = [(t, m) for t, m in said if m]
    if rc:
        out["stderr_tail"] = "\n".join(line for _, line in lines[-8:])
    if not said:
        return out
    t_said, m = said[0]
    names = m.group(1).split(", ")
    done = [t for t, line in lines if line.lstrip().startswith("compiled ")]
    after = _costs(cache)
    actual = (max(done) - t_said) if done else None
    out.update(announced_s=int(m.group(2)), workers=int(m.group(3)),
               actual_s=None if actual is None else round(actual, 1),
               ratio=None if actual is None else round(actual / int(m.group(2)), 2),
               kernels={n: {"announced_cpu_s": round(kernels.kernel_cost(n, before), 1),
                            "actual_cpu_s": after.get(n)} for n in names},
               load_avg_1m_after=os.getloadavg()[0])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="reproduce,plugin")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    rows = []
    for r in range(a.rounds):
        for scenario in a.scenarios.split(","):
            with tempfile.TemporaryDirectory(prefix="nhstab-announce-") as tmp:
                for label, cmd in SCENARIOS[scenario]:
                    row = {"round": r, "scenario": scenario, "command": label,
                           "utc": time.strftime("%H:%M:%S", time.gmtime()),
                           **run(cmd, Path(tmp), Path(tmp) / "numba")}
                    print(json.dumps(row), flush=True)
                    rows.append(row)
    for row in rows:
        if "announced_s" in row:
            ok = row["ratio"] is not None and 0.7 <= row["ratio"] <= 1.3
            print(f"{row['scenario']}/{row['command']}: announced {row['announced_s']} s,"
                  f" took {row['actual_s']} s ({row['ratio']}x, {'within' if ok else 'outside'}"
                  f" ±30 %) on {row['workers']} core(s), load {row['load_avg_1m']:.1f}")
            taken = [k["actual_cpu_s"] for k in row["kernels"].values()
                     if k["actual_cpu_s"] is not None]
            if row["scenario"] == "reproduce" and taken:
                from nhstab.kernels import part_kind

                for kind in ("loop", "law", "plant"):
                    cpu = [k["actual_cpu_s"] for n, k in row["kernels"].items()
                           if part_kind(n) == kind and k["actual_cpu_s"] is not None]
                    if cpu:
                        print(f"  mean CPU per {kind} part {sum(cpu) / len(cpu):.1f} s"
                              f" (nhstab.kernels.DEFAULT_PART_CPU_S[{kind!r}]'s measure)")
    if a.json:
        a.json.write_text(json.dumps({"machine": _common.machine(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
