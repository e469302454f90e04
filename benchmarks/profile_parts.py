"""Issue 21: where target 1's time goes inside the compiled loop and parts, by ``perf``.

    python benchmarks/profile_parts.py [--runs 512] [--horizon 4] [--repeat 6] [--top 12]
                                       [--json PATH]

Runs target 1's problem (asmc_bf, thesis fidelity and disturbances, RK4, h = 1 ms, all
metrics, one numba thread) through ``nhstab.simulate`` under ``perf record -F 1999``, then maps
every sample in numba's compiled code onto the function it fell in (the batch-major loop
``run_chunk``, the law's and the plant's parts) and, inside each, onto its innermost loop (a
backward jump in the disassembly), with that loop's packed (``ymm ...pd``) and scalar
(``...sd``) double operations. Needs ``perf`` and ``objdump``; the numba cache is filled first
in a process of its own, so the profiled one loads every part from it.

numba keeps no address map of the code it loads from its cache, so the profiled process keeps
each part's object code as numba loads it (:func:`capture_object_code`, the one use of numba's
private ``CPUCodeLibrary._unserialize``; tests/test_profile_parts.py checks it still works),
reads the symbols of each object with ``nm`` and asks numba for their addresses. Not a test:
nothing is asserted about speed.
"""

from __future__ import annotations

import argparse
import bisect
import collections
import functools
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_CHILD = "NHSTAB_PROFILE_PARTS_CHILD"


def capture_object_code() -> dict[int, bytes]:
    """From now on, keep the object code of every library numba loads from its cache, by the
    library's ``id``: a wrapper of numba's private ``CPUCodeLibrary._unserialize``."""
    from numba.core import codegen

    kept: dict[int, bytes] = {}
    original = codegen.CPUCodeLibrary._unserialize.__func__

    def unserialize(cls, cg, state):
        lib = original(cls, cg, state)
        if state[1] == "object":
            kept[id(lib)] = state[2][0]
        return lib

    codegen.CPUCodeLibrary._unserialize = classmethod(unserialize)
    return kept


def symbols(kept: dict[int, bytes], out_dir: Path) -> list[dict]:
    """Every compiled function of nhstab's loaded parts: its part, symbol, address, size and
    the object file it was written to (for the disassembly)."""
    from numba.core.registry import CPUDispatcher

    rows = []
    for mod in [m for m in list(sys.modules.values()) if m is not None]:
        for obj in list(vars(mod).values()):
            if not (isinstance(obj, CPUDispatcher)
                    and obj.py_func.__module__.startswith("nhstab_")):
                continue
            for i, cres in enumerate(obj.overloads.values()):
                code = kept.get(id(cres.library))
                if code is None:
                    continue
                path = out_dir / f"{obj.py_func.__module__}.{obj.py_func.__name__}.{i}.o"
                path.write_bytes(code)
                nm = subprocess.run(["nm", "-S", "--defined-only", str(path)],
                                    capture_output=True, text=True, check=True).stdout
                for line in nm.splitlines():
                    parts = line.split()
                    if len(parts) == 4 and parts[2] in "tT":
                        rows.append({"part": obj.py_func.__name__, "symbol": parts[3],
                                     "offset": int(parts[0], 16), "size": int(parts[1], 16),
                                     "address": cres.library.get_pointer_to_function(parts[3]),
                                     "object": str(path)})
    return rows


def _child(args) -> None:
    import numba

    numba.set_num_threads(1)
    kept = capture_object_code()
    run = _common.target1(args.runs, horizon=args.horizon)
    run()  # loads every part from the cache
    out = Path(os.environ[_CHILD])
    json.dump(symbols(kept, out), (out / "symbols.json").open("w"))
    for _ in range(args.repeat):
        run()


@functools.cache
def _instructions(obj: str) -> tuple[list[int], list[str]]:
    """The addresses and the instructions of an object file's disassembly (read once)."""
    dis = subprocess.run(["objdump", "-d", "--no-show-raw-insn", obj], capture_output=True,
                         text=True, check=True).stdout
    ins = [(int(m.group(1), 16), m.group(2)) for m in
           (re.match(r"\s+([0-9a-f]+):\s+(.*)", line) for line in dis.splitlines()) if m]
    return [a for a, _ in ins], [t for _, t in ins]


def _loops(obj: str, symbol: dict) -> list[tuple[int, int, str]]:
    """(start, end, text) of the backward jumps' ranges in a function's disassembly."""
    addrs, texts = _instructions(obj)
    lo = bisect.bisect_left(addrs, symbol["offset"])
    hi = bisect.bisect_left(addrs, symbol["offset"] + symbol["size"])
    loops = []
    for k in range(lo, hi):
        m = re.match(r"j\w+\s+([0-9a-f]+)", texts[k])
        if m and int(m.group(1), 16) < addrs[k]:
            start = int(m.group(1), 16)
            body = texts[bisect.bisect_left(addrs, start):k + 1]
            packed = sum(bool(re.match(r"v\w+pd\b", t)) and "ymm" in t for t in body)
            scalar = sum(bool(re.match(r"v?(add|sub|mul|div|f\w*madd\w*|f\w*msub\w*|max|min|"
                                       r"sqrt)sd\b", t)) for t in body)
            loops.append((start, addrs[k], f"{len(body)} instructions, {packed} packed, "
                                           f"{scalar} scalar"))
    return loops


def profile(args) -> dict:
    """Fill the cache, run the child under perf, map its samples."""
    work = Path(tempfile.mkdtemp(prefix="nhstab-profile-"))
    subprocess.run([sys.executable, __file__, "--runs", "8", "--horizon", "0.01",
                    "--repeat", "0", "--warm-only"], check=True)
    data = work / "perf.data"
    subprocess.run(["perf", "record", "-q", "-F", "1999", "-o", str(data), sys.executable,
                    __file__, *sys.argv[1:]], check=True, env={**os.environ, _CHILD: str(work)})
    ips = subprocess.run(["perf", "script", "-i", str(data), "-F", "ip,dso"],
                         capture_output=True, text=True, check=True).stdout.splitlines()
    syms = sorted(json.load((work / "symbols.json").open()), key=lambda s: s["address"])
    starts = [s["address"] for s in syms]
    by_sym: collections.Counter = collections.Counter()
    jit = 0
    for line in ips:
        fields = line.split()
        if not fields or ("JIT" not in line and "perf-" not in line and "unknown" not in line):
            continue
        jit += 1
        ip = int(fields[0], 16)
        i = bisect.bisect_right(starts, ip) - 1
        if i >= 0 and ip < syms[i]["address"] + syms[i]["size"]:
            by_sym[(i, ip - syms[i]["address"] + syms[i]["offset"])] += 1
    parts: collections.Counter = collections.Counter()
    loops: collections.Counter = collections.Counter()
    loop_text = {}
    cache: dict[int, list] = {}
    for (i, off), n in by_sym.items():
        s = syms[i]
        parts[s["part"]] += n
        if i not in cache:
            cache[i] = _loops(s["object"], s)
        inner = min((lp for lp in cache[i] if lp[0] <= off <= lp[1]),
                    key=lambda lp: lp[1] - lp[0], default=None)
        # a loop is its range: several backward jumps can share a start
        key = (s["part"], *(inner[:2] if inner else (-1, -1)))
        loops[key] += n
        loop_text[key] = inner[2] if inner else "outside any loop"
    shutil.rmtree(work, ignore_errors=True)
    return {"samples_in_compiled_code": jit,
            "parts": {p: n / jit for p, n in parts.most_common()},
            "loops": [{"part": p, "loop_at": f"{a:#x}-{b:#x}", "share": n / jit,
                       "ops": loop_text[(p, a, b)]}
                      for (p, a, b), n in loops.most_common(args.top)]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=512)
    ap.add_argument("--horizon", type=float, default=4.0)
    ap.add_argument("--repeat", type=int, default=6)
    ap.add_argument("--top", type=int, default=12)
    ap.add_argument("--json")
    ap.add_argument("--warm-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.warm_only:
        _common.target1(args.runs, horizon=args.horizon)()
        return
    if os.environ.get(_CHILD):
        _child(args)
        return
    for tool in ("perf", "objdump", "nm"):
        if shutil.which(tool) is None:
            sys.exit(f"profile_parts: needs {tool}")
    res = {"machine": _common.machine(), "args": vars(args), **profile(args)}
    _common.header("share of the samples in compiled code, per part")
    for p, share in res["parts"].items():
        print(f"  {100 * share:5.1f} %  {p}")
    print("# per innermost loop")
    for lp in res["loops"]:
        print(f"  {100 * lp['share']:5.1f} %  {lp['part']:<18} {lp['loop_at']:>15}  {lp['ops']}")
    _common.write_json(args.json, res)


if __name__ == "__main__":
    main()
