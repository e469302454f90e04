"""nhstab.kernels: per-law kernels, their cache key, and the compile message (issues 9, 10)."""

from __future__ import annotations

import inspect
import json
import subprocess
import sys

import numpy as np
import pytest

import nhstab
from nhstab import kernels


def test_compile_message_says_what_and_how_long_then_progress(monkeypatch, tmp_path):
    """A cold start is not silent: one line naming the parts to compile and the estimated
    duration, then one line per part compiled; a warm start says nothing. Two laws on one
    plant share the loop and the plant's part: each part is compiled once."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    kernels.clear_caches()

    def compile_part(part):
        part.marker.parent.mkdir(parents=True, exist_ok=True)
        part.marker.touch()
        return 6.0

    monkeypatch.setattr(kernels, "compile_part", compile_part)
    monkeypatch.setattr(kernels.os, "cpu_count", lambda: 1)
    monkeypatch.setattr(kernels.os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    lines: list[str] = []
    done = kernels.compile_kernels([nhstab.ASMC, nhstab.Backstepping, nhstab.ASMC], lines.append)
    assert set(done) == {"loop", "law-asmc", "plant-free_link", "law-backstepping"}
    assert lines[0].startswith("compiling the simulation kernel's parts loop, ")
    # nothing recorded on this machine: the default per kind, one after the other
    expect = sum(kernels.DEFAULT_PART_CPU_S[k] for k in ("loop", "law", "law", "plant"))
    assert f"about {expect:.0f} s on 1 core(s)" in lines[0]
    assert lines[1] == "  compiled loop (1/4) in 6 s"
    assert len(lines) == 5 and all(" in 6 s" in line for line in lines[1:])
    lines.clear()
    assert kernels.compile_kernels([nhstab.ASMC], lines.append) == {}
    assert lines == []
    kernels.clear_caches()


def _record(**costs) -> None:
    """Compile costs as :func:`nhstab.kernels.compile_one` records them."""
    for name, cpu_s in costs.items():
        kernels._record_cost(name.replace("__", "-"), cpu_s)


def test_compile_estimate_is_the_recorded_costs_scheduled_on_the_workers(monkeypatch, tmp_path):
    """The announced duration (docs/simulator.md, "The compile announcement"): each kernel's
    recorded CPU (else the mean of the recorded ones, else the default), handed in order to
    the first free worker after its start-up, stretched by a load above the core count."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    est = kernels.compile_estimate
    default = kernels.DEFAULT_PART_CPU_S
    assert est(["loop", "law-a"], 1, load=0.0, cores=2) == default["loop"] + default["law"]
    _record(**{"law__a": 10.0, "law__b": 20.0, "loop": 16.0})
    assert kernels.recorded_costs() == {"law-a": 10.0, "law-b": 20.0, "loop": 16.0}
    start = kernels.WORKER_START_S
    # a -> worker 0, b -> worker 1, c (unrecorded: the mean of the laws, 15) -> worker 0;
    # an unrecorded loop variant costs the recorded loop's figure
    assert est(["law-a", "law-b", "law-c"], 2, load=0.0, cores=2) == max(start + 10 + 15,
                                                                         start + 20)
    assert est(["loop_f001"], 1, load=0.0, cores=2) == 16.0
    assert est(["plant-p"], 1, load=0.0, cores=2) == default["plant"]
    assert est(["law-b"], 1, load=1.9, cores=2) == 20.0  # a load within the cores: no stretch
    assert est(["law-b"], 1, load=6.0, cores=2) == 20.0 * 3.0
    _record(**{"law__a": 12.5})  # a later compile of the same part replaces its figure
    assert kernels.recorded_costs()["law-a"] == 12.5


def test_the_announcement_prints_the_estimate_and_a_compile_records_its_cost(monkeypatch,
                                                                           tmp_path):
    """What is printed is :func:`nhstab.kernels.compile_estimate` of the parts to compile on
    the workers used, and :func:`nhstab.kernels.compile_part` records the CPU it took under
    the part's name for the next estimate."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    kernels.clear_caches()
    monkeypatch.setattr(kernels.os, "cpu_count", lambda: 1)
    monkeypatch.setattr(kernels.os, "getloadavg", lambda: (3.0, 0.0, 0.0))
    _record(**{"loop": 7.0, "law__asmc": 2.0, "plant__free_link": 4.0})
    monkeypatch.setattr(kernels, "_compile", lambda part: sum(i * i for i in range(200_000)))
    lines: list[str] = []
    kernels.compile_kernels([nhstab.ASMC, nhstab.ASMCBF], lines.append)
    # loop 7 + asmc 2 + asmc_bf (the laws' mean, 2) + free link 4 in one worker, at load 3
    assert f"about {(7.0 + 2.0 + 2.0 + 4.0) * 3.0:.0f} s on 1 core(s)" in lines[0]
    costs = kernels.recorded_costs()
    assert set(costs) == {"loop", "law-asmc", "law-asmc_bf", "plant-free_link"}
    assert 0.0 < costs["law-asmc_bf"] < 2.0  # this compile's own CPU, not the estimate
    kernels.clear_caches()


def test_kernel_key_differs_per_law_and_the_source_names_the_law():
    assert kernels.kernel_key(nhstab.ASMC) != kernels.kernel_key(nhstab.ASMCBF)
    assert kernels.kernel_key(nhstab.ASMC, nhstab.PPR) != kernels.kernel_key(nhstab.ASMC)
    src = kernels._source("nhstab.controllers.asmc", False, nhstab.PPR)
    assert "from nhstab.controllers.asmc import law as _law" in src
    assert "from nhstab.kernels import no_update as _update" in src
    assert f"import {kernels._plant_part(nhstab.PPR).stem} as _plant" in src
    sources = [src] + [part.source() for part in kernels.kernel_parts(nhstab.ASMC, nhstab.PPR)]
    assert "from nhstab.plants import ppr_dynamics as _dynamics" in sources[3]
    assert "from nhstab.controllers.asmc import law as _law" in sources[2]
    for text in sources:
        assert not [line for line in text.partition("# END-OF-HEADER")[0].splitlines()
                    if "  # bound: " in line]
    src = kernels._source("nhstab.controllers.sigma_process", True)
    assert "from nhstab.controllers.sigma_process import update as _update" in src
    # the loop is one for every law and plant; a law's part is its own
    loop, law, plant = kernels.kernel_parts(nhstab.ASMCBF)
    assert loop == kernels.kernel_parts(nhstab.ASMC, nhstab.PPR)[0]
    assert law != kernels.kernel_parts(nhstab.ASMC)[1]
    assert plant == kernels.kernel_parts(nhstab.ASMC)[2]


def _array_copies(dispatcher) -> list[str]:
    """Assignments ``array_var = other_var`` left in a compiled function's typed IR."""
    from numba.core import ir

    ann = dispatcher.overloads[dispatcher.signatures[0]].type_annotation
    return [str(st) for blk in ann.blocks.values() for st in blk.body
            if isinstance(st, ir.Assign) and isinstance(st.value, ir.Var)
            and "array" in str(ann.typemap[st.target.name])]


def test_kernel_pipeline_removes_the_copies_inlining_makes():
    """The 5x regression of the per-law kernels (docs/benchmarks.md): an ``inline="always"``
    callee's array parameters become copies of the caller's arrays, each an atomic reference
    count per call; the kernel's pipeline propagates them away, as numba's parfors do."""
    import numpy as np
    from numba import njit

    from nhstab._numba_pipeline import KernelPipeline

    @njit(inline="always")
    def axpy(a, b, c, i):
        c[i] = a[i] * b[i]

    def loop(a, b, c):
        for i in range(a.shape[0]):
            axpy(a, b, c, i)

    plain = njit(loop)
    kernel_like = njit(pipeline_class=KernelPipeline)(loop)
    for fn in (plain, kernel_like):
        a, c = np.arange(4.0), np.zeros(4)
        fn(a, a, c)
        assert c.tolist() == [0.0, 1.0, 4.0, 9.0]
    assert len(_array_copies(plain)) == 3  # numba's own pipeline: the copies are there
    assert _array_copies(kernel_like) == []


def test_generated_kernels_use_the_kernel_pipeline():
    from nhstab._numba_pipeline import KernelPipeline

    mod = kernels.kernel(nhstab.ASMC)
    law, plant = (p.module() for p in kernels.kernel_parts(nhstab.ASMC)[1:])
    for fn in (mod.run_batch, mod.evaluate_single, mod.loop, law.law_chunk, law.update_chunk,
               plant.chart_chunk, plant.forces_chunk, plant.derivative_chunk,
               plant.theta_final_chunk):
        assert fn._compiler.pipeline_class is KernelPipeline
    # the loop's first arguments are the parts' functions as kernels declares them
    head = tuple(inspect.signature(mod.loop.py_func).parameters)[:len(mod._head)]
    assert head == (*kernels.PART_FUNCTIONS["law"],
                    *kernels.PART_FUNCTIONS["plant"], "angle_index", "has_update")
    assert all(hasattr(m, name) for m, kind in ((law, "law"), (plant, "plant"))
               for name in kernels.PART_FUNCTIONS[kind])


def test_features_of_a_batch_name_the_paths_it_uses():
    """The kernel's specialization key (issue 10): what a batch's settings use."""
    assert kernels.features_for() == kernels.NOMINAL == kernels.Features(2, False, False)
    assert kernels.features_for("euler") == kernels.Features(method=0)
    assert kernels.features_for("rk45") == kernels.NOMINAL  # evaluate_single
    assert kernels.features_for(control="sampled").sampled
    assert kernels.features_for(noise_std=[0, 0, 0.1, 0, 0, 0]).noise
    # a belief, like the input-channel errors, is a run-time path of every kernel: a robustness
    # study runs it in the same batches as its nominal runs
    assert "belief" not in kernels.Features._fields
    # the header binds them; the nominal kernel keeps its file name, the others get a suffix
    head = kernels._source("nhstab.controllers.asmc", False, None, None,
                           kernels.Features(1, True, False)).partition("# END-OF")[0]
    assert {"_METHOD = 1", "_SAMPLED = True", "_NOISE = False",
            "_HAS_UPDATE = False"} <= set(head.splitlines())
    assert kernels._variant(None, kernels.NOMINAL) == ""
    assert kernels._variant(None, kernels.Features(1, True, False)) == "_f110"


def test_simulate_compiles_the_paths_its_batch_uses():
    """A noisy batch runs in a kernel with the noise path (not the nominal one, which would
    ignore it), a nominal batch in the nominal kernel."""
    model = nhstab.Model(nhstab.FreeLink(), "thesis")
    ctrl = nhstab.ASMCBF(c=1.0, k=1.5, M=2.0)
    x0 = model.initial_state(np.array([[0.5, 0.0, 0.3, 0.0, 0.2, 0.0]]))
    kw = dict(horizon=0.05, dt=1e-3, store_trajectory=False)
    nominal = nhstab.simulate(model, ctrl, x0, **kw)
    noisy = nhstab.simulate(model, ctrl, x0, noise_std=0.05, **kw)
    assert not np.array_equal(nominal.metrics, noisy.metrics)
    assert kernels.kernel(nhstab.ASMCBF, nhstab.FreeLink)._NOISE is False
    assert kernels.kernel(nhstab.ASMCBF, nhstab.FreeLink,
                          features=kernels.Features(noise=True))._NOISE is True
    # the law's constants (its switch kind, its basis pairs) are part of the kernel too
    assert kernels.is_compiled(nhstab.ASMCBF, nhstab.FreeLink,
                               features=kernels.features_for(noise_std=0.05, controller=ctrl))
    assert kernels.features_for(controller=ctrl).constants == ctrl.kernel_constants() != ()


_COUNT = """
import json, nhstab
from nhstab import kernels
out = {}
for name, feats in (("nominal", kernels.NOMINAL), ("all", kernels.Features(2, True, True))):
    mod = kernels.kernel(nhstab.LinearFeedback, nhstab.PPR, features=feats)
    kernels.compile_one(nhstab.LinearFeedback, nhstab.PPR, features=feats)
    cres = next(iter(mod.loop.overloads.values()))
    body = [st for b in cres.type_annotation.blocks.values() for st in b.body]
    out[name] = [len(body), sum("gaussian_noise" in str(st) for st in body),
                 sum("delayed_inputs" in str(st) for st in body)]
print(json.dumps(out))
"""


@pytest.mark.slow
def test_unused_paths_are_pruned_before_typing(tmp_path):
    """The nominal kernel's typed IR (what numba types and lowers, hence its compile time)
    holds no noise generator and is smaller than the kernel with every path."""
    import os

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    proc = subprocess.run([sys.executable, "-c", _COUNT], env=env, capture_output=True,
                          text=True, check=True)
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["all"][1] > 0 and got["nominal"][1] == 0
    assert got["nominal"][0] < 0.9 * got["all"][0]


_COMPILER = """
import json, os, sys, time
import nhstab
from nhstab import kernels
print("ready", flush=True)
while not os.path.exists(sys.argv[1]):  # both start the compile together
    time.sleep(0.01)
kernels.compile_one(nhstab.LinearFeedback, nhstab.PPR)
st = kernels.kernel(nhstab.LinearFeedback, nhstab.PPR).loop.stats
print(json.dumps([sum(st.cache_misses.values()), sum(st.cache_hits.values())]))
"""


@pytest.mark.slow
def test_two_processes_needing_one_kernel_compile_it_once(tmp_path):
    """Two processes that need the same uncached kernel at once (two test workers, parallel
    sweeps, a launcher's jobs): one compiles it, the other waits and loads it from the cache
    (a cache hit), instead of both compiling it."""
    import os

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    go = tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", _COMPILER, str(go)], env=env,
                              stdout=subprocess.PIPE, text=True) for _ in range(2)]
    for p in procs:
        assert p.stdout.readline().strip() == "ready"
    go.touch()
    got = []
    for p in procs:
        out, _ = p.communicate(timeout=900)
        assert p.returncode == 0
        got.append(tuple(json.loads(out.strip().splitlines()[-1])))
    assert sorted(got) == [(0, 1), (1, 0)], got  # one compile (a miss), one load (a hit)


def test_the_runner_compiles_the_kernels_of_the_paths_its_runs_use(monkeypatch):
    """Before any run, the runner compiles each batch's kernel with the paths its settings use
    (a sampled sweep's kernel is not the nominal one, which would be compiled for nothing)."""
    from runner import execute
    from runner.compose import compose_job, experiment_from_config, hydra_context
    from runner.experiment import prepare

    with hydra_context():
        prepared = [prepare(experiment_from_config(compose_job(list(o)))[0]) for o in (
            ["case=bs_ppr_1"],
            ["case=bs_ppr_1", "sim.control=sampled", "sim.sample_period=0.01"],
            ["case=bs_ppr_1", "sim.noise_std=0.01", "sim.method=euler"])]
    seen = []
    monkeypatch.setattr(kernels, "compile_kernels", lambda specs, progress: seen.extend(specs))
    execute.compile_kernels(prepared)
    assert [s[2] for s in seen] == [kernels.NOMINAL, kernels.Features(sampled=True),
                                    kernels.Features(method=0, noise=True)]
    assert {s[:2] for s in seen} == {(nhstab.Backstepping, nhstab.PPR)}
