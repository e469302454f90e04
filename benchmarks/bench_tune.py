"""Issue 14's target: ``nhstab tune`` end to end against ``nhstab.simulate`` of the same runs.

1. ``nhstab tune asmc_fl_1_surface_fixed`` (asmc_fl_1 from its IC, 20 s horizon, h = 1 ms RK4,
   TPE over k1..k5, journal storage in the store, trajectories stored) with ``tune.trials=N``
   in a fresh store, as a subprocess, timed from start to exit (start-up, composition, every
   ask-batch's ``run_and_store`` call, Optuna's asks and tells, the study table, gains file; no
   report). The command's own ``tune: time:`` line splits it into runs (simulate + store) and
   Optuna's ask + tell.
2. The reference, in the same script run right after: the N stored runs' experiments, prepared
   in this process, simulated with :func:`nhstab.simulate` in batches of the same size (the
   trajectories recorded, as the study's runs did), only the simulate calls timed.

3. Optuna's own floor, in the same script run: the study's sampler (TPE, seed 0, the same
   search space and ask-batches) asked the same number of trials with Optuna's in-memory
   storage and told the objective and constraint values the study measured, trial by trial:
   what Optuna costs per trial with no storage and no simulation.

Target: (1) <= 3 x (2). Nothing asserts it; the figures go to stdout and ``--json``.

Usage::

    python benchmarks/bench_tune.py                      # N = 2000, batch 64
    python benchmarks/bench_tune.py --trials 256 --batch 64 --json out.json
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine  # noqa: E402

NHSTAB = [sys.executable, "-c", "from runner.cli import main; main()"]
_TIME = re.compile(r"tune: time: runs \(simulate \+ store\) (?P<runs_s>[\d.]+) s, Optuna ask \+ "
                   r"tell (?P<optuna_s>[\d.]+) s \((?P<optuna_ms_per_trial>[\d.]+) ms per trial: "
                   r"ask (?P<ask_ms>[\d.]+), tell (?P<tell_ms>[\d.]+); the journal "
                   r"(?P<journal_ms>[\d.]+) of it, (?P<journal_writes>\d+) writes and "
                   r"(?P<journal_fsyncs>\d+) fsyncs in [\d.]+ s\), nhstab's own "
                   r"(?P<own_s>[\d.]+) s .*whole study loop (?P<loop_s>[\d.]+) s")


def bench_tune(trials: int, batch: int, tmp: Path) -> dict:
    cmd = [*NHSTAB, "tune", "asmc_fl_1_surface_fixed", f"tune.trials={trials}",
           f"tune.batch={batch}", "tune.study=bench", "--store", "results", "--no-report",
           "--out", "out"]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {res.returncode}:\n{res.stderr}")
    m = _TIME.search(res.stdout)
    if m is None:
        raise RuntimeError(f"no timing line in:\n{res.stdout}")
    return {"command": " ".join(cmd[3:]), "wall_s": wall,
            **{k: float(v) for k, v in m.groupdict().items()},
            "stdout_tail": res.stdout.strip().splitlines()[-3:]}


def bench_optuna_floor(tmp: Path, trials: int, batch: int) -> dict:
    """TPE alone: the study's sampler and search space in Optuna's in-memory storage, told
    the values and constraints the study measured (trial n gets trial n's), asked in the same
    batches; the asks and tells timed."""
    import optuna

    from runner.studies import tune
    from runner.studies.tune import _loop

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    spec = tune.load_spec("asmc_fl_1_surface_fixed", ["tune.study=bench", f"tune.trials={trials}",
                                                      f"tune.batch={batch}"])
    storage, _ = _loop._storage(spec, str(tmp / "results"))
    told = optuna.load_study(study_name="bench", storage=storage).get_trials(deepcopy=False)
    study = optuna.create_study(sampler=_loop._sampler(spec))
    dists = {p.key: p.distribution() for p in spec.params}
    ask_s = tell_s = 0.0
    per_batch = []  # ms per ask in each batch: the cost grows with the study
    for lo in range(0, len(told), batch):
        t0 = time.perf_counter()
        asked = [study.ask(dists) for _ in told[lo:lo + batch]]
        t1 = time.perf_counter()
        per_batch.append(1000 * (t1 - t0) / len(asked))
        for t, ref in zip(asked, told[lo:lo + batch], strict=True):
            for key, value in ref.system_attrs.items():
                if key.startswith("constraints:"):
                    t.set_constraint(key.split(":", 1)[1], value)
            if ref.values is None:
                study.tell(t, state=optuna.trial.TrialState.FAIL)
            else:
                study.tell(t, ref.values)
        tell_s += time.perf_counter() - t1
        ask_s += t1 - t0
    n = len(told)
    return {"trials": n, "ask_s": ask_s, "tell_s": tell_s,
            "ms_per_trial": 1000 * (ask_s + tell_s) / n, "ask_ms": 1000 * ask_s / n,
            "tell_ms": 1000 * tell_s / n, "ask_ms_per_batch": per_batch}


def bench_simulate(tmp: Path, batch: int) -> dict:
    import numpy as np

    import nhstab
    from nhstab.store import Store
    from runner.experiment import prepare
    from runner.studies.tune import trial_table

    table = trial_table(tmp / "results", "bench")
    store = Store(tmp / "results")
    runs = store.load_runs().set_index("run_id")
    prepared = [prepare(json.loads(runs.loc[rid, "config"])) for rid in table["run_id"]]
    kw = dict(prepared[0].sim_kwargs)
    total, calls = 0.0, 0
    for lo in range(0, len(prepared), batch):
        part = prepared[lo:lo + batch]
        t0 = time.perf_counter()
        nhstab.simulate([p.model for p in part], [p.controller for p in part],
                        np.stack([p.x0 for p in part]),
                        disturbance=[p.disturbance for p in part],
                        noise_seed=[p.noise_seed for p in part], **kw)
        total += time.perf_counter() - t0
        calls += 1
    return {"runs": len(prepared), "distinct": int(table["run_id"].nunique()),
            "simulate_s": total, "calls": calls, "per_run_ms": 1000 * total / len(prepared)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="nhstab_tune_") as d:
        tmp = Path(d)
        before = machine()
        tune = bench_tune(args.trials, args.batch, tmp)
        ref = bench_simulate(tmp, args.batch)
        floor = bench_optuna_floor(tmp, args.trials, args.batch)
    ratio = tune["wall_s"] / ref["simulate_s"]
    out = {"trials": args.trials, "batch": args.batch, "tune": tune, "simulate": ref,
           "optuna_floor": floor, "ratio": ratio, "target": 3.0, "machine_before": before,
           "machine_after": machine()}
    print(f"nhstab tune, {args.trials} trials (batches of {args.batch}), end to end: "
          f"{tune['wall_s']:.1f} s (runs: simulate + store {tune['runs_s']:.1f} s; Optuna ask + "
          f"tell {tune['optuna_s']:.1f} s = {tune['optuna_ms_per_trial']:.1f} ms per trial: ask "
          f"{tune['ask_ms']:.1f}, tell {tune['tell_ms']:.1f}, the journal {tune['journal_ms']:.1f} "
          f"of it ({tune['journal_writes']:.0f} writes, {tune['journal_fsyncs']:.0f} fsyncs); "
          f"nhstab's own {tune['own_s']:.1f} s; start-up and the rest "
          f"{tune['wall_s'] - tune['runs_s'] - tune['optuna_s'] - tune['own_s']:.1f} s)")
    print(f"nhstab.simulate of the same {ref['runs']} runs ({ref['distinct']} distinct), "
          f"{ref['calls']} calls: {ref['simulate_s']:.1f} s ({ref['per_run_ms']:.1f} ms per run)")
    print(f"Optuna alone (TPE, in-memory storage, the study's values): {floor['trials']} trials "
          f"{floor['ask_s'] + floor['tell_s']:.1f} s = {floor['ms_per_trial']:.1f} ms per trial "
          f"(ask {floor['ask_ms']:.1f}: {floor['ask_ms_per_batch'][0]:.1f} in the first batch, "
          f"{floor['ask_ms_per_batch'][-1]:.1f} in the last; tell {floor['tell_ms']:.1f}) = "
          f"{(floor['ask_s'] + floor['tell_s']) / ref['simulate_s']:.2f} x the simulation")
    print(f"ratio {ratio:.2f} (target <= 3)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=str) + "\n")


if __name__ == "__main__":
    main()
