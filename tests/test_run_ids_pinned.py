"""The run ids of today's experiments, pinned: a refactor of how a config becomes an
experiment (runner/experiment.py, runner/schema.py) must not change them, so that a store
written before it still dedupes (docs/architecture.md, "The experiment").

A run id is ``sha256(experiment_hash-text, nhstab version, nhstab source hash)``
(nhstab/store/ids.py); the pinned value is the experiment's hash, the part the runner decides,
which no edit of nhstab/ changes. The record's config columns are pinned the same way (one
digest per experiment). Regenerate with ``python tests/test_run_ids_pinned.py`` only for a
change that is meant to re-identify every stored run.
"""

from __future__ import annotations

import hashlib
import json

import pytest

#: one job per thesis case and fidelity, and the sections that only some runs have
JOBS = {
    **{f"{c}/{f}": [f"case={c}", f"fidelity={f}"]
       for c in ("bs_ppr_1", "bs_ppr_2", "bs_ppr_3", "asmc_fl_1", "asmc_fl_2", "asmc_fl_3",
                 "asmcbf_fl_1")
       for f in ("thesis", "chained", "physical")},
    "sigma_process/physical": ["case=bs_ppr_1", "controller=sigma_process", "fidelity=physical"],
    "draw": ["case=asmc_fl_1", "fidelity=physical", "uncertainty=random", "uncertainty.delta=0.2",
             "uncertainty.seed=3", "uncertainty.perturb=[plant,input_gain]"],
    "belief": ["case=bs_ppr_1", "fidelity=physical", "plant=free_link", "belief=free_link",
               "belief.m=1.3"],
    "box": ["plant=free_link", "controller=asmc", "ic=random_box", "ic.seed=4",
            "disturbance=thesis", "disturbance.scale=0.5", "sim.noise_std=0.01",
            "sim.input_gain=[1.1,0.9,1.0]", "sim.v_limit=2"],
}
#: a sweep as the batched sweeper identifies it: one composed base, values set on plain dicts
SWEEP_BASE = ["case=asmc_fl_2", "fidelity=chained"]
SWEEP = [("controller.c1", [1, 1.5, 2.0]), ("ic.values", [[0.1, 0.2, 0.3, 0, 0, 0], None])]

PINNED_IDS = {
    "bs_ppr_1/thesis": "67ea81194f0ffc45",
    "bs_ppr_1/chained": "8023658af3f7d7ba",
    "bs_ppr_1/physical": "4611781106a53ccf",
    "bs_ppr_2/thesis": "60b44d0629bd20a2",
    "bs_ppr_2/chained": "2fec06e52234d36c",
    "bs_ppr_2/physical": "314f065c5112af02",
    "bs_ppr_3/thesis": "e7a2ea9c1382e18c",
    "bs_ppr_3/chained": "18154a119561bbde",
    "bs_ppr_3/physical": "aa342a59cb5fef38",
    "asmc_fl_1/thesis": "9aaf193e5339b7b6",
    "asmc_fl_1/chained": "292a941face889ab",
    "asmc_fl_1/physical": "350be7e4855141c5",
    "asmc_fl_2/thesis": "bc91f6fed0368e45",
    "asmc_fl_2/chained": "6ef108a4496992bd",
    "asmc_fl_2/physical": "48115f3a0b5d3b2d",
    "asmc_fl_3/thesis": "5b5b0cebb5203a68",
    "asmc_fl_3/chained": "3118e0cb328fea8c",
    "asmc_fl_3/physical": "a42cc9a4a0053f57",
    "asmcbf_fl_1/thesis": "dec68bdbfa5c707f",
    "asmcbf_fl_1/chained": "f54c72195822887d",
    "asmcbf_fl_1/physical": "12ce890035eac6c8",
    "sigma_process/physical": "00961d93c1b3dbff",
    "draw": "8198b4e99bd13806",
    "belief": "044823751f4709af",
    "box": "9f66482f2a89f219"
}
PINNED_COLUMNS = {
    "bs_ppr_1/thesis": "62281c679fb95e2e",
    "bs_ppr_1/chained": "b614762c1201bcb9",
    "bs_ppr_1/physical": "f5059592cc6d0481",
    "bs_ppr_2/thesis": "c37eee48117bfcd7",
    "bs_ppr_2/chained": "a538f2d35a4e2047",
    "bs_ppr_2/physical": "d0d656284bd2a863",
    "bs_ppr_3/thesis": "ce7f3f9a29b7d799",
    "bs_ppr_3/chained": "62ec1e5ea90f80d2",
    "bs_ppr_3/physical": "57447c321d81401a",
    "asmc_fl_1/thesis": "9c2370ecea6af542",
    "asmc_fl_1/chained": "e1a449a8934aa679",
    "asmc_fl_1/physical": "a41a4d33b06ffdf9",
    "asmc_fl_2/thesis": "6a6a59e0f824e41d",
    "asmc_fl_2/chained": "8d14a565afe02d39",
    "asmc_fl_2/physical": "5b61329ba7f03c3b",
    "asmc_fl_3/thesis": "5ebd0ba7acb16e59",
    "asmc_fl_3/chained": "ff2dea608105d394",
    "asmc_fl_3/physical": "86c4f15153b3f953",
    "asmcbf_fl_1/thesis": "30bf71cf7f0ddcbc",
    "asmcbf_fl_1/chained": "a5ad275b6aa7d557",
    "asmcbf_fl_1/physical": "da8728204ea344b3",
    "sigma_process/physical": "f0f68a2f3a0b09ee",
    "draw": "6c0f49568fc7fcfb",
    "belief": "034b04666d782554",
    "box": "8ed94cc4435140e4"
}
PINNED_SWEEP = [
    "65ec6978e00b3a66",
    "8d9ea1573d1a2032",
    "1453c87a2245dcb1",
    "28a0dc59264cf571",
    "c2c3b9654f98b2e0",
    "0f922a1d221ff485"
]


def _compute():
    from nhstab.store import experiment_hashes
    from runner.columns import config_columns
    from runner.compose import compose_container, experiment_from_container, hydra_context
    from runner.expand import set_path
    from runner.experiment import experiment_ids, prepare_many

    exps = {}
    with hydra_context():
        for name, overrides in JOBS.items():
            container, choices = compose_container(overrides)
            exps[name] = experiment_from_container(container, choices, overrides)[0]
        base = experiment_from_container(*compose_container(SWEEP_BASE), SWEEP_BASE)[0]
    prepared = dict(zip(exps, prepare_many(list(exps.values())), strict=True))
    ids = dict(zip(exps, experiment_hashes([p.experiment.config for p in prepared.values()]),
                   strict=True))
    columns = {}
    for name, p in prepared.items():
        cols = config_columns(p.experiment, p.ic, p.realized)
        text = json.dumps(cols, sort_keys=True, default=repr)
        columns[name] = hashlib.sha256(text.encode()).hexdigest()[:16]
    jobs = []
    for c in SWEEP[0][1]:
        for values in SWEEP[1][1]:
            job = json.loads(json.dumps(base))
            set_path(job, "controller.c1", c)
            if values is not None:
                set_path(job, "ic.values", values)
            jobs.append(job)
    sweep_ids = experiment_ids(jobs)
    from runner.experiment import experiment_id

    assert sweep_ids == [experiment_id(j) for j in jobs]
    sweep = experiment_hashes([prepare_many([j])[0].experiment.config for j in jobs])
    return ids, columns, sweep


@pytest.fixture(scope="module")
def computed():
    return _compute()


def test_every_case_keeps_its_experiment_hash(computed):
    assert computed[0] == PINNED_IDS


def test_every_case_keeps_its_config_columns(computed):
    assert computed[1] == PINNED_COLUMNS


def test_a_sweeps_runs_keep_their_experiment_hashes(computed):
    assert computed[2] == PINNED_SWEEP
    assert len(set(PINNED_SWEEP)) == len(PINNED_SWEEP)


if __name__ == "__main__":
    ids, columns, sweep = _compute()
    print("PINNED_IDS =", json.dumps(ids, indent=4))
    print("PINNED_COLUMNS =", json.dumps(columns, indent=4))
    print("PINNED_SWEEP =", json.dumps(sweep, indent=4))
