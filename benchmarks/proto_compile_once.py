"""Issue 21, item 2: a loop compiled once that calls the law through a chunk-level entry,
against the law inlined per pair; what each costs to compile and to run.

    python benchmarks/proto_compile_once.py [--runs 500] [--horizon 2.0] [--json PATH]

A prototype, side by side with today's design (docs/simulator.md, "Compile once per part:
measured"). The loop (:func:`_loop`) is a batch-major RK4 of target 1's problem at ``thesis``
fidelity (the free link's chained form with the thesis disturbances through
:func:`nhstab.kernel.disturbance` and :func:`nhstab.kernel.chained_derivative`, the controller
state integrated with it, settling time and final norm as in bench_handwritten.py): per step,
the time factors once for the chunk, then per stage one call ``law_chunk(t, tf, X, Z, P, U, DZ,
AUX, WORK, n)`` over the chunk's ``[channel, run]`` arrays and one loop over runs for the
disturbance and the model. A law written for one run (nhstab's ``law(t, tf, x, z, p, u, dz,
aux, work)``) becomes a chunk entry by a four-line wrapper (:func:`asmc_bf_chunk`,
:func:`super_twisting_chunk`), compiled and cached on its own.

The same loop is compiled two ways:

- ``once``: with the law's argument typed as numba's first-class function type
  (``types.FunctionType(LAW_SIG)``): one compiled loop for every law, cached by numba; a law is
  called through a pointer, once per stage per chunk;
- ``inlined``: the law's dispatcher as the argument (its own numba type): the loop is
  specialized, and compiled, per law, as today's generated kernels are.

Each measurement is a fresh process with a fresh ``NUMBA_CACHE_DIR`` shared by one scenario's
processes, CPU time by ``resource.getrusage(RUSAGE_SELF)``:

1. asmc_bf (target 1's law) first: its wrapper's compile, the ``once`` loop's compile, the
   ``inlined`` loop's compile, then each run on ``--runs`` runs (best of 3, one thread);
2. in the same cache, a new law (the example plug-in's super-twisting): its wrapper's compile,
   the ``once`` loop's load, the ``inlined`` loop's compile (numba does not reuse a
   dispatcher-specialized loop across processes: its cache key names the callee object);
3. in a fresh cache, today's kernels: ``nhstab.kernels.compile_one`` of asmc_bf then of
   super-twisting on the free link (CPU), and ``nhstab.simulate`` of the same runs (all
   metrics, one thread, best of 3).

Final states of ``once`` and ``inlined`` are compared bit for bit, and against nhstab's final
norm and settling time. Needs the example plug-in (examples/nhstab-supertwisting). Not a test:
nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from numba import njit, types

from nhstab._numba_pipeline import column
from nhstab.controllers.asmc_bf import law as _asmc_bf_law
from nhstab.kernel import chained_derivative, disturbance, exact_time_factors

try:
    from nhstab_supertwisting import law as _st_law
except ImportError:  # pragma: no cover - the example plug-in is not installed
    _st_law = None

HERE = Path(__file__).resolve().parent
_A2 = types.float64[:, ::1]
#: the chunk-level law entry: (t, tf, X, Z, P, U, DZ, AUX, WORK, n), arrays ``[channel, run]``
LAW_SIG = types.none(types.float64, types.float64[::1], _A2, _A2, _A2, _A2, _A2, _A2, _A2,
                     types.int64)
LOOP_ARGS = (types.FunctionType(LAW_SIG), _A2, _A2, _A2, types.float64, types.float64[:, ::1],
             types.int64[:, ::1], types.int64, types.float64[::1], types.int64, types.int64,
             types.int64, types.float64, types.int64, types.int64, _A2, types.float64[::1],
             types.float64[::1])


@njit(cache=True, nogil=True, error_model="numpy")
def asmc_bf_chunk(t, tf, X, Z, P, U, DZ, AUX, WORK, n):
    """asmc_bf's one-run law over a chunk's runs (the wrapper nhstab would generate)."""
    for b in range(n):
        _asmc_bf_law(t, tf, column(X, b), column(Z, b), column(P, b), column(U, b),
                     column(DZ, b), column(AUX, b), column(WORK, b))


@njit(cache=True, nogil=True, error_model="numpy")
def super_twisting_chunk(t, tf, X, Z, P, U, DZ, AUX, WORK, n):
    """The example plug-in's one-run law over a chunk's runs."""
    for b in range(n):
        _st_law(t, tf, column(X, b), column(Z, b), column(P, b), column(U, b),
                column(DZ, b), column(AUX, b), column(WORK, b))


@njit(inline="always")
def _norm6(Y, b):
    return max(abs(Y[0, b]), abs(Y[1, b]), abs(Y[2, b]), abs(Y[3, b]), abs(Y[4, b]),
               abs(Y[5, b]))


def _loop(law_chunk, y0, z0, pk, bias, terms, iterm, nterm, om, nf, n_aux, n_work, h, n_steps,
          chunk, final, settling, final_norm):
    """RK4 over runs ``y0[run, 6]`` (controller state ``z0[run, nz]``, parameters ``pk[run,
    np]``), batch-major, chunk by chunk; final state, settling time, final norm per run."""
    nb = y0.shape[0]
    nz = z0.shape[1]
    nzc = max(nz, 1)
    tf0 = np.empty(max(2 * nf, 1))
    tfh = np.empty(max(2 * nf, 1))
    tf1 = np.empty(max(2 * nf, 1))
    d = np.empty(3)
    dy = np.empty(6)
    for lo in range(0, nb, chunk):
        m = min(lo + chunk, nb) - lo
        Y = np.empty((6, m))
        Z = np.zeros((nzc, m))
        P = np.empty((pk.shape[1], m))
        Xs = np.empty((6, m))
        Zs = np.zeros((nzc, m))
        U = np.zeros((3, m))
        DZ = np.zeros((nzc, m))
        AUX = np.zeros((max(n_aux, 1), m))
        WORK = np.full((max(n_work, 1), m), np.nan)
        K = np.empty((4, 6, m))
        KZ = np.zeros((4, nzc, m))
        band = np.empty(m)
        last = np.full(m, -1.0)
        for b in range(m):
            for i in range(6):
                Y[i, b] = y0[lo + b, i]
            for i in range(nz):
                Z[i, b] = z0[lo + b, i]
            for i in range(pk.shape[1]):
                P[i, b] = pk[lo + b, i]
            band[b] = max(0.02 * _norm6(Y, b), 0.01)
        for n in range(n_steps):
            t = n * h
            exact_time_factors(om, nf, t, tf0)
            exact_time_factors(om, nf, t + 0.5 * h, tfh)
            exact_time_factors(om, nf, t + h, tf1)
            for b in range(m):
                out = _norm6(Y, b) > band[b]
                last[b] = n * out + last[b] * (1.0 - out)
            for s in range(4):
                a = 0.0 if s == 0 else (h if s == 3 else 0.5 * h)
                ts = t if s == 0 else (t + h if s == 3 else t + 0.5 * h)
                tfs = tf0 if s == 0 else (tf1 if s == 3 else tfh)
                for b in range(m):
                    for i in range(6):
                        Xs[i, b] = Y[i, b] + a * K[s - 1, i, b] if s > 0 else Y[i, b]
                    for i in range(nz):
                        Zs[i, b] = Z[i, b] + a * KZ[s - 1, i, b] if s > 0 else Z[i, b]
                law_chunk(ts, tfs, Xs, Zs, P, U, DZ, AUX, WORK, m)
                for b in range(m):
                    x = column(Xs, b)
                    disturbance(terms, iterm, nterm, tfs, x, d)
                    chained_derivative(0, bias, x, column(U, b), d, dy)
                    for i in range(6):
                        K[s, i, b] = dy[i]
                    for i in range(nz):
                        KZ[s, i, b] = DZ[i, b]
            for b in range(m):
                for i in range(6):
                    Y[i, b] = Y[i, b] + h * (K[0, i, b] / 6.0 + K[1, i, b] / 3.0
                                             + K[2, i, b] / 3.0 + K[3, i, b] / 6.0)
                for i in range(nz):
                    Z[i, b] = Z[i, b] + h * (KZ[0, i, b] / 6.0 + KZ[1, i, b] / 3.0
                                             + KZ[2, i, b] / 3.0 + KZ[3, i, b] / 6.0)
        for b in range(m):
            nrm = _norm6(Y, b)
            if nrm > band[b]:
                last[b] = n_steps
            for i in range(6):
                final[lo + b, i] = Y[i, b]
            settling[lo + b] = np.inf if last[b] >= n_steps else (last[b] + 1.0) * h
            final_norm[lo + b] = nrm


#: compiled once for every law (first-class function argument), cached by numba
loop_once = njit(cache=True, nogil=True, error_model="numpy")(_loop)
#: specialized per law (the law's dispatcher as the argument), as a generated kernel is
loop_inlined = njit(cache=True, nogil=True, error_model="numpy")(_loop)

_CHUNK_OF = {"asmc_bf": asmc_bf_chunk, "super_twisting": super_twisting_chunk}


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _controller(law: str):
    import nhstab

    if law == "asmc_bf":
        return nhstab.ASMCBF(c=1.0, k=1.5, M=2.0)
    from nhstab_supertwisting import SuperTwisting

    return SuperTwisting()


def _inputs(law: str, n: int) -> dict:
    """The loop's arguments for ``n`` target-1 runs of ``law``."""
    import _common

    from nhstab import THESIS_DISTURBANCE, kernel

    ctrl = _controller(law)
    dist = THESIS_DISTURBANCE
    freqs, terms = kernel.time_basis(ctrl.time_frequencies(), dist.pack())
    iterm = np.zeros((len(terms), 4), np.int64)
    kernel.int_terms(terms, len(terms), iterm)
    return dict(y0=np.ascontiguousarray(_common.random_ics(n)),
                z0=np.tile(ctrl.initial_state(), (n, 1)).reshape(n, ctrl.n_state),
                pk=np.tile(ctrl.pack(dist), (n, 1)), bias=float(dist.bias),
                terms=np.ascontiguousarray(terms), iterm=iterm, nterm=len(terms),
                om=np.asarray(freqs, dtype=float), nf=len(freqs), n_aux=len(ctrl.internals),
                n_work=ctrl.n_work)


def _run(loop, chunk_fn, inp: dict, horizon: float, dt: float = 1e-3, chunk: int = 128):
    n = inp["y0"].shape[0]
    final, settling, fnorm = np.empty((n, 6)), np.empty(n), np.empty(n)
    loop(chunk_fn, inp["y0"], inp["z0"], inp["pk"], inp["bias"], inp["terms"], inp["iterm"],
         inp["nterm"], inp["om"], inp["nf"], inp["n_aux"], inp["n_work"], dt,
         round(horizon / dt), chunk, final, settling, fnorm)
    return final, settling, fnorm


def _best(fn, repeat: int = 3) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def child(step: str, runs: int, horizon: float) -> dict:
    """One measurement process (see the module docstring)."""
    import nhstab  # noqa: F401  (the numba cache dir)

    out: dict = {"step": step}
    if step == "nhstab":
        import _common

        from nhstab import kernels

        for law, cls in (("asmc_bf", nhstab.ASMCBF), ("super_twisting",
                                                      type(_controller("super_twisting")))):
            c0 = _cpu()
            kernels.compile_one(cls, nhstab.FreeLink)
            out[f"compile_{law}_cpu_s"] = round(_cpu() - c0, 2)
        run = _common.target1(runs, horizon=horizon)
        res = run()
        out["run_s"] = round(_best(run), 3)
        out["final_norm"] = np.asarray(res.metrics["final_norm"]).tolist()
        out["settling"] = np.asarray(res.metrics["settling_s"]).tolist()
        return out
    law = step
    chunk_fn = _CHUNK_OF[law]
    c0 = _cpu()
    chunk_fn.compile(LAW_SIG)
    out["law_chunk_compile_cpu_s"] = round(_cpu() - c0, 2)
    c0 = _cpu()
    loop_once.compile(LOOP_ARGS)
    out["loop_once_compile_cpu_s"] = round(_cpu() - c0, 2)
    out["loop_once_cache_hits"] = sum(loop_once.stats.cache_hits.values())
    inp = _inputs(law, runs)
    tiny = _inputs(law, 1)
    c0 = _cpu()
    _run(loop_inlined, chunk_fn, tiny, 2e-3)
    out["loop_inlined_compile_cpu_s"] = round(_cpu() - c0, 2)
    out["loop_inlined_cache_hits"] = sum(loop_inlined.stats.cache_hits.values())
    once = _run(loop_once, chunk_fn, inp, horizon)
    inl = _run(loop_inlined, chunk_fn, inp, horizon)
    out["once_equals_inlined"] = all(np.array_equal(a, b, equal_nan=True)
                                     for a, b in zip(once, inl, strict=True))
    out["once_run_s"] = round(_best(lambda: _run(loop_once, chunk_fn, inp, horizon)), 3)
    out["inlined_run_s"] = round(_best(lambda: _run(loop_inlined, chunk_fn, inp, horizon)), 3)
    out["final_norm"] = once[2].tolist()
    out["settling"] = once[1].tolist()
    return out


def _spawn(step: str, cache: str, a) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache, NUMBA_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    code = (f"import json, sys; sys.path.insert(0, {str(HERE)!r});"
            " import proto_compile_once as p;"
            f" print('RESULT ' + json.dumps(p.child({step!r}, {a.runs}, {a.horizon})))")
    load = os.getloadavg()[0]
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return {**json.loads(line[7:]), "load_avg_1m": load}
    raise RuntimeError(f"{step}: {proc.stderr[-1500:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=500)
    ap.add_argument("--horizon", type=float, default=2.0)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    rows = {}
    with tempfile.TemporaryDirectory(prefix="proto-once-") as tmp:
        for step in ("asmc_bf", "super_twisting"):
            rows[step] = _spawn(step, f"{tmp}/proto", a)
        rows["nhstab"] = _spawn("nhstab", f"{tmp}/nhstab", a)
    for row in rows.values():
        print(json.dumps({k: v for k, v in row.items() if k not in ("final_norm", "settling")}))
    fn_p, fn_n = np.array(rows["asmc_bf"]["final_norm"]), np.array(rows["nhstab"]["final_norm"])
    st_p, st_n = np.array(rows["asmc_bf"]["settling"]), np.array(rows["nhstab"]["settling"])
    print(f"against nhstab.simulate: max rel. diff of final norm"
          f" {np.max(np.abs(fn_p - fn_n) / np.maximum(fn_n, 1e-300)):.2g}, settling equal in"
          f" {int(np.sum(st_p == st_n))}/{len(st_n)}")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
