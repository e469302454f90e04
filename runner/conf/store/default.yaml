# The results store (docs/store.md). Point root at shared storage to run on a cluster.
defaults:
  - store_schema
  - _self_
root: ./results
rerun: false     # true: run again even when the store already has the run
lease: 600       # seconds a claim stays valid without a heartbeat (refreshed every lease/4 while held)
wait_timeout: 3600  # seconds a sweep waits at its end for runs other processes hold (null: no limit)
warn_trajectory_bytes: 1.0e9  # a sweep warns before it runs past this many trajectory bytes (null: never)
