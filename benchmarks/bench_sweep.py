"""Sweep-level benchmarks of issue 6 (targets 2, 3 and the single-run part of 5).

Each measurement runs the real console command in a subprocess against a fresh store in a
temporary directory and reports wall time and the peak resident memory of the command (its
process tree's maximum RSS, from ``resource.getrusage(RUSAGE_CHILDREN)``):

* ``cli10k``: ``nhstab-run -m hydra/sweeper=batched ... ic.seed='range(N)'`` — asmc_bf at thesis
  fidelity with the thesis disturbances, random ICs, 10 s horizon, h = 1 ms RK4, trajectories
  stored at 100 Hz — then the same command again (every run already stored);
* ``per_job``: the batched sweeper against Hydra's basic sweeper on the same J-job sweep
  (1 s horizon), reported as cost per job, and beside them one job of that sweep through
  per-run ``solve_ivp`` RK45 (``bench_solve_ivp.py``: 1 s simulated, bounded by a timeout,
  the 10 s figure extrapolated and labelled so);
* ``single``: ``nhstab-run case=bs_ppr_1`` end to end, including start-up (warm numba cache);
* ``targets12`` (issue 12, not in the default set): each target beside its reference in the same
  run — the 10,000-run CLI sweep (with 100 Hz trajectories and metrics only, first and repeat,
  peak RSS) beside the in-process ``nhstab.simulate`` of its runs; a single run and ``nhstab
  query`` beside a bare ``import hydra, numba, pyarrow``; the Hydra compositions of a 60-job
  per-job sweep; a warm ``nhstab reproduce``. With ``--baseline DIR`` (a plain checkout of the
  code before, imported through PYTHONPATH) every command also runs on that code, beside;
* ``reproduce`` (not in the default set): only the warm ``nhstab reproduce`` part of
  ``targets12``, current and ``--baseline`` interleaved ``--repeat`` times;
* ``sweep12`` (not in the default set): only the N-run CLI sweep part of ``targets12``
  (``--tags traj,metrics``: ``--tags metrics`` is the metrics-only sweep and its repeat,
  ``--tags traj`` issue 12's trajectory target alone), current and ``--baseline`` interleaved
  ``--repeat`` times, the in-process simulate measured before and after each round;
* ``run_path`` (not in the default set): the runner's per-run path in process —
  ``run_and_store`` of N metrics-only runs (the sweep's experiments; random plant draws, as a
  robustness study's) minus its simulate calls, per run — current and ``--baseline``
  interleaved ``--repeat`` times.

Usage::

    python benchmarks/bench_sweep.py                     # everything, N = 10000, J = 200
    python benchmarks/bench_sweep.py --only single --repeat 5
    python benchmarks/bench_sweep.py --runs 2000 --jobs 50 --json out.json
    git archive ebef11b | tar -x -C /tmp/base
    python benchmarks/bench_sweep.py --only targets12 --baseline /tmp/base --json t12.json
    python benchmarks/bench_sweep.py --only compose60 --baseline /tmp/base   # composition only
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

RUN = [sys.executable, "-c", "from runner.app import main; main()"]


def _timed(cmd: list[str], cwd: Path) -> dict:
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {res.returncode}:\n{res.stdout}\n"
                           f"{res.stderr}")
    # ru_maxrss is the max over all waited-for children so far: only meaningful when it grew
    return {"wall_s": wall, "peak_rss_mib": peak / 1024 if peak > before else None,
            "stdout_tail": res.stdout.strip().splitlines()[-3:]}


def bench_cli(n: int, tmp: Path) -> dict:
    sweep = ["-m", "hydra/sweeper=batched", "plant=free_link", "controller=asmc_bf",
             "fidelity=thesis", "disturbance=thesis", "ic=random_box", f"ic.seed=range({n})",
             "sim.horizon=10", "sim.dt=0.001", "sim.method=rk4", "sim.output_dt=0.01",
             f"store.root={tmp / 'cli'}", f"hydra.sweep.dir={tmp / 'cli-m'}"]
    first = _timed([*RUN, *sweep], tmp)
    again = _timed([*RUN, *sweep], tmp)
    return {"runs": n, "first": first, "repeat": again}


def bench_per_job(jobs: int, tmp: Path, ivp_timeout: float = 120.0) -> dict:
    common = ["plant=free_link", "controller=asmc_bf", "fidelity=thesis", "disturbance=thesis",
              "ic=random_box", f"ic.seed=range({jobs})", "sim.horizon=1"]
    out = {}
    for name, extra in (("basic", []), ("batched", ["hydra/sweeper=batched"])):
        r = _timed([*RUN, "-m", *extra, *common, f"store.root={tmp / name}",
                    f"hydra.sweep.dir={tmp / (name + '-m')}"], tmp)
        r["per_job_s"] = r["wall_s"] / jobs
        out[name] = r
    out["ratio_basic_over_batched"] = out["basic"]["wall_s"] / out["batched"]["wall_s"]
    out["jobs"] = jobs
    # per-run solve_ivp RK45 on the same closed loop over the same 1 s, side by side in this
    # benchmark run (bench_solve_ivp.py, one IC, bounded by a timeout, extrapolated)
    raw = tmp / "solve_ivp.json"
    _timed([sys.executable, str(Path(__file__).with_name("bench_solve_ivp.py")), "--runs", "1",
            "--sim-time", "1", "--timeout", str(ivp_timeout), "--json", str(raw)], tmp)
    ivp = json.loads(raw.read_text())
    run = ivp["runs"][0]
    out["solve_ivp"] = {"wall_s": run["wall_s"], "finished": run["finished"],
                        "simulated_s": run["simulated_s"],
                        "rhs_evaluations": run["rhs_evaluations"],
                        "extrapolated": ivp["extrapolated"]}
    # one 1 s job through solve_ivp (extrapolated from the part done if it timed out) over
    # the batched sweeper's cost per 1 s job
    out["ratio_solve_ivp_over_batched_per_job"] = (
        ivp["extrapolated"]["per_simulated_second_s"] / out["batched"]["per_job_s"])
    return out


def bench_single(repeat: int, tmp: Path) -> dict:
    cmd = [*RUN, "case=bs_ppr_1", f"store.root={tmp / 'single'}", "store.rerun=true",
           f"hydra.run.dir={tmp / 'single-out'}"]
    _timed(cmd, tmp)  # warm the numba cache and the OS file cache
    walls = [_timed(cmd, tmp)["wall_s"] for _ in range(repeat)]
    return {"walls_s": walls, "median_s": sorted(walls)[len(walls) // 2]}


# --------------------------------------------------------------------------------------------
# Issue 12's targets: each a ratio against a reference measured beside it in this run
# --------------------------------------------------------------------------------------------
SWEEP10K = ["plant=free_link", "controller=asmc_bf", "fidelity=thesis", "disturbance=thesis",
            "ic=random_box", "sim.horizon=10", "sim.dt=0.001", "sim.method=rk4",
            "sim.output_dt=0.01"]

#: in-process reference: nhstab.simulate on the runs of the CLI sweep, batches of 2000, only
#: the simulate calls timed (the experiments are composed and built beforehand)
_SIMULATE_REF = """
import json, sys, time
from runner.compose import compose_job, experiment_from_config, hydra_context
from runner.experiment import prepare
from runner.execute import _simulate
n, traj, overrides = int(sys.argv[1]), sys.argv[2] == "1", sys.argv[3:]
with hydra_context():
    cfg = compose_job([*overrides, "ic.seed=0", f"sim.store_trajectory={str(traj).lower()}"])
exp, _ = experiment_from_config(cfg)
preps = [prepare(dict(exp, ic=dict(exp["ic"], seed=i))) for i in range(n)]
_simulate(preps[:2])  # load the kernel from numba's cache
t0, c0 = time.perf_counter(), time.process_time()
for lo in range(0, n, 2000):
    _simulate(preps[lo:lo + 2000])
print(json.dumps({"simulate_s": time.perf_counter() - t0,
                  "simulate_cpu_s": time.process_time() - c0}))
"""

#: a per-job sweep run in process with every Hydra composition timed, and (where the code has
#: runner.expand.JobConfigs) the making of each job's config from a composed one: the copy and
#: the value overrides, its own compositions counted as compositions
_COMPOSE_COUNT = """
import json, sys, time
from hydra._internal.config_loader_impl import ConfigLoaderImpl
real, spent, derived, inside = ConfigLoaderImpl.load_configuration, [], [], [0.0]
def timed(self, *a, **k):
    t0 = time.perf_counter()
    try:
        return real(self, *a, **k)
    finally:
        spent.append(time.perf_counter() - t0)
        inside[0] += spent[-1]
ConfigLoaderImpl.load_configuration = timed
try:
    from runner.expand import JobConfigs
except ImportError:  # the code before JobConfigs: Hydra's launcher composes every job
    JobConfigs = None
if JobConfigs is not None:
    real_call = JobConfigs.__call__
    def timed_call(self, overrides):
        inside[0], t0 = 0.0, time.perf_counter()
        try:
            return real_call(self, overrides)
        finally:
            derived.append(time.perf_counter() - t0 - inside[0])
    JobConfigs.__call__ = timed_call
from runner.app import run_cli
t0 = time.perf_counter()
code = run_cli(sys.argv[2:])
print(json.dumps({"code": code, "wall_s": time.perf_counter() - t0, "jobs": int(sys.argv[1]),
                  "compositions": len(spent), "compose_s": sum(spent),
                  "derived": len(derived), "derive_s": sum(derived)}))
"""


def _env(code_dir: Path | None) -> dict:
    env = dict(os.environ)
    if code_dir is not None:  # a plain checkout of the reference commit, imported first
        env["PYTHONPATH"] = str(code_dir) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _run(cmd: list[str], cwd: Path, code_dir: Path | None = None, ok=(0,)) -> dict:
    """Wall time and the command's own peak RSS (GNU time's %M), the last line of stdout."""
    rss = cwd / ".rss"
    t0 = time.perf_counter()
    res = subprocess.run(["/usr/bin/time", "-o", str(rss), "-f", "%M %U %S", *cmd], cwd=cwd,
                         capture_output=True, text=True, env=_env(code_dir))
    wall = time.perf_counter() - t0
    if res.returncode not in ok:
        raise RuntimeError(f"{' '.join(cmd)} exited {res.returncode}:\n{res.stdout[-2000:]}\n"
                           f"{res.stderr[-2000:]}")
    lines = res.stdout.strip().splitlines()
    rss_kib, user, system = rss.read_text().split()[-3:]
    return {"wall_s": wall, "peak_rss_mib": int(rss_kib) / 1024,
            "cpu_s": float(user) + float(system),  # the command's CPU time (user + system)
            "last": lines[-1] if lines else ""}


def _label(code_dir: Path | None) -> str:
    return "reference" if code_dir else "current"


class _Noted(dict):
    """The results so far; each one is printed as it is measured (a long run cut short keeps
    what it measured)."""

    def __setitem__(self, key, value) -> None:
        super().__setitem__(key, value)
        print(f"[{time.strftime('%H:%M:%S')} load {os.getloadavg()[0]:.1f}] {key}: "
              f"{json.dumps(value)}", flush=True)


def bench_targets12(n: int, tmp: Path, baseline: Path | None, repeat: int) -> dict:
    """Issue 12's targets, side by side (``baseline``: a checkout of the code before it)."""
    out: dict = _Noted(runs=n, baseline=str(baseline) if baseline else None)
    codes = [None] + ([baseline] if baseline else [])
    # single run and query against a bare import, interleaved
    bare = [sys.executable, "-c", "import hydra, numba, pyarrow"]
    for code in codes:
        single = [*RUN, "case=bs_ppr_1", f"store.root={tmp / 'single'}", "store.rerun=true",
                  f"hydra.run.dir={tmp / 'single-out'}"]
        _run(single, tmp, code)
        rows = [(_run(bare, tmp)["wall_s"], _run(single, tmp, code)["wall_s"])
                for _ in range(repeat)]
        out[f"single_{_label(code)}"] = {"bare_s": [r[0] for r in rows],
                                        "single_s": [r[1] for r in rows]}
    bench_sweep12(n, tmp, baseline, out, query_repeat=repeat)
    bench_compose60(tmp, codes, out)
    out.update(bench_reproduce(tmp, baseline, 2))
    return out


def _simulate_ref(cmd: list[str], tmp: Path, walls: list, cpus: list) -> None:
    """One :data:`_SIMULATE_REF` measurement: its wall and CPU time appended."""
    got = json.loads(_run(cmd, tmp)["last"])
    walls.append(got["simulate_s"])
    cpus.append(got.get("simulate_cpu_s"))


def bench_sweep12(n: int, tmp: Path, baseline: Path | None, out: dict | None = None,
                  tags=("traj", "metrics"), query_repeat: int = 0, rounds: int = 1) -> dict:
    """The N-run CLI sweep through the batched sweeper (first run, then the repeat with
    everything stored) for the current code and ``baseline``, beside the in-process
    ``nhstab.simulate`` of its runs, measured before, between and after them
    (``simulate_<tag>_s``: the mean; the load moves within minutes on a shared machine).
    ``rounds`` > 1 interleaves current and reference that many times, each into a fresh store
    (``cli_<tag>_<code>_rounds``; ``cli_<tag>_<code>`` is the first round), with a simulate
    measurement after each round."""
    out = _Noted(runs=n, baseline=str(baseline) if baseline else None) if out is None else out
    codes = [None] + ([baseline] if baseline else [])
    bare = [sys.executable, "-c", "import hydra, numba, pyarrow"]
    for tag in tags:
        traj = tag == "traj"
        ref_cmd = [sys.executable, "-c", _SIMULATE_REF, str(n), "1" if traj else "0",
                   *SWEEP10K]
        sims: list = []
        cpus: list = []
        _simulate_ref(ref_cmd, tmp, sims, cpus)
        got: dict = {code: [] for code in codes}
        for k in range(rounds):
            for code in codes:
                root = tmp / f"s10k-{tag}-{_label(code)}-{k}"
                cmd = [*RUN, "-m", "hydra/sweeper=batched", *SWEEP10K, f"ic.seed=range({n})",
                       f"sim.store_trajectory={str(traj).lower()}", f"store.root={root}",
                       f"hydra.sweep.dir={root}-m"]
                first = _run(cmd, tmp, code)
                again = _run(cmd, tmp, code)
                got[code].append({"first": first, "repeat": again})
                if k == 0:
                    out[f"cli_{tag}_{_label(code)}"] = got[code][0]
                if traj and code is None and query_repeat and k == 0:  # nhstab query
                    q = [sys.executable, "-c", "from runner.cli import main; main()", "query",
                         "SELECT count(*) AS n, avg(settling_s) AS s FROM runs", "--store",
                         str(root)]
                    rows = [(_run(bare, tmp)["wall_s"], _run(q, tmp)["wall_s"])
                            for _ in range(query_repeat)]
                    out["query"] = {"bare_s": [r[0] for r in rows],
                                    "query_s": [r[1] for r in rows]}
            _simulate_ref(ref_cmd, tmp, sims, cpus)
        if rounds > 1:
            for code in codes:
                out[f"cli_{tag}_{_label(code)}_rounds"] = got[code]
        out[f"simulate_{tag}_each_s"] = sims
        out[f"simulate_{tag}_s"] = sum(sims) / len(sims)
        if None not in cpus:  # the CPU time of the simulate calls: a ratio less moved by load
            out[f"simulate_{tag}_cpu_each_s"] = cpus
            out[f"simulate_{tag}_cpu_s"] = sum(cpus) / len(cpus)
    return out


#: the runner's per-run path in process: run_and_store of N metrics-only runs of the sweep's
#: experiments (or of random plant draws, as a robustness study's batch) into a fresh store,
#: minus the time inside its simulate calls; the kernel loaded from the cache before
_RUN_PATH = """
import json, sys, tempfile, time
from runner.compose import compose_job, experiment_from_config, hydra_context
import runner.execute as E
from nhstab.store import Store
kind, n, overrides = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
with hydra_context():
    exp, meta = experiment_from_config(compose_job([*overrides, "sim.store_trajectory=false"]))
if kind == "sweep":
    exps = [dict(exp, ic=dict(exp["ic"], seed=i)) for i in range(n)]
else:
    exps = [dict(exp, uncertainty={"kind": "random", "delta": 0.1, "seed": i,
                                   "perturb": ["plant"]}) for i in range(n)]
with tempfile.TemporaryDirectory() as d:
    E.run_and_store(Store(d), [dict(exps[0], sim=dict(exps[0]["sim"], horizon=0.01))], [meta])
real, inside = E._simulate, [0.0]
def timed(batch):
    t0 = time.perf_counter()
    try:
        return real(batch)
    finally:
        inside[0] += time.perf_counter() - t0
E._simulate = timed
with tempfile.TemporaryDirectory() as d:
    t0 = time.perf_counter()
    out = E.run_and_store(Store(d), exps, [meta] * n, sweep_id="bench")
    wall = time.perf_counter() - t0
assert len(out.ran) == n, out.ran
print(json.dumps({"wall_s": wall, "simulate_s": inside[0],
                  "per_run_ms": (wall - inside[0]) / n * 1e3}))
"""

#: the two batches of the run_path part: the 10,000-run sweep's experiments (1 s horizon:
#: the per-run path does not depend on it) and random plant draws of asmc_fl_1 at physical
_RUN_PATH_KINDS = {
    "sweep": [*SWEEP10K[:5], "ic.seed=0", "sim.horizon=1", "sim.dt=0.001", "sim.method=rk4"],
    "draws": ["case=asmc_fl_1", "fidelity=physical", "sim.horizon=1"],
}


def bench_run_path(n: int, tmp: Path, baseline: Path | None, repeat: int) -> dict:
    """run_and_store's cost per run beyond its simulate calls (:data:`_RUN_PATH`), current
    and ``baseline`` interleaved ``repeat`` times for each batch kind."""
    out: dict = _Noted(runs=n, baseline=str(baseline) if baseline else None)
    codes = [None] + ([baseline] if baseline else [])
    for kind, overrides in _RUN_PATH_KINDS.items():
        got: dict = {code: [] for code in codes}
        for _ in range(repeat):
            for code in codes:
                r = _run([sys.executable, "-c", _RUN_PATH, kind, str(n), *overrides], tmp, code)
                got[code].append(json.loads(r["last"]))
        for code in codes:
            out[f"run_path_{kind}_{_label(code)}"] = got[code]
    return out


def bench_reproduce(tmp: Path, baseline: Path | None, repeat: int) -> dict:
    """A warm ``nhstab reproduce`` (every run stored, the report written once before into the
    same ``--out``), current and reference interleaved, ``repeat`` times each."""
    out: dict = _Noted()
    codes = [None] + ([baseline] if baseline else [])
    cmds = {code: [sys.executable, "-c", "from runner.cli import main; main()", "reproduce",
                   "--store", str(tmp / f"repro-{_label(code)}"), "--out",
                   str(tmp / f"repro-out-{_label(code)}")] for code in codes}
    for code in codes:
        _run(cmds[code], tmp, code, ok=(0, 1))  # fills the store, writes the report
    walls: dict = {code: [] for code in codes}
    for _ in range(repeat):
        for code in codes:
            walls[code].append(_run(cmds[code], tmp, code, ok=(0, 1))["wall_s"])
    for code in codes:
        out[f"reproduce_{_label(code)}_s"] = walls[code]
    return out


def bench_compose60(tmp: Path, codes: list, out: dict) -> dict:
    """The compositions (and job configs made from them) of a 60-job per-job sweep with the
    basic launcher, in process, for each code (current first, then the reference)."""
    for code in codes:
        root = tmp / f"c60-{_label(code)}"
        r = _run([sys.executable, "-c", _COMPOSE_COUNT, "60", "-m", "case=bs_ppr_1",
                  "controller.k1=range(1,61)", "sim.horizon=0.1", f"store.root={root}",
                  f"hydra.sweep.dir={root}-m"], tmp, code)
        out[f"compose60_{_label(code)}"] = json.loads(r["last"])
    return out


def _median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


def _print12(r: dict) -> None:
    w = [r.get(f"reproduce_{code}_s") for code in ("current", "reference")]
    if all(w):
        print(f"warm nhstab reproduce: current / reference {_median(w[0]) / _median(w[1]):.2f}x"
              " (medians)")
    for code in ("current", "reference"):
        s = r.get(f"single_{code}")
        if s:
            b, m = _median(s["bare_s"]), _median(s["single_s"])
            print(f"single run ({code}): median {m:.2f} s vs bare import {b:.2f} s: "
                  f"{m / b:.2f}x")
    if "query" in r:
        b, q = _median(r["query"]["bare_s"]), _median(r["query"]["query_s"])
        print(f"nhstab query over {r['runs']} runs: median {q:.2f} s vs bare import {b:.2f} s: "
              f"{q / b:.2f}x")
    for tag in ("traj", "metrics"):
        if f"simulate_{tag}_s" not in r:
            continue
        sim = r[f"simulate_{tag}_s"]
        for code in ("current", "reference"):
            for c in r.get(f"cli_{tag}_{code}_rounds") or [r.get(f"cli_{tag}_{code}")]:
                if not c:
                    continue
                f, a = c["first"], c["repeat"]
                cpu = r.get(f"simulate_{tag}_cpu_s")
                print(f"{r['runs']}-run CLI sweep, {tag} ({code}): {f['wall_s']:.1f} s = "
                      f"{f['wall_s'] / sim:.2f}x the in-process simulate ({sim:.1f} s); peak "
                      f"RSS {f['peak_rss_mib']:.0f} MiB; repeat {a['wall_s']:.2f} s = "
                      f"{a['wall_s'] / f['wall_s']:.3f}x"
                      + (f"; CPU {f['cpu_s']:.1f} s = {f['cpu_s'] / cpu:.2f}x the simulate's "
                         f"({cpu:.1f} s), repeat CPU {a['cpu_s']:.2f} s"
                         if cpu and "cpu_s" in f else ""))
    for kind in _RUN_PATH_KINDS:
        med = {}
        for code in ("current", "reference"):
            got = r.get(f"run_path_{kind}_{code}")
            if got:
                med[code] = _median([g["per_run_ms"] for g in got])
                print(f"run_and_store per-run path, {kind} ({code}): median {med[code]:.3f} ms "
                      f"per run beyond simulate ({len(got)} samples of {r['runs']} runs)")
        if len(med) == 2:
            print(f"  {kind}: current / reference {med['current'] / med['reference']:.2f}x")
    for code in ("current", "reference"):
        c = r.get(f"compose60_{code}")
        if c:
            per_job = (c["compose_s"] + c.get("derive_s", 0.0)) / c["jobs"]
            print(f"60-job per-job sweep ({code}): {c['compositions']} compositions "
                  f"{c['compose_s']:.2f} s, {c.get('derived', 0)} job configs from copies "
                  f"{c.get('derive_s', 0.0):.2f} s: {per_job * 1e3:.0f} ms per job; wall "
                  f"{c['wall_s']:.1f} s")
    for code in ("current", "reference"):
        w = r.get(f"reproduce_{code}_s")
        if w:
            print(f"warm nhstab reproduce ({code}): {', '.join(f'{x:.1f}' for x in w)} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=10000)
    ap.add_argument("--jobs", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--only", choices=("cli10k", "per_job", "single", "targets12",
                                       "compose60", "reproduce", "sweep12", "run_path"),
                    action="append")
    ap.add_argument("--tags", default="traj,metrics",
                    help="sweep12: which sweeps, traj and/or metrics (comma-separated)")
    ap.add_argument("--baseline", type=Path, metavar="DIR",
                    help="targets12: a checkout of the reference code (git archive REF | tar -x"
                         " -C DIR), run beside the current one")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    todo = args.only or ["single", "per_job", "cli10k"]
    results: dict = {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "nproc": os.cpu_count(),
                     "loadavg_before": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="nhstab-bench-") as d:
        tmp = Path(d)
        if "single" in todo:
            results["single"] = bench_single(args.repeat, tmp)
            print(f"single run end to end: median {results['single']['median_s']:.2f} s "
                  f"({', '.join(f'{w:.2f}' for w in results['single']['walls_s'])})")
        if "per_job" in todo:
            r = results["per_job"] = bench_per_job(args.jobs, tmp)
            print(f"{args.jobs} jobs: basic {r['basic']['wall_s']:.1f} s "
                  f"({r['basic']['per_job_s'] * 1e3:.0f} ms/job), batched "
                  f"{r['batched']['wall_s']:.1f} s ({r['batched']['per_job_s'] * 1e3:.0f} "
                  f"ms/job): ratio {r['ratio_basic_over_batched']:.1f}x")
            ivp = r["solve_ivp"]
            print(f"solve_ivp RK45, one job of the same sweep: {ivp['wall_s']:.1f} s for "
                  f"{ivp['simulated_s']:.4g} s simulated"
                  f"{'' if ivp['finished'] else ' (stopped at the timeout)'}, "
                  f"{ivp['rhs_evaluations']} RHS evaluations; "
                  f"{'EXTRAPOLATED ' if not ivp['finished'] else ''}per 1 s job "
                  f"{ivp['extrapolated']['per_simulated_second_s']:.4g} s = "
                  f"{r['ratio_solve_ivp_over_batched_per_job']:.0f}x the batched cost per job; "
                  f"EXTRAPOLATED one 10 s run {ivp['extrapolated']['one_10s_run_s']:.4g} s")
        if "cli10k" in todo:
            r = results["cli10k"] = bench_cli(args.runs, tmp)
            print(f"CLI sweep of {args.runs} runs: {r['first']['wall_s']:.1f} s, peak RSS "
                  f"{r['first']['peak_rss_mib']} MiB; repeat (all stored) "
                  f"{r['repeat']['wall_s']:.1f} s")
        if "reproduce" in todo:
            r = results["reproduce"] = bench_reproduce(tmp, args.baseline, args.repeat)
            _print12(r)
        if "targets12" in todo:
            r = results["targets12"] = bench_targets12(args.runs, tmp, args.baseline,
                                                       args.repeat)
            _print12(r)
        if "sweep12" in todo:  # issue 12's sweep targets alone, beside the reference
            r = results["sweep12"] = bench_sweep12(args.runs, tmp, args.baseline,
                                                   tags=tuple(args.tags.split(",")),
                                                   rounds=args.repeat)
            _print12(r)
        if "run_path" in todo:  # the runner's per-run path in process (issues 12 and 13)
            r = results["run_path"] = bench_run_path(args.runs, tmp, args.baseline,
                                                     args.repeat)
            _print12(r)
        if "compose60" in todo:  # issue 12's composition target alone, beside the reference
            r = results["compose60"] = bench_compose60(
                tmp, [None] + ([args.baseline] if args.baseline else []),
                _Noted(baseline=str(args.baseline) if args.baseline else None))
            _print12(r)
    results["loadavg_after"] = os.getloadavg()
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
