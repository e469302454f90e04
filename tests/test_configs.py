"""Every config group option and every thesis case preset composes, instantiates and runs.

After lightning-hydra-template's tests/test_configs.py: compose through Hydra's compose API,
instantiate with ``hydra.utils.instantiate`` and with the runner's own plain-dict path (they
must agree), then run each for 0.1 s through the execute layer.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from hydra.utils import instantiate
from runner_util import PLAIN_BS

import nhstab
from runner.compose import compose_job, describe_error, experiment_from_config, hydra_context
from runner.execute import run_experiments
from runner.experiment import experiment_id, normalize_experiment, prepare
from runner.schema import ConfigError
from runner.sections import ic_values

CONF = resources.files("runner.conf")
GROUPS = ("plant", "controller", "fidelity", "disturbance", "ic", "sim", "metrics", "store",
          "report", "case", "belief", "uncertainty")
OPTIONS = [(g, p.name[:-5]) for g in GROUPS for p in sorted(CONF.joinpath(g).iterdir())
           if p.name.endswith(".yaml")]
#: what an option needs beside it to mean something (a belief of its own plant at physical
#: fidelity; random plant draws at physical fidelity)
WITH = {("belief", "free_link"): ["plant=free_link", "fidelity=physical", "belief.m=1.1"],
        ("belief", "ppr"): ["fidelity=physical", "belief.a1=2.4"],
        ("uncertainty", "random"): ["fidelity=physical"]}

# technical notes §4, typed in from the table (independent of the YAML files)
PI = math.pi
CASES = {
    "bs_ppr_1": ("ppr", "backstepping", dict(k1=1, k2=2.1, k3=2, k4=2.7, k5=1.2, k6=1, k7=1.2),
                 [PI, 1.8, -1.2, 1, 0.5, -0.5], 8, None, False, 0),
    "bs_ppr_2": ("ppr", "backstepping", dict(k1=1.3, k2=2.2, k3=1, k4=3, k5=1, k6=1.8, k7=1.7),
                 [0, 0, 0, 0.3, 0, 0], 7, None, False, 0),
    "bs_ppr_3": ("ppr", "backstepping", dict(k1=1.4, k2=1.2, k3=2, k4=1.5, k5=1.2, k6=2.8, k7=2),
                 [0, 1, -0.6, -1, 0.1, 0], 6, None, False, 0),
    "asmc_fl_1": ("free_link", "asmc", dict(k1=1.3, k2=2, k3=1, k4=1.6, k5=1.5),
                  [-PI, -0.8, 0.2, -0.8, -6, 2.5], 7, 5, False, 0),
    "asmc_fl_2": ("free_link", "asmc", dict(k1=1, k2=2.2, k3=1.7, k4=1, k5=1.1),
                  [0, 0, 0, 0, 0, 0], 8, 5, True, 0),
    "asmc_fl_3": ("free_link", "asmc", dict(k1=1, k2=1.2, k3=2.7, k4=1.4, k5=1),
                  [0, 0.01, 0.6, 0, 1.2, -0.25], 6, 3, False, 0),
    "asmcbf_fl_1": ("free_link", "asmc_bf", dict(c=1, k=1.5, M=2), [0, 0, 0, 0, 0, 0], 5, 5,
                    True, 6),
}


@pytest.fixture(scope="module")
def hydra():
    with hydra_context():
        yield


def compose(*overrides):
    cfg = compose_job(list(overrides))
    experiment, meta = experiment_from_config(cfg)
    return cfg, experiment, meta


def test_every_group_has_its_options():
    names = {g: {o for gg, o in OPTIONS if gg == g} for g in GROUPS}
    assert names["plant"] == {"ppr", "free_link"}
    assert names["controller"] == {"backstepping", "asmc", "asmc_bf", "sigma_process"}
    assert names["fidelity"] == {"thesis", "chained", "physical"}
    assert {"none", "thesis", "bias"} <= names["disturbance"]
    assert names["ic"] == {"fixed", "random_box"}
    assert set(CASES) <= names["case"]
    assert names["belief"] == {"none", "free_link", "ppr"}
    assert names["uncertainty"] == {"none", "random"}


@pytest.mark.parametrize(("group", "option"), OPTIONS)
def test_option_composes_and_instantiates(hydra, group, option):
    cfg, experiment, meta = compose(f"{group}={option}", *WITH.get((group, option), ()))
    assert cfg.hydra.runtime.choices[group] == option
    prepared = prepare(experiment)
    # Hydra's own instantiate of the _target_ nodes gives the same objects as the plain path
    plant = instantiate(cfg.plant, _convert_="all")
    if group == "uncertainty" and option != "none":  # the true plant is a draw around it
        assert type(plant) is type(prepared.model.plant) and plant != prepared.model.plant
        assert prepared.model.belief == plant
    else:
        assert plant == prepared.model.plant
    if group == "belief" and option != "none":
        assert prepared.model.belief == instantiate(cfg.belief, _convert_="all") != plant
    ctrl = instantiate(cfg.controller, _convert_="all")
    assert type(ctrl) is type(prepared.controller)
    assert ctrl == prepared.controller
    # the run id does not depend on metadata
    assert experiment_id(experiment) == prepared.run_id


def test_every_option_runs_briefly(hydra):
    exps = [compose(f"{g}={o}", "sim.horizon=0.1", *WITH.get((g, o), ()))[1] for g, o in OPTIONS]
    out = run_experiments(exps)
    bad = [(o, r["status"], r["message"]) for o, r in zip(OPTIONS, out.records, strict=True)
           if r["status"] == "failed"]
    assert not bad
    assert out.trajectories is not None and set(out.trajectories["run_id"]) == {
        r["run_id"] for r in out.records}


@pytest.mark.parametrize("case", sorted(CASES))
def test_case_preset_matches_the_thesis_table(hydra, case):
    plant, law, gains, ic, settle, surface, trivial, n_terms = CASES[case]
    cfg, experiment, meta = compose(f"case={case}")
    prepared = prepare(experiment)
    assert prepared.model.plant.name == plant
    assert prepared.controller.name == law
    for k, v in gains.items():
        assert getattr(prepared.controller, k) == pytest.approx(v), k
    np.testing.assert_allclose(prepared.ic, ic, rtol=0, atol=1e-15)
    assert len(prepared.disturbance.terms) == n_terms
    assert meta["case"] == {"name": case, "claimed_settling_s": settle,
                            "claimed_surface_s": surface, "trivial_ic": trivial}
    assert experiment["ic"]["mapping"] is None  # the fidelity's default (notes §1)
    assert normalize_experiment(experiment)["ic"]["mapping"] == "positional"


def test_every_case_runs_at_every_fidelity(hydra):
    exps, metas = [], []
    for case in sorted(CASES):
        for fid in nhstab.FIDELITIES:
            _, e, m = compose(f"case={case}", f"fidelity={fid}", "sim.horizon=0.1")
            exps.append(e)
            metas.append(m)
    out = run_experiments(exps, metas)
    for rec in out.records:
        assert rec["status"] in ("ok", "diverged", "left_domain"), rec["message"]
        assert rec["case"] in CASES
        assert rec["ic_mapping"] == ("chart" if rec["fidelity"] == "physical" else "positional")
    assert len({r["run_id"] for r in out.records}) == len(exps)


def test_case_gains_follow_the_law_not_the_case(hydra):
    # the specializing config gains/<case>_<law>: a case with another law keeps that law's
    # defaults, and the case's IC and plant
    _, e, meta = compose("case=bs_ppr_2", "controller=sigma_process")
    assert e["controller"]["_target_"] == "nhstab.SigmaProcess"
    assert "k1" not in e["controller"]
    assert e["ic"]["values"] == [0, 0, 0, 0.3, 0, 0]
    assert e["plant"]["_target_"] == "nhstab.PPR"
    assert meta["case"]["name"] == "bs_ppr_2"
    _, e2, _ = compose("case=bs_ppr_2", "controller.k1=5")
    assert e2["controller"]["k1"] == 5 and e2["controller"]["k2"] == 2.2


@pytest.mark.parametrize(("override", "words"), [
    ("plant=foo", ["plant/foo", "free_link", "ppr"]),
    ("controller.k9=1", ["controller.k9"]),
    ("sim.dt=abc", ["sim.dt", "abc"]),
    ("sim.store_trajectory=maybe", ["sim.store_trajectory", "maybe"]),
    ("disturbance.terms=[{channel: d1, coef: 1, zz: 2}]", ["zz"]),
    ("ic.values=[1,2]", None),
])
def test_composition_rejects_bad_keys_and_types(hydra, override, words):
    if words is None:  # a list of the wrong length passes OmegaConf; the runner rejects it
        _, e, _ = compose(override)
        with pytest.raises(ConfigError, match=r"ic\.values = \[1\.0, 2\.0\]"):
            normalize_experiment(e)
        return
    with pytest.raises(Exception) as info:
        compose(override)
    text = describe_error(info.value)
    for w in words:
        assert w in text, text
    assert "\n" not in text and "Traceback" not in text


def test_unknown_key_added_with_plus_is_rejected_by_the_law(hydra):
    _, e, _ = compose("+controller.k9=1")
    with pytest.raises(ConfigError, match="unknown key.*k9.*nhstab.Backstepping"):
        normalize_experiment(e)


def test_ids_identical_from_hydra_and_from_plain_dicts(hydra):
    _, e, meta = compose("ic.values=[0.5,0.3,0.2,0,0,0]", "sim.horizon=0.1",
                         "case.name=anything", "store.root=/elsewhere")
    assert experiment_id(e) == experiment_id(PLAIN_BS)
    # the same experiment written in another but equivalent way
    alt = dict(PLAIN_BS, ic={"kind": "fixed", "values": [0.5, 0.3, 0.2, 0.0, 0.0, 0.0],
                             "mapping": "positional"},
               plant={"_target_": "nhstab.plants.PPR", "a1": 2.3})
    assert experiment_id(alt) == experiment_id(PLAIN_BS)
    changed = dict(PLAIN_BS, sim={"horizon": 0.2})
    assert experiment_id(changed) != experiment_id(PLAIN_BS)
    assert normalize_experiment(normalize_experiment(e)) == normalize_experiment(e)


def test_mapping_null_means_the_fidelity_default(hydra):
    _, e_null, _ = compose("fidelity=physical")
    _, e_chart, _ = compose("fidelity=physical", "ic.mapping=chart")
    assert experiment_id(e_null) == experiment_id(e_chart)
    _, e_pos, _ = compose("fidelity=physical", "ic.mapping=positional")
    with pytest.raises(ConfigError, match="mapping must be 'chart' at physical"):
        prepare(e_pos)


def test_random_box_is_reproducible_from_the_seed(hydra):
    _, a, _ = compose("ic=random_box", "ic.seed=7")
    _, b, _ = compose("ic=random_box", "ic.seed=7")
    _, c, _ = compose("ic=random_box", "ic.seed=8")
    ia, ib, ic = (ic_values(normalize_experiment(x)["ic"]) for x in (a, b, c))
    np.testing.assert_array_equal(ia, ib)
    assert not np.allclose(ia, ic)
    low, high = np.array(a["ic"]["low"]), np.array(a["ic"]["high"])
    assert np.all(ia >= low) and np.all(ia <= high)
    # another process, from the seed and bounds alone
    code = ("import numpy as np; print(repr(np.random.default_rng(7).uniform("
            f"{list(low)}, {list(high)}).tolist()))")
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           check=True).stdout
    np.testing.assert_array_equal(ia, eval(other))  # noqa: S307 - our own repr of floats
    assert experiment_id(a) == experiment_id(b) != experiment_id(c)


def test_configs_ship_inside_the_package():
    # the editable install finds them as package data of runner.conf ...
    assert CONF.joinpath("config.yaml").is_file()
    assert CONF.joinpath("case", "bs_ppr_1.yaml").is_file()
    # ... and pyproject.toml ships them in a wheel
    text = Path(__file__).resolve().parents[1].joinpath("pyproject.toml").read_text()
    assert '"runner.conf" = ["*.yaml", "**/*.yaml"]' in text


@pytest.mark.slow
def test_configs_found_from_a_regular_pip_install(tmp_path):
    """Build a wheel, install it into a target directory (no editable finder), run a case."""
    repo = Path(__file__).resolve().parents[1]
    wheels = tmp_path / "wheels"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", str(repo), "--no-deps",
                            "-w", str(wheels), "-q"], capture_output=True, text=True,
                           timeout=600)
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = wheels.glob("nhstab-*.whl")
    target = tmp_path / "site"
    inst = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-compile",
                           "--target", str(target), str(wheel), "-q"], capture_output=True,
                          text=True, timeout=600)
    assert inst.returncode == 0, inst.stderr[-2000:]
    assert (target / "runner" / "conf" / "case" / "asmcbf_fl_1.yaml").is_file()
    code = (
        "import sys, runner, runner.app; "
        f"assert runner.__file__.startswith({str(target)!r}), runner.__file__; "
        "sys.exit(runner.app.run_cli(sys.argv[1:]))"
    )
    env = dict(os.environ, PYTHONPATH=str(target))
    # --dry-run composes, validates and builds the nhstab objects (no kernel compile: the
    # installed copy has its own, cold, numba cache)
    res = subprocess.run([sys.executable, "-c", code, "case=asmcbf_fl_1", "fidelity=physical",
                          "store.root=res", "--dry-run"], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "1 run (" in res.stdout and "not stored; 1 would run" in res.stdout
    shown = subprocess.run([sys.executable, "-c", code, "case=asmcbf_fl_1", "--cfg", "job"],
                           cwd=tmp_path, capture_output=True, text=True, timeout=300, env=env)
    assert shown.returncode == 0, shown.stderr
    assert "name: asmcbf_fl_1" in shown.stdout and "_target_: nhstab.ASMCBF" in shown.stdout
