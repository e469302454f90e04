# @package _global_
# Thesis case asmcbf_fl_1: thesis §5.1.3 (figs 5.11-5.13), disturbances d1..d3 on (technical notes §4).
# Claim: settles in < 5 s; sliding surfaces s -> 0 in about 5 s (shown, not judged).
# trivial_ic: the IC is the origin, so the claim holds trivially (notes §4).
# Gains: the asmc_bf defaults (controller/asmc_bf.yaml), which are this case's.
defaults:
  - override /plant: free_link
  - override /controller: asmc_bf
  - override /disturbance: thesis
  - override /ic: fixed

case:
  name: asmcbf_fl_1
  claimed_settling_s: 5.0
  claimed_surface_s: 5.0
  trivial_ic: true

ic:
  # [x, y, theta, x', y', theta'] in thesis notation
  values: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
  mapping: null   # positional at thesis/chained, chart at physical (notes §1)
