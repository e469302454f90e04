"""Time the super-twisting law against nhstab's asmc on the same closed loops, side by side.

Both laws run the same batch (free link, thesis fidelity, random ICs, RK4 at 1 ms), alternately,
so both see the same machine load; the best of the repeats is compared.
"""

import argparse
import os
import time

import numpy as np
from nhstab_supertwisting import SuperTwisting

import nhstab


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2000)
    ap.add_argument("--horizon", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    model = nhstab.Model(nhstab.FreeLink(), "thesis")
    ics = np.random.default_rng(0).uniform([-1, -1, -0.5, -0.5, -0.5, -0.5],
                                           [1, 1, 0.5, 0.5, 0.5, 0.5], size=(a.runs, 6))
    x0 = model.initial_state(ics)
    laws = {"super_twisting": SuperTwisting(),
            "asmc": nhstab.ASMC(k1=1.3, k2=2.0, k3=1.0, k4=1.6, k5=1.5)}

    def run(law):
        t0 = time.perf_counter()
        nhstab.simulate(model, law, x0, horizon=a.horizon, dt=1e-3, store_trajectory=False)
        return time.perf_counter() - t0

    for name, law in laws.items():  # the first call compiles the law's kernel or loads it
        t0 = time.perf_counter()
        nhstab.simulate(model, law, x0[:1], horizon=1e-3, dt=1e-3)
        print(f"{name}: first call (compile or cache load) {time.perf_counter() - t0:.2f} s")
    load = os.getloadavg()[0]
    times = {name: [] for name in laws}
    for _ in range(a.repeat):
        for name, law in laws.items():  # alternate: both see the same machine load
            times[name].append(run(law))
    best = {name: min(t) for name, t in times.items()}
    for name, t in best.items():
        print(f"{name}: best of {a.repeat} {t:.3f} s, {t / a.runs * 1e3:.3f} ms per run")
    print(f"super_twisting / asmc: {best['super_twisting'] / best['asmc']:.3f}"
          f" (load average {load:.1f} -> {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
