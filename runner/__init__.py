"""runner: the face of nhstab. Hydra app (``nhstab-run``), config schema, sweep execution and
the ``nhstab`` CLI (docs/cli.md); Hydra's DictConfig stops here (docs/architecture.md).

Python API for stored runs (pandas frames, from :class:`nhstab.store.Store`)::

    from runner import load_runs, load_trajectory
    runs = load_runs("controller = 'asmc' AND settled", store="results")
    traj = load_trajectory(runs.run_id[0], store="results")

Running experiments from plain dicts (no Hydra): :func:`runner.execute.run_and_store`,
:func:`runner.execute.run_experiments`.
"""

from __future__ import annotations

import os

__all__ = ["load_runs", "load_trajectory", "DEFAULT_STORE"]

#: the default store root, as in conf/store/default.yaml
DEFAULT_STORE = "./results"


def _store(store):
    from nhstab.store import Store

    return store if isinstance(store, Store) else Store(store)


def load_runs(where: str | None = None, *, store: str | os.PathLike = DEFAULT_STORE):
    """The ``runs`` view (docs/store.md) as a DataFrame sorted by run id; ``where``: an SQL
    condition on it, e.g. ``"fidelity = 'physical' AND status = 'ok'"``."""
    return _store(store).load_runs(where)


def load_trajectory(run_id: str, *, store: str | os.PathLike = DEFAULT_STORE):
    """The trajectory table of one run (``t``, x1..x6, v1, v2, w, d1..d3, internals, ...); a
    KeyError if the run or its trajectory is not stored."""
    return _store(store).load_trajectory(run_id)
