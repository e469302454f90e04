"""The results store: run segments of Parquet plus manifests, queried through DuckDB.

Layout, formats and guarantees: docs/store.md. The public API::

    from nhstab.store import Store, run_id, experiment_hash
    store = Store("results")
    store.write_segment(records, trajectories, sweep_id=...)
    store.load_runs("status = 'ok'"); store.load_trajectory(rid); store.query(sql)

``hostname()`` is the name the store gives this process's host in claims, temporary names and
records (``$NHSTAB_HOST`` if set, docs/cluster.md); ``pid_alive(pid)`` the test by which it
judges a process of the same host name.
"""

from ._fs import HOST_ENV, hostname, pid_alive
from .claims import Claimed
from .errors import QueryError, SettingError, StoreFault, fault_message
from .formats import to_csv, to_json, to_records
from .ids import (
    EXPERIMENT_KEYS,
    OPTIONAL_KEYS,
    canonical_json,
    experiment_hash,
    experiment_hashes,
    run_id,
    run_ids,
)
from .maintenance import PROBLEM_KINDS, Problem
from .segments import (
    FINAL_STATUSES,
    RESERVED_COLUMNS,
    STATUSES,
    STORE_COLUMNS,
    RunChunk,
    SegmentWriter,
)
from .store import Store

__all__ = [
    "Store", "SegmentWriter", "RunChunk", "Claimed", "Problem", "PROBLEM_KINDS", "QueryError",
    "StoreFault", "SettingError", "fault_message",
    "run_id", "run_ids", "experiment_hash", "experiment_hashes", "canonical_json",
    "EXPERIMENT_KEYS", "OPTIONAL_KEYS",
    "STATUSES", "FINAL_STATUSES", "STORE_COLUMNS", "RESERVED_COLUMNS",
    "to_json", "to_csv", "to_records", "hostname", "pid_alive", "HOST_ENV",
]
