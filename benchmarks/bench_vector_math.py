"""Issue 21, item 3: numba's vector math (Intel SVML) against libm, on a batch-major loop of
``physical``-fidelity math.

    python benchmarks/bench_vector_math.py [--runs 512] [--steps 2000] [--repeat 5] [--json PATH]

At ``physical`` fidelity the chart and the input map call sin, cos, tan and atan2 once per step
per run. The loop here has that shape: the step loop outside, one pass over ``--runs`` runs in
``[channel, run]`` arrays per step, the body (:func:`_pass`) straight-line: the chart-like
functions of three channels (technical notes §1: θ → sin θ, cos θ, tan θ; an angle back by
atan2), the result fed back as the next step's state so nothing is optimized away.

The script runs itself twice in subprocesses, ``NUMBA_DISABLE_INTEL_SVML`` = 1 and 0 (each with
its own empty ``NUMBA_CACHE_DIR``), and reports for each: ``numba.config.USING_SVML``,
llvmlite's ``has_svml()``, the packed/scalar double operations and the vector-math calls in the
compiled body (``inspect_asm``), the best time; then the largest difference of the two runs'
final states in units in the last place and relative. SVML is used only when numba finds
``libsvml.so`` (``pip install intel-cmplr-lib-rt``) *and* llvmlite's LLVM was built with the SVML
patch. Not a test: nothing is asserted.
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

import numpy as np


def _child(runs: int, steps: int, repeat: int, out: Path) -> None:
    import llvmlite.binding as llb
    import numba
    from numba import njit

    @njit(error_model="numpy")
    def _pass(X, h):
        for j in range(X.shape[1]):
            th = X[0, j]
            s, c, t = np.sin(th), np.cos(th), np.tan(0.5 * th)
            a = np.arctan2(X[1, j] * s + X[2, j], c + 2.0)
            X[0, j] = th + h * (a - th + 0.1 * t)
            X[1, j] = X[1, j] + h * (c * X[2, j] - s * X[1, j])
            X[2, j] = X[2, j] + h * (s - 0.5 * X[2, j])

    @njit
    def loop(X, h, steps):
        for _ in range(steps):
            _pass(X, h)

    rng = np.random.default_rng(0)
    X0 = rng.uniform(-1.0, 1.0, size=(3, runs))
    X = X0.copy()
    loop(X, 1e-3, 1)  # compile
    best = np.inf
    for _ in range(repeat):
        X = X0.copy()
        t0 = time.perf_counter()
        loop(X, 1e-3, steps)
        best = min(best, time.perf_counter() - t0)
    asm = next(iter(_pass.inspect_asm().values()))
    ops = re.findall(r"^\s*(v?[a-z0-9]+)\s+([^\n]*)$", asm, flags=re.M)
    np.save(out.with_suffix(".npy"), X)
    out.write_text(json.dumps({
        "USING_SVML": bool(numba.config.USING_SVML),
        "llvmlite_has_svml": bool(llb.targets.has_svml()),
        "DISABLE_INTEL_SVML": bool(numba.config.DISABLE_INTEL_SVML),
        "best_s": best, "ns_per_run_step": best / (runs * steps) * 1e9,
        "packed_ymm_pd": sum(1 for op, a in ops if op.endswith("pd") and "%ymm" in a),
        "svml_calls": len(re.findall(r"__svml_\w+", asm)),
        "libm_calls": len(re.findall(r"call.*\b(sin|cos|tan|atan2)\b", asm)),
    }))


def _ulp_diff(a: np.ndarray, b: np.ndarray) -> float:
    ia = a.view(np.int64)
    ib = b.view(np.int64)
    ia = np.where(ia < 0, np.int64(-(2**63)) - ia, ia)
    ib = np.where(ib < 0, np.int64(-(2**63)) - ib, ib)
    return float(np.max(np.abs(ia - ib)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=512)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.runs, args.steps, args.repeat, args.child)
        return
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import _common

    got = {}
    with tempfile.TemporaryDirectory(prefix="nhstab-svml-") as d:
        for label, disable in (("libm", "1"), ("svml", "0")):
            out = Path(d) / f"{label}.json"
            env = dict(os.environ, NUMBA_DISABLE_INTEL_SVML=disable,
                       NUMBA_CACHE_DIR=str(Path(d) / f"cache-{label}"))
            subprocess.run([sys.executable, __file__, "--runs", str(args.runs), "--steps",
                            str(args.steps), "--repeat", str(args.repeat), "--child", str(out)],
                           env=env, check=True)
            got[label] = json.loads(out.read_text())
            got[label]["final"] = np.load(out.with_suffix(".npy"))
            print(f"{label}: " + json.dumps({k: v for k, v in got[label].items()
                                              if k != "final"}), flush=True)
    a, b = got["libm"].pop("final"), got["svml"].pop("final")
    diff = {"max_ulp": _ulp_diff(a, b),
            "max_rel": float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-300)))}
    print(f"final states, svml against libm: max {diff['max_ulp']:.0f} ulp, max relative "
          f"{diff['max_rel']:.3g}; speed libm / svml "
          f"{got['libm']['best_s'] / got['svml']['best_s']:.2f}x")
    if args.json:
        _common.write_json(str(args.json), {"benchmark": "bench_vector_math", "args": {
            k: str(v) for k, v in vars(args).items() if k != "child"}, **got, "difference": diff})


if __name__ == "__main__":
    main()
