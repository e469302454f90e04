# A belief preset with the PPR's parameters (conf/plant/ppr.yaml): change some, e.g.
# `plant=ppr fidelity=physical belief=ppr belief.a1=2.5` (docs/robustness.md).
defaults:
  - /plant@_here_: ppr
  - _self_
