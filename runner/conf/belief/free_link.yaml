# A belief preset with the free link's parameters (conf/plant/free_link.yaml): change some,
# e.g. `plant=free_link fidelity=physical belief=free_link belief.m=1.2` (docs/robustness.md).
defaults:
  - /plant@_here_: free_link
  - _self_
