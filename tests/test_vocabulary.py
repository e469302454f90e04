"""Each concept's names are declared once (issue 12): statuses and fidelities in
nhstab.vocabulary, the chained state's names in nhstab.layout; everything else reads them."""

from __future__ import annotations

import re
from pathlib import Path

import nhstab.layout as layout
import nhstab.vocabulary as vocab

ROOT = Path(__file__).resolve().parent.parent
#: a tuple or list literal spelling a concept's names again
SPELLED = {
    "statuses": re.compile(r"""["']ok["'],\s*["']diverged["'],\s*["']left_domain["']"""),
    "fidelities": re.compile(r"""["']thesis["'],\s*["']chained["'],\s*["']physical["']"""),
    "state names": re.compile(r"""["']x1["'],\s*["']x2["'],\s*["']x3["'],\s*["']x4["'],"""
                              r"""\s*["']x5["'],\s*["']x6["']"""),
}
DECLARED = {"nhstab/vocabulary.py", "nhstab/layout.py"}
#: nhstab/kernel.py's channel layout still lists x1..x6 (that module is another issue's; its
#: statuses are derived): the one place left, named here so that no new one appears
LEFT = {("state names", "nhstab/kernel.py")}


def test_the_names_are_the_declared_objects():
    from nhstab import kernel, models, store
    from nhstab.controllers import linear
    from reports import figures
    from runner import sweep
    from runner.studies import reproduce

    assert kernel.STATUS_NAMES is vocab.SIMULATION_STATUSES
    assert store.STATUSES is vocab.STATUSES and store.FINAL_STATUSES is vocab.FINAL_STATUSES
    assert sweep.SUMMARY_KEYS[:len(vocab.STATUSES)] == vocab.STATUSES
    assert models.FIDELITIES is reproduce.FIDELITIES is vocab.FIDELITIES
    assert models.MAPPINGS is vocab.MAPPINGS
    assert models.CHAINED_NAMES is linear._COLS is figures.STATE_CHANNELS is \
        layout.CHAINED_NAMES
    assert vocab.FINAL_STATUSES == set(vocab.STATUSES) - {vocab.FAILED}


def test_no_module_spells_them_again():
    found = []
    for folder in ("nhstab", "runner", "reports", "hydra_plugins"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel in DECLARED:
                continue
            text = path.read_text()
            found += [(what, rel) for what, pat in SPELLED.items()
                      if pat.search(text) and (what, rel) not in LEFT]
    assert not found, found
