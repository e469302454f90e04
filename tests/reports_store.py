"""A real results store filled with runs of ``nhstab.simulate``, for the reports tests.

The records mimic what the runner stores (docs/architecture.md, "Store contract"): run id,
status, message, flattened config (plant, controller, fidelity, case, adaptation, ic_mapping,
gains by name, ic_x ... ic_dtheta), every metric of ``nhstab.METRIC_NAMES``, the claim metadata
of the case presets (claimed_settling_s, claimed_surface_s, trivial_ic), provenance, and the
experiment as ``config`` JSON. Trajectories are ``SimulationResult.to_frame(b)`` with a
``run_id`` column. Nothing here is checked against expected numbers: the tests compare reports
with what this store holds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from html.parser import HTMLParser

import numpy as np
import pandas as pd
from cases import CASES, Case, make_controller, make_plant

import nhstab
from nhstab.store import Store, run_id
from nhstab.vocabulary import IC_NAMES

#: the claims of technical notes §4 (settling bound, surface time), as the case presets hold them
CLAIMS = {
    "bs_ppr_1": (8.0, None), "bs_ppr_2": (7.0, None), "bs_ppr_3": (6.0, None),
    "asmc_fl_1": (7.0, 5.0), "asmc_fl_2": (8.0, 5.0), "asmc_fl_3": (6.0, 3.0),
    "asmcbf_fl_1": (5.0, 5.0),
}

HORIZON = 10.0
DT = 1e-3
OUTPUT_DT = 0.01


@dataclass(frozen=True)
class Spec:
    """One run to simulate."""

    case: Case
    law: str  # the case's law or "sigma_process"
    fidelity: str
    adaptation: str | None
    ic: tuple
    extra: tuple = ()  # extra (column, value) pairs for the record
    ic_mapping: str | None = None  # None: the fidelity's default (notes §1)

    @property
    def mapping(self) -> str:
        if self.ic_mapping is not None:
            return self.ic_mapping
        return "chart" if self.fidelity == "physical" else "positional"


def _controller(spec: Spec):
    if spec.law == "sigma_process":
        return nhstab.SigmaProcess()
    over = {} if spec.adaptation is None else {"adaptation": spec.adaptation}
    return make_controller(spec.case, **over)


def _gains(ctrl) -> dict:
    out = {}
    for k, v in vars(ctrl).items():
        if isinstance(v, bool) or not isinstance(v, int | float):
            continue
        out[k] = float(v)
    return out


def _experiment(spec: Spec, plant, ctrl) -> dict:
    plant_params = {k: float(v) for k, v in vars(plant).items() if isinstance(v, float)}
    return {
        "plant": {"name": plant.name, **plant_params},
        "controller": {"name": ctrl.name, **_gains(ctrl),
                       **({"adaptation": spec.adaptation} if spec.adaptation else {})},
        "fidelity": spec.fidelity,
        "disturbance": {"preset": spec.case.disturbance or "none"},
        "ic": {"values": [float(v) for v in spec.ic], "mapping": spec.mapping},
        "sim": {"horizon": HORIZON, "dt": DT, "output_dt": OUTPUT_DT, "method": "rk4"},
        "metrics": {"eps_rel": 0.02, "eps_abs": 0.01},
    }


def _record(spec: Spec, plant, ctrl, metrics: dict, status: str, message: str) -> dict:
    exp = _experiment(spec, plant, ctrl)
    claimed, surface = CLAIMS[spec.case.name]
    rec = {
        "run_id": run_id(exp),
        "status": status,
        "message": message,
        "config": exp,
        "case": spec.case.name,
        "plant": plant.name,
        "controller": ctrl.name,
        "fidelity": spec.fidelity,
        "adaptation": spec.adaptation,
        "ic_mapping": spec.mapping,
        **{f"ic_{n}": float(v) for n, v in zip(IC_NAMES, spec.ic, strict=True)},
        **_gains(ctrl),
        **{f"plant_{k}": v for k, v in exp["plant"].items() if k != "name"},
        "claimed_settling_s": claimed,
        "claimed_surface_s": surface if surface is not None else math.nan,
        "trivial_ic": spec.case.trivial_ic,
        "disturbance": spec.case.disturbance or "none",
        "nhstab_version": nhstab.__version__,
        "source_hash": nhstab.source_hash(),
    }
    for name in nhstab.METRIC_NAMES:
        v = metrics[name]
        rec[name] = bool(v) if name == "settled" else float(v)
    rec.update(dict(spec.extra))
    return rec


def simulate_into(store: Store, specs: Sequence[Spec], *, trajectories: bool = True,
                  sweep_id: str | None = None) -> list[str]:
    """Simulate ``specs`` (one batch per law, plant and fidelity) and store them; their ids."""
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(specs):
        groups.setdefault((s.law, s.case.plant, s.fidelity, s.case.disturbance), []).append(i)
    ids: list[str | None] = [None] * len(specs)
    for idx in groups.values():
        batch = [specs[i] for i in idx]
        plant = make_plant(batch[0].case.plant)
        model = nhstab.Model(plant, batch[0].fidelity)
        ctrls = [_controller(s) for s in batch]
        x0 = np.stack([model.initial_state(s.ic, s.mapping) for s in batch])
        dist = nhstab.THESIS_DISTURBANCE if batch[0].case.disturbance == "thesis" else None
        res = nhstab.simulate(model, ctrls, x0, horizon=HORIZON, dt=DT, output_dt=OUTPUT_DT,
                              disturbance=dist, store_trajectory=trajectories)
        records, frames = [], []
        for b, (s, c) in enumerate(zip(batch, ctrls, strict=True)):
            m = {k: v[b] for k, v in res.metrics.items()}
            rec = _record(s, plant, c, m, res.status[b], res.message[b])
            records.append(rec)
            if trajectories:
                frames.append(res.to_frame(b).assign(run_id=rec["run_id"]))
        store.write_segment(records, pd.concat(frames, ignore_index=True) if frames else None,
                            sweep_id=sweep_id)
        for i, rec in zip(idx, records, strict=True):
            ids[i] = rec["run_id"]
    return [str(r) for r in ids]


def reproduction_specs(cases: Sequence[str] | None = None) -> list[Spec]:
    """What ``nhstab reproduce`` runs (issue 9): each case at three fidelities, at thesis and
    chained also from the chart IC, sigma_process from the same ICs at chained and physical,
    and asmcbf_fl_1 with the oracle adaptation. (Unlike ``nhstab reproduce``, the chart rows
    are kept where both mappings give the same state.)"""
    out = []
    for c in CASES:
        if cases is not None and c.name not in cases:
            continue
        for adaptation in ("leakage", "oracle") if c.law == "asmc_bf" else ("leakage",):
            for fid in nhstab.FIDELITIES:
                out.append(Spec(c, c.law, fid, adaptation, c.ic))
            for fid in ("thesis", "chained"):
                out.append(Spec(c, c.law, fid, adaptation, c.ic, ic_mapping="chart"))
        for fid in ("chained", "physical"):
            out.append(Spec(c, "sigma_process", fid, None, c.ic))
    return out


def sweep_specs(n: int, seed: int = 0) -> list[Spec]:
    """``n`` runs of asmc_fl_3's law from random ICs, alternately at ``thesis`` and ``chained``
    fidelity (a small sweep with several outcomes)."""
    rng = np.random.default_rng(seed)
    c = next(c for c in CASES if c.name == "asmc_fl_3")
    box = np.array([1.0, 1.0, 0.5, 0.5, 0.5, 0.5])
    return [Spec(c, c.law, ("thesis", "chained")[i % 2], "leakage",
                 tuple(float(v) for v in rng.uniform(-box, box))) for i in range(n)]


class _TableParser(HTMLParser):
    """Collects every ``<table id=...>``: header ``data-key``s and rows of (value, text)."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: dict[str, dict] = {}
        self._table = None
        self._cell = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self._table = self.tables.setdefault(a.get("id", ""), {"keys": [], "rows": []})
        elif self._table is not None and tag == "th":
            self._table["keys"].append(a.get("data-key"))
        elif self._table is not None and tag == "tr":
            self._row = []
        elif self._table is not None and tag == "td":
            self._cell = [a.get("data-value"), ""]

    def handle_data(self, data):
        if self._cell is not None:
            self._cell[1] += data

    def handle_endtag(self, tag):
        if tag == "td" and self._cell is not None:
            self._row.append((self._cell[0], self._cell[1].strip()))
            self._cell = None
        elif tag == "tr" and self._table is not None and getattr(self, "_row", None):
            self._table["rows"].append(self._row)
            self._row = []
        elif tag == "table":
            self._table = None


def parse_tables(html: str) -> dict[str, dict]:
    """The tables of a report page by id: ``{"keys": [...], "rows": [[(value, text), ...]]}``."""
    p = _TableParser()
    p.feed(html)
    return p.tables
