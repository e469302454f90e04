# The results store (docs/store.md). Point root at shared storage to run on a cluster.
defaults:
  - store_schema
  - _self_
root: ./results
rerun: false     # true: run again even when the store already has the run
