"""A value is checked once on its way from YAML to the kernel, by its declaration (issue 12):
a law's gains and a plant's parameters declare their checks; the config schema derives keys,
defaults and types from those declarations; an experiment is normalized once and each
component checked once."""

from __future__ import annotations

import dataclasses

import pytest
from runner_util import PLAIN_BS

import nhstab
from runner import columns, schema
from runner import experiment as ex


@pytest.fixture
def counted(monkeypatch):
    calls = {"check_component": 0, "number": []}
    real_cc, real_num = schema.check_component, schema._number

    def cc(*a, **k):
        calls["check_component"] += 1
        return real_cc(*a, **k)

    def num(*a, **k):
        calls["number"].append(a[0])  # the key's path
        return real_num(*a, **k)

    monkeypatch.setattr(ex, "check_component", cc)
    monkeypatch.setattr(schema, "_number", num)
    return calls


def test_a_prepared_experiment_checks_each_component_once(counted):
    prepared = ex.prepare(PLAIN_BS)
    assert counted["check_component"] == 2  # plant and controller, each once
    columns.config_columns(prepared.experiment)
    again = ex.normalize_experiment(prepared.experiment)
    assert again is prepared.experiment and counted["check_component"] == 2
    assert (again.plant_cls, again.controller_cls) == (nhstab.PPR, nhstab.Backstepping)
    # 7 gains + 3 targets of the law, 5 parameters + the margin of the plant: each coerced
    # once, as a number because it is declared one
    gains = [f"controller.{f.name}" for f in dataclasses.fields(nhstab.Backstepping)
             if f.metadata.get("kind") == "number"]
    params = [f"plant.{f.name}" for f in dataclasses.fields(nhstab.PPR)
              if f.metadata.get("kind") == "number"]
    assert len(gains) == 10 and len(params) == 6
    counted["number"].clear()
    ex.normalize_experiment(dict(PLAIN_BS))
    component = [p for p in counted["number"] if p.startswith(("plant.", "controller."))]
    assert sorted(component) == sorted(gains + params)


def test_run_and_store_normalizes_each_experiment_once(tmp_path, monkeypatch):
    from runner import execute

    seen = []
    real = ex._normalized  # what normalize_experiment and normalize_many check with

    def norm(e, memo):
        seen.append(type(e).__name__)
        return real(e, memo)

    monkeypatch.setattr(ex, "_normalized", norm)
    out = execute.run_and_store(tmp_path / "st", [dict(PLAIN_BS)])
    assert out.ran and seen == ["dict"], seen


@pytest.mark.parametrize("plant", [nhstab.FreeLink, nhstab.PPR])
def test_plant_parameters_are_declared_with_their_checks(plant):
    """Every numeric parameter of nhstab's plants is declared (parameter()), so its check and
    its schema come from one place; the messages are the ones the runner tests expect."""
    declared = {f.name for f in dataclasses.fields(plant) if "check" in f.metadata}
    assert declared == {f.name for f in dataclasses.fields(plant) if f.init}
    name = sorted(declared - {"domain_margin"})[0]
    with pytest.raises(ValueError, match=f"plant parameter {name} must be a finite number > 0, "
                                         "got -1.0"):
        plant(**{name: -1})
    with pytest.raises(ValueError, match="domain_margin must be in"):
        plant(domain_margin=2.0)
    _, section = schema.check_component("plant", {"_target_": f"nhstab.{plant.__name__}",
                                                  name: 2}, nhstab.plants.Plant)
    assert section[name] == 2.0 and isinstance(section[name], float)
    with pytest.raises(schema.ConfigError, match=f"plant.{name} = 'x': expected a number"):
        schema.check_component("plant", {"_target_": f"nhstab.{plant.__name__}", name: "x"},
                               nhstab.plants.Plant)


def test_the_switch_schema_is_the_switch_declaration():
    from nhstab.controllers.base import Controller

    base = {"_target_": "nhstab.ASMC", "k1": 1, "k2": 1, "k3": 1, "k4": 1, "k5": 1}
    _, sec = schema.check_component("controller", dict(base, switch="sat"), Controller)
    assert sec["switch"] == {"kind": "sat", "width": 0.05}
    with pytest.raises(schema.ConfigError,
                       match=r"controller.switch: unknown key\(s\) phi \(known: kind, width\)"):
        schema.check_component("controller", dict(base, switch={"phi": 1}), Controller)


@pytest.mark.parametrize("low, words", [
    ([-1, -1, True, 0, 0, 0], "ic.low[2] = True: expected a number"),
    ([-1, -1, "x", 0, 0, 0], "ic.low[2] = 'x': expected a number"),
    ([-1, -1, None, 0, 0, 0], "ic.low[2] = None: expected a value (float)"),
    ("abc", "ic.low = 'abc': expected a list"),
])
def test_a_list_entry_is_checked_and_named_like_any_value(low, words):
    """The per-annotation coercers (runner.schema._coercer) keep the messages: the fast path
    for plain numbers hands anything else to the entry's own check."""
    from runner.schema import ConfigError
    from runner.sections import check_ic

    ic = {"kind": "random_box", "seed": 1, "low": low, "high": [1] * 6}
    with pytest.raises(ConfigError) as info:
        check_ic(ic, "thesis")
    assert str(info.value).startswith(words), str(info.value)
    ok = check_ic(dict(ic, low=[-1, -1.5, 0, 0, 0, 0]), "thesis")
    assert ok["low"] == [-1.0, -1.5, 0.0, 0.0, 0.0, 0.0]
    assert all(type(v) is float for v in ok["low"] + ok["high"])


@pytest.mark.parametrize("check, section, words", [
    ("check_ic", {"kind": "random_box", "seed": -1, "low": [0] * 5, "high": [1] * 6},
     "ic.low = [0.0, 0.0, 0.0, 0.0, 0.0]: expected 6 entries"),
    ("check_ic", {"kind": "random_box", "seed": -1, "low": [2] * 6, "high": [1] * 6},
     "ic.seed = -1: must be an integer >= 0"),
    ("check_uncertainty", {"kind": "random", "seed": -1, "delta": 2.0},
     "uncertainty.delta = 2.0: must be a number in [0, 1)"),
    ("check_uncertainty", {"kind": "random", "seed": -1, "delta": 0.1},
     "uncertainty.seed = -1: must be an integer >= 0"),
])
def test_a_section_wrong_twice_names_the_same_key_first(check, section, words):
    """Of two errors in one section, the message names the one it always named first."""
    from runner import sections
    from runner.schema import ConfigError

    with pytest.raises(ConfigError) as info:
        getattr(sections, check)(section, "thesis")
    assert str(info.value).startswith(words), str(info.value)


def test_an_integral_float_is_an_integer_in_the_stores_range():
    """``ic.seed = 3.0`` is the integer 3, and ``1e30`` (integral, too) is out of the store's
    64-bit range like the integer it equals: it was taken as is and failed at the write."""
    section = {"kind": "random_box", "seed": 3.0}
    assert schema.check_section("ic", section, schema.RandomBoxIC)["seed"] == 3
    with pytest.raises(schema.ConfigError, match=r"ic.seed = 1000000000000000019884624838656: "
                                                 r"out of range"):
        schema.check_section("ic", dict(section, seed=1e30), schema.RandomBoxIC)
