"""Issue 10: a JAX peer of target 1, ``jax.jit`` + ``lax.scan``, float64 on the CPU.

    python benchmarks/bench_jax.py [--runs 10000] [--threads 2] [--repeat 3] [--check-runs 200]
                                   [--json PATH]

Needs the optional ``bench`` extra (``pip install -e '.[bench]'``: jax). The closed loop is
``bench_handwritten.py``'s, the loop of target 1 (asmc_bf with c = 1, k = 1.5, M = 2, leakage
estimator, sign switching, thesis disturbances, ``thesis`` fidelity, RK4 at h = 1 ms over 10 s,
random ICs of ``ic=random_box`` seeds 0 .. runs-1; equations notes §4 "B3", disturbances notes
§4, RK4 and the time-factor scheme notes §7 / docs/simulator.md): the 13 states are a tuple of
arrays over the batch, one ``lax.scan`` step per RK4 step, the same time-factor scheme (sin/cos
of omega t by angle addition, exact every 64 steps), the metrics settling time and final norm.

Checked before timing: final states, settling times and final norms agree with
``nhstab.simulate`` on ``--check-runs`` runs (tests/test_bench_jax.py runs the same check on a
few). Then JAX and ``nhstab.simulate`` (all 36 metrics, ``--threads`` numba threads) are timed
alternately in one process; reported: best and median wall time, CPU time (JAX's XLA runtime
picks its own threads), and the ratio nhstab / JAX of the best times. Compile time of the
jitted loop is reported apart (the first call). Not a test: nothing is asserted about speed.
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402
from bench_handwritten import RESYNC  # noqa: E402  (the kernel's resync interval)

#: angular frequencies of the thesis disturbances' time factors (rad/s, notes §4)
OMEGA = (10.0, 20.0, 30.0, 50.0, 2.0)


def _f(y, tf, c, k, M):
    """d/dt of the 13 states (notes §4 "B3" with the thesis disturbances), as
    ``bench_handwritten._f``; tf = sin/cos of (10, 20, 30, 50, 2) rad/s times t."""
    x1, x2, x3, x4, x5, x6, wh, a1, b1, a2, b2, a3, b3 = y
    s10, c10, s20, c20, s30, c30, s50, c50, s2, c2 = tf
    s1 = x1 + c * x2
    s2_ = x3 + c * x4
    s3 = x5 + c * x6
    v1 = -(x2 + k * s1 + k * jnp.sign(s1)) / c - (a1 * s10 + b1 * c10)
    v2 = -(x4 + k * s2_ + k * jnp.sign(s2_)) / c - (a2 * s20 + b2 * c20)
    w = -(x6 + k * s3 + k * jnp.sign(s3)) / c - x3 * v1 - (a3 * s30 + b3 * c30) + wh
    d1 = 0.61 * s10 + 0.1 * x1 * x1
    d2 = 0.6 * s20 + s50 * x2 * x2
    d3 = 0.5 * s30 + (-0.3 * c2) * x1 * x1
    return (x2, v1 + d1, x4, v2 + d2, x6, x3 * v1 + w + d3, -s3 - k * wh,
            c * s1 * s10 - M * a1, c * s1 * c10 - M * b1,
            c * s2_ * s20 - M * a2, c * s2_ * c20 - M * b2,
            c * s3 * s30 - M * a3, c * s3 * c30 - M * b3)


def _exact(t):
    out = []
    for om in OMEGA:
        out += [jnp.sin(om * t), jnp.cos(om * t)]
    return tuple(out)


def _rot(tf, cs):
    """Advance every (sin, cos) pair of tf by the angles whose (cos, sin) pairs are cs."""
    out = []
    for j, (rc, rs) in enumerate(cs):
        s, c = tf[2 * j], tf[2 * j + 1]
        out += [s * rc + c * rs, c * rc - s * rs]
    return tuple(out)


def make_loop(horizon: float, dt: float, gains: dict = _common.GAINS):
    """The jitted closed loop: x0 (runs, 6) -> (final 13 states (runs, 13), settling (runs,),
    final norm (runs,))."""
    c, k, M = gains["c"], gains["k"], gains["M"]
    h = dt
    n_steps = round(horizon / dt)
    half = tuple((math.cos(om * 0.5 * h), math.sin(om * 0.5 * h)) for om in OMEGA)
    full = tuple((math.cos(om * h), math.sin(om * h)) for om in OMEGA)

    def axpy(y, a, q):
        return tuple(yi + a * qi for yi, qi in zip(y, q, strict=True))

    def norm(y):
        return jnp.max(jnp.abs(jnp.stack(y[:6])), axis=0)

    def step(carry, n):
        y, tf, last_out, band = carry
        last_out = jnp.where(norm(y) > band, n, last_out)
        t = n * h
        tf = lax.cond(n % RESYNC == 0, lambda: _exact(t), lambda: tf)
        th = _rot(tf, half)
        t1 = _rot(tf, full)
        q1 = _f(y, tf, c, k, M)
        q2 = _f(axpy(y, 0.5 * h, q1), th, c, k, M)
        q3 = _f(axpy(y, 0.5 * h, q2), th, c, k, M)
        q4 = _f(axpy(y, h, q3), t1, c, k, M)
        incr = tuple((1.0 / 6.0) * a + (1.0 / 3.0) * b + (1.0 / 3.0) * cc + (1.0 / 6.0) * d
                     for a, b, cc, d in zip(q1, q2, q3, q4, strict=True))
        return (axpy(y, h, incr), t1, last_out, band), None

    @jax.jit
    def loop(x0):
        zero = jnp.zeros(x0.shape[0], dtype=x0.dtype)
        y = tuple(x0[:, i] for i in range(6)) + (zero,) * 7
        band = jnp.maximum(0.02 * jnp.max(jnp.abs(x0), axis=1), 0.01)
        last = jnp.full(x0.shape[0], -1, dtype=jnp.int64)
        (y, _, last, _), _ = lax.scan(step, (y, _exact(0.0), last, band),
                                      jnp.arange(n_steps, dtype=jnp.int64))
        nrm = norm(y)
        last = jnp.where(nrm > band, n_steps, last)
        settling = jnp.where(last >= n_steps, jnp.inf, (last + 1.0) * h)
        return jnp.stack(y, axis=1), settling, nrm

    return loop


def run_jax(loop, x0):
    """(final, settling, final norm as numpy arrays, wall seconds), results on the host."""
    t0 = time.perf_counter()
    final, settling, fnorm = jax.block_until_ready(loop(jnp.asarray(x0)))
    wall = time.perf_counter() - t0
    return np.asarray(final), np.asarray(settling), np.asarray(fnorm), wall


def check(n: int, horizon: float, dt: float) -> dict:
    """JAX against ``nhstab.simulate`` on the first n runs of target 1."""
    _, _, x0, _ = _common.problem(n)
    final, settling, fnorm, _ = run_jax(make_loop(horizon, dt), x0)
    return _common.agreement(final, settling, fnorm, horizon, dt)


def main() -> None:
    ap = _common.peer_arguments(__doc__.splitlines()[0])
    args = ap.parse_args()

    import nhstab  # noqa: F401  (configures the numba cache)

    _common.header(f"bench_jax: target 1, nhstab.simulate vs jax {jax.__version__} jit +"
                   f" lax.scan ({jax.default_backend()}, float64)")
    dt = 1e-3
    _, _, x0, _ = _common.problem(args.runs)
    loop = make_loop(args.horizon, dt)
    t0 = time.perf_counter()
    loop.lower(jnp.asarray(x0)).compile()
    t_jax_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    _common.simulate_target1(1, horizon=dt)
    t_fw_first = time.perf_counter() - t0
    print(f"# first calls: jax trace + compile {t_jax_compile:.2f} s, nhstab (compile or cache"
          f" load) {t_fw_first:.2f} s")
    chk = check(args.check_runs, args.horizon, dt)
    print(_common.agreement_line(chk, "jax"))
    framework = _common.target1(args.runs, horizon=args.horizon)
    run_jax(loop, x0)  # the first call of the compiled loop (dispatch caches)
    rows, raw = _common.side_by_side(
        ("jax", "jax jit + lax.scan"), lambda: run_jax(loop, x0), framework,
        [int(s) for s in args.threads.split(",")], args.repeat, args.runs)
    print()
    _common.table(rows, _common.SIDE_BY_SIDE_COLUMNS)
    print("# others = share of the CPUs used by other processes during the measurement;"
          " threads = nhstab's numba threads (XLA picks its own: see cpu s)")
    _common.write_json(args.json, {"benchmark": "bench_jax", "args": vars(args),
                                   "jax": jax.__version__, "backend": jax.default_backend(),
                                   "first_call_s": {"jax_compile": t_jax_compile,
                                                    "nhstab": t_fw_first},
                                   "check": chk, "timings": raw})


if __name__ == "__main__":
    main()
